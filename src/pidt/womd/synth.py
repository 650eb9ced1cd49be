"""Procedurally generated driving scenarios, written as WOMD tf.Example records.

Each scenario is a small map (a straight or curved multi-lane road, a 4-way or
T junction with traffic lights, or a freeway on-ramp merge) and 91 steps at
10 Hz of traffic on it: vehicles follow lane paths with IDM longitudinal
control, change lanes on straight stretches when the leader is slow, queue at
red lights and merge in zipper order; cyclists ride in the rightmost lane,
pedestrians walk on the sidewalks and parked cars stand beside the road.  The
SDC (no lane changes) drives along its route to a goal point where it stops
if it gets there.

The records have exactly the keys, lengths and value kinds of real WOMD v1.x
tf.Example files (`RECORD_SPEC`): 128 object rows, 20000 roadgraph points
(padded with -1 / invalid), 16 traffic-light slots.

Guarantees for the logged SDC, by construction and enforced at the end:
the box yaw equals the velocity heading (or the lane heading when stopped),
|acceleration| <= 5.5 m/s^2, path curvature <= 1/7.75 1/m, at least 0.6 m
between its box and any road edge along straight lanes (turns are concentric
with the kerb), and no other object overlaps it: after simulation every object
that overlaps another one (boxes grown by 0.1 m) at some step is dropped, the
SDC never.

Everything is a function of (seed, index): `generate(seed, index)` returns the
same bytes every time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Iterable

import numpy as np
from tensorflow_datasets.proto import tf_example_pb2

from pidt.womd import features as F

DT = 0.1
NUM_STEPS = F.NUM_STEPS
NUM_OBJECTS = F.NUM_OBJECTS
NUM_LIGHTS = F.NUM_TRAFFIC_LIGHTS
NUM_RG_POINTS = 20000
SPACING = 0.5  # m between roadgraph samples
PATH_DS = 0.25  # m between samples of a vehicle's path

MAP_KINDS = ("straight", "curved", "junction4", "junction3", "merge")

# Roadgraph codes.
LANE_FREEWAY, LANE_SURFACE = 1, 2
BROKEN_WHITE, SOLID_WHITE, DOUBLE_WHITE = 6, 7, 8
BROKEN_YELLOW, BROKEN_DOUBLE_YELLOW, SOLID_YELLOW, DOUBLE_YELLOW, PASSING_YELLOW = 9, 10, 11, 12, 13
EDGE_BOUNDARY, EDGE_MEDIAN = 15, 16
STOP_SIGN, CROSSWALK = 17, 18

# Traffic-light codes (WOMD).
TL_UNKNOWN, TL_ARROW_STOP, TL_ARROW_CAUTION, TL_ARROW_GO = 0, 1, 2, 3
TL_STOP, TL_CAUTION, TL_GO, TL_FLASHING_STOP, TL_FLASHING_CAUTION = 4, 5, 6, 7, 8
GREEN, YELLOW, RED = 0, 1, 2

ACCEL_MIN, SDC_MAX_CURVATURE = -5.5, 1 / 7.75


# ---------------------------------------------------------------------------
# Geometry: dense polylines with exact headings


def _unit(h):
    return np.stack([np.cos(h), np.sin(h)], axis=-1)


def _left(h):
    return np.stack([-np.sin(h), np.cos(h)], axis=-1)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclasses.dataclass
class Curve:
    xy: np.ndarray  # [n, 2] float64
    h: np.ndarray  # [n] heading (unwrapped)

    @property
    def s(self):
        seg = np.hypot(*np.diff(self.xy, axis=0).T)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self):
        return float(self.s[-1])

    def offset(self, d):
        return Curve(self.xy + d * _left(self.h), self.h.copy())

    def reversed(self):
        return Curve(self.xy[::-1].copy(), self.h[::-1] + np.pi)

    def clip(self, s0, s1):
        s = self.s
        keep = (s >= s0 - 1e-9) & (s <= s1 + 1e-9)
        return Curve(self.xy[keep], self.h[keep])


def line(p0, h, length) -> Curve:
    n = max(2, int(math.ceil(length / SPACING)) + 1)
    t = np.linspace(0.0, length, n)
    return Curve(np.asarray(p0, float) + t[:, None] * _unit(h), np.full(n, float(h)))


def arc(p0, h0, radius, angle) -> Curve:
    """Arc from p0 with heading h0 turning by `angle` (positive = left)."""
    n = max(2, int(math.ceil(abs(angle) * radius / SPACING)) + 1)
    sign = 1.0 if angle > 0 else -1.0
    centre = np.asarray(p0, float) + sign * radius * _left(h0)
    h = h0 + np.linspace(0.0, angle, n)
    xy = centre - sign * radius * _left(h)
    return Curve(xy, h)


def join(*parts: Curve) -> Curve:
    out = [parts[0]]
    for p in parts[1:]:
        if p.xy.shape[0] < 2:
            continue
        last = out[-1]
        h = p.h + 2 * np.pi * np.round((last.h[-1] - p.h[0]) / (2 * np.pi))
        out.append(Curve(p.xy[1:], h[1:]))
    return Curve(np.concatenate([c.xy for c in out]), np.concatenate([c.h for c in out]))


def fillet(p_in, h_in, p_out, h_out, radius) -> Curve:
    """Line from p_in (heading h_in), an arc of `radius`, line to p_out (heading h_out)."""
    p_in, p_out = np.asarray(p_in, float), np.asarray(p_out, float)
    phi = float(_wrap(h_out - h_in))
    if abs(phi) < 1e-6:
        return line(p_in, h_in, float(np.dot(p_out - p_in, _unit(h_in))))
    u_in, u_out = _unit(h_in), _unit(h_out)
    # Intersection p_in + a u_in = p_out - b u_out.
    m = np.stack([u_in, u_out], axis=1)
    a, b = np.linalg.solve(m, p_out - p_in)
    tangent = radius * math.tan(abs(phi) / 2)
    l1, l2 = a - tangent, b - tangent
    if l1 < -1e-6 or l2 < -1e-6:
        raise ValueError(f"fillet radius {radius:.1f} does not fit ({l1:.2f}, {l2:.2f})")
    start = p_in + max(l1, 0.0) * u_in
    parts = []
    if l1 > 1e-3:
        parts.append(line(p_in, h_in, l1))
    bend = arc(start, h_in, radius, phi)
    parts.append(bend)
    if l2 > 1e-3:
        parts.append(line(bend.xy[-1], h_in + phi, l2))
    return join(*parts)


def max_fillet_radius(p_in, h_in, p_out, h_out) -> float:
    p_in, p_out = np.asarray(p_in, float), np.asarray(p_out, float)
    phi = float(_wrap(h_out - h_in))
    m = np.stack([_unit(h_in), _unit(h_out)], axis=1)
    a, b = np.linalg.solve(m, p_out - p_in)
    return min(a, b) / math.tan(abs(phi) / 2)


# ---------------------------------------------------------------------------
# Maps


@dataclasses.dataclass
class Lane:
    curve: Curve
    type: int
    speed: float  # speed limit, m/s
    straight: bool = False
    connector: bool = False
    approach: int = -1  # signal approach of a junction connector, -1 = none
    movement: str = ""  # "L", "S", "R" for connectors
    successors: list = dataclasses.field(default_factory=list)
    predecessors: list = dataclasses.field(default_factory=list)
    left: int = -1  # parallel straight neighbour lanes (same direction, same s range)
    right: int = -1
    rightmost: bool = False
    id: int = 0

    def __post_init__(self):
        self.length = self.curve.length


@dataclasses.dataclass
class Strip:
    """A straight stretch of road beside which sidewalks and parking lie."""

    origin: np.ndarray  # on the road reference line
    heading: float
    length: float
    half_width_right: float  # distance from the reference to the right road edge
    half_width_left: float  # to the left edge; None-like (-1) = no left side usable
    sidewalks: bool = True


@dataclasses.dataclass
class Map:
    kind: str
    lanes: list = dataclasses.field(default_factory=list)
    features: list = dataclasses.field(default_factory=list)  # (type, Curve or xy [n,2])
    strips: list = dataclasses.field(default_factory=list)
    num_approaches: int = 0
    signalized: bool = False
    flashing_stop_approaches: tuple = ()  # unsignalized: approaches that must stop (and wait)

    def add_lane(self, lane: Lane) -> int:
        self.lanes.append(lane)
        return len(self.lanes) - 1

    def connect(self, a: int, b: int):
        self.lanes[a].successors.append(b)
        self.lanes[b].predecessors.append(a)

    def add(self, rg_type: int, curve):
        self.features.append((rg_type, curve))

    @property
    def junction(self):
        return self.kind in ("junction4", "junction3")


def _set_neighbours(m: Map, group: list):
    """group: lane indices of parallel straight lanes, ordered left to right."""
    for a, b in zip(group[:-1], group[1:]):
        m.lanes[a].right, m.lanes[b].left = b, a
    if group:
        m.lanes[group[-1]].rightmost = True


def _road(m: Map, ref: Curve, n_fwd: int, n_bwd: int, width: float, shoulder: float,
          lane_type: int, speed: float, straight: bool, rng, edges=True, centre_type=None):
    """Lanes, lines and (optionally) edges of a road along `ref` (forward = ref direction,
    on its right; backward lanes on its left).  Returns (forward, backward) lane indices,
    each ordered from the centre line outwards."""
    fwd, bwd = [], []
    for k in range(n_fwd):
        fwd.append(m.add_lane(Lane(ref.offset(-(k + 0.5) * width), lane_type, speed, straight)))
    for k in range(n_bwd):
        bwd.append(m.add_lane(Lane(ref.offset((k + 0.5) * width).reversed(), lane_type, speed,
                                   straight)))
    if straight:
        _set_neighbours(m, fwd)
        _set_neighbours(m, bwd)
    else:
        for group in (fwd, bwd):
            if group:
                m.lanes[group[-1]].rightmost = True
    if n_fwd and n_bwd:
        ctype = centre_type or int(rng.choice([DOUBLE_YELLOW, DOUBLE_YELLOW, BROKEN_DOUBLE_YELLOW,
                                               PASSING_YELLOW, SOLID_YELLOW]))
        m.add(ctype, ref)
    white = BROKEN_WHITE if rng.random() < 0.85 else SOLID_WHITE
    for k in range(1, n_fwd):
        m.add(white, ref.offset(-k * width))
    for k in range(1, n_bwd):
        m.add(white, ref.offset(k * width).reversed())
    if shoulder > 0.3:
        if n_fwd:
            m.add(SOLID_WHITE, ref.offset(-n_fwd * width))
        if n_bwd:
            m.add(SOLID_WHITE, ref.offset(n_bwd * width).reversed())
    if edges:
        m.add(EDGE_BOUNDARY, ref.offset(-(n_fwd * width + shoulder)))
        m.add(EDGE_BOUNDARY, ref.offset(n_bwd * width + shoulder).reversed())
    return fwd, bwd


def _crosswalk(m: Map, centre, heading, half_width, depth=4.0):
    """Crosswalk polygon across a road whose direction is `heading`."""
    u, n = _unit(heading), _left(heading)
    c = np.asarray(centre, float)
    pts = [c - depth / 2 * u - half_width * n, c - depth / 2 * u + half_width * n,
           c + depth / 2 * u + half_width * n, c + depth / 2 * u - half_width * n]
    m.add(CROSSWALK, np.stack(pts))


def map_straight(rng) -> Map:
    m = Map("straight")
    length = rng.uniform(380, 480)
    one_way = rng.random() < 0.2
    n_fwd = int(rng.integers(2, 5)) if one_way else int(rng.integers(1, 4))
    n_bwd = 0 if one_way else int(rng.integers(1, 4))
    width = rng.uniform(3.3, 3.8)
    shoulder = rng.choice([0.0, rng.uniform(0.5, 2.5)])
    lane_type = LANE_FREEWAY if one_way and rng.random() < 0.5 else LANE_SURFACE
    speed = rng.uniform(20, 28) if lane_type == LANE_FREEWAY else rng.uniform(10, 17)
    ref = line((-length / 2, 0.0), 0.0, length)
    _road(m, ref, n_fwd, n_bwd, width, shoulder, lane_type, speed, True, rng)
    hw_r, hw_l = n_fwd * width + shoulder, n_bwd * width + shoulder
    if rng.random() < 0.4 and lane_type == LANE_SURFACE:
        _crosswalk(m, (rng.uniform(-length / 4, length / 4), (hw_l - hw_r) / 2), 0.0,
                   (hw_l + hw_r) / 2)
    m.strips.append(Strip(ref.xy[0], 0.0, length, hw_r, hw_l, lane_type == LANE_SURFACE))
    return m


def map_curved(rng) -> Map:
    m = Map("curved")
    radius = rng.uniform(60, 250)
    angle = rng.uniform(0.5, 1.6) * rng.choice([-1, 1])
    l1, l2 = rng.uniform(100, 160), rng.uniform(100, 160)
    ref = join(line((0.0, 0.0), 0.0, l1), arc((l1, 0.0), 0.0, radius, angle))
    ref = join(ref, line(ref.xy[-1], angle, l2))
    n = int(rng.integers(1, 3))
    width = rng.uniform(3.4, 3.8)
    shoulder = rng.choice([0.0, rng.uniform(0.5, 1.5)])
    speed = min(rng.uniform(11, 20), math.sqrt(2.5 * (radius - 3 * width)))
    _road(m, ref, n, n, width, shoulder, LANE_SURFACE, speed, False, rng)
    hw = n * width + shoulder
    m.strips.append(Strip(ref.xy[0], 0.0, l1 - 5, hw, hw))
    end = ref.xy[-1] - l2 * _unit(angle) + 5 * _unit(angle)
    m.strips.append(Strip(end, float(angle), l2 - 5, hw, hw))
    return m


def map_junction(rng, arms: int) -> Map:
    m = Map("junction4" if arms == 4 else "junction3")
    angles = [0.0, np.pi / 2, np.pi, 3 * np.pi / 2][:arms]
    n = int(rng.integers(1, 4))
    width = rng.uniform(3.3, 3.7)
    shoulder = rng.choice([0.0, rng.uniform(0.3, 1.0)])
    big_w = n * width + shoulder
    kerb = rng.uniform(6.0, 12.0)  # corner radius
    r = big_w + kerb + 5.0  # stop line distance from the centre
    arm_len = min(rng.uniform(115, 140), 16000.0 / (arms * (4 * n + 2) * 2 * 1.15) * SPACING)
    speed = rng.uniform(10, 15)
    m.signalized = arms == 4 or rng.random() < 0.6
    m.num_approaches = arms
    if not m.signalized:
        m.flashing_stop_approaches = (1,)  # the minor road of the T
    incoming, outgoing = [], []
    for a, th in enumerate(angles):
        ref = line(r * _unit(th), th, arm_len)  # outward
        fwd, bwd = _road(m, ref, n, n, width, shoulder, LANE_SURFACE, speed, True, rng,
                         edges=False)
        outgoing.append(fwd)
        incoming.append(bwd)
        _crosswalk(m, (r - 2.75) * _unit(th), th, big_w)
        m.strips.append(Strip(ref.xy[0] + 3 * _unit(th), th, arm_len - 3, big_w, big_w))
        if not m.signalized and a in m.flashing_stop_approaches:
            m.add(STOP_SIGN, (r * _unit(th) + 0.5 * width * _left(th))[None])
    # Kerbs: one edge polyline per pair of neighbouring arms (road on the left).
    for a in range(arms):
        b = (a + 1) % arms
        ta, tb = angles[a], angles[b] if b else angles[b] + 2 * np.pi
        far = r + arm_len
        p_in = far * _unit(ta) + big_w * _left(ta)
        p_out = far * _unit(tb) - big_w * _left(tb)
        if abs(_wrap(tb - ta - np.pi)) < 1e-6:  # the straight side of a T
            m.add(EDGE_BOUNDARY, line(p_in, ta + np.pi, float(np.linalg.norm(p_out - p_in))))
        else:
            m.add(EDGE_BOUNDARY, fillet(p_in, ta + np.pi, p_out, tb, kerb))
    e = width / 2 + shoulder
    for a in range(arms):
        for b in range(arms):
            if a == b:
                continue
            phi = _wrap(angles[b] - angles[a] - np.pi)
            move = "S" if abs(phi) < 0.3 else ("L" if phi > 0 else "R")
            if not m.signalized and move == "L" and a not in m.flashing_stop_approaches:
                continue  # no unprotected left turns across the major road
            for k, lane in enumerate(incoming[a]):
                if move == "L" and k != 0 or move == "R" and k != n - 1:
                    continue
                k_out = {"L": 0, "R": n - 1, "S": k}[move]
                out = outgoing[b][k_out]
                src, dst = m.lanes[lane].curve, m.lanes[out].curve
                p_in, h_in, p_out, h_out = src.xy[-1], src.h[-1], dst.xy[0], dst.h[0]
                if move == "S":
                    curve = line(p_in, h_in, float(np.linalg.norm(p_out - p_in)))
                elif move == "R":
                    curve = fillet(p_in, h_in, p_out, h_out, kerb + e)
                else:
                    radius = 0.8 * max_fillet_radius(p_in, h_in, p_out, h_out)
                    curve = fillet(p_in, h_in, p_out, h_out, radius)
                c = m.add_lane(Lane(curve, LANE_SURFACE, speed, False, True, a, move))
                m.connect(lane, c)
                m.connect(c, out)
    return m


def map_merge(rng) -> Map:
    m = Map("merge")
    n = int(rng.integers(2, 4))
    width = rng.uniform(3.5, 3.8)
    half = rng.uniform(230, 260)
    speed = rng.uniform(22, 28)
    y_r = -(n - 0.5) * width  # rightmost main lane centre
    y_aux = -(n + 0.5) * width
    x_merge = rng.uniform(20, 80)
    taper = rng.uniform(50, 70)
    aux = rng.uniform(40, 80)
    x_aux = x_merge - taper - aux
    # Reverse curves for the taper (lateral shift = width over `taper`).
    beta = 2 * math.atan(width / taper)
    rad = taper / (2 * math.sin(beta))
    alpha = rng.uniform(0.12, 0.25)
    ramp_in = rng.uniform(120, 160)
    ramp_rad = 300.0
    p_aux = np.array([x_aux, y_aux])
    # Entry: straight at heading alpha, then an arc to heading 0 ending at p_aux.
    bend_start = p_aux - np.array([ramp_rad * math.sin(alpha), ramp_rad * (1 - math.cos(alpha))])
    start = bend_start - ramp_in * _unit(alpha)
    ramp = join(line(start, alpha, ramp_in), arc(bend_start, alpha, ramp_rad, -alpha),
                line(p_aux, 0.0, aux))
    ramp = join(ramp, arc(ramp.xy[-1], 0.0, rad, beta))
    ramp = join(ramp, arc(ramp.xy[-1], beta, rad, -beta))
    ramp.xy[-1] = (x_merge, y_r)  # exact end on the main lane
    x0, x1 = -half, half
    main = []
    for k in range(n):
        y = -(k + 0.5) * width
        if k < n - 1:
            main.append(m.add_lane(Lane(line((x0, y), 0.0, x1 - x0), LANE_FREEWAY, speed, True)))
    up = m.add_lane(Lane(line((x0, y_r), 0.0, x_merge - x0), LANE_FREEWAY, speed, True))
    down = m.add_lane(Lane(line((x_merge, y_r), 0.0, x1 - x_merge), LANE_FREEWAY, speed, True))
    rlane = m.add_lane(Lane(ramp, LANE_FREEWAY, speed, False))
    m.lanes[rlane].rightmost = True
    m.connect(up, down)
    m.connect(rlane, down)
    # Lane-change neighbours: the full-length lanes and the split rightmost lane.
    _set_neighbours(m, main)
    if main:
        m.lanes[main[-1]].rightmost = False
        m.lanes[main[-1]].right = up
        m.lanes[up].left = main[-1]
    m.lanes[up].rightmost = m.lanes[down].rightmost = True
    # Lines.
    m.add(SOLID_YELLOW, line((x0, 0.0), 0.0, x1 - x0))
    for k in range(1, n):
        m.add(BROKEN_WHITE, line((x0, -k * width), 0.0, x1 - x0))
    m.add(SOLID_WHITE, line((x0, -n * width), 0.0, x_aux - x0))
    m.add(BROKEN_WHITE, line((x_aux, -n * width), 0.0, x_merge - taper - x_aux))
    # Edges: median side, then the gore (main right edge, a blunt nose, back along the
    # ramp's left edge), then the ramp's right edge continuing as the main right edge.
    m.add(EDGE_MEDIAN, line((x1, 0.5), np.pi, x1 - x0))
    ramp_left = ramp.offset(width / 2)
    gap = -n * width - ramp_left.xy[:, 1]  # how far the ramp's left edge is below the main edge
    nose_i = int(np.nonzero(gap >= 1.2)[0].max())
    x_nose = ramp_left.xy[nose_i, 0]
    gore_main = line((x0, -n * width), 0.0, x_nose - x0)
    nose = line((x_nose, -n * width), -np.pi / 2, gap[nose_i])
    back = Curve(ramp_left.xy[:nose_i + 1], ramp_left.h[:nose_i + 1]).reversed()
    back.xy[0] = nose.xy[-1]
    m.add(EDGE_BOUNDARY, join(gore_main, nose, back))
    right = ramp.offset(-width / 2)
    right.xy[-1] = (x_merge, -n * width)
    m.add(EDGE_BOUNDARY, join(right, line((x_merge, -n * width), 0.0, x1 - x_merge)))
    m.strips.append(Strip(np.array([x0, 0.0]), 0.0, x1 - x0, -1.0, 0.5, False))
    return m


def build_map(rng, kind: str) -> Map:
    if kind == "straight":
        return map_straight(rng)
    if kind == "curved":
        return map_curved(rng)
    if kind == "junction4":
        return map_junction(rng, 4)
    if kind == "junction3":
        return map_junction(rng, 3)
    if kind == "merge":
        return map_merge(rng)
    raise ValueError(f"unknown map kind {kind!r}; known: {MAP_KINDS}")


# ---------------------------------------------------------------------------
# Vehicle paths


@dataclasses.dataclass
class Path:
    lanes: list  # lane indices in driving order
    starts: np.ndarray  # [K] arc length at which each lane starts
    xy: np.ndarray  # [P, 2] samples every PATH_DS
    h: np.ndarray  # [P] heading, unwrapped
    length: float


def random_route(m: Map, lane: int, rng, min_length=450.0, first=None) -> list:
    route, total = [lane], m.lanes[lane].length
    while total < min_length and m.lanes[route[-1]].successors:
        succ = m.lanes[route[-1]].successors
        nxt = first if first is not None and len(route) == 1 and first in succ else \
            succ[int(rng.integers(len(succ)))]
        route.append(nxt)
        total += m.lanes[nxt].length
    return route


def make_path(m: Map, route: list) -> Path:
    curve = join(*[m.lanes[k].curve for k in route])
    s = curve.s
    lengths = np.array([m.lanes[k].length for k in route])
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    su = np.arange(0.0, s[-1] + 1e-9, PATH_DS)
    xy = np.stack([np.interp(su, s, curve.xy[:, 0]), np.interp(su, s, curve.xy[:, 1])], -1)
    h = np.interp(su, s, curve.h)
    return Path(list(route), starts * (s[-1] / max(lengths.sum(), 1e-9)), xy, h, float(su[-1]))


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


# ---------------------------------------------------------------------------
# Traffic simulation


@dataclasses.dataclass
class Agents:
    """Per-object logs in the local map frame, float64, [O, T]."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray  # bool
    length: np.ndarray  # [O]
    width: np.ndarray
    height: np.ndarray
    type: np.ndarray  # [O] int
    sdc: int  # row of the SDC


