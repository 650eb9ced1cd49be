"""Traffic: signal schedules and the vehicle model that fills the 91 logged steps.

Vehicles follow their `Path` with IDM longitudinal control (desired speed
capped by the path's speed envelope), change lanes on straight stretches
when their leader is slow, and obey the control of each junction connector
on their path:
- signal: stop 1 m before the line at red (and at yellow when they can at
  <= 3 m/s^2), otherwise go;
- stop: come to a stop at the line, wait (1-3 s), then go once the junction
  is clear: nobody else inside it, nobody else released into it, and for a
  two-way stop no main-road vehicle within 4 s of it;
- yield (main-road left turns at a two-way stop): go when the junction is
  clear as above, else stop at the line and wait.
Signals run fixed-time phases (green, 3 s yellow, 1.5 s all-red).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pidt.womd.synth.curves import left, unit
from pidt.womd.synth.maps import NONE, SIGNAL, STOP, YIELD, Map
from pidt.womd.synth.routes import (PATH_DS, ROUTE_AHEAD, Path, lane_offsets, make_path,
                                    random_route, wander)

DT = 0.1
NUM_STEPS = 91
GREEN, YELLOW, RED = 0, 1, 2
YELLOW_S, ALL_RED_S = 3.0, 1.5
ACCEL_MIN = -5.5  # m/s^2
CONTROL_CODE = {NONE: 0, SIGNAL: 1, STOP: 2, YIELD: 3}
MAX_CONTROLS = 6  # junction connectors tracked per path
PRIORITY_WINDOW = 4.0  # s: a main-road vehicle this close blocks a stop / yield
LINE_BRAKE = 2.0  # m/s^2: braking towards a stop line
SDC_AHEAD = 250.0  # m: extra route the SDC takes on after a lane change
LANE_CHANGE_EVERY = 5  # steps between looks for a lane change


def cycle_length(m: Map, ni: int) -> float:
    return float(sum(g + YELLOW_S + ALL_RED_S for _, g in m.nodes[ni].phases))


def light_schedule(m: Map, offsets) -> np.ndarray:
    """[signal rows, T] GREEN / YELLOW / RED; offsets[n] = seconds into node
    n's cycle at t = 0."""
    t = np.arange(NUM_STEPS) * DT
    out = np.full((len(m.signals), NUM_STEPS), RED, np.int64)
    for ni, node in enumerate(m.nodes):
        if not node.phases:
            continue
        cycle = cycle_length(m, ni)
        tc = (t + offsets[ni]) % cycle
        begin = 0.0
        for rows, green in node.phases:
            local = tc - begin
            for r in rows:
                out[r, (local >= 0) & (local < green)] = GREEN
                out[r, (local >= green) & (local < green + YELLOW_S)] = YELLOW
            begin += green + YELLOW_S + ALL_RED_S
    return out


def row_green_windows(m: Map, row: int):
    """(node, start, green) of the phase holding signal row `row`."""
    ni = m.signals[row].node
    begin = 0.0
    for rows, green in m.nodes[ni].phases:
        if row in rows:
            return ni, begin, green
        begin += green + YELLOW_S + ALL_RED_S
    return ni, 0.0, 0.0


def controls(m: Map, path: Path):
    """Junction connectors along a path: (stop-line s, code, signal row, node, approach)."""
    out = []
    for lane, start in zip(path.lanes, path.starts):
        ln = m.lanes[lane]
        if ln.connector and ln.node >= 0:
            out.append((start, CONTROL_CODE[ln.control], ln.signal, ln.node, ln.approach))
    return out[:MAX_CONTROLS]


@dataclasses.dataclass
class Vehicle:
    s: float
    v: float
    kind: str  # "sdc" | "vehicle" | "cyclist"
    length: float
    width: float
    height: float
    desired: float
    path: Path
    wait: float = 1.5  # s at a stop sign
    change_at: float = -1.0  # s: the SDC's planned lane change (from then on when free)


