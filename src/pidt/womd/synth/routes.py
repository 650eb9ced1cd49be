"""Routes: walks in a map's lane graph, and the paths vehicles drive along them.

A route is a list of lane indices, each a successor of the one before.  Its
`Path` samples the joined lane centres every `PATH_DS` metres and carries
what the traffic model needs along it: the speed envelope (curvature-limited
speed with braking ahead of bends) and a small lane-keeping wander (drivers
do not hold the lane centre to the centimetre; WOMD's SDC curvature on
straight roads is ~0.001-0.005 1/m).

`continuations` enumerates every legal route from a lane, the raw material
of WOMD-style `path_samples` (the SDC's own route plus its alternatives).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pidt.womd.synth.curves import join, left
from pidt.womd.synth.maps import Map

PATH_DS = 0.25  # m between samples of a vehicle's path
LATERAL_ACCEL = 2.2  # m/s^2 design lateral acceleration in bends
BRAKE = 1.5  # m/s^2 comfortable braking ahead of a bend
WANDER_AMPLITUDE = (0.04, 0.15)  # m, lane-keeping wander per component
WANDER_WAVELENGTH = (18.0, 60.0)  # m


@dataclasses.dataclass
class Path:
    lanes: list  # lane indices in driving order
    starts: np.ndarray  # [K] arc length at which each lane starts
    xy: np.ndarray  # [P, 2] samples every PATH_DS
    h: np.ndarray  # [P] heading, unwrapped
    vmax: np.ndarray  # [P] speed envelope (m/s)
    length: float


ROUTE_AHEAD = 200.0  # m of route beyond a vehicle's start: 9 s at up to ~20 m/s and a margin


def random_route(m: Map, lane: int, rng, min_length=None, first=None, s=0.0) -> list:
    """A random walk from `lane` until `min_length` metres (default: ROUTE_AHEAD
    past arc length `s` on the lane) or a dead end; `first`, if a successor of
    `lane`, is taken as the first step."""
    min_length = s + ROUTE_AHEAD if min_length is None else min_length
    route, total = [lane], m.lanes[lane].length
    while total < min_length and m.lanes[route[-1]].successors:
        succ = m.lanes[route[-1]].successors
        nxt = first if first is not None and len(route) == 1 and first in succ else \
            succ[int(rng.integers(len(succ)))]
        route.append(nxt)
        total += m.lanes[nxt].length
    return route


def continuations(m: Map, lane: int, length: float, limit: int = 64) -> list:
    """Every route from `lane` (inclusive) that reaches `length` metres or ends
    at the map's edge, depth first in successor order; at most `limit`."""
    out, stack = [], [([lane], m.lanes[lane].length)]
    while stack and len(out) < limit:
        route, total = stack.pop()
        succ = m.lanes[route[-1]].successors
        if total >= length or not succ:
            out.append(route)
            continue
        for nxt in reversed(succ):
            stack.append((route + [nxt], total + m.lanes[nxt].length))
    return out


def wander(rng, components: int = 2):
    """Random lane-keeping wander: (amplitude, wavenumber, phase) per component."""
    return [(rng.uniform(*WANDER_AMPLITUDE), 2 * np.pi / rng.uniform(*WANDER_WAVELENGTH),
             rng.uniform(0, 2 * np.pi)) for _ in range(components)]


def make_path(m: Map, route: list, sway=()) -> Path:
    """The path along `route`, sampled every PATH_DS, with lateral `sway`
    (from `wander`) added: d(s) = sum A sin(k s + phase)."""
    key = tuple(route)
    base = m.path_cache.get(key)
    if base is None:
        base = m.path_cache[key] = _centre_path(m, route)
    if not sway:
        return base
    su = np.arange(base.xy.shape[0]) * PATH_DS
    d = np.zeros_like(su)
    dd = np.zeros_like(su)
    for a, k, p in sway:
        ph = k * su + p
        d += a * np.sin(ph)
        dd += (a * k) * np.cos(ph)
    xy = base.xy + d[:, None] * left(base.h)
    return Path(base.lanes, base.starts, xy, base.h + np.arctan(dd), base.vmax, base.length)


def _centre_path(m: Map, route: list) -> Path:
    """The path along the lane centres of `route`, with its speed envelope."""
    curve = join(*[m.lanes[k].curve for k in route])
    s = curve.s
    lengths = np.array([m.lanes[k].length for k in route])
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]]) * (s[-1] / max(lengths.sum(), 1e-9))
    su = np.arange(0.0, s[-1] + 1e-9, PATH_DS)
    xy = np.stack([np.interp(su, s, curve.xy[:, 0]), np.interp(su, s, curve.xy[:, 1])], -1)
    h = np.interp(su, s, curve.h)
    kappa = np.abs(np.gradient(h, PATH_DS)) if h.shape[0] > 1 else np.zeros_like(h)
    # Bends: |kappa| smoothed over ~2 m so a polyline's kinks do not count.
    kappa = np.convolve(kappa, np.ones(9) / 9, mode="same")
    limit = np.array([m.lanes[k].speed for k in route])[
        np.clip(np.searchsorted(starts, su, side="right") - 1, 0, len(route) - 1)]
    vcurve = np.minimum(limit, np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-4)))
    # Braking envelope: e(s)^2 = min over s' >= s of vcurve(s')^2 + 2 b (s' - s).
    q = vcurve ** 2 + 2 * BRAKE * su
    vmax = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2 * BRAKE * su, 0.0))
    return Path(list(route), starts, xy, h, vmax, float(su[-1]))


def lane_offsets(m: Map, path: Path) -> np.ndarray:
    """Arc length along `path` at which each lane starts, NaN if it is not on it.

    Lanes merging into a lane of the path (another predecessor of it) get the
    offset that puts their end at the merge point, and lanes branching off the
    same lane get the branch point: vehicles on them count as ahead on the
    path, so queues keep their order through merges and diverges.
    """
    off = np.full(len(m.lanes), np.nan)
    for lane, start in zip(path.lanes, path.starts):
        off[lane] = start
    for k in range(1, len(path.lanes)):
        x, start = path.lanes[k], path.starts[k]
        for y in m.lanes[x].predecessors:
            if np.isnan(off[y]):
                off[y] = start - m.lanes[y].length
        for z in m.lanes[path.lanes[k - 1]].successors:
            if np.isnan(off[z]):
                off[z] = start
    return off