def light_schedule(m: Map, rng) -> np.ndarray:
    """[approaches, T] GREEN / YELLOW / RED."""
    t = np.arange(NUM_STEPS)
    if not m.junction:
        return np.zeros((0, NUM_STEPS), np.int64)
    if not m.signalized:
        out = np.full((m.num_approaches, NUM_STEPS), GREEN)
        out[list(m.flashing_stop_approaches)] = RED
        return out
    green = rng.integers(60, 121, m.num_approaches)
    yellow, all_red = 30, 20
    phase = green + yellow + all_red
    cycle = int(phase.sum())
    tc = (t + int(rng.integers(cycle))) % cycle
    out = np.full((m.num_approaches, NUM_STEPS), RED)
    begin = 0
    for a in range(m.num_approaches):
        local = tc - begin
        out[a, (local >= 0) & (local < green[a])] = GREEN
        out[a, (local >= green[a]) & (local < green[a] + yellow)] = YELLOW
        begin += int(phase[a])
    return out


def _spawn_groups(m: Map) -> list:
    """Non-connector lanes; lanes ending in the same merge are spawned as one queue."""
    groups, seen = [], set()
    for i, lane in enumerate(m.lanes):
        if lane.connector or i in seen:
            continue
        group = [i]
        if len(lane.successors) == 1:
            succ = m.lanes[lane.successors[0]]
            if not succ.connector and len(succ.predecessors) > 1:
                group = [p for p in succ.predecessors if not m.lanes[p].connector]
        seen.update(group)
        groups.append(group)
    return groups


