"""Scenes: a map, the SDC's route and role in it, and every object's 91-step log.

The scene mix follows WOMD (measured on the 53 real scenarios, docs/data.md):
each scenario first draws what its SDC does, turning (heading change > 45
degrees between t = 10 and t = 90) with probability `TURN_SHARE` and being
stopped (< 0.5 m/s in > 20 % of its steps) with `STOP_SHARE_TURNING` /
`STOP_SHARE_OTHER`, then builds a map and an SDC plan for it:
- turn: an approach lane and a left or right connector at a junction; at a
  signal the SDC arrives on green (or, when it should also stop, waits at
  red and turns when its phase starts), at a stop sign it stops and goes;
- stop without a turn: a long red (often behind a stopped queue) or a stop
  sign with a long wait;
- neither: through a junction on green or uncontrolled, or along a road.
The whole scene is simulated and the SDC's realised behaviour checked; a
scene that does not match its draw is rebuilt from the next random stream
(at most `MAX_TRIES`), so the shares hold by construction, not by luck.

Around it: vehicles on every lane (queues at red lights and stop signs),
cyclists in rightmost lanes, parked cars in kerbside bays, behind kerbs and
in parking lots, pedestrians standing or walking on sidewalks.  Finally any
object whose box (grown by 0.1 m) overlaps another at a step where both are
valid is dropped, never the SDC.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np

from pidt.womd.synth.curves import SPACING, left, unit, wrap
from pidt.womd.synth.maps import LANE_SURFACE, MAP_KINDS, NONE, SIGNAL, STOP, YIELD, Map, build_map
from pidt.womd.synth.routes import PATH_DS, make_path, random_route, wander
from pidt.womd.synth.traffic import (DT, GREEN, NUM_STEPS, Traffic, Vehicle, cycle_length,
                                     light_schedule, row_green_windows)

VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
CURRENT = 10  # WOMD's current step

# Scene mix, from the real WOMD scenarios (docs/data.md: 0.30 turn > 45 deg,
# 0.17 stopped; a quarter of the turning SDCs also stop).
TURN_SHARE = 0.31
STOP_SHARE_TURNING = 0.25
STOP_SHARE_OTHER = 0.13
MAX_TRIES = 8
TURN_DEG, STOP_SPEED, STOP_FRACTION = 45.0, 0.5, 0.2
SDC_LANE_CHANGE = 0.45  # of the SDCs that neither turn nor stop (where a lane is beside)
# Map kinds for SDCs that must meet a junction, and for the others.
SDC_ROUTE = 450.0  # m: the SDC's route, long enough for its path samples
SPAWN_RADIUS = 110.0  # m from the SDC's start: traffic beyond it is never seen
SENSOR_RANGE = (70.0, 95.0)  # m: objects are valid while this close to the SDC (WOMD: ~75 m)
JUNCTION_KINDS = {"junction4": 0.2, "junction3": 0.15, "corridor": 0.35, "grid": 0.3}
OTHER_KINDS = {"junction4": 0.1, "junction3": 0.1, "corridor": 0.26, "grid": 0.22,
               "straight": 0.18, "curved": 0.07, "merge": 0.07}


@dataclasses.dataclass
class Scene:
    """One scenario in the map's local frame (metres)."""

    map: Map
    sdc_route: list  # lane indices the SDC drives along (a walk in the lane graph)
    sdc_start: float  # its arc length on that route at t = 0
    sdc_changes: list  # [(step, route)]: its new route from each lane change on
    x: np.ndarray  # [O, T] object logs; row 0 is the SDC
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray  # [O, T] bool
    length: np.ndarray  # [O]
    width: np.ndarray
    height: np.ndarray
    type: np.ndarray  # [O] WOMD object type
    lights: np.ndarray  # [signal rows, T] GREEN / YELLOW / RED
    target: tuple  # (turn, stop) drawn for the SDC
    tries: int = 1


def sdc_behaviour(yaw, speed):
    """(turned, stopped) of a logged SDC: heading change > 45 degrees between
    t = 10 and its last step, < 0.5 m/s in more than 20 % of its steps."""
    turn = abs(float(wrap(yaw[-1] - yaw[CURRENT]))) > math.radians(TURN_DEG)
    stopped = float(np.mean(speed < STOP_SPEED)) > STOP_FRACTION
    return turn, stopped


