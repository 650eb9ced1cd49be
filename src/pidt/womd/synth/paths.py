"""The SDC's route paths, as WOMD's `path_samples/*` (Waymax `Paths`).

A scenario's paths are polylines along lane centres from near the SDC's start:
its own route (on route: the walk in the lane graph it drives, and the route
it takes on after a lane change), then every other legal continuation from
the first lane of each (off route), from `routes.continuations`.  Each starts
`PATH_BEHIND` metres behind the SDC's position at log step 0 (or at its lane's
start) and is sampled every `PATH_SPACING` metres for up to K points, so a
path is 399.5 m long unless its lanes end at the map's edge first (its later
points are then invalid: a path that ends).  An own route shorter than that
is extended along the first continuation of its last lane (where the SDC
drives after the log ends does not change any metric).  At most P paths:
the on-route ones first, then the others in depth-first successor order.

Shapes follow Waymax's parse spec: P = 45 paths of K = 800 points.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pidt.womd import features as F
from pidt.womd.synth.maps import Map
from pidt.womd.synth.routes import PATH_DS, continuations, make_path

PATH_SPACING = 0.5  # m between path samples
PATH_BEHIND = 10.0  # m of path behind the SDC's logged start


@dataclasses.dataclass
class PathSamples:
    """Path samples in the map's local frame."""

    xy: np.ndarray  # [P, K, 2]
    valid: np.ndarray  # [P, K] bool
    lane: np.ndarray  # [P, K] int: lane index into map.lanes, -1 where invalid
    arc_length: np.ndarray  # [P, K] m from each path's first point, -1 where invalid
    on_route: np.ndarray  # [P] bool
    routes: list  # the lane routes of the valid paths, in path order


def _begin(m: Map, route: list, xy) -> float:
    """Arc length on `route`'s centre path PATH_BEHIND behind the point nearest `xy`."""
    path = make_path(m, route)
    i = int(np.argmin(np.hypot(path.xy[:, 0] - xy[0], path.xy[:, 1] - xy[1])))
    return max(i * PATH_DS - PATH_BEHIND, 0.0)


def _extend(m: Map, route: list, length: float) -> list:
    """`route` continued along the first continuation of its last lane until
    its lanes add up to `length` metres (or the map ends)."""
    total = sum(m.lanes[k].length for k in route)
    if total >= length or not m.lanes[route[-1]].successors:
        return list(route)
    last = route[-1]
    more = continuations(m, last, length - total + m.lanes[last].length, limit=1)[0]
    return list(route) + more[1:]


def _same_lanes(a: list, b: list) -> bool:
    n = min(len(a), len(b))
    return a[:n] == b[:n]


def sdc_path_samples(m: Map, own_routes: list, start_xy, num_paths: int = F.NUM_PATHS,
                     num_points: int = F.NUM_PATH_POINTS, spacing: float = PATH_SPACING) -> PathSamples:
    """Path samples for an SDC at `start_xy` (log step 0) whose own routes are
    `own_routes` (its route first, then each route taken on at a lane change)."""
    reach = (num_points - 1) * spacing
    chosen = []  # (route, begin, on_route)
    owns = []
    for route in own_routes:
        begin = _begin(m, route, start_xy)
        route = _extend(m, list(route), begin + reach)
        if not any(_same_lanes(route, r) for r, _ in owns):
            owns.append((route, begin))
            chosen.append((route, begin, True))
    for first, begin in list(owns):
        for alt in continuations(m, first[0], begin + reach):
            if any(_same_lanes(alt, r) for r, _, _ in chosen):
                continue
            chosen.append((alt, begin, False))
    chosen = chosen[:num_paths]

    xy = np.full((num_paths, num_points, 2), -1.0)
    valid = np.zeros((num_paths, num_points), bool)
    lane = np.full((num_paths, num_points), -1, np.int64)
    arc = np.full((num_paths, num_points), -1.0)
    on_route = np.zeros(num_paths, bool)
    s_rel = np.arange(num_points) * spacing
    for p, (route, begin, on) in enumerate(chosen):
        path = make_path(m, route)
        s = begin + s_rel
        ok = s <= path.length + 1e-9
        su = np.arange(path.xy.shape[0]) * PATH_DS
        xy[p, ok, 0] = np.interp(s[ok], su, path.xy[:, 0])
        xy[p, ok, 1] = np.interp(s[ok], su, path.xy[:, 1])
        which = np.clip(np.searchsorted(path.starts, s[ok], side="right") - 1, 0, len(route) - 1)
        lane[p, ok] = np.asarray(route)[which]
        arc[p, ok] = s_rel[ok]
        valid[p] = ok
        on_route[p] = on
    return PathSamples(xy, valid, lane, arc, on_route, [r for r, _, _ in chosen])
