"""Maps: the lane graph, road lines, road edges and the places beside the road.

A `Map` is built in local metres (the records rotate and shift it at random).
Its `lanes` form the lane graph (`successors` / `predecessors` indices): lane
centres are what vehicles drive along, connectors are the lanes inside
junctions (one per movement: "L", "S", "R"), each with the control its
vehicles obey there (a signal row, a stop sign, a yield or none).  Routes
(pidt.womd.synth.routes) are walks in this graph, so every legal continuation
from a lane can be enumerated from the map alone.

`features` are the other roadgraph polylines (lines, edges, crosswalks, stop
signs); road edges have the road on their left, as in WOMD.  `kerbs` are the
straight stretches of road edge where sidewalks and kerbside parking lie, and
`lots` parking lots behind a kerb.  The map kinds are built in
pidt.womd.synth.junctions (junction maps) and pidt.womd.synth.roads (straight,
curved, merge); `build_map` picks by name.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pidt.womd.synth.curves import Curve, left, unit

# Roadgraph codes (WOMD).
LANE_FREEWAY, LANE_SURFACE = 1, 2
BROKEN_WHITE, SOLID_WHITE, DOUBLE_WHITE = 6, 7, 8
BROKEN_YELLOW, BROKEN_DOUBLE_YELLOW, SOLID_YELLOW, DOUBLE_YELLOW, PASSING_YELLOW = 9, 10, 11, 12, 13
EDGE_BOUNDARY, EDGE_MEDIAN = 15, 16
STOP_SIGN, CROSSWALK = 17, 18
RG_TYPES = (1, 2, 6, 7, 8, 9, 10, 11, 12, 13, 15, 16, 17, 18)

# Controls of a junction connector.
NONE, SIGNAL, STOP, YIELD = "none", "signal", "stop", "yield"


@dataclasses.dataclass
class Lane:
    curve: Curve
    type: int
    speed: float  # speed limit, m/s
    straight: bool = False  # lane changes allowed (straight neighbours share s)
    connector: bool = False  # inside a junction
    node: int = -1  # junction of a connector
    approach: int = -1  # arm the connector leaves from
    movement: str = ""  # "L", "S", "R" for connectors
    control: str = NONE  # what a vehicle obeys before entering this connector
    signal: int = -1  # signal row (Map.signals) when control == SIGNAL
    successors: list = dataclasses.field(default_factory=list)
    predecessors: list = dataclasses.field(default_factory=list)
    left: int = -1  # parallel straight neighbour lanes (same direction, same s range)
    right: int = -1
    rightmost: bool = False
    id: int = 0  # roadgraph id, set when the scenario is assembled

    def __post_init__(self):
        self.length = self.curve.length


@dataclasses.dataclass
class Kerb:
    """A straight stretch of road edge: the road lies on the left of `heading`.
    Sidewalks are on its right; `parking` > 0 is a kerbside parking bay of
    that width on its left between `bay` = (t0, t1) along it."""

    origin: np.ndarray  # [2] start of the stretch
    heading: float
    length: float
    parking: float = 0.0
    bay: tuple = (0.0, 0.0)
    sidewalk: bool = True
    main: bool = False  # along the main road (lots only go behind these)

    def point(self, t, lateral):
        """Point t along the kerb, `lateral` to its left (towards the road)."""
        return self.origin + np.multiply.outer(t, unit(self.heading)) + \
            np.multiply.outer(lateral, left(self.heading))


@dataclasses.dataclass
class Lot:
    """A parking lot: a rectangle (its edge a closed road-edge loop) with rows
    of stalls; `origin` is a corner, `heading` along its length, the lot
    extends `depth` to the left of heading."""

    origin: np.ndarray
    heading: float
    length: float
    depth: float


@dataclasses.dataclass
class Signal:
    """One signal row: the movements `group` ("all", "L" or "SR") of an approach."""

    node: int
    arm: int
    group: str


@dataclasses.dataclass
class Node:
    """A junction: `arms` (see junctions.Arm) around `centre`."""

    centre: np.ndarray
    control: str  # "signal" | "all_stop" | "minor_stop"
    arms: list
    radius: float = 0.0  # the junction box: vehicles within it occupy the junction
    phases: list = dataclasses.field(default_factory=list)  # [(signal rows, green s)]


@dataclasses.dataclass
class Map:
    kind: str
    lanes: list = dataclasses.field(default_factory=list)
    features: list = dataclasses.field(default_factory=list)  # (type, Curve or xy [n,2])
    kerbs: list = dataclasses.field(default_factory=list)
    lots: list = dataclasses.field(default_factory=list)
    nodes: list = dataclasses.field(default_factory=list)
    signals: list = dataclasses.field(default_factory=list)
    path_cache: dict = dataclasses.field(default_factory=dict, repr=False)  # routes.make_path

    def add_lane(self, lane: Lane) -> int:
        self.lanes.append(lane)
        return len(self.lanes) - 1

    def connect(self, a: int, b: int):
        self.lanes[a].successors.append(b)
        self.lanes[b].predecessors.append(a)

    def add(self, rg_type: int, curve):
        self.features.append((rg_type, curve))

    @property
    def junction(self) -> bool:
        return bool(self.nodes)

    @property
    def signalized(self) -> bool:
        return bool(self.signals)


def set_neighbours(m: Map, group: list):
    """group: lane indices of parallel straight lanes, ordered left to right."""
    for a, b in zip(group[:-1], group[1:]):
        m.lanes[a].right, m.lanes[b].left = b, a
    if group:
        m.lanes[group[-1]].rightmost = True


@dataclasses.dataclass
class Section:
    """A road's cross-section about its reference line: `n_fwd` lanes in the
    reference direction on its right, `n_bwd` against it on its left, split by
    a `median` (0: a centre line; > 0: a painted median of that width)."""

    n_fwd: int
    n_bwd: int
    width: float
    median: float = 0.0
    shoulder: float = 0.3  # kerb offset beyond the outer lane
    speed: float = 12.0
    lane_type: int = LANE_SURFACE
    centre_type: int = DOUBLE_YELLOW
    lane_line: int = BROKEN_WHITE

    def lane_offset(self, forward: bool, k: int) -> float:
        """Lateral offset (left positive) of lane k (0 next to the centre)."""
        d = self.median / 2 + (k + 0.5) * self.width
        return -d if forward else d

    def kerb_offset(self, forward: bool) -> float:
        """Lateral offset of the kerb on the forward (right) or backward side."""
        n = self.n_fwd if forward else self.n_bwd
        d = self.median / 2 + n * self.width + self.shoulder
        return -d if forward else d


def add_road(m: Map, ref: Curve, sec: Section, straight: bool):
    """Lanes and road lines (no edges) of a road along `ref`.  Returns (forward,
    backward) lane indices, each ordered from the centre outwards."""
    fwd = [m.add_lane(Lane(ref.offset(sec.lane_offset(True, k)), sec.lane_type, sec.speed,
                           straight)) for k in range(sec.n_fwd)]
    bwd = [m.add_lane(Lane(ref.offset(sec.lane_offset(False, k)).reversed(), sec.lane_type,
                           sec.speed, straight)) for k in range(sec.n_bwd)]
    if straight:
        set_neighbours(m, fwd)
        set_neighbours(m, bwd)
    else:
        for group in (fwd, bwd):
            if group:
                m.lanes[group[-1]].rightmost = True
    if sec.n_fwd and sec.n_bwd:
        if sec.median > 0:
            m.add(SOLID_YELLOW, ref.offset(-sec.median / 2))
            m.add(SOLID_YELLOW, ref.offset(sec.median / 2).reversed())
        else:
            m.add(sec.centre_type, ref)
    for k in range(1, sec.n_fwd):
        m.add(sec.lane_line, ref.offset(-(sec.median / 2 + k * sec.width)))
    for k in range(1, sec.n_bwd):
        m.add(sec.lane_line, ref.offset(sec.median / 2 + k * sec.width).reversed())
    return fwd, bwd


def crosswalk(m: Map, centre, heading, half_width, depth=4.0, shift=0.0):
    """Crosswalk polygon across a road whose direction is `heading`; `shift`
    moves its centre sideways (left positive)."""
    u, n = unit(heading), left(heading)
    c = np.asarray(centre, float) + shift * n
    pts = [c - depth / 2 * u - half_width * n, c - depth / 2 * u + half_width * n,
           c + depth / 2 * u + half_width * n, c + depth / 2 * u - half_width * n]
    m.add(CROSSWALK, np.stack(pts))


MAP_KINDS = ("junction4", "junction3", "corridor", "grid", "straight", "curved", "merge")


def build_map(rng, kind: str) -> Map:
    from pidt.womd.synth import junctions, roads

    builders = {"junction4": junctions.map_junction4, "junction3": junctions.map_junction3,
                "corridor": junctions.map_corridor, "grid": junctions.map_grid,
                "straight": junctions.map_straight,
                "curved": roads.map_curved, "merge": roads.map_merge}
    if kind not in builders:
        raise ValueError(f"unknown map kind {kind!r}; known: {MAP_KINDS}")
    return builders[kind](rng)
