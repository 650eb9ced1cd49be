"""Junction maps: 4-way and T junctions, alone or in a row along a main road.

Every junction map is a main road along +x with one to three junctions
(`Node`s) on it; each junction has the main road's two arms (east, west) and
one or two cross-street arms (north and/or south), optionally skewed by up to
20 degrees and laterally offset (an offset junction: the cross street's
straight movement is a reverse curve).  Arms carry 1-3 lanes per direction
(a `Section`); where two junctions share a block, its lanes run from one stop
line to the other.

Geometry of a junction, per arm (outward heading theta, lateral axis to its
left): outgoing lanes on the right of the arm's reference line, incoming on
its left; the kerb corner between two neighbouring arms is a fillet of radius
`kerb_radius` between their kerb lines; the crosswalk lies just outside the
corner's tangent points and the stop line (where the lanes begin) just behind
it.  Connectors: right turns from the rightmost incoming lane, concentric with
the kerb (so they keep the lane's clearance from it); left turns from lane 0
on a fillet of 0.8 x the largest radius that fits; straight movements lane to
lane (a reverse curve when the arms are offset).  Kerbside parking bays widen
the road by a parking lane away from the junction mouths (the kerb steps out
over 4 m), so turning vehicles keep their clearance at the corners.

Control: signalised junctions run split phases (one approach at a time, left
turns on arrows) or, where the main road has two or more incoming lanes, a
dedicated left-turn lane per main approach with protected left arrows for
both main approaches first, then their through and right movements, then
the cross street split; unsignalised junctions are all-way stops or two-way
stops (the cross street stops, main-road left turns yield).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pidt.womd.synth.curves import (Curve, arc, fillet, join, left, line, max_fillet_radius, profile,
                                    segment, shifted, solve2, unit, wrap)
from pidt.womd.synth.maps import (DOUBLE_YELLOW, EDGE_BOUNDARY, LANE_SURFACE, NONE,
                                  SIGNAL, SOLID_WHITE, STOP, STOP_SIGN, YIELD, BROKEN_WHITE,
                                  BROKEN_DOUBLE_YELLOW, SOLID_YELLOW, PASSING_YELLOW, Kerb, Lane,
                                  Lot, Map, Node, Section, Signal, add_road, crosswalk)

CROSSWALK_DEPTH = 4.0
MOUTH = 1.5 + CROSSWALK_DEPTH  # stop line distance behind the corner's tangent point (m)
BAY_START = 7.0  # parking bays start this far behind the stop line (m) ...
BAY_TAPER = 4.0  # ... and reach full width over this length
MIN_TURN_RADIUS = 8.0  # m; the SDC's path curvature stays below 1/7.75


@dataclasses.dataclass
class Arm:
    angle: float  # outward heading from the junction centre
    sec: Section  # forward = outgoing lanes, backward = incoming
    extent: float  # lanes and kerbs run out to this distance (map end or block midpoint)
    offset: float = 0.0  # lateral shift of the arm's reference line (left of angle)
    shared: bool = False  # a block shared with the next junction (lanes built by the row)
    left_only: bool = False  # incoming lane 0 carries only left turns
    parking_out: float = 0.0  # parking-bay width beside the outgoing / incoming lanes
    parking_in: float = 0.0
    control: str = NONE  # of the incoming approach
    main: bool = False  # one of the main road's arms
    r: float = 0.0  # stop-line distance from the centre (set by plan_node)
    tangent_in: float = 0.0  # corner tangent points on the incoming / outgoing kerb
    tangent_out: float = 0.0
    out_lanes: list = dataclasses.field(default_factory=list)  # from the centre line out
    in_lanes: list = dataclasses.field(default_factory=list)

    def origin(self, centre):
        return np.asarray(centre, float) + self.offset * left(self.angle)

    def point(self, centre, t, lateral):
        return self.origin(centre) + np.multiply.outer(t, unit(self.angle)) + \
            np.multiply.outer(lateral, left(self.angle))

    def kerb_lateral(self, incoming: bool):
        """Lateral offset of the kerb as a function of t (the parking bay steps out)."""
        base = self.sec.kerb_offset(not incoming)
        bay = self.parking_in if incoming else self.parking_out
        sign = 1.0 if incoming else -1.0
        t0 = self.r + BAY_START
        return lambda t: base + sign * bay * np.clip((np.asarray(t) - t0) / BAY_TAPER, 0.0, 1.0)


def _ccw_gap(a: Arm, b: Arm) -> float:
    return float((b.angle - a.angle) % (2 * np.pi))


def plan_node(node: Node, kerb_radius: float, min_r: float = 8.0):
    """Sets each arm's stop-line distance `r` and corner tangent points."""
    arms, c = node.arms, node.centre
    for a in arms:
        a.r, a.tangent_in, a.tangent_out = min_r, -np.inf, -np.inf
    for i, a in enumerate(arms):
        b = arms[(i + 1) % len(arms)]
        gap = _ccw_gap(a, b)
        if abs(gap - np.pi) < 0.05 or gap > np.pi:
            continue  # the straight side of a T: no corner
        la, lb = a.sec.kerb_offset(False), b.sec.kerb_offset(True)
        rhs = (b.origin(c) + lb * left(b.angle)) - (a.origin(c) + la * left(a.angle))
        ta, tb = solve2(unit(a.angle), -unit(b.angle), rhs)
        phi = wrap(b.angle - a.angle - np.pi)
        tan = kerb_radius * math.tan(abs(phi) / 2)
        a.tangent_in, b.tangent_out = ta + tan, tb + tan
    for a in arms:
        a.r = max(a.r, a.tangent_in + MOUTH, a.tangent_out + MOUTH)
    node.radius = min(a.r for a in arms) - 1.0