class Traffic:
    def __init__(self, m: Map, rng, lights: np.ndarray):
        self.m, self.rng, self.lights = m, rng, lights
        self.paths: list = []
        self.rows: list = []  # dict per vehicle

    def add(self, lane, s, v, kind, length, width, height, desired, path: Path):
        self.paths.append(path)
        self.rows.append(dict(s=s, v=v, kind=kind, length=length, width=width, height=height,
                              desired=desired))

    def _controlled(self, path: Path):
        for lane, start in zip(path.lanes, path.starts):
            ln = self.m.lanes[lane]
            if ln.connector and ln.approach >= 0:
                return start, ln.approach
        return np.inf, -1

    def run(self, sdc_goal: float) -> Agents:
        m, rng = self.m, self.rng
        nv = len(self.rows)
        col = lambda k: np.array([r[k] for r in self.rows], float)
        s, v = col("s"), col("v")
        length, width, height, desired = col("length"), col("width"), col("height"), col("desired")
        kind = np.array([r["kind"] for r in self.rows])
        is_sdc = kind == "sdc"
        cyclist = kind == "cyclist"
        headway = np.where(is_sdc, 1.5, rng.uniform(1.1, 2.0, nv))
        a_max = np.where(is_sdc, 1.8, rng.uniform(1.2, 2.2, nv))
        a_max = np.where(cyclist, 1.0, a_max)
        b_comf, s0 = 2.5, 2.0
        goal = np.where(is_sdc, sdc_goal, np.inf)
        pmax = max(p.xy.shape[0] for p in self.paths) + 4000
        kmax = 8
        pxy = np.zeros((nv, pmax, 2))
        ph = np.zeros((nv, pmax))
        plen = np.zeros(nv)
        seg_start = np.full((nv, kmax), np.inf)
        seg_lane = np.zeros((nv, kmax), np.int64)
        lane_off = np.full((nv, len(m.lanes)), np.nan)
        stop_s = np.full(nv, np.inf)
        stop_app = np.zeros(nv, np.int64)

        def set_path(i, path: Path):
            n = path.xy.shape[0]
            pxy[i, :n], ph[i, :n] = path.xy, path.h
            pxy[i, n:], ph[i, n:] = path.xy[-1], path.h[-1]
            plen[i] = path.length
            k = min(len(path.lanes), kmax)
            seg_start[i] = np.inf
            seg_start[i, :k], seg_lane[i, :k] = path.starts[:k], path.lanes[:k]
            lane_off[i] = lane_offsets(m, path)
            stop_s[i], app = self._controlled(path)
            stop_app[i] = max(app, 0)

        for i, p in enumerate(self.paths):
            set_path(i, p)

        # Lane changes: lateral offset d from the path, cosine profile.
        lc_t0 = np.full(nv, -1.0)
        lc_dur = np.ones(nv)
        lc_d0 = np.zeros(nv)
        lc_origin = np.full(nv, -1)
        cooldown = rng.uniform(0, 3, nv)
        committed = np.zeros(nv, bool)
        active = np.ones(nv, bool)
        rows = np.arange(nv)

        out = {k: np.zeros((nv, NUM_STEPS)) for k in ("x", "y", "yaw", "vx", "vy")}
        valid = np.zeros((nv, NUM_STEPS), bool)
        lanes_straight = np.array([ln.straight for ln in m.lanes])
        lane_origin = np.array([ln.curve.xy[0] for ln in m.lanes])
        lane_dir = np.array([_unit(ln.curve.h[0]) for ln in m.lanes])

        def sample(arr, s_):
            f = np.clip(s_ / PATH_DS, 0, pmax - 2)
            i0 = np.floor(f).astype(np.int64)
            w = (f - i0)
            a0 = arr[rows, i0]
            a1 = arr[rows, i0 + 1]
            w = w.reshape(w.shape + (1,) * (a0.ndim - 1))
            return a0 * (1 - w) + a1 * w

        for t in range(NUM_STEPS):
            time = t * DT
            # Lateral offset and its rate.
            tau = np.clip((time - lc_t0) / lc_dur, 0.0, 1.0)
            changing = (lc_t0 >= 0) & (tau < 1.0)
            d = np.where(lc_t0 >= 0, lc_d0 * 0.5 * (1 + np.cos(np.pi * tau)), 0.0)
            dd = np.where(changing, -lc_d0 * np.pi / (2 * lc_dur) * np.sin(np.pi * tau), 0.0)
            lc_origin = np.where(changing, lc_origin, -1)
            active &= s + length / 2 < plen - 0.5
            centre = sample(pxy, s)
            head = sample(ph, s)
            pos = centre + d[:, None] * _left(head)
            vel = v[:, None] * _unit(head) + dd[:, None] * _left(head)
            speed = np.hypot(vel[:, 0], vel[:, 1])
            yaw = np.where(speed > 1e-6, np.arctan2(vel[:, 1], vel[:, 0]), head)
            out["x"][:, t], out["y"][:, t] = pos[:, 0], pos[:, 1]
            out["vx"][:, t], out["vy"][:, t] = vel[:, 0], vel[:, 1]
            out["yaw"][:, t] = yaw
            valid[:, t] = active
            if t == NUM_STEPS - 1:
                break

            # Where everyone is, in lane terms.
            k = (seg_start <= s[:, None]).sum(axis=1) - 1
            lane = seg_lane[rows, k]
            s_lane = s - seg_start[rows, k]
            has2 = lc_origin >= 0
            lane2 = np.where(has2, lc_origin, lane)
            o2 = lane_origin[lane2]
            s_lane2 = np.where(has2, ((pos - o2) * lane_dir[lane2]).sum(-1), s_lane)
            g1 = lane_off[:, lane] + s_lane[None, :] - s[:, None]
            g2 = lane_off[:, lane2] + s_lane2[None, :] - s[:, None]
            g1 = np.where(g1 > 0, g1, np.inf)
            g2 = np.where(g2 > 0, g2, np.inf)
            ds = np.fmin(g1, g2)
            ds = np.where(np.isnan(ds), np.inf, ds)
            ds[rows, rows] = np.inf
            ds[:, ~active] = np.inf
            ds = np.where(ds < 100.0, ds - (length[:, None] + length[None, :]) / 2, np.inf)
            lead = np.argmin(ds, axis=1)
            gap = ds[rows, lead]
            v_lead = v[lead]

            def idm(gap_, v_lead_):
                s_star = s0 + np.maximum(0.0, v * headway + v * (v - v_lead_) /
                                         (2 * np.sqrt(a_max * b_comf)))
                s_star = np.where(np.isfinite(gap_), s_star, 0.0)
                return a_max * (1 - (v / np.maximum(desired, 0.1)) ** 4
                                - (s_star / np.maximum(gap_, 0.1)) ** 2)

            acc = idm(gap, v_lead)
            # Traffic lights: stop 1 m before the line if the light says so and we can.
            if self.lights.shape[0]:
                state = self.lights[stop_app, t]
                to_line = stop_s - s - length / 2
                need = v ** 2 / (2 * np.maximum(to_line - 1.0, 0.05))
                before = to_line > -0.2
                stop = before & ~committed & (
                    ((state == RED) & (need <= 6.0)) | ((state == YELLOW) & (need <= 3.0)))
                committed |= before & ~stop & (state != GREEN) & np.isfinite(stop_s)
                acc = np.where(stop, np.minimum(acc, idm(to_line - 1.0 + s0, 0.0)), acc)
            acc = np.where(np.isfinite(goal), np.minimum(acc, idm(goal - s + s0, 0.0)), acc)
            acc = np.clip(acc, ACCEL_MIN, a_max)
            v_new = np.maximum(0.0, v + acc * DT)
            s = s + DT * (v + v_new) / 2
            v = v_new
            cooldown -= DT

            # Lane changes (rare; a Python loop over the few candidates).
            cand = np.nonzero(active & ~is_sdc & ~cyclist & (lc_origin < 0) & (cooldown <= 0)
                              & (v > 6.0) & lanes_straight[lane])[0]
            for i in cand:
                ln = m.lanes[lane[i]]
                slow = np.isfinite(gap[i]) and gap[i] < 40 and v_lead[i] < desired[i] - 2.0
                if not (slow and rng.random() < 0.3) and rng.random() > 0.004:
                    continue
                options = [o for o in (ln.left, ln.right) if o >= 0]
                if not options:
                    continue
                target = options[int(rng.integers(len(options)))]
                tl = m.lanes[target]
                dur = rng.uniform(3.5, 5.0)
                s_t = float(np.dot(pos[i] - tl.curve.xy[0], _unit(tl.curve.h[0])))
                if tl.length - s_t < v[i] * dur * 1.3 + 15 or s_t < 5:
                    continue
                # Gap acceptance: nobody in the target lane's corridor around us.
                rel = pos[active] - tl.curve.xy[0]
                along = rel @ _unit(tl.curve.h[0]) - s_t
                across = np.abs(rel @ _left(tl.curve.h[0]))
                near = (across < 3.2) & (along > -max(12.0, 1.6 * v[i]) - length[i]) & (
                    along < max(12.0, 1.2 * v[i]) + length[i])
                if near.any():
                    continue
                route = random_route(m, target, rng)
                path = make_path(m, route)
                set_path(i, path)
                lat = float(np.dot(pos[i] - tl.curve.xy[0], _left(tl.curve.h[0])))
                lc_d0[i], lc_t0[i], lc_dur[i] = lat, (t + 1) * DT, dur
                lc_origin[i] = lane[i]
                s[i] = s_t + v[i] * DT
                cooldown[i] = dur + rng.uniform(5, 15)
        return out, valid, length, width, height, kind