def _vehicle_size(rng, truck_p=0.08):
    if rng.random() < truck_p:
        return rng.uniform(7.0, 11.0), rng.uniform(2.4, 2.6), rng.uniform(2.8, 3.6)
    return rng.uniform(4.0, 5.2), rng.uniform(1.75, 2.05), rng.uniform(1.4, 1.9)


# ---------------------------------------------------------------------------
# The SDC's plan


@dataclasses.dataclass
class Plan:
    lane: int
    s: float
    v: float
    route: list
    offsets: dict  # node -> signal cycle offset (s)
    wait: float = 1.5
    queue: int = 0  # stopped vehicles placed ahead of the SDC
    change_at: float = -1.0  # s: a lane change (where the road has a lane beside)


def _approaches(m: Map):
    """(incoming lane, connector) pairs of every junction."""
    return [(i, c) for i, ln in enumerate(m.lanes) if not ln.connector
            for c in ln.successors if m.lanes[c].connector]


def _green_offset(m: Map, row: int, t0: float, t1: float, rng) -> float:
    """A cycle offset that keeps `row` green from t0 to t1 (s after t = 0), as
    far as its green lasts."""
    ni, begin, green = row_green_windows(m, row)
    slack = max(green - (t1 - t0), 0.0)
    return (begin + rng.uniform(0.0, slack) - t0) % cycle_length(m, ni)


def _red_until(m: Map, row: int, t_green: float) -> float:
    """A cycle offset under which `row` turns green at t_green (red before, as
    far as the cycle allows)."""
    ni, begin, green = row_green_windows(m, row)
    cycle = cycle_length(m, ni)
    return (begin - min(t_green, cycle - green - 0.1)) % cycle


def plan_sdc(m: Map, rng, turn: bool, stop: bool, desired: float) -> Plan | None:
    """The SDC's start, speed, route and the signal offsets that give it the
    drawn behaviour; None when the map has no approach that fits."""
    pairs = _approaches(m)
    if turn:
        pairs = [p for p in pairs if m.lanes[p[1]].movement in "LR"]
    elif pairs and rng.random() < 0.75:
        pairs = [p for p in pairs if m.lanes[p[1]].movement == "S"]
    else:
        pairs = []
    if stop:
        # A red light, or a stop sign (for a turn: an all-way stop, where the
        # turn is not held up by main-road traffic).
        pairs = [p for p in pairs if m.lanes[p[1]].control == SIGNAL or (
            m.lanes[p[1]].control == STOP and (
                not turn or m.nodes[m.lanes[p[1]].node].control == "all_stop"))]
    else:
        pairs = [p for p in pairs if m.lanes[p[1]].control in (SIGNAL, NONE)]
    if not pairs:
        if turn or (stop and m.junction):
            return None
        return _cruise(m, rng, desired)
    lane, conn = pairs[int(rng.integers(len(pairs)))]
    ln, cn = m.lanes[lane], m.lanes[conn]
    route = random_route(m, lane, rng, SDC_ROUTE, first=conn)
    offsets, wait, queue = {}, float(rng.uniform(0.5, 1.5)), 0
    if stop:
        if turn and cn.control == SIGNAL:  # waiting at the line for its phase
            d, v = rng.uniform(0.9, 1.3), 0.0  # its front 1.0-1.4 m before the line
        elif turn:  # about to stop at the sign
            d = rng.uniform(1.5, 8.0)
            v = min(desired * rng.uniform(0.2, 0.6), math.sqrt(2 * 2.0 * max(d - 2.5, 0.0)))
        else:
            d = rng.uniform(1.5, 25.0)
            v = min(desired * rng.uniform(0.3, 0.9), math.sqrt(2 * 2.0 * max(d - 2.5, 0.0)))
        if cn.control == SIGNAL:
            t_green = rng.uniform(2.3, 3.3) if turn else rng.uniform(3.5, 40.0)
            offsets[cn.node] = _red_until(m, cn.signal, t_green)
            if not turn and rng.random() < 0.5:
                queue = int(rng.integers(1, 5))
        else:
            wait = float(rng.uniform(1.5, 3.0) if turn else rng.uniform(3.0, 8.0))
    else:
        v = desired * rng.uniform(0.6, 1.0)
        # A turn starts within ~3.5 s, so it is well under way by the end.
        d = rng.uniform(5.0, max(8.0, 3.5 * v)) if turn else rng.uniform(6.0, 45.0)
        if cn.control == SIGNAL:
            t_arr = d / max(0.8 * v, 3.0)
            offsets[cn.node] = _green_offset(m, cn.signal, max(t_arr - 2.0, 0.0), t_arr + 3.0,
                                             rng)
    s = max(ln.length - d - 2.5, 0.5)
    return Plan(lane, s, v, route, offsets, wait, queue)