def arm_lanes(m: Map, node: Node, a: Arm):
    """Lanes and lines of a non-shared arm, from its stop line out to its extent."""
    ref = line(a.point(node.centre, a.r, 0.0), a.angle, a.extent - a.r)
    a.out_lanes, a.in_lanes = add_road(m, ref, a.sec, straight=True)


def _movement(a: Arm, b: Arm) -> str:
    phi = wrap(b.angle - a.angle - np.pi)
    return "S" if abs(phi) < np.pi / 4 else ("L" if phi > 0 else "R")


def connect_node(m: Map, ni: int, kerb_radius: float):
    """Connector lanes of junction `ni` with their controls."""
    node = m.nodes[ni]
    arms = node.arms
    for ai, a in enumerate(arms):
        n_in = len(a.in_lanes)
        for b in arms:
            if b is a or not b.out_lanes or not n_in:
                continue
            move = _movement(a, b)
            n_out = len(b.out_lanes)
            if move == "L":
                pairs = [(0, 0)]
            elif move == "R":
                pairs = [(n_in - 1, n_out - 1)]
            else:
                first = 1 if a.left_only and n_in > 1 else 0
                pairs = [(k, min(k, n_out - 1)) for k in range(first, n_in)]
            control, group = _control(node, a, move)
            if control is None:
                continue
            for k_in, k_out in pairs:
                src, dst = m.lanes[a.in_lanes[k_in]], m.lanes[b.out_lanes[k_out]]
                curve = _connector_curve(src.curve, dst.curve, move, kerb_radius, a.sec)
                if curve is None:
                    continue
                lane = Lane(curve, LANE_SURFACE, min(src.speed, dst.speed), False, True,
                            node=ni, approach=ai, movement=move, control=control)
                if control == SIGNAL:
                    lane.signal = _signal_row(m, ni, ai, group)
                c = m.add_lane(lane)
                m.connect(a.in_lanes[k_in], c)
                m.connect(c, b.out_lanes[k_out])


def _control(node: Node, a: Arm, move: str):
    """(control, signal group) of a movement, or (None, None) when it is banned."""
    if node.control == "signal":
        if a.left_only:
            return SIGNAL, "L" if move == "L" else "SR"
        return SIGNAL, "all"
    if node.control == "all_stop":
        return STOP, None
    # Two-way stop: the cross street stops; main-road left turns yield.
    if not a.main:
        return STOP, None
    return (YIELD, None) if move == "L" else (NONE, None)


def _signal_row(m: Map, ni: int, ai: int, group: str) -> int:
    for k, s in enumerate(m.signals):
        if (s.node, s.arm, s.group) == (ni, ai, group):
            return k
    m.signals.append(Signal(ni, ai, group))
    return len(m.signals) - 1