# ---------------------------------------------------------------------------
# Scenario assembly


VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3


def _vehicle_size(rng, truck_p=0.08):
    if rng.random() < truck_p:
        return rng.uniform(7.0, 11.0), rng.uniform(2.4, 2.6), rng.uniform(2.8, 3.6)
    return rng.uniform(4.0, 5.2), rng.uniform(1.75, 2.05), rng.uniform(1.4, 1.9)


def _choose_sdc(m: Map, rng):
    """(lane, s, route) for the SDC."""
    lanes = m.lanes
    if m.junction:
        cands = [i for i, ln in enumerate(lanes) if ln.successors and
                 lanes[ln.successors[0]].connector]
        lane = cands[int(rng.integers(len(cands)))]
        succ = lanes[lane].successors
        first = succ[int(rng.integers(len(succ)))]
        s = lanes[lane].length - rng.uniform(8, 70)
        return lane, s, random_route(m, lane, rng, first=first)
    if m.kind == "merge":
        ramp = [i for i, ln in enumerate(lanes) if not ln.straight]
        if rng.random() < 0.5:
            lane = ramp[0]
            return lane, rng.uniform(10, 90), random_route(m, lane, rng)
        mains = [i for i, ln in enumerate(lanes) if ln.straight and ln.curve.xy[0, 0] < -100]
        lane = mains[int(rng.integers(len(mains)))]
        return lane, rng.uniform(20, 120), random_route(m, lane, rng)
    lane = int(rng.integers(len(lanes)))
    return lane, rng.uniform(15, 110), random_route(m, lane, rng)