def _route_length(m: Map, route) -> float:
    return float(sum(m.lanes[k].length for k in route))


def _cruise(m: Map, rng, desired: float) -> Plan:
    """Along a road, clear of stop signs and yields, with road enough ahead."""
    plan = _cruise_once(m, rng, desired)
    for _ in range(6):
        need = desired * NUM_STEPS * DT + 30.0
        if _route_length(m, plan.route) - plan.s >= need:
            break
        plan = _cruise_once(m, rng, desired)
    ahead = _route_length(m, plan.route) - desired * NUM_STEPS * DT - 30.0
    plan.s = float(min(plan.s, max(ahead, 0.0)))
    return plan


def _cruise_once(m: Map, rng, desired: float) -> Plan:
    lanes = m.lanes
    if m.kind == "merge":
        ramp = [i for i, ln in enumerate(lanes) if not ln.straight]
        # Well inside the map, so traffic from behind is there too.
        if rng.random() < 0.5:
            lane = ramp[0]
            return Plan(lane, rng.uniform(60, 150), desired * rng.uniform(0.6, 1.0),
                        random_route(m, lane, rng, SDC_ROUTE), {})
        mains = [i for i, ln in enumerate(lanes) if ln.straight and ln.curve.xy[0, 0] < -100]
        lane = mains[int(rng.integers(len(mains)))]
        return Plan(lane, rng.uniform(80, 180), desired * rng.uniform(0.6, 1.0),
                    random_route(m, lane, rng, SDC_ROUTE), {})
    # Not into a stop sign or a yield: that would stop it.
    cands = [i for i, ln in enumerate(lanes) if not ln.connector and ln.length > 30 and not any(
        lanes[c].control in (STOP, YIELD) for c in ln.successors)]
    cands = cands or [i for i, ln in enumerate(lanes) if not ln.connector]
    lane = cands[int(rng.integers(len(cands)))]
    s = rng.uniform(0.0, max(lanes[lane].length - 20.0, 1.0))
    return Plan(lane, s, desired * rng.uniform(0.6, 1.0), random_route(m, lane, rng, SDC_ROUTE), {})


# ---------------------------------------------------------------------------
# Traffic around the SDC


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


def _must_stop(m: Map, route, lights, s) -> float:
    """Distance from s to the first line on the route the vehicle must stop
    at when t = 0 (red / yellow signal or a stop sign), inf if none."""
    path_starts = np.concatenate([[0.0], np.cumsum([m.lanes[k].length for k in route])[:-1]])
    for lane, start in zip(route, path_starts):
        ln = m.lanes[lane]
        if ln.connector and start > s:
            if ln.control == STOP or (ln.control == SIGNAL and lights[ln.signal, 0] != GREEN):
                return start - s
            if ln.control == SIGNAL:
                return np.inf
    return np.inf