def _connector_curve(src: Curve, dst: Curve, move: str, kerb_radius: float, sec: Section):
    p_in, h_in, p_out, h_out = src.xy[-1], src.h[-1], dst.xy[0], dst.h[0]
    if move == "S":
        rel = p_out - p_in
        return shifted(p_in, h_in, float(rel @ unit(h_in)), float(rel @ left(h_in)))
    if move == "R":
        radius = kerb_radius + sec.width / 2 + sec.shoulder  # concentric with the kerb
        try:
            return fillet(p_in, h_in, p_out, h_out, radius)
        except ValueError:
            radius = 0.95 * max_fillet_radius(p_in, h_in, p_out, h_out)
    else:
        radius = 0.8 * max_fillet_radius(p_in, h_in, p_out, h_out)
    if not radius >= MIN_TURN_RADIUS:
        return None
    return fillet(p_in, h_in, p_out, h_out, radius)


def node_features(m: Map, node: Node, kerb_radius: float, rng):
    """Kerbs (road edges, with kerb stretches for sidewalks and parking),
    crosswalks and stop signs of a junction."""
    c, arms = node.centre, node.arms
    for i, a in enumerate(arms):
        b = arms[(i + 1) % len(arms)]
        gap = _ccw_gap(a, b)
        lat_a, lat_b = a.kerb_lateral(True), b.kerb_lateral(False)
        oa, ob = a.origin(c), b.origin(c)
        if abs(gap - np.pi) < 0.05:  # straight side: a's incoming kerb runs into b's outgoing
            part_a = profile(oa, a.angle, a.extent, 0.0, lat_a)
            part_b = profile(ob, b.angle, 0.0, b.extent, lat_b)
            kerb = join(part_a, part_b)
            m.add(EDGE_BOUNDARY, kerb)
            _add_kerb(m, a, c, True, a.r, a.extent)
            _add_kerb(m, b, c, False, b.r, b.extent)
            continue
        # Kerb corner: in along a's incoming side, the fillet, out along b's outgoing side.
        part_a = profile(oa, a.angle, a.extent, a.tangent_in, lat_a)
        phi = wrap(b.angle - a.angle - np.pi)
        bend = arc(part_a.xy[-1], a.angle + np.pi, kerb_radius, phi)
        part_b = profile(ob, b.angle, b.tangent_out, b.extent, lat_b)
        bend.xy[-1] = part_b.xy[0]
        m.add(EDGE_BOUNDARY, join(part_a, bend, part_b))
        _add_kerb(m, a, c, True, a.tangent_in, a.extent)
        _add_kerb(m, b, c, False, b.tangent_out, b.extent)
    for a in arms:
        lo, hi = a.sec.kerb_offset(True), a.sec.kerb_offset(False)
        crosswalk(m, a.point(c, a.r - 1.0 - CROSSWALK_DEPTH / 2, 0.0), a.angle, (hi - lo) / 2,
                  CROSSWALK_DEPTH, (hi + lo) / 2)
        if a.control == STOP and a.in_lanes:
            m.add(STOP_SIGN, a.point(c, a.r, hi - 0.6)[None])


def _add_kerb(m: Map, a: Arm, c, incoming: bool, t_near: float, t_far: float):
    """Kerb stretch of an arm side, oriented with the road on its left."""
    bay = a.parking_in if incoming else a.parking_out
    base = a.sec.kerb_offset(not incoming)
    sign = 1.0 if incoming else -1.0
    lateral = base + sign * bay
    t_bay = a.r + BAY_START + BAY_TAPER
    if incoming:  # runs inwards: from the far end towards the junction
        origin = a.point(c, t_far, lateral)
        heading = a.angle + np.pi
        kerb = Kerb(origin, float(heading), t_far - t_near, bay, (0.0, max(t_far - t_bay, 0.0)))
    else:
        origin = a.point(c, t_near, lateral)
        kerb = Kerb(origin, float(a.angle), t_far - t_near, bay,
                    (max(t_bay - t_near, 0.0), t_far - t_near))
    kerb.main = a.main
    if kerb.length > 3:
        m.kerbs.append(kerb)