def simulate(m: Map, rng):
    lights = light_schedule(m, rng)
    traffic = Traffic(m, rng, lights)
    # SDC first.
    sdc_lane, sdc_s, sdc_route = _choose_sdc(m, rng)
    sdc_len, sdc_w = rng.uniform(4.6, 5.0), rng.uniform(1.9, 2.05)
    lane_speed = m.lanes[sdc_lane].speed
    desired = lane_speed * rng.uniform(0.85, 1.05)
    sdc_path = make_path(m, sdc_route)
    v0 = desired * rng.uniform(0.5, 1.0) if rng.random() < 0.85 else 0.0
    stop_s, app = traffic._controlled(sdc_path)
    if app >= 0 and lights[app, 0] != GREEN:
        v0 = min(v0, math.sqrt(2 * 2.0 * max(stop_s - sdc_s - sdc_len / 2 - 1.0, 0.0)))
    reach = sdc_s + desired * NUM_STEPS * DT * rng.uniform(0.5, 1.3) + 10
    goal = min(reach, sdc_path.length - 20.0)
    traffic.add(sdc_lane, sdc_s, v0, "sdc", sdc_len, sdc_w, rng.uniform(1.5, 1.8), desired,
                sdc_path)
    occupied = {sdc_lane: [(sdc_s, sdc_len)]}
    density = rng.uniform(0.25, 1.0)
    cyclist_p = 0.0 if m.kind == "merge" else rng.choice([0.0, 0.0, 0.08])
    for group in _spawn_groups(m):
        glens = [m.lanes[g].length for g in group]
        u = rng.uniform(10, 60)  # distance to the group's end
        while u < max(glens) - 5:
            owners = [g for g, gl in zip(group, glens) if gl - 5 > u]
            lane = owners[int(rng.integers(len(owners)))]
            ln = m.lanes[lane]
            s = ln.length - u
            is_cyc = ln.rightmost and rng.random() < cyclist_p and ln.type == LANE_SURFACE
            if is_cyc:
                L, W, H = rng.uniform(1.6, 2.0), rng.uniform(0.6, 0.8), rng.uniform(1.5, 1.9)
                want = rng.uniform(4.0, 7.0)
            else:
                L, W, H = _vehicle_size(rng)
                want = ln.speed * rng.uniform(0.8, 1.1)
            step = L + 2.0 + want * rng.uniform(0.8, 2.0) / density + rng.exponential(15 / density)
            clash = any(abs(s - s1) < (L + l1) / 2 + 6.0 for g in group
                        for s1, l1 in occupied.get(g, []))
            if not clash:
                v0 = want * rng.uniform(0.6, 1.0)
                route = random_route(m, lane, rng)
                p = make_path(m, route)
                ctl_s, ctl_app = traffic._controlled(p)
                if ctl_app >= 0 and lights[ctl_app, 0] != GREEN:
                    v0 = min(v0, math.sqrt(2 * 2.0 * max(ctl_s - s - L / 2 - 1.0, 0.0)))
                # Not faster than the queue ahead allows.
                ahead = [(s1 - s - (L + l1) / 2) for s1, l1 in occupied.get(lane, []) if s1 > s]
                if ahead:
                    v0 = min(v0, max(0.0, (min(ahead) - 2.0) / 1.5))
                traffic.add(lane, s, v0, "cyclist" if is_cyc else "vehicle", L, W, H, want, p)
                occupied.setdefault(lane, []).append((s, L))
            u += step
    logs, valid, length, width, height, kind = traffic.run(goal)
    types = np.where(kind == "cyclist", CYCLIST, VEHICLE)
    return logs, valid, length, width, height, types, lights