def populate(m: Map, rng, traffic: Traffic, plan: Plan, lights):
    """Vehicles and cyclists on every lane, stopped queues at red lights and
    stop signs; `occupied` keeps them clear of the SDC and of each other."""
    sdc = traffic.vehicles[0]
    here = sdc.path.xy[min(int(plan.s / PATH_DS), sdc.path.xy.shape[0] - 1)]
    occupied = {plan.lane: [(plan.s, sdc.length)]}

    freeway = m.kind == "merge"  # fast traffic: denser, and it comes from further
    sparse = m.kind == "curved"  # a lone road: no cross traffic to fill the view
    radius = SPAWN_RADIUS * (2.0 if freeway else 1.0)

    def near(lane, s):
        xy = m.lanes[lane].curve.xy
        p = xy[min(max(int(s / SPACING), 0), xy.shape[0] - 1)]
        return (p[0] - here[0]) ** 2 + (p[1] - here[1]) ** 2 < radius ** 2
    density = (rng.uniform(0.9, 1.6) if freeway else rng.uniform(0.6, 1.2) if sparse
               else rng.uniform(0.15, 0.8))
    cyclist_p = 0.0 if m.kind == "merge" else rng.choice([0.0, 0.0, 0.08])
    queue_p = rng.uniform(0.3, 0.9)

    def add(lane, s, v, L, W, H, want, kind="vehicle", route=None, wait=None):
        route = route or random_route(m, lane, rng, s=s)
        traffic.add(Vehicle(s, v, kind, L, W, H, want, make_path(m, route, wander(rng)),
                            rng.uniform(0.8, 2.5) if wait is None else wait))
        occupied.setdefault(lane, []).append((s, L))

    def free(lane, s, L, margin=6.0):
        return not any(abs(s - s1) < (L + l1) / 2 + margin for s1, l1 in occupied.get(lane, []))

    # Stopped queues at the lines of red approaches and stop signs.
    incoming = [i for i, ln in enumerate(m.lanes) if not ln.connector and ln.successors
                and m.lanes[ln.successors[0]].connector]
    for lane in incoming:
        ln = m.lanes[lane]
        is_sdc_lane = lane == plan.lane
        if not (is_sdc_lane or near(lane, ln.length)):
            continue
        conn = plan.route[1] if is_sdc_lane and len(plan.route) > 1 else \
            ln.successors[int(rng.integers(len(ln.successors)))]
        cn = m.lanes[conn]
        red = cn.control == SIGNAL and (lights[cn.signal, :16] != GREEN).all()
        if not (red or cn.control == STOP):
            continue
        count = plan.queue if is_sdc_lane else (
            int(rng.integers(1, 6)) if rng.random() < queue_p else 0)
        if cn.control == STOP and not is_sdc_lane:
            count = min(count, 2)
        front = ln.length - rng.uniform(1.0, 2.0)
        for _ in range(count):
            L, W, H = _vehicle_size(rng)
            s = front - L / 2
            if s < L or not free(lane, s, L, 1.0):
                break
            add(lane, s, 0.0, L, W, H, ln.speed * rng.uniform(0.8, 1.1),
                route=random_route(m, lane, rng, first=conn, s=s))
            front = s - L / 2 - rng.uniform(1.5, 3.5)
        if is_sdc_lane and count:
            # The SDC waits behind its queue.
            sdc.s = max(min(sdc.s, front - sdc.length / 2 - rng.uniform(0.0, 6.0)), 0.5)
            occupied[lane][0] = (sdc.s, sdc.length)
            sdc.v = min(sdc.v, math.sqrt(2 * 2.0 * max(front - sdc.s - sdc.length / 2 - 2.0, 0)))

    # Moving traffic upstream of everything, spaced by a random density.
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
            if near(lane, s) and all(free(g, s, L) for g in group):
                route = random_route(m, lane, rng, s=s)
                v0 = want * rng.uniform(0.6, 1.0)
                v0 = min(v0, math.sqrt(2 * 2.0 * max(_must_stop(m, route, lights, s) - L / 2 - 1.0,
                                                     0.0)))
                # Not faster than the queue ahead allows.
                ahead = [(s1 - s - (L + l1) / 2) for s1, l1 in occupied.get(lane, []) if s1 > s]
                if ahead:
                    v0 = min(v0, max(0.0, (min(ahead) - 2.0) / 1.5))
                add(lane, s, v0, L, W, H, want, "cyclist" if is_cyc else "vehicle", route)
            u += step