def signal_phases(m: Map, ni: int, rng):
    """Phases of a signalised junction: [(signal rows, green seconds)]."""
    node = m.nodes[ni]
    rows = {(s.arm, s.group): k for k, s in enumerate(m.signals) if s.node == ni}
    green = lambda: float(rng.uniform(7.0, 18.0))
    phases = []
    mains = [ai for ai, a in enumerate(node.arms) if a.main and a.left_only]
    if len(mains) == 2:
        phases.append(([rows[(ai, "L")] for ai in mains if (ai, "L") in rows], green()))
        phases.append(([rows[(ai, "SR")] for ai in mains if (ai, "SR") in rows], green()))
    for ai, a in enumerate(node.arms):
        if ai in mains:
            continue
        if (ai, "all") in rows:
            phases.append(([rows[(ai, "all")]], green()))
    node.phases = [p for p in phases if p[0]]


# ---------------------------------------------------------------------------
# Map kinds


def _section(rng, n_fwd, n_bwd, width, shoulder, speed, median=0.0) -> Section:
    centre = int(rng.choice([DOUBLE_YELLOW, DOUBLE_YELLOW, BROKEN_DOUBLE_YELLOW, PASSING_YELLOW,
                             SOLID_YELLOW]))
    lines = BROKEN_WHITE if rng.random() < 0.85 else SOLID_WHITE
    return Section(n_fwd, n_bwd, width, median, shoulder, speed, LANE_SURFACE, centre, lines)


