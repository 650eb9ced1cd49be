"""The field metrics (pidt.fieldmetrics) on small hand-made scenes with known
answers: intention classes, red-light running, at-fault collisions, time to
collision, comfort, driving-direction compliance, arrival rates and the
aggregate score."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import datatypes as dt
from pidt.config import Comfort, FieldMetrics, Intention, ScoreWeights
from pidt.fieldmetrics import collision, comfort, intention, rules, score, ttc
from pidt.sim.state import log_state

T = 91
DT = 0.1
STEPS = jnp.arange(10, T)  # the reset state, then the 80 simulated steps
CFG = FieldMetrics()


def track(x, y=0.0, yaw=None, length=4.5, width=2.0, valid=True):
    """An object's log [T] from positions; velocity and (by default) yaw from
    the motion, so the boxes move as a vehicle would."""
    x = np.broadcast_to(np.asarray(x, np.float64), (T,)).astype(np.float64)
    y = np.broadcast_to(np.asarray(y, np.float64), (T,)).astype(np.float64)
    vx, vy = np.gradient(x, DT), np.gradient(y, DT)
    if yaw is None:
        moving = np.hypot(vx, vy) > 1e-6
        yaw = np.where(moving, np.arctan2(vy, vx), 0.0)
    return dict(x=x, y=y, yaw=np.broadcast_to(yaw, (T,)), vx=vx, vy=vy, length=length, width=width,
                valid=np.broadcast_to(valid, (T,)))


def scenario(tracks, lanes=(), lights=()):
    """Row 0 is the SDC.  lanes: (id, xy [n, 2]) lane centres (type 2);
    lights: (lane id, (x, y) stop point, state [T] or a code)."""
    f32 = lambda k: np.stack([np.asarray(t[k], np.float32) for t in tracks])
    n = len(tracks)
    full = lambda k: np.repeat(np.array([t[k] for t in tracks], np.float32)[:, None], T, 1)
    traj = dt.Trajectory(x=f32("x"), y=f32("y"), z=np.zeros((n, T), np.float32), vel_x=f32("vx"),
                         vel_y=f32("vy"), yaw=f32("yaw"), length=full("length"), width=full("width"),
                         height=np.full((n, T), 1.5, np.float32), valid=np.stack([t["valid"] for t in tracks]),
                         timestamp_micros=np.tile(np.arange(T, dtype=np.int32) * 100000, (n, 1)))
    meta = dt.ObjectMetadata(ids=np.arange(n, dtype=np.int32), object_types=np.ones(n, np.int32),
                             is_sdc=np.arange(n) == 0, is_modeled=np.zeros(n, bool), is_valid=np.ones(n, bool),
                             objects_of_interest=np.zeros(n, bool))
    pts, dirs, ids = [np.zeros((0, 2))], [np.zeros((0, 2))], [np.zeros(0, np.int32)]
    for lane_id, xy in lanes:
        xy = np.asarray(xy, np.float64)
        d = np.zeros_like(xy)
        seg = np.diff(xy, axis=0)
        d[:-1] = seg / np.hypot(*seg.T)[:, None]
        pts.append(xy), dirs.append(d), ids.append(np.full(len(xy), lane_id, np.int32))
    p, d, i = np.concatenate(pts), np.concatenate(dirs), np.concatenate(ids)
    m = max(len(p), 1)
    pad = lambda a, fill: np.concatenate([a, np.full((m - len(a),) + a.shape[1:], fill, a.dtype)])
    p, d, i = pad(p, -1.0), pad(d, 0.0), pad(i, -1)
    rg = dt.RoadgraphPoints(x=p[:, 0].astype(np.float32), y=p[:, 1].astype(np.float32),
                            z=np.zeros(m, np.float32), dir_x=d[:, 0].astype(np.float32),
                            dir_y=d[:, 1].astype(np.float32), dir_z=np.zeros(m, np.float32),
                            types=np.where(i >= 0, 2, -1).astype(np.int32), ids=i,
                            valid=i >= 0)
    L = max(len(lights), 1)
    tl = {k: np.full((L, T), -1, np.int32) for k in ("state", "lane_ids")}
    pos = {k: np.full((L, T), -1.0, np.float32) for k in ("x", "y", "z")}
    valid = np.zeros((L, T), bool)
    for k, (lane_id, (sx, sy), state) in enumerate(lights):
        tl["state"][k], tl["lane_ids"][k] = state, lane_id
        pos["x"][k], pos["y"][k], pos["z"][k] = sx, sy, 0.0
        valid[k] = True
    lights = dt.TrafficLights(x=pos["x"], y=pos["y"], z=pos["z"], state=tl["state"], lane_ids=tl["lane_ids"],
                              valid=valid)
    return dt.Scenario(traj, meta, rg, lights)


# Jitted once per scene shape (eager op-by-op dispatch over 80 steps is slow).
_red_light_fn = jax.jit(lambda s: rules.red_light_violations(s, 0, STEPS, CFG))
_at_fault_fn = jax.jit(lambda traj: (
    collision.at_fault_onsets(traj, 0, STEPS, CFG.moving_speed, CFG.fault_zone).any(),
    jax.vmap(lambda t: collision.contacts_at(traj, 0, t, CFG.fault_zone)[0].any())(STEPS[1:]).any()))
_ttc_fn = jax.jit(lambda traj, steps: ttc.ttc_over_time(traj, 0, steps, CFG.moving_speed))
_comfort_fn = jax.jit(lambda traj: comfort.comfort_violations(traj, 0, STEPS[1:], Comfort()))
_direction_fn = jax.jit(lambda s: rules.direction_compliance(s, 0, STEPS, CFG)[0])


def final(tracks, **kw):
    """The scene as a finished rollout (sim := log) at its last step."""
    return log_state(scenario(tracks, **kw), 32, T - 1)


def line(x0, x1, y=0.0):
    xs = np.arange(x0, x1 + 1e-9, 0.5)
    return np.stack([xs, np.full_like(xs, y)], -1)


def at_speed(v, x0=0.0):
    """Positions [T] of constant speed v from x0 (v may be an array of per-step speeds)."""
    v = np.broadcast_to(np.asarray(v, np.float64), (T,))
    return x0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])


# ---------------------------------------------------------------------------
# Intention


def _classify(tr):
    return int(intention.classify(jnp.asarray(tr["x"]), jnp.asarray(tr["y"]), jnp.asarray(tr["yaw"]),
                                  jnp.asarray(tr["vx"]), jnp.asarray(tr["vy"]), jnp.asarray(tr["valid"]),
                                  10, Intention()))


def _arc(radius, turn, speed=8.0, lead=40.0):
    """Straight from x = -lead to x = 0, then an arc of `turn` radians (left >
    0) of the given radius, then straight on: positions [T] at constant speed."""
    s = at_speed(speed, -lead)  # arc length from the arc's start
    arc_len = radius * abs(turn)
    side = math.copysign(1.0, turn)
    x, y = np.empty(T), np.empty(T)
    for k, sk in enumerate(s):
        if sk < 0:
            x[k], y[k] = sk, 0.0
        else:
            a = min(sk, arc_len) / radius
            x[k], y[k] = radius * math.sin(a), side * radius * (1 - math.cos(a))
            if sk > arc_len:
                h = side * abs(turn)
                x[k] += (sk - arc_len) * math.cos(h)
                y[k] += (sk - arc_len) * math.sin(h)
    return track(x, y)


def test_intention_classes_of_hand_made_trajectories():
    assert _classify(track(np.full(T, 5.0))) == intention.STATIONARY  # a standing SDC
    assert _classify(track(at_speed(0.02))) == intention.STATIONARY  # creeping: < 2 m/s, < 5 m
    assert _classify(track(at_speed(10.0))) == intention.STRAIGHT
    lane_change = track(at_speed(10.0), 3.5 / (1 + np.exp(-(np.arange(T) - 45) / 5.0)))
    assert _classify(lane_change) == intention.STRAIGHT  # heading back to straight, 3.5 m aside
    assert _classify(_arc(15.0, math.pi / 2)) == intention.LEFT
    assert _classify(_arc(15.0, -math.pi / 2)) == intention.RIGHT
    assert _classify(_arc(6.0, math.pi, speed=5.0, lead=10.0)) == intention.U_TURN  # back, 12 m aside
    assert intention.CLASSES[intention.U_TURN] == "u_turn"


# ---------------------------------------------------------------------------
# Red-light running


def _red_light(sdc, lights, lanes):
    return bool(np.any(_red_light_fn(final([sdc], lanes=lanes, lights=lights))))


STRAIGHT_LANE = (7, line(50.0, 90.0))
LEFT_LANE = (8, np.stack([50.0 + 15 * np.sin(np.linspace(0, np.pi / 2, 48)),
                          15 * (1 - np.cos(np.linspace(0, np.pi / 2, 48)))], -1))
RED, GREEN, ARROW_RED, FLASHING_RED = 4, 6, 1, 7


def test_red_light_crossing_on_red_only():
    through = track(at_speed(10.0))  # front crosses x = 50 at step ~48
    assert _red_light(through, [(7, (50.0, 0.0), RED)], [STRAIGHT_LANE])
    assert _red_light(through, [(7, (50.0, 0.0), ARROW_RED)], [STRAIGHT_LANE])
    assert not _red_light(through, [(7, (50.0, 0.0), GREEN)], [STRAIGHT_LANE])
    assert not _red_light(through, [(7, (50.0, 0.0), FLASHING_RED)], [STRAIGHT_LANE])  # a stop sign
    # Green until it has crossed, red after: no violation.
    late = np.where(np.arange(T) < 60, GREEN, RED)
    assert not _red_light(through, [(7, (50.0, 0.0), late)], [STRAIGHT_LANE])
    # Stopping before the line; a neighbouring lane 3.5 m aside; driving the other way.
    assert not _red_light(track(np.minimum(at_speed(10.0), 46.0)), [(7, (50.0, 0.0), RED)], [STRAIGHT_LANE])
    assert not _red_light(track(at_speed(10.0), 3.5), [(7, (50.0, 0.0), RED)], [STRAIGHT_LANE])
    assert not _red_light(track(at_speed(-10.0, 95.0)), [(7, (50.0, 0.0), RED)], [STRAIGHT_LANE])


def test_red_light_of_the_movement_it_takes():
    """One stop line, two movements with their own lights: going straight on
    a green straight light is fine while the left arrow is red, and not the
    other way round."""
    lanes = [STRAIGHT_LANE, LEFT_LANE]
    through = track(at_speed(10.0))
    assert not _red_light(through, [(7, (50.0, 0.0), GREEN), (8, (50.0, 0.0), ARROW_RED)], lanes)
    assert _red_light(through, [(7, (50.0, 0.0), RED), (8, (50.0, 0.0), GREEN)], lanes)
    left = _arc(15.0, math.pi / 2, speed=8.0)
    left = track(left["x"] + 50.0, left["y"])  # the arc starts at the stop line
    assert _red_light(left, [(7, (50.0, 0.0), GREEN), (8, (50.0, 0.0), ARROW_RED)], lanes)
    assert not _red_light(left, [(7, (50.0, 0.0), RED), (8, (50.0, 0.0), GREEN)], lanes)


# ---------------------------------------------------------------------------
# At-fault collisions


def _at_fault(tracks):
    """(an at-fault collision starts, any collision) of the SDC over the episode."""
    fault, hit = _at_fault_fn(final(tracks).sim_trajectory)
    return bool(fault), bool(hit)


def test_rear_end_collision_fault():
    # The SDC (10 m/s) runs into a slower car ahead (5 m/s): its front hits, its fault.
    assert _at_fault([track(at_speed(10.0)), track(at_speed(5.0, 20.0))]) == (True, True)
    # A faster car (10 m/s) runs into the SDC (5 m/s) from behind: not its fault.
    assert _at_fault([track(at_speed(5.0, 20.0)), track(at_speed(10.0))]) == (False, True)
    # Standing SDC, hit from behind: not its fault.
    assert _at_fault([track(np.full(T, 35.0)), track(at_speed(10.0))])[0] is False
    # The SDC runs into a parked car: its fault.
    assert _at_fault([track(at_speed(10.0)), track(np.full(T, 40.0))])[0] is True
    # Overlapping from the first step on is not a collision that starts in the episode.
    assert _at_fault([track(at_speed(5.0)), track(at_speed(5.0, 3.0))]) == (False, True)


def test_side_contact_fault_goes_to_who_closes_in():
    """A contact on the SDC's side (a cyclist beside its middle, clear of its
    front and rear zones): its fault when it moves into the cyclist, not when
    the cyclist moves into it."""
    ramp = np.clip((np.arange(T) - 30) * 0.05, 0.0, 1.5)  # 0.5 m/s sideways from step 30
    cyclist = lambda y: track(at_speed(8.0), y, length=1.6, width=0.7)
    assert _at_fault([track(at_speed(8.0), -2.0 + ramp), cyclist(0.0)]) == (True, True)
    assert _at_fault([track(at_speed(8.0), -2.0), cyclist(-ramp)]) == (False, True)


# ---------------------------------------------------------------------------
# Time to collision


def test_time_to_collision_toward_a_standing_car():
    # Front-to-rear gap at step t: 60 - t - 4.5 m at 10 m/s closing.
    tracks = [track(at_speed(10.0)), track(np.full(T, 60.0)),
              track(at_speed(10.0, 20.0), 3.5),  # alongside, same speed: never
              track(at_speed(15.0, -30.0))]  # behind, faster: not ahead
    traj = final(tracks).sim_trajectory
    got = np.asarray(_ttc_fn(traj, jnp.arange(10, 55)))
    want = (60.0 - np.arange(10, 55) - 4.5) / 10.0
    np.testing.assert_allclose(got, want, atol=1e-3)
    # Once overlapping (and after passing through) the car is not a future collision.
    assert np.isinf(np.asarray(_ttc_fn(traj, jnp.arange(57, 91)))).all()
    under = got < CFG.ttc_bound_s
    assert under.sum() == 8  # steps 47..54: gap below 9.5 m
    standing = final([track(np.full(T, 0.0)), track(at_speed(-5.0, 40.0))]).sim_trajectory
    assert np.isinf(np.asarray(_ttc_fn(standing, STEPS))).all()


# ---------------------------------------------------------------------------
# Comfort


def _comfort(v):
    bad, scored = _comfort_fn(final([track(at_speed(v))]).sim_trajectory)
    return np.asarray(bad), np.asarray(scored)


def _speeds(accel, v0=12.0):
    """Per-step speeds from per-step accelerations [T] (m/s^2)."""
    return v0 + np.concatenate([[0.0], np.cumsum(accel[:-1] * DT)])


def test_comfort_bounds():
    bad, scored = _comfort(10.0)
    assert not bad.any() and scored.sum() == 80 - 2  # the last window // 2 steps are not scored
    t = np.arange(T) * DT
    onset = lambda a: -a * 0.5 * (1 - np.cos(np.pi * np.clip((t - 3.0) / 2.0, 0.0, 1.0)))  # 2 s to reach -a
    assert not _comfort(np.maximum(_speeds(onset(2.0)), 0.0))[0].any()  # gentle braking
    assert _comfort(np.maximum(_speeds(onset(6.0)), 0.0))[0].any()  # braking at 6 m/s^2 > 4.05
    # Acceleration jumping from 2.3 to -3.5 m/s^2 (both within bounds) in one
    # step: jerk above 4.13 m/s^3 even over nuPlan's 1.5 s jerk filter ...
    bad, _ = _comfort(_speeds(np.where(t < 4.0, 2.3, -3.5), 10.0))
    assert bad.any() and not bad[:25].any()
    # ... while a jump from 0 to 2.3 m/s^2 is not (it is over 5 steps).
    assert not _comfort(_speeds(np.where(t < 4.0, 0.0, 2.3), 8.0))[0].any()
    five = jax.jit(lambda traj: comfort.comfort_violations(traj, 0, STEPS[1:], Comfort(jerk_window=5)))
    bad5, _ = five(final([track(at_speed(_speeds(np.where(t < 4.0, 0.0, 2.3), 8.0)))]).sim_trajectory)
    assert np.asarray(bad5).any()


# ---------------------------------------------------------------------------
# Driving-direction compliance


def test_driving_direction_compliance():
    lanes = [(1, line(-150.0, 150.0, 0.0)), (2, line(-150.0, 150.0, -3.5)[::-1])]  # oncoming: toward -x
    score_of = lambda tr: float(_direction_fn(final([tr], lanes=lanes)))
    assert score_of(track(at_speed(10.0, -50.0))) == 1.0
    assert score_of(track(at_speed(10.0, -50.0), -3.5)) == 0.0  # in the oncoming lane: 10 m a second
    assert score_of(track(at_speed(4.0, -50.0), -3.5)) == 0.5  # 4 m against it in one second
    assert score_of(track(at_speed(-10.0, 50.0), -3.5)) == 1.0  # with the oncoming lane's direction


# ---------------------------------------------------------------------------
# Arrival rates and the aggregate score


def test_units_the_evaluation_averages_in():
    from pidt import evaluate as E
    from pidt.fieldmetrics import NOT_PERCENT

    assert set(NOT_PERCENT) <= set(E._NOT_PERCENT)  # aggregate keeps seconds and metres, not %


def test_arrival_rates():
    progress = jnp.array([np.linspace(0, 0.9, 80), np.linspace(0, 1.2, 80), np.linspace(0, 0.9, 80)])
    valid = jnp.ones_like(progress, bool)
    out = score.arrivals(progress, valid, jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 0.0, 0.0]),
                         (0.75, 0.8, 0.85, 0.9, 0.95))
    np.testing.assert_array_equal(out["arrival_85"], [1, 1, 0])  # the third went off-road
    np.testing.assert_array_equal(out["arrival_90"], [0, 1, 0])  # strictly above the threshold
    np.testing.assert_array_equal(out["arrival_95"], [0, 1, 0])
    np.testing.assert_allclose(out["arrival_mean"], [0.6, 1.0, 0.0])
    np.testing.assert_array_equal(score.arrivals(progress, ~valid, 0.0, 0.0, (0.5,))["arrival_50"], [0, 0, 0])


def _score(**kw):
    base = dict(at_fault_collision=0.0, offroad=0.0, red_light=0.0, direction_compliance=1.0, progress=1.0,
                ttc_violation=0.0, comfort_violation=0.0)
    base.update(kw)
    return float(score.aggregate_score(**base, min_progress=0.2, weights=ScoreWeights()))


def test_aggregate_score_on_hand_made_cases():
    assert _score() == 1.0
    assert _score(ttc_violation=1.0) == pytest.approx(7 / 12)
    assert _score(comfort_violation=1.0) == pytest.approx(10 / 12)
    assert _score(progress=0.5) == pytest.approx((2.5 + 5 + 2) / 12)
    assert _score(progress=1.4) == 1.0  # progress counts up to 1
    assert _score(direction_compliance=0.5, ttc_violation=1.0) == pytest.approx(0.5 * 7 / 12)
    for hard in ("at_fault_collision", "offroad", "red_light"):
        assert _score(**{hard: 1.0}) == 0.0
    assert _score(progress=0.1) == 0.0  # not making progress
    assert _score(progress=float("nan")) == 0.0


# ---------------------------------------------------------------------------
# Every field metric of an episode (field_summary) on hand-made episodes


def _paths(polylines, on_route, num_points=384):
    """Route paths from polylines [n_i, 2], padded with invalid points."""
    P = len(polylines)
    x, y, arc = (np.full((P, num_points), -1.0, np.float32) for _ in range(3))
    valid = np.zeros((P, num_points), bool)
    for p, xy in enumerate(polylines):
        n = len(xy)
        x[p, :n], y[p, :n] = xy[:, 0], xy[:, 1]
        arc[p, :n] = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        valid[p, :n] = True
    return dt.Paths(x=x, y=y, z=np.zeros_like(x), ids=np.where(valid, 1, -1).astype(np.int32), valid=valid,
                    arc_length=arc, on_route=np.asarray(on_route, bool)[:, None])


def _summarize(state):
    from pidt.fieldmetrics import field_summary
    from pidt.sim.rollout import object_metrics_over_time

    from pidt.evaluate import MIN_ROUTE_M, logged_path_length

    m = object_metrics_over_time(state, 0, STEPS, ("sdc_progress",), 11)
    route_ok = logged_path_length(state.log_trajectory, 0, 10) >= MIN_ROUTE_M  # as the evaluation does
    return field_summary(state, 0, STEPS, m, {"offroad": jnp.float32(0), "collision": jnp.float32(0)}, CFG, 11,
                         log_route_ok=route_ok)


_summary_fn = jax.jit(_summarize)


def _episode(log_tracks, sim_sdc=None, paths=None, **kw):
    """field_summary of an episode whose log is `log_tracks` (row 0 the SDC);
    the SDC drives `sim_sdc` (default: its log), the others their logs."""
    state = final(log_tracks, **kw)
    if sim_sdc is not None:
        sim = state.sim_trajectory
        put = lambda a, v: a.at[0].set(jnp.asarray(np.broadcast_to(v, (T,)), a.dtype))
        state = state.replace(sim_trajectory=sim.replace(
            x=put(sim.x, sim_sdc["x"]), y=put(sim.y, sim_sdc["y"]), yaw=put(sim.yaw, sim_sdc["yaw"]),
            vel_x=put(sim.vel_x, sim_sdc["vx"]), vel_y=put(sim.vel_y, sim_sdc["vy"])))
    if paths is not None:
        state = state.replace(sdc_paths=jax.tree_util.tree_map(jnp.asarray, paths))
    return {k: float(v) for k, v in _summary_fn(state).items()}


def _u_turn(x0=-5.0, radius=3.0, speed=5.0):
    """Straight along +x from x0 to 0, a left half circle of `radius` (ending at
    y = 2 radius heading -x), then straight back along -x, at constant speed."""
    return _arc(radius, math.pi, speed=speed, lead=-x0)


ROAD = [(1, line(-150.0, 150.0, 0.0)), (2, line(-150.0, 150.0, 6.0)[::-1])]  # +x lane, oncoming lane 6 m aside
ROUTE = line(-60.0, 120.0, 0.0)  # the SDC's route: straight on along lane 1


def test_field_summary_of_a_standing_sdc():
    """A standing logged SDC driven as logged: every field metric clean, route
    progress full (Waymax: end == start counts as 1), so it arrives.  Without
    route paths there is no route to measure progress along (the logged path
    is shorter than MIN_ROUTE_M): progress, arrival, making progress and the
    score are undefined (NaN), the rules still hold."""
    standing = track(np.full(T, 5.0))
    red = [(1, (20.0, 0.0), RED)]  # a red light 15 m ahead it never reaches
    ahead = track(np.full(T, 30.0))  # a parked car ahead: no TTC for a standing SDC
    s = _episode([standing, ahead], paths=_paths([ROUTE], [True]), lanes=ROAD, lights=red)
    assert s["intention"] == intention.STATIONARY
    assert (s["route_paths"], s["sdc_progression"], s["route_progress"]) == (1, 1, 1)
    assert math.isnan(s["route_progress_log"])
    assert s["off_route"] == s["wrong_way"] == s["off_route_step_rate"] == s["wrong_way_step_rate"] == 0
    assert s["arrival_75"] == s["arrival_95"] == s["arrival_mean"] == 1
    assert s["red_light"] == s["at_fault_collision"] == s["ttc_violation"] == s["comfort_violation"] == 0
    assert s["min_ttc"] == pytest.approx(CFG.ttc_horizon_s)  # none: capped at the horizon
    assert (s["direction_compliance"], s["against_direction_m"]) == (1, 0)
    assert s["making_progress"] == s["score"] == 1
    s = _episode([standing, ahead], lanes=ROAD, lights=red)
    assert s["route_paths"] == 0
    for k in ("route_progress", "route_progress_log", "sdc_progression", "off_route", "wrong_way", "arrival_75",
              "arrival_mean", "making_progress", "score"):
        assert math.isnan(s[k]), k
    assert s["red_light"] == s["at_fault_collision"] == s["comfort_violation"] == 0 and s["direction_compliance"] == 1


def test_field_summary_of_an_sdc_that_stands_while_its_log_drives():
    """The log drives on at 10 m/s from x = 0 (to x = 90), the SDC stays at
    x = 0: progression 0, no arrival, not making progress, score 0."""
    log = track(at_speed(10.0))
    s = _episode([log], sim_sdc=track(np.zeros(T)), paths=_paths([ROUTE], [True]), lanes=ROAD)
    assert s["intention"] == intention.STRAIGHT
    assert s["sdc_progression"] == pytest.approx(0.0, abs=1e-6)
    assert s["route_progress"] == s["sdc_progression"]  # paths present: the reports use Waymax's progression
    assert s["route_progress_log"] == pytest.approx(0.0, abs=1e-6)
    assert s["arrival_mean"] == s["making_progress"] == s["score"] == 0
    assert s["off_route"] == s["wrong_way"] == s["comfort_violation"] == 0 and s["direction_compliance"] == 1


def test_field_summary_of_a_u_turn():
    """A U-turn into the oncoming lane (6 m aside), where the SDC's route goes
    straight on: off route and wrong way once 5 m (3.5 m) from the route,
    progression negative (it ends behind its start: not making progress, so
    the score is 0), uncomfortable (a 3 m radius at 5 m/s:
    1.7 rad/s, 8.3 m/s^2 lateral), yet driving with the oncoming lane's
    direction.  Driven as logged (a logged U-turn with its route path), every
    route metric is clean and the intention is a U-turn."""
    straight = track(at_speed(5.0, -5.0))  # the log: -5 -> 40 m along lane 1
    turn = _u_turn()
    s = _episode([straight], sim_sdc=turn, paths=_paths([ROUTE], [True]), lanes=ROAD)
    assert s["intention"] == intention.STRAIGHT  # the class is the log's
    assert s["off_route"] == s["wrong_way"] == 1
    end_x = float(turn["x"][-1])  # back along -x at y = 6, 30.6 m behind the start: nearest route point (end_x, 0)
    assert s["sdc_progression"] == pytest.approx((end_x + 5.0) / 45.0, abs=0.02)
    assert s["arrival_mean"] == 0 and s["comfort_violation"] == 1
    assert (s["direction_compliance"], s["against_direction_m"]) == (1, 0)
    assert s["sdc_progression"] < CFG.min_progress and s["making_progress"] == s["score"] == 0

    # The logged U-turn, its route the U-turn (straight on is off route): clean.
    u_route = np.stack([turn["x"], turn["y"]], -1)[::2]
    s = _episode([turn], paths=_paths([u_route, ROUTE], [True, False]), lanes=ROAD)
    assert s["intention"] == intention.U_TURN
    assert s["sdc_progression"] == pytest.approx(1.0) and s["arrival_95"] == 1
    assert s["off_route"] == s["wrong_way"] == 0 and s["direction_compliance"] == 1
    # Going straight on instead: off its route, on a legal path (not wrong way).
    s = _episode([turn], sim_sdc=straight, paths=_paths([u_route, ROUTE], [True, False]), lanes=ROAD)
    assert s["off_route"] == 1 and s["wrong_way"] == 0 and s["arrival_mean"] == 0