def _static_objects(m: Map, rng):
    """Pedestrians on sidewalks and parked cars beside the road."""
    rows = []
    t = np.arange(NUM_STEPS) * DT
    for strip in m.strips:
        u, n = _unit(strip.heading), _left(strip.heading)
        sides = []
        if strip.half_width_right > 0:
            sides.append(-1)
        if strip.half_width_left > 0:
            sides.append(1)
        for side in sides:
            hw = strip.half_width_right if side < 0 else strip.half_width_left
            if rng.random() < 0.35:  # parked cars
                a = rng.uniform(5, 30)
                count = int(rng.integers(1, 6))
                for _ in range(count):
                    L, W, H = _vehicle_size(rng, 0.03)
                    if a + L > strip.length:
                        break
                    c = strip.origin + (a + L / 2) * u + side * (hw + 1.0 + W / 2) * n
                    yaw = strip.heading + (np.pi if rng.random() < 0.5 else 0.0)
                    rows.append((np.tile(c, (NUM_STEPS, 1)), np.full(NUM_STEPS, yaw),
                                 np.zeros((NUM_STEPS, 2)), np.ones(NUM_STEPS, bool),
                                 L, W, H, VEHICLE))
                    a += L + rng.uniform(1.0, 8.0)
            if strip.sidewalks and rng.random() < 0.6:
                for _ in range(int(rng.integers(1, 4))):
                    a = rng.uniform(0, strip.length)
                    lat = side * (hw + 4.5 + rng.uniform(-0.6, 0.6))
                    speed = 0.0 if rng.random() < 0.2 else rng.uniform(0.8, 1.6)
                    direction = 1.0 if rng.random() < 0.5 else -1.0
                    along = a + direction * speed * t
                    xy = strip.origin + along[:, None] * u + lat * n
                    yaw = strip.heading + (0.0 if direction > 0 else np.pi)
                    vel = np.tile(direction * speed * u, (NUM_STEPS, 1))
                    ok = (along >= 0) & (along <= strip.length)
                    size = rng.uniform(0.45, 0.9)
                    rows.append((xy, np.full(NUM_STEPS, yaw), vel, ok, size,
                                 size * rng.uniform(0.8, 1.0), rng.uniform(1.5, 1.9), PEDESTRIAN))
    return rows


def _box_overlap(a, b):
    """Separating-axis test for box arrays a, b = (x, y, yaw, length, width), [M] each."""
    def corners(x, y, yaw, L, W):
        c, s = np.cos(yaw), np.sin(yaw)
        dx = np.stack([L / 2, L / 2, -L / 2, -L / 2], -1)
        dy = np.stack([W / 2, -W / 2, -W / 2, W / 2], -1)
        return (x[:, None] + c[:, None] * dx - s[:, None] * dy,
                y[:, None] + s[:, None] * dx + c[:, None] * dy)
    ca, cb = corners(*a), corners(*b)
    ok = np.ones(a[0].shape[0], bool)
    for yaw in (a[2], b[2]):
        for ax in (_unit(yaw), _left(yaw)):
            pa = ca[0] * ax[:, :1] + ca[1] * ax[:, 1:]
            pb = cb[0] * ax[:, :1] + cb[1] * ax[:, 1:]
            ok &= np.minimum(pa.max(1), pb.max(1)) - np.maximum(pa.min(1), pb.min(1)) > 0
    return ok


def drop_overlapping(x, y, yaw, valid, length, width, sdc, margin=0.1):
    """Indices to keep so that no two kept boxes (grown by margin) overlap at a step
    where both are valid.  The SDC is always kept; otherwise the later row goes."""
    n = x.shape[0]
    reach = np.hypot(length, width) / 2 + margin
    dx = x[:, None, :] - x[None, :, :]
    dy = y[:, None, :] - y[None, :, :]
    close = (dx * dx + dy * dy < (reach[:, None] + reach[None, :])[:, :, None] ** 2)
    close &= valid[:, None, :] & valid[None, :, :]
    i, j, t = np.nonzero(close & np.triu(np.ones((n, n), bool), 1)[:, :, None])
    keep = np.ones(n, bool)
    if i.size:
        L, W = length + 2 * margin, width + 2 * margin
        hit = _box_overlap((x[i, t], y[i, t], yaw[i, t], L[i], W[i]),
                           (x[j, t], y[j, t], yaw[j, t], L[j], W[j]))
        pairs = sorted(set(zip(i[hit].tolist(), j[hit].tolist())))
        for a, b in pairs:
            if keep[a] and keep[b]:
                keep[a if b == sdc else b] = False
    return keep