def _network(rng, layouts, rows: int = 1, main_lanes=None, controls=None,
             spacing=(70.0, 140.0), kind=None) -> Map:
    """Main roads along +x (`rows` of them, 80-140 m apart) with a junction at
    each layout: a set of cross arms, "N", "S" or "NS".  With two rows the
    cross streets at the same junction index join the two roads (a block
    grid; the second row's layouts are drawn here)."""
    m = Map(kind or {1: "junction4" if layouts[0] == "NS" else "junction3"}.get(
        len(layouts), "corridor"))
    width = rng.uniform(3.2, 3.7)
    shoulder = rng.uniform(0.2, 0.8)
    kerb_radius = rng.uniform(6.5, 12.0)
    park = lambda p: rng.uniform(2.2, 2.6) if rng.random() < p else 0.0
    xs = [0.0]
    for _ in layouts[1:]:
        xs.append(xs[-1] + rng.uniform(*spacing))
    gap_y = rng.uniform(80.0, 140.0)
    row_layouts = [list(layouts)]
    if rows == 2:
        # Row 0's northern arms continue to row 1, whose other arms are drawn.
        row_layouts[0] = [("N" if i % 2 == 0 or "N" in lay else "") + ("S" if "S" in lay else "")
                          for i, lay in enumerate(layouts)]
        row_layouts.append([("S" if "N" in lay else "") +
                            ("N" if rng.random() < 0.4 else "") for lay in row_layouts[0]])
    cross_secs = {}
    first_node = []
    for r in range(rows):
        y = r * gap_y
        n_main = main_lanes or int(rng.choice([1, 2, 2, 3]))
        n_opp = n_main if rng.random() < 0.8 else max(1, n_main - 1 + int(rng.integers(0, 2)))
        median = rng.uniform(2.8, 3.4) if n_main >= 2 and rng.random() < 0.3 else 0.0
        main = _section(rng, n_main, n_opp, width, shoulder, rng.uniform(8.5, 13.5), median)
        reach = (120.0, 190.0) if len(layouts) == 1 else (90.0, 160.0)  # lone junctions see further
        ends = (rng.uniform(*reach), rng.uniform(*reach))
        p_n, p_s = park(0.5), park(0.5)
        first_node.append(len(m.nodes))
        for j, layout in enumerate(row_layouts[r]):
            if not layout:  # no cross street here: the main road runs through
                layout = ""
            control = controls[j] if controls else str(
                rng.choice(["signal", "all_stop", "minor_stop"], p=[0.5, 0.2, 0.3]))
            protected = control == "signal" and min(n_main, n_opp) >= 2 and rng.random() < 0.5
            e_ext = (xs[j + 1] - xs[j]) / 2 if j + 1 < len(xs) else ends[1]
            w_ext = (xs[j] - xs[j - 1]) / 2 if j > 0 else ends[0]
            east = Arm(0.0, dataclasses.replace(main, n_fwd=n_main, n_bwd=n_opp), e_ext,
                       shared=j + 1 < len(xs), parking_out=p_s, parking_in=p_n, main=True,
                       left_only=protected)
            west = Arm(np.pi, dataclasses.replace(main, n_fwd=n_opp, n_bwd=n_main), w_ext,
                       shared=j > 0, parking_out=p_n, parking_in=p_s, main=True,
                       left_only=protected)
            linked_n = rows == 2 and r == 0 and "N" in layout
            linked_s = rows == 2 and r == 1 and "S" in layout
            skew = rng.uniform(-0.35, 0.35) if rng.random() < 0.3 and rows == 1 else 0.0
            if j not in cross_secs:
                n_cross = int(rng.choice([1, 1, 2])) if n_main >= 2 else 1
                cross_secs[j] = (_section(rng, n_cross, n_cross, width, shoulder,
                                          rng.uniform(6.5, 10.0)), park(0.35), park(0.35))
            cross, pk_e, pk_w = cross_secs[j]
            offset = rng.uniform(2.0, 5.0) * rng.choice([-1, 1]) if (
                layout == "NS" and rows == 1 and rng.random() < 0.25) else 0.0
            arms = [east]
            if "N" in layout:
                arms.append(Arm(np.pi / 2 + skew, cross, gap_y / 2 if linked_n else
                                rng.uniform(*reach), offset / 2, shared=linked_n,
                                parking_out=pk_e, parking_in=pk_w))
            arms.append(west)
            if "S" in layout:
                arms.append(Arm(3 * np.pi / 2 + skew, cross, gap_y / 2 if linked_s else
                                rng.uniform(*reach), offset / 2, shared=linked_s,
                                parking_out=pk_w, parking_in=pk_e))
            if len(arms) == 2:
                control = "none"
            for a in arms:
                if control == "signal":
                    a.control = SIGNAL
                elif control == "all_stop" or (control == "minor_stop" and not a.main):
                    a.control = STOP
            m.nodes.append(Node(np.array([xs[j], y]), control, arms))
    for node in m.nodes:
        plan_node(node, kerb_radius)
    # Main roads: end pieces and the blocks between junctions.
    for r in range(rows):
        nodes = m.nodes[first_node[r]:first_node[r] + len(xs)]
        y = r * gap_y
        arm_lanes(m, nodes[0], _arm(nodes[0], np.pi))
        for j in range(len(nodes) - 1):
            a, b = _arm(nodes[j], 0.0), _arm(nodes[j + 1], np.pi)
            x0, x1 = xs[j] + a.r, xs[j + 1] - b.r
            fwd, bwd = add_road(m, line((x0, y), 0.0, x1 - x0), a.sec, straight=True)
            a.out_lanes, a.in_lanes = fwd, bwd
            b.out_lanes, b.in_lanes = bwd, fwd
        arm_lanes(m, nodes[-1], _arm(nodes[-1], 0.0))
    # Cross streets: shared blocks between the rows, then the free arms.
    if rows == 2:
        for j in range(len(xs)):
            a = _arm(m.nodes[first_node[0] + j], np.pi / 2)
            b = _arm(m.nodes[first_node[1] + j], 3 * np.pi / 2)
            if a is None or b is None:
                continue
            y0, y1 = a.r, gap_y - b.r
            fwd, bwd = add_road(m, line((xs[j], y0), np.pi / 2, y1 - y0), a.sec, straight=True)
            a.out_lanes, a.in_lanes = fwd, bwd
            b.out_lanes, b.in_lanes = bwd, fwd
    for node in m.nodes:
        for a in node.arms:
            if not a.shared and not (a.main and a.out_lanes):
                arm_lanes(m, node, a)
    for ni, node in enumerate(m.nodes):
        if len(node.arms) > 2:
            connect_node(m, ni, kerb_radius)
        else:  # a straight joint: the two main pieces meet end to end
            _join_through(m, node)
        node_features(m, node, kerb_radius, rng)
        if node.control == "signal":
            signal_phases(m, ni, rng)
    outer = (lambda k: True) if rows == 1 else (
        lambda k: abs(np.sin(k.heading)) < 0.1 and (k.origin[1] < 0 or k.origin[1] > gap_y))
    _add_lots(m, rng, outer)
    return m