def static_objects(m: Map, rng):
    """Parked cars (kerbside bays, behind kerbs, parking lots) and pedestrians
    on sidewalks: (xy [T, 2], yaw [T], vel [T, 2], valid [T], L, W, H, type)."""
    rows = []
    t = np.arange(NUM_STEPS) * DT
    still = lambda c, yaw, L, W, H, typ: rows.append(
        (np.tile(c, (NUM_STEPS, 1)), np.full(NUM_STEPS, yaw), np.zeros((NUM_STEPS, 2)),
         np.ones(NUM_STEPS, bool), L, W, H, typ))
    bay_fill = rng.uniform(0.3, 0.95)
    ped_rate = rng.uniform(0.0, 0.006)  # pedestrians per metre of sidewalk (WOMD: ~1 in view)
    for kerb in m.kerbs:
        u = unit(kerb.heading)
        if kerb.parking > 0 and kerb.bay[1] - kerb.bay[0] > 6:
            a = kerb.bay[0] + rng.uniform(0.5, 3.0)
            while True:
                L, W, H = _vehicle_size(rng, 0.02)
                if a + L > kerb.bay[1] - 0.5:
                    break
                if rng.random() < bay_fill:
                    c = kerb.point(a + L / 2, kerb.parking / 2 + rng.uniform(-0.1, 0.1))
                    still(c, kerb.heading + rng.uniform(-0.03, 0.03), L, W, H, VEHICLE)
                a += L + rng.uniform(0.8, 3.0)
        elif rng.random() < 0.25:  # a few cars on driveways behind the kerb
            a = rng.uniform(5, max(kerb.length - 10, 6))
            for _ in range(int(rng.integers(1, 4))):
                L, W, H = _vehicle_size(rng, 0.03)
                if a + L > kerb.length:
                    break
                c = kerb.point(a + L / 2, -(1.0 + W / 2))
                still(c, kerb.heading + (np.pi if rng.random() < 0.5 else 0.0), L, W, H, VEHICLE)
                a += L + rng.uniform(1.0, 8.0)
        if kerb.sidewalk:
            for _ in range(rng.poisson(ped_rate * kerb.length)):
                a = rng.uniform(0, kerb.length)
                lat = -rng.uniform(1.5, 4.0)
                size = rng.uniform(0.45, 0.9)
                dims = (size, size * rng.uniform(0.8, 1.0), rng.uniform(1.5, 1.9))
                if rng.random() < 0.45:  # standing
                    still(kerb.point(a, lat), rng.uniform(-np.pi, np.pi), *dims, PEDESTRIAN)
                    continue
                speed = rng.uniform(0.8, 1.6)
                direction = 1.0 if rng.random() < 0.5 else -1.0
                along = a + direction * speed * t
                xy = kerb.point(along, np.full_like(along, lat))
                yaw = kerb.heading + (0.0 if direction > 0 else np.pi)
                vel = np.tile(direction * speed * u, (NUM_STEPS, 1))
                ok = (along >= 0) & (along <= kerb.length)
                rows.append((xy, np.full(NUM_STEPS, yaw), vel, ok, *dims, PEDESTRIAN))
    for lot in m.lots:
        fill = rng.uniform(0.3, 0.9)
        u, n = unit(lot.heading), left(lot.heading)
        # Rows of 2.6 m x 5.5 m stalls along both long sides and a double row
        # in the middle when the lot is deep enough; 6.5 m aisles between.
        depths = [3.0, lot.depth - 3.0]
        if lot.depth > 29:
            depths += [lot.depth / 2 - 2.75, lot.depth / 2 + 2.75]
        for dcen in depths:
            for a in np.arange(2.0, lot.length - 2.0, 2.6):
                if rng.random() > fill:
                    continue
                L, W, H = _vehicle_size(rng, 0.01)
                c = lot.origin + (a + 1.3) * u + (dcen + rng.uniform(-0.3, 0.3)) * n
                yaw = lot.heading + np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0)
                still(c, yaw + rng.uniform(-0.05, 0.05), L, W, H, VEHICLE)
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
        for ax in (unit(yaw), left(yaw)):
            pa = ca[0] * ax[:, :1] + ca[1] * ax[:, 1:]
            pb = cb[0] * ax[:, :1] + cb[1] * ax[:, 1:]
            ok &= np.minimum(pa.max(1), pb.max(1)) - np.maximum(pa.min(1), pb.min(1)) > 0
    return ok


def drop_overlapping(x, y, yaw, valid, length, width, sdc, margin=0.1):
    """Indices to keep so that no two kept boxes (grown by margin) overlap at a step
    where both are valid.  The SDC is always kept; otherwise the later row goes."""
    n = x.shape[0]
    reach = np.hypot(length, width) / 2 + margin
    # Candidate pairs: the boxes around their whole tracks overlap.
    big = 1e9
    x0 = np.where(valid, x, big).min(1) - reach
    x1 = np.where(valid, x, -big).max(1) + reach
    y0 = np.where(valid, y, big).min(1) - reach
    y1 = np.where(valid, y, -big).max(1) + reach
    cand = (x0[:, None] <= x1[None, :]) & (x0[None, :] <= x1[:, None]) & \
        (y0[:, None] <= y1[None, :]) & (y0[None, :] <= y1[:, None])
    pi, pj = np.nonzero(np.triu(cand, 1))
    keep = np.ones(n, bool)
    if not pi.size:
        return keep
    dx, dy = x[pi] - x[pj], y[pi] - y[pj]
    close = (dx * dx + dy * dy < ((reach[pi] + reach[pj]) ** 2)[:, None]) & valid[pi] & valid[pj]
    p, t = np.nonzero(close)
    if p.size:
        i, j = pi[p], pj[p]
        L, W = length + 2 * margin, width + 2 * margin
        hit = _box_overlap((x[i, t], y[i, t], yaw[i, t], L[i], W[i]),
                           (x[j, t], y[j, t], yaw[j, t], L[j], W[j]))
        for a, b in sorted(set(zip(i[hit].tolist(), j[hit].tolist()))):
            if keep[a] and keep[b]:
                keep[a if b == sdc else b] = False
    return keep