# ---------------------------------------------------------------------------
# Records

FLOAT, INT, BYTES = "float_list", "int64_list", "bytes_list"


def record_spec() -> dict:
    """Every key of a real WOMD tf.Example record: key -> (kind, length)."""
    spec = {f.key: (f.kind, f.length(NUM_RG_POINTS)) for f in F.feature_spec()}
    spec[F.SCENARIO_ID_KEY] = (BYTES, 1)
    spec["state/difficulty_level"] = (INT, NUM_OBJECTS)
    return spec


RECORD_SPEC = record_spec()


def scenario_id(seed: int, index: int) -> str:
    return hashlib.sha256(f"pidt-synth:{seed}:{index}".encode()).hexdigest()[:16]


def _polylines(m: Map):
    """(type, id, xy [n, 2]) for every roadgraph polyline, lanes first."""
    out = []
    for lane in m.lanes:
        out.append((lane.type, lane.id, lane.curve.xy))
    next_id = (max(l.id for l in m.lanes) + 1) if m.lanes else 1
    for rg_type, geom in m.features:
        xy = geom.xy if isinstance(geom, Curve) else np.asarray(geom, float)
        out.append((rg_type, next_id, xy))
        next_id += 1
    return out


def _roadgraph(m: Map, rot, shift, z0):
    polys = _polylines(m)
    n = sum(p[2].shape[0] for p in polys)
    if n > NUM_RG_POINTS:
        raise ValueError(f"{m.kind} map has {n} roadgraph points, more than {NUM_RG_POINTS}")
    xyz = np.full((NUM_RG_POINTS, 3), -1.0)
    direction = np.full((NUM_RG_POINTS, 3), -1.0)
    types = np.full(NUM_RG_POINTS, -1, np.int64)
    ids = np.full(NUM_RG_POINTS, -1, np.int64)
    valid = np.zeros(NUM_RG_POINTS, np.int64)
    at = 0
    for rg_type, pid, xy in polys:
        k = xy.shape[0]
        w = xy @ rot.T + shift
        seg = np.diff(w, axis=0)
        norm = np.hypot(seg[:, 0], seg[:, 1])[:, None]
        d = np.zeros((k, 3))
        d[:-1, :2] = seg / np.maximum(norm, 1e-12)
        xyz[at:at + k, :2], xyz[at:at + k, 2] = w, z0
        direction[at:at + k] = d
        types[at:at + k], ids[at:at + k], valid[at:at + k] = rg_type, pid, 1
        at += k
    return xyz, direction, types, ids, valid


def _traffic_lights(m: Map, lights, rng, rot, shift, z0):
    """[T, 16] state / valid / id and x, y, z of the signal's stop point."""
    state = np.full((NUM_STEPS, NUM_LIGHTS), -1, np.int64)
    valid = np.zeros((NUM_STEPS, NUM_LIGHTS), np.int64)
    ids = np.full((NUM_STEPS, NUM_LIGHTS), -1, np.int64)
    pos = np.full((NUM_STEPS, NUM_LIGHTS, 3), -1.0)
    if not m.junction:
        return state, valid, ids, pos
    conns = [ln for ln in m.lanes if ln.connector]
    conns = conns[:NUM_LIGHTS]
    for slot, ln in enumerate(conns):
        app = lights[ln.approach]
        arrow = ln.movement == "L" and m.signalized
        if m.signalized:
            codes = (np.array([TL_ARROW_GO, TL_ARROW_CAUTION, TL_ARROW_STOP]) if arrow
                     else np.array([TL_GO, TL_CAUTION, TL_STOP]))
            col = codes[app]
        else:
            code = TL_FLASHING_STOP if ln.approach in m.flashing_stop_approaches \
                else TL_FLASHING_CAUTION
            col = np.full(NUM_STEPS, code)
        if rng.random() < 0.05:  # the perception system lost this light for a while
            a = int(rng.integers(NUM_STEPS))
            col = col.copy()
            col[a:a + int(rng.integers(5, 30))] = TL_UNKNOWN
        state[:, slot] = col
        valid[:, slot] = 1
        ids[:, slot] = ln.id
        p = ln.curve.xy[0] @ rot.T + shift
        pos[:, slot] = (p[0], p[1], z0)
    return state, valid, ids, pos


def _choose_interesting(x, y, valid, types, sdc, rng):
    """tracks_to_predict (<= 8) and objects_of_interest (<= 2) rows."""
    cur = valid[:, F.NUM_PAST]
    fut = valid[:, F.NUM_PAST + 1:].mean(axis=1)
    moved = np.hypot(x[:, -1] - x[:, 0], y[:, -1] - y[:, 0])
    dist = np.hypot(x[:, F.NUM_PAST] - x[sdc, F.NUM_PAST], y[:, F.NUM_PAST] - y[sdc, F.NUM_PAST])
    ok = cur & (fut > 0.99) & ((moved > 2.0) | (types != VEHICLE))
    ok[sdc] = False
    order = [i for i in np.argsort(dist, kind="stable") if ok[i]]
    ttp = [sdc] + order[:int(rng.integers(0, 8))]
    ooi = order[:int(rng.integers(0, 3))] if rng.random() < 0.5 else []
    return ttp, ooi


def _example(values: dict) -> bytes:
    ex = tf_example_pb2.Example()
    feats = ex.features.feature
    for key, (kind, length) in RECORD_SPEC.items():
        v = values[key]
        if kind == BYTES:
            feats[key].bytes_list.value.append(v)
            continue
        arr = np.asarray(v).reshape(-1)
        if arr.shape[0] != length:
            raise AssertionError(f"{key}: {arr.shape[0]} values, expected {length}")
        if kind == FLOAT:
            feats[key].float_list.value.extend(arr.astype(np.float32).tolist())
        else:
            feats[key].int64_list.value.extend(arr.astype(np.int64).tolist())
    return ex.SerializeToString(deterministic=True)