def _arm(node: Node, angle: float):
    for a in node.arms:
        if abs(wrap(a.angle - angle)) < 0.4:
            return a
    return None


def _join_through(m: Map, node: Node):
    """A row position without a cross street: connect the main road's pieces."""
    east, west = _arm(node, 0.0), _arm(node, np.pi)
    for k, lane in enumerate(west.in_lanes):  # eastbound, ending at the joint
        if k < len(east.out_lanes):
            c = m.add_lane(Lane(shifted(m.lanes[lane].curve.xy[-1], 0.0,
                                        float(m.lanes[east.out_lanes[k]].curve.xy[0, 0]
                                              - m.lanes[lane].curve.xy[-1, 0]), 0.0),
                                m.lanes[lane].type, m.lanes[lane].speed, True))
            m.connect(lane, c)
            m.connect(c, east.out_lanes[k])
    for k, lane in enumerate(east.in_lanes):  # westbound
        if k < len(west.out_lanes):
            c = m.add_lane(Lane(shifted(m.lanes[lane].curve.xy[-1], np.pi,
                                        float(m.lanes[lane].curve.xy[-1, 0]
                                              - m.lanes[west.out_lanes[k]].curve.xy[0, 0]), 0.0),
                                m.lanes[lane].type, m.lanes[lane].speed, True))
            m.connect(lane, c)
            m.connect(c, west.out_lanes[k])


def _add_lots(m: Map, rng, where=lambda kerb: True, p=0.3, most=2):
    """Parking lots behind some long main-road kerb stretches: a rectangle
    whose edge is a closed counter-clockwise road-edge loop (the lot is
    drivable area), set back behind the sidewalk and clear of side streets."""
    margin = 20.0  # from either end of the stretch: a skewed side street leans this far
    for kerb in list(m.kerbs):
        if (len(m.lots) >= most or not kerb.main or kerb.length < 2 * margin + 30
                or not where(kerb)):
            continue
        if rng.random() > p:
            continue
        depth = rng.uniform(18.0, 34.0)
        length = min(kerb.length - 2 * margin, rng.uniform(30.0, 70.0))
        t0 = rng.uniform(margin, kerb.length - length - margin)
        back = rng.uniform(4.5, 7.0)  # sidewalk and verge between the kerb and the lot
        # Lot frame: heading against the kerb's, so the lot (right of the kerb)
        # lies on the left of it.
        h = kerb.heading + np.pi
        origin = kerb.point(t0 + length, -back)
        u, n = unit(h), left(h)
        corners = [origin, origin + length * u, origin + length * u + depth * n,
                   origin + depth * n, origin]
        loop = join(*[segment(p0, p1) for p0, p1 in zip(corners[:-1], corners[1:])])
        m.add(EDGE_BOUNDARY, loop)
        m.lots.append(Lot(origin, float(h), length, depth))


def map_junction4(rng) -> Map:
    return _network(rng, ["NS"])


def map_junction3(rng) -> Map:
    return _network(rng, [str(rng.choice(["N", "S"]))])


def map_corridor(rng) -> Map:
    count = int(rng.choice([2, 2, 3, 3, 4]))
    layouts = [str(rng.choice(["NS", "NS", "N", "S"])) for _ in range(count)]
    return _network(rng, layouts)


def map_grid(rng) -> Map:
    """Two parallel main roads joined by two or three cross streets."""
    count = int(rng.choice([2, 2, 3]))
    layouts = [str(rng.choice(["NS", "N"])) for _ in range(count)]
    return _network(rng, layouts, rows=2, kind="grid")


def map_straight(rng) -> Map:
    """A straight arterial: side streets stop where they meet it (two-way stops)."""
    count = int(rng.choice([1, 2]))
    layouts = [str(rng.choice(["N", "S", "NS"], p=[0.4, 0.4, 0.2])) for _ in range(count)]
    return _network(rng, layouts, main_lanes=int(rng.choice([2, 2, 3])),
                    controls=["minor_stop"] * count, spacing=(110.0, 180.0), kind="straight")