class Traffic:
    def __init__(self, m: Map, rng, lights: np.ndarray):
        self.m, self.rng, self.lights = m, rng, lights
        self.vehicles: list = []
        self.sdc_routes: list = []  # (step, route) of each SDC lane change

    def add(self, vehicle: Vehicle):
        self.vehicles.append(vehicle)

    def run(self):
        """Simulates every vehicle; returns (logs {x, y, yaw, vx, vy} [V, T],
        valid [V, T], length, width, height [V], kind [V])."""
        m, rng, lights = self.m, self.rng, self.lights
        veh = self.vehicles
        nv = len(veh)
        col = lambda k: np.array([getattr(x, k) for x in veh], float)
        s, v = col("s"), col("v")
        length, width, height, desired = col("length"), col("width"), col("height"), col("desired")
        wait = col("wait")
        change_at = col("change_at")
        kind = np.array([x.kind for x in veh])
        is_sdc = kind == "sdc"
        cyclist = kind == "cyclist"
        headway = np.where(is_sdc, 1.5, rng.uniform(1.1, 2.0, nv))
        a_max = np.where(is_sdc, 2.0, rng.uniform(1.2, 2.2, nv))
        a_max = np.where(cyclist, 1.0, a_max)
        b_comf, s0 = 2.5, 2.0
        root_ab = 2 * np.sqrt(a_max * b_comf)
        # Room for the longest path, and for paths taken on at a lane change.
        pmax = max(x.path.xy.shape[0] for x in veh) + int((ROUTE_AHEAD + SDC_AHEAD + 150.0)
                                                          / PATH_DS)
        kmax = 10
        pxyh = np.zeros((nv, pmax, 4))  # x, y, cos and sin of the heading along each path
        pv = np.zeros((nv, pmax))
        plen = np.zeros(nv)
        seg_start = np.full((nv, kmax), np.inf)
        seg_lane = np.zeros((nv, kmax), np.int64)
        lane_off = np.full((nv, len(m.lanes)), np.nan)
        nc = MAX_CONTROLS + 1
        c_s = np.full((nv, nc), np.inf)
        c_code = np.zeros((nv, nc), np.int64)
        c_row = np.zeros((nv, nc), np.int64)
        c_node = np.zeros((nv, nc), np.int64)
        c_app = np.full((nv, nc), -1, np.int64)
        offsets_cache = {}

        def set_path(i, path: Path):
            n = path.xy.shape[0]
            pxyh[i, :n, :2], pv[i, :n] = path.xy, path.vmax
            pxyh[i, :n, 2], pxyh[i, :n, 3] = np.cos(path.h), np.sin(path.h)
            pxyh[i, n:], pv[i, n:] = pxyh[i, n - 1], path.vmax[-1]
            plen[i] = path.length
            k = min(len(path.lanes), kmax)
            seg_start[i] = np.inf
            seg_start[i, :k], seg_lane[i, :k] = path.starts[:k], path.lanes[:k]
            key = tuple(path.lanes)
            if key not in offsets_cache:
                offsets_cache[key] = lane_offsets(m, path)
            lane_off[i] = offsets_cache[key]
            c_s[i], c_code[i], c_row[i], c_node[i], c_app[i] = np.inf, 0, 0, 0, -1
            for j, (cs, code, row, node, app) in enumerate(controls(m, path)):
                c_s[i, j], c_code[i, j], c_row[i, j], c_node[i, j], c_app[i, j] = \
                    cs, code, max(row, 0), node, app

        for i, x in enumerate(veh):
            set_path(i, x.path)

        rows = np.arange(nv)
        nxt = np.zeros(nv, np.int64)  # next control on the path, and its fields
        cur = {}

        def load_controls():
            cur.update(s=c_s[rows, nxt], code=c_code[rows, nxt], row=c_row[rows, nxt],
                       node=c_node[rows, nxt], app=c_app[rows, nxt])

        load_controls()
        committed = np.zeros(nv, bool)  # through a yellow / red it could not stop for
        released = np.zeros(nv, bool)  # past a stop sign or yield
        timer = np.zeros(nv)  # time stopped at the line
        lights_t = lights.T.copy() if lights.shape[0] else None

        # Lane changes: lateral offset d from the path, cosine profile, kept
        # sparse (vehicle -> (start time, duration, initial offset, old lane)).
        changes = {}
        lc_origin = np.full(nv, -1)
        d, dd = np.zeros(nv), np.zeros(nv)
        cooldown = rng.uniform(0, 3, nv)
        active = np.ones(nv, bool)

        out = {k: np.zeros((NUM_STEPS, nv)) for k in ("x", "y", "yaw", "vx", "vy")}
        valid = np.zeros((NUM_STEPS, nv), bool)
        lanes_straight = np.array([ln.straight for ln in m.lanes])
        lane_origin = np.array([ln.curve.xy[0] for ln in m.lanes])
        lane_dir = np.array([unit(ln.curve.h[0]) for ln in m.lanes])
        lane_node = np.array([ln.node if ln.connector else -1 for ln in m.lanes])
        lane_app = np.array([ln.approach if ln.connector else -1 for ln in m.lanes])
        goal = np.where(is_sdc, plen - 12.0, np.inf)  # the SDC stops short of its path's end
        half = length / 2
        top = pmax - 2

        for t in range(NUM_STEPS):
            time = t * DT
            if changes:
                for i, (t0, dur, d0, origin) in list(changes.items()):
                    tau = min(max((time - t0) / dur, 0.0), 1.0)
                    d[i] = d0 * 0.5 * (1 + math.cos(math.pi * tau))
                    dd[i] = -d0 * math.pi / (2 * dur) * math.sin(math.pi * tau) if tau < 1 else 0.0
                    if tau >= 1.0:
                        del changes[i]
                        lc_origin[i], d[i], dd[i] = -1, 0.0, 0.0
            active &= s + half < plen - 0.5
            f = np.minimum(s * (1 / PATH_DS), top)
            i0 = f.astype(np.int64)
            w = (f - i0)[:, None]
            a0 = pxyh[rows, i0]
            p = a0 + (pxyh[rows, i0 + 1] - a0) * w
            # Interpolated (cos, sin) of the heading: within 1e-6 of unit length
            # at 0.25 m samples; the yaw below is exactly their angle.
            ch, sh = p[:, 2], p[:, 3]
            if changes:
                px, py = p[:, 0] - d * sh, p[:, 1] + d * ch
                vx, vy = v * ch - dd * sh, v * sh + dd * ch
            else:
                px, py, vx, vy = p[:, 0], p[:, 1], v * ch, v * sh
            out["x"][t], out["y"][t], out["vx"][t], out["vy"][t] = px, py, vx, vy
            yaw = np.arctan2(sh, ch)
            if changes:  # the lateral rate turns the velocity off the path heading
                yaw = np.where((v > 1e-6) | (dd != 0), np.arctan2(vy, vx), yaw)
            out["yaw"][t] = yaw
            valid[t] = active
            if t == NUM_STEPS - 1:
                break

            # Leaders: the nearest vehicle ahead on (or merging into) the path.
            # Inactive vehicles sit far behind everyone, and one's own entry is
            # ~0: both drop out of `ds > 0.01`.
            k = (seg_start <= s[:, None]).sum(axis=1) - 1
            lane = seg_lane[rows, k]
            s_lane = np.where(active, s - seg_start[rows, k], -1e9)
            ds = lane_off[:, lane] + (s_lane[None, :] - s[:, None])
            if changes:
                has2 = lc_origin >= 0
                lane2 = np.where(has2, lc_origin, lane)
                s_lane2 = np.where(has2, (px - lane_origin[lane2, 0]) * lane_dir[lane2, 0]
                                   + (py - lane_origin[lane2, 1]) * lane_dir[lane2, 1], s_lane)
                s_lane2 = np.where(active, s_lane2, -1e9)
                g2 = lane_off[:, lane2] + (s_lane2[None, :] - s[:, None])
                ds = np.fmin(np.where(ds > 0.01, ds, np.inf), np.where(g2 > 0.01, g2, np.inf))
            ds = np.where(ds > 0.01, ds, np.inf)  # NaN (not on the path) -> inf too
            lead = np.argmin(ds, axis=1)
            gap = ds[rows, lead]
            gap = np.where(gap < 100.0, gap - (half + half[lead]), np.inf)
            v_lead = v[lead]
            f = np.minimum((s + 0.5 * v) * (1 / PATH_DS), top)
            i1 = f.astype(np.int64)
            b0 = pv[rows, i1]
            v0 = np.minimum(desired, b0 + (pv[rows, i1 + 1] - b0) * (f - i1))

            # Junction control of the next connector on the path.
            to_line = cur["s"] - s - half
            passed = to_line < -0.5
            if passed.any():
                nxt = np.where(passed, np.minimum(nxt + 1, MAX_CONTROLS), nxt)
                committed &= ~passed
                released &= ~passed
                timer[passed] = 0.0
                load_controls()
                to_line = cur["s"] - s - half
            code = cur["code"]
            ahead = (to_line > -0.2) & active & (to_line < 1e9)
            hold = np.zeros(nv, bool)
            if lights_t is not None:
                sig = ahead & (code == 1)
                if sig.any():
                    state = lights_t[t][cur["row"]]
                    need = v * v / (2 * np.maximum(to_line - 1.0, 0.05))
                    slow = v <= 2.0  # can always stop
                    stop = sig & ~committed & (((state == RED) & ((need <= 6.0) | slow))
                                               | ((state == YELLOW) & ((need <= 3.0) | slow)))
                    committed |= sig & ~stop & (state != GREEN) & ~slow
                    hold |= stop
            sign = ahead & (code >= 2) & ~released
            if sign.any():
                node, app = cur["node"], cur["app"]
                at_line = sign & (to_line < 4.0) & (v < 0.3)
                timer[at_line] += DT
                ready = sign & (((code == 2) & at_line & (timer >= wait))
                                | ((code == 3) & (to_line < 10.0)))
                if ready.any():
                    # Conflicts: a vehicle from another approach inside the junction
                    # (on one of its connectors) or released into it, or main-road
                    # traffic with priority about to arrive.
                    on_node, on_app = lane_node[lane], lane_app[lane]
                    entering = active & released & ahead
                    eta = to_line / np.maximum(v, 1.0)
                    prio = active & ahead & (code == 0) & (eta < PRIORITY_WINDOW)
                    cand = np.nonzero(ready)[0]
                    for i in cand[np.argsort(-timer[cand], kind="stable")]:  # first come first go
                        n, a = node[i], app[i]
                        others = active & (rows != i)
                        if ((others & (on_node == n) & (on_app != a)).any()
                                or (others & (entering | prio) & (node == n) & (app != a)).any()):
                            continue
                        released[i] = True
                        entering[i] = True
                hold |= sign & ~released

            # IDM behind the leader; at a line to stop at (and for the SDC its
            # path's end) no faster than v = sqrt(2 b d), d the distance left, so
            # vehicles stop at the line rather than creeping up to it.
            s_lead = s0 + np.maximum(0.0, v * headway + v * (v - v_lead) / root_ab)
            inter = np.where(gap < 1e9, s_lead / np.maximum(gap, 0.1), 0.0)
            acc = a_max * (1 - (v / np.maximum(v0, 0.1)) ** 4 - inter * inter)
            left_m = np.fmin(np.where(hold, to_line - 1.0, np.inf), goal - s)
            bind = left_m < 1e9
            if bind.any():
                # Never above the comfortable profile; once above it, the exact
                # deceleration that stops at the line.
                room = np.maximum(left_m, 0.0)
                v_line = np.sqrt(2 * LINE_BRAKE * room)
                acc = np.where(bind, np.minimum(acc, (v_line - v) / DT), acc)
                exact = -v * v / (2 * np.maximum(room, 0.05))
                acc = np.where(bind & (v > v_line), np.minimum(acc, exact), acc)
            acc = np.clip(acc, ACCEL_MIN, a_max)
            v_new = np.maximum(v + acc * DT, 0.0)
            s = s + DT * 0.5 * (v + v_new)
            v = v_new
            cooldown -= DT

            # Lane changes (rare; a Python loop over the few candidates).
            if t % LANE_CHANGE_EVERY:
                continue
            sdc_turn = (change_at >= 0) & (time >= change_at) & (time < change_at + 3.0)
            cand = np.nonzero(active & (~is_sdc | sdc_turn) & ~cyclist & (lc_origin < 0)
                              & (cooldown <= 0) & (v > 4.0) & lanes_straight[lane])[0]
            for i in cand:
                ln = m.lanes[lane[i]]
                if is_sdc[i]:
                    if not (ln.left >= 0 or ln.right >= 0):
                        continue
                elif v[i] <= 6.0:
                    continue
                else:
                    slow_lead = (np.isfinite(gap[i]) and gap[i] < 40
                                 and v_lead[i] < desired[i] - 2.0)
                    if not (slow_lead and rng.random() < 0.8) and rng.random() > 0.02:
                        continue
                options = [o for o in (ln.left, ln.right) if o >= 0]
                if not options:
                    continue
                target = options[int(rng.integers(len(options)))]
                tl = m.lanes[target]
                dur = rng.uniform(3.5, 5.0)
                pos_i = np.array([px[i], py[i]])
                s_t = float(np.dot(pos_i - tl.curve.xy[0], unit(tl.curve.h[0])))
                if tl.length - s_t < v[i] * dur * 1.3 + 15 or s_t < 5:
                    continue
                # Gap acceptance: nobody in the target lane's corridor around us.
                rel = np.stack([px[active], py[active]], -1) - tl.curve.xy[0]
                along = rel @ unit(tl.curve.h[0]) - s_t
                across = np.abs(rel @ left(tl.curve.h[0]))
                near = (across < 3.2) & (along > -max(12.0, 1.6 * v[i]) - length[i]) & (
                    along < max(12.0, 1.2 * v[i]) + length[i])
                if near.any():
                    continue
                route = random_route(m, target, rng, s=s_t + (SDC_AHEAD if is_sdc[i] else 0.0))
                if sum(m.lanes[k].length for k in route) / PATH_DS > pmax - 2:
                    continue
                path = make_path(m, route, wander(rng))
                if is_sdc[i]:
                    self.sdc_routes.append((t + 1, route))
                    change_at[i] = -1.0
                    goal[i] = path.length - 12.0
                set_path(i, path)
                nxt[i], committed[i], released[i], timer[i] = 0, False, False, 0.0
                load_controls()
                j = min(int(round(s_t / PATH_DS)), path.xy.shape[0] - 1)
                lat = float(np.dot(pos_i - path.xy[j], left(path.h[j])))
                changes[i] = ((t + 1) * DT, dur, lat, lane[i])
                lc_origin[i] = lane[i]
                s[i] = s_t + v[i] * DT
                cooldown[i] = dur + rng.uniform(5, 15)
        logs = {k: a.T.copy() for k, a in out.items()}
        return logs, valid.T.copy(), length, width, height, kind