def generate(seed: int, index: int, kind: str | None = None) -> bytes:
    """One serialized tf.Example scenario; a pure function of (seed, index, kind)."""
    rng = np.random.default_rng([int(seed), int(index), 0x5EED])
    kind = kind or str(rng.choice(MAP_KINDS, p=[0.22, 0.18, 0.25, 0.2, 0.15]))
    m = build_map(rng, kind)
    base = int(rng.integers(1, 200))
    for i, lane in enumerate(m.lanes):
        lane.id = base + i
    logs, valid, length, width, height, types, lights = simulate(m, rng)
    sdc = 0
    statics = _static_objects(m, rng)
    x, y, yaw = logs["x"], logs["y"], logs["yaw"]
    vx, vy = logs["vx"], logs["vy"]
    if statics:
        x = np.concatenate([x, np.stack([r[0][:, 0] for r in statics])])
        y = np.concatenate([y, np.stack([r[0][:, 1] for r in statics])])
        yaw = np.concatenate([yaw, np.stack([r[1] for r in statics])])
        vx = np.concatenate([vx, np.stack([r[2][:, 0] for r in statics])])
        vy = np.concatenate([vy, np.stack([r[2][:, 1] for r in statics])])
        valid = np.concatenate([valid, np.stack([r[3] for r in statics])])
        length = np.concatenate([length, [r[4] for r in statics]])
        width = np.concatenate([width, [r[5] for r in statics]])
        height = np.concatenate([height, [r[6] for r in statics]])
        types = np.concatenate([types, [r[7] for r in statics]])
    present = valid.any(axis=1)
    keep = drop_overlapping(x, y, yaw, valid, length, width, sdc) & present
    # At most 128 rows: the nearest to the SDC at the current step.
    dist = np.hypot(x[:, F.NUM_PAST] - x[sdc, F.NUM_PAST], y[:, F.NUM_PAST] - y[sdc, F.NUM_PAST])
    dist = np.where(valid[:, F.NUM_PAST], dist, dist + 1e4)
    rows = [i for i in np.argsort(dist, kind="stable") if keep[i]][:NUM_OBJECTS]
    rows = [r for r in rows if r != sdc]
    rng.shuffle(rows)
    sdc_row = int(rng.integers(0, min(4, len(rows) + 1)))
    rows.insert(sdc_row, sdc)
    rows = np.asarray(rows)
    n = rows.shape[0]

    # World frame: a random rotation and offset, as WOMD's coordinates are.
    theta = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    shift = rng.uniform(-6000, 6000, 2)
    z0 = rng.uniform(-60, 60)

    def full(value, dtype=np.float64):
        return np.full((NUM_OBJECTS, NUM_STEPS), value, dtype)

    gx, gy = full(-1.0), full(-1.0)
    wx = x[rows] * rot[0, 0] + y[rows] * rot[0, 1] + shift[0]
    wy = x[rows] * rot[1, 0] + y[rows] * rot[1, 1] + shift[1]
    v = valid[rows]
    fields = {}
    gx[:n], gy[:n] = np.where(v, wx, -1.0), np.where(v, wy, -1.0)
    fields["x"], fields["y"] = gx, gy
    z = full(-1.0)
    z[:n] = np.where(v, z0 + height[rows, None] / 2, -1.0)
    fields["z"] = z
    wvx = vx[rows] * rot[0, 0] + vy[rows] * rot[0, 1]
    wvy = vx[rows] * rot[1, 0] + vy[rows] * rot[1, 1]
    for name, val in (("velocity_x", wvx), ("velocity_y", wvy),
                      ("bbox_yaw", _wrap(yaw[rows] + theta)),
                      ("speed", np.hypot(wvx, wvy)), ("vel_yaw", np.arctan2(wvy, wvx)),
                      ("length", np.broadcast_to(length[rows, None], v.shape)),
                      ("width", np.broadcast_to(width[rows, None], v.shape)),
                      ("height", np.broadcast_to(height[rows, None], v.shape))):
        a = full(-1.0)
        a[:n] = np.where(v, val, -1.0)
        fields[name] = a
    vfull = full(0, np.int64)
    vfull[:n] = v
    fields["valid"] = vfull
    ts = full(-1, np.int64)
    ts[:n] = np.where(v, np.arange(NUM_STEPS) * 100000, -1)
    fields["timestamp_micros"] = ts

    values = {}
    begin = 0
    for period, steps in F.PERIODS:
        for name, arr in fields.items():
            values[f"state/{period}/{name}"] = arr[:, begin:begin + steps]
        begin += steps

    obj_types = types[rows]
    ttp_rows, ooi_rows = _choose_interesting(gx[:n], gy[:n], v, obj_types, sdc_row, rng)
    ids = rng.choice(np.arange(1, 4000), size=n, replace=False)
    meta = {k: np.full(NUM_OBJECTS, -1, np.int64) for k in
            ("id", "type", "is_sdc", "tracks_to_predict", "objects_of_interest",
             "difficulty_level")}
    meta["id"][:n] = ids
    meta["type"][:n] = obj_types
    meta["is_sdc"][:n] = 0
    meta["is_sdc"][sdc_row] = 1
    meta["tracks_to_predict"][:n] = 0
    meta["tracks_to_predict"][ttp_rows] = 1
    meta["objects_of_interest"][:n] = 0
    meta["objects_of_interest"][ooi_rows] = 1
    meta["difficulty_level"][:n] = 0
    meta["difficulty_level"][ttp_rows] = rng.integers(1, 3, len(ttp_rows)) * \
        (rng.random(len(ttp_rows)) < 0.15)
    for k, arr in meta.items():
        values[f"state/{k}"] = arr

    xyz, direction, rg_types, rg_ids, rg_valid = _roadgraph(m, rot, shift, z0)
    values["roadgraph_samples/xyz"] = xyz
    values["roadgraph_samples/dir"] = direction
    values["roadgraph_samples/type"] = rg_types
    values["roadgraph_samples/id"] = rg_ids
    values["roadgraph_samples/valid"] = rg_valid

    tl_state, tl_valid, tl_ids, tl_pos = _traffic_lights(m, lights, rng, rot, shift, z0)
    begin = 0
    for period, steps in F.PERIODS:
        sl = slice(begin, begin + steps)
        values[f"traffic_light_state/{period}/state"] = tl_state[sl]
        values[f"traffic_light_state/{period}/valid"] = tl_valid[sl]
        values[f"traffic_light_state/{period}/id"] = tl_ids[sl]
        for c, name in enumerate("xyz"):
            values[f"traffic_light_state/{period}/{name}"] = tl_pos[sl, :, c]
        values[f"traffic_light_state/{period}/timestamp_micros"] = np.arange(
            begin, begin + steps) * 100000
        begin += steps
    values[F.SCENARIO_ID_KEY] = scenario_id(seed, index).encode()
    return _example(values)


def generate_many(seed: int, indices: Iterable[int]):
    for i in indices:
        yield generate(seed, i)


VALIDATION_OFFSET = 1_000_000_000  # generator indices of the validation split start here


def split_indices(split: str, count: int) -> range:
    """Generator indices of a split: train 0.., validation VALIDATION_OFFSET.. (disjoint)."""
    if split not in ("train", "validation"):
        raise ValueError(f"split must be 'train' or 'validation', got {split!r}")
    if count > VALIDATION_OFFSET:
        raise ValueError(f"at most {VALIDATION_OFFSET} scenarios per split, got {count}")
    start = 0 if split == "train" else VALIDATION_OFFSET
    return range(start, start + count)


def write_split(out_dir, split: str, count: int, per_file: int, seed: int,
                progress=None) -> list:
    """Writes `count` scenarios of `split` as `<split>-00000-of-0000N.tfrecord` shards
    of `per_file` records into out_dir; returns the file paths.  `progress` (e.g. a
    tqdm bar) gets .update(1) per scenario."""
    import os

    from pidt.womd.tfrecord import frame

    if per_file < 1:
        raise ValueError(f"scenarios_per_file must be >= 1, got {per_file}")
    indices = list(split_indices(split, count))
    shards = [indices[i:i + per_file] for i in range(0, len(indices), per_file)]
    paths = []
    for k, shard in enumerate(shards):
        path = os.path.join(os.fspath(out_dir), f"{split}-{k:05d}-of-{len(shards):05d}.tfrecord")
        with open(path, "wb") as f:
            for i in shard:
                f.write(frame(generate(seed, i)))
                if progress is not None:
                    progress.update(1)
        paths.append(path)
    return paths