# ---------------------------------------------------------------------------
# Assembly


def _draw_target(seed: int, index: int):
    """(turn, stop) for the SDC of a generator index.  A golden-ratio sequence
    over the index (shifted per seed) instead of independent draws, so every
    run of consecutive indices, a split included, has the intended shares."""
    shift = int.from_bytes(hashlib.sha256(f"pidt-mix:{seed}".encode()).digest()[:8], "little")
    u = (index * GOLDEN + shift / 2 ** 64) % 1.0
    both = TURN_SHARE * STOP_SHARE_TURNING
    if u < TURN_SHARE:
        return True, u < both
    return False, u < TURN_SHARE + (1 - TURN_SHARE) * STOP_SHARE_OTHER


GOLDEN = (math.sqrt(5) - 1) / 2


def _pick(rng, weights: dict) -> str:
    names = list(weights)
    p = np.array([weights[k] for k in names])
    return str(rng.choice(names, p=p / p.sum()))


def _attempt(rng, kind, turn, stop):
    """One try: (scene arrays, map, plan, lights) or None when no plan fits."""
    if kind is None:
        kind = _pick(rng, JUNCTION_KINDS if (turn or stop) else OTHER_KINDS)
    m = build_map(rng, kind)
    sdc_len, sdc_w = rng.uniform(4.6, 5.0), rng.uniform(1.9, 2.05)
    desired = None
    plan = None
    for _ in range(4):
        lane_speed = float(np.median([ln.speed for ln in m.lanes]))
        desired = lane_speed * rng.uniform(0.65, 1.05)
        plan = plan_sdc(m, rng, turn, stop, desired)
        if plan is not None:
            break
    if plan is None:
        plan = _cruise(m, rng, desired)
    offsets = [plan.offsets.get(ni, rng.uniform(0, max(cycle_length(m, ni), 1.0)))
               for ni in range(len(m.nodes))]
    lights = light_schedule(m, offsets)
    traffic = Traffic(m, rng, lights)
    sdc_path = make_path(m, plan.route, wander(rng))
    if not (turn or stop) and rng.random() < SDC_LANE_CHANGE:
        plan.change_at = float(rng.uniform(0.5, 5.0))
    traffic.add(Vehicle(plan.s, plan.v, "sdc", sdc_len, sdc_w, rng.uniform(1.5, 1.8),
                        min(desired, m.lanes[plan.lane].speed * 1.05), sdc_path, plan.wait,
                        plan.change_at))
    populate(m, rng, traffic, plan, lights)
    logs, valid, length, width, height, kind_arr = traffic.run()
    types = np.where(kind_arr == "cyclist", CYCLIST, VEHICLE)
    return m, plan, lights, logs, valid, length, width, height, types, traffic.sdc_routes


def build_scene(seed: int, index: int, kind: str | None = None) -> Scene:
    """The scene of generator index `index`; a pure function of its arguments."""
    if kind is not None and kind not in MAP_KINDS:
        raise ValueError(f"unknown map kind {kind!r}; known: {MAP_KINDS}")
    turn, stop = _draw_target(seed, index)
    if kind in ("curved", "merge"):
        turn = stop = False
    for attempt in range(MAX_TRIES):
        rng = np.random.default_rng([int(seed), int(index), attempt, 0x5EED])
        m, plan, lights, logs, valid, length, width, height, types, changes = _attempt(
            rng, kind, turn, stop)
        speed = np.hypot(logs["vx"][0], logs["vy"][0])
        ok = valid[0].all()
        if ok and sdc_behaviour(logs["yaw"][0], speed) == (turn, stop):
            break
    statics = static_objects(m, rng)
    x, y, yaw, vx, vy = (logs[k] for k in ("x", "y", "yaw", "vx", "vy"))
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
    sensor = rng.uniform(*SENSOR_RANGE)
    valid = valid & ((x - x[:1]) ** 2 + (y - y[:1]) ** 2 < sensor ** 2)
    keep = drop_overlapping(x, y, yaw, valid, length, width, 0) & valid.any(axis=1)
    k = np.nonzero(keep)[0]
    return Scene(m, plan.route, plan.s, changes, x[k], y[k], yaw[k], vx[k], vy[k], valid[k], length[k],
                 width[k], height[k], types[k], lights, (turn, stop), attempt + 1)
