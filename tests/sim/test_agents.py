import jax
import numpy as np

from pidt import sim
from pidt.sim.scene import straight_road
from pidt.sim.state import count_road_edges


def _reset(objects):
    sc = straight_road(objects)
    return sim.reset(sc, count_road_edges(sc.roadgraph_points))


def test_reset_timing():
    st = _reset([(0, 0, 5, 4, 2)])
    assert int(st.timestep) == 10 and int(st.remaining_steps) == 80
    assert bool(st.sim_trajectory.valid[0, :11].all()) and not bool(st.sim_trajectory.valid[0, 11:].any())
    assert float(st.sim_trajectory.x[0, 11]) == -1.0


def test_expert_and_playback_rollout_tracks_the_log():
    st = _reset([(0, 0, 5, 4, 2), (30, 0, 8, 4, 2)])
    out = jax.jit(lambda s: sim.rollout(s, sim.combine(sim.expert_actor(), sim.log_playback_actor()), 80))(st)
    traj = out.final_state.sim_trajectory
    np.testing.assert_allclose(traj.x[:, 10:], st.log_trajectory.x[:, 10:], atol=1e-3)
    assert int(out.final_state.timestep) == 90 and bool(out.final_state.is_done)
    assert out.metrics["overlap"].value.shape == (81, 2)
    assert not bool(out.metrics["kinematic_infeasibility"].valid[0].any())
    # Determinism: same inputs, same outputs.
    again = jax.jit(lambda s: sim.rollout(s, sim.combine(sim.expert_actor(), sim.log_playback_actor()), 80))(st)
    np.testing.assert_array_equal(traj.x, again.final_state.sim_trajectory.x)


def test_step_freezes_z_and_keeps_controlled_objects_valid():
    st = _reset([(0, 0, 5, 4, 2), (30, 0, 8, 4, 2)])
    log = st.log_trajectory
    log = log.replace(valid=log.valid.at[:, 50:].set(False), z=log.z.at[:, 11:].set(3.0))
    st = st.replace(log_trajectory=log)
    out = sim.rollout(st, sim.constant_velocity_actor(), 80, ())
    traj = out.final_state.sim_trajectory
    assert np.all(np.asarray(traj.z[:, 11:]) == 0.0)  # frozen at the reset value
    # A controlled object with valid actions stays valid after its log ends.
    assert bool(traj.valid[0, 60])
    np.testing.assert_allclose(traj.x[0, 60], 5 * 6.0, atol=1e-3)
    assert not bool(traj.valid[1, 60])  # a replayed object follows its log


def test_idm_brakes_for_a_stopped_leader_and_accelerates_when_free():
    # Object 1 follows object 2, which is stopped 12 m ahead; object 3 has a free road.
    st = _reset([(-100, 0, 5, 4, 2), (0, 0, 10, 4, 2), (12, 0, 0, 4, 2), (60, 3, 10, 4, 2)])
    mask = sim.idm_controlled_mask(st)
    np.testing.assert_array_equal(mask, [False, True, True, True])
    out = sim.agents.idm_output(st, mask)
    speed = np.asarray(out.update.speed)
    assert speed[1] < 10.0 - 0.1  # brakes
    assert speed[3] > 10.0  # a = 2 (1 - (10/30)^4) > 0
    np.testing.assert_allclose(speed[3], 10 + 0.1 * 2 * (1 - (10 / 30) ** 4), rtol=1e-5)


def test_idm_excludes_objects_overlapping_at_step_zero():
    st = _reset([(-100, 0, 5, 4, 2), (0, 0, 10, 4, 2), (2, 0.5, 10, 4, 2), (40, 0, 10, 4, 2)])
    np.testing.assert_array_equal(sim.idm_controlled_mask(st), [False, False, False, True])


def _kin(x, y, yaw, speed):
    """Kinematics of one object (arrays [1]) moving along its yaw."""
    from pidt.sim.dynamics import Kinematics

    a = lambda v: np.asarray([v], np.float32)  # noqa: E731
    return Kinematics(a(x), a(y), a(yaw), a(speed * np.cos(yaw)), a(speed * np.sin(yaw)), np.asarray([True]))


def test_tracking_expert_on_the_log_is_the_log_inverse():
    from pidt.sim.agents import tracking_action
    from pidt.sim.dynamics import BicycleModel

    # The log accelerates at 1 m/s^2 along a circle of curvature 0.02.
    bike = BicycleModel()
    ref = _kin(0.0, 0.0, 0.0, 10.0)
    nxt = bike.forward(ref, np.float32([[1.0, 0.02]]), np.asarray([True]))
    action, valid = tracking_action(ref, ref, nxt, bike)
    expected, _ = bike.inverse_raw(ref, nxt)
    np.testing.assert_allclose(action, expected, atol=1e-6)
    np.testing.assert_allclose(action[0], [1.0, 0.02], atol=1e-3)
    assert bool(valid[0])


def test_tracking_expert_steers_and_speeds_back_to_the_log():
    from pidt.sim.agents import TrackingParams, tracking_action
    from pidt.sim.dynamics import BicycleModel

    bike, p = BicycleModel(), TrackingParams(lookahead_s=1.0, min_lookahead_m=3.0, time_constant_s=1.0)
    ref, nxt = _kin(0.0, 0.0, 0.0, 10.0), _kin(1.0, 0.0, 0.0, 10.0)  # straight, constant speed
    travel = 10.0 * 0.1
    # 1 m left of the log, parallel: head for the path L = 10 m ahead; no speed change.
    left = tracking_action(_kin(0.0, 1.0, 0.0, 10.0), ref, nxt, bike, p)[0][0]
    np.testing.assert_allclose(left, [0.0, -np.arctan2(1.0, 10.0) / travel], atol=1e-6)
    right = tracking_action(_kin(0.0, -1.0, 0.0, 10.0), ref, nxt, bike, p)[0][0]
    np.testing.assert_allclose(right, -left, atol=1e-6)
    # On the path but heading 0.1 rad to the left: turn back to the log's heading.
    turned = tracking_action(_kin(0.0, 0.0, 0.1, 10.0), ref, nxt, bike, p)[0][0]
    np.testing.assert_allclose(turned[1], -0.1 / travel, atol=1e-5)
    # 2 m behind the log at its speed: aim at 2 m/s faster (e_x / tau).
    behind = tracking_action(_kin(-2.0, 0.0, 0.0, 10.0), ref, nxt, bike, p)[0][0]
    np.testing.assert_allclose(behind[0], 2.0 / 0.1, atol=1e-4)
    # Far ahead at a crawl: brake to a stop within the step, never into reverse.
    ahead = tracking_action(_kin(30.0, 0.0, 0.0, 0.5), ref, nxt, bike, p)[0][0]
    np.testing.assert_allclose(ahead[0], -0.5 / 0.1, atol=1e-5)


def test_tracking_actor_recovers_from_a_lateral_offset():
    """Closed loop: started 1.5 m beside its straight log, the tracking expert
    converges back onto it, while the log-inverse expert runs parallel."""
    from pidt.sim.agents import tracking_actor

    st = _reset([(0, 0, 8, 4, 2)])
    cur = st.sim_trajectory
    st = st.replace(sim_trajectory=cur.replace(y=cur.y.at[0, :11].set(1.5)))
    run = lambda actor: jax.jit(lambda s: sim.rollout(s, actor, 60, ()))(st)  # noqa: E731
    y_track = np.asarray(run(tracking_actor()).final_state.sim_trajectory.y[0, 70])
    y_inverse = np.asarray(run(sim.expert_actor()).final_state.sim_trajectory.y[0, 70])
    assert abs(y_track) < 0.1 and abs(y_inverse) > 1.0


def _braking_log():
    """One object's straight log [1, 91]: 10 m/s to step 30, braking at 2.5 m/s^2
    to a stand at step 70, standing to the end."""
    from types import SimpleNamespace

    dt, steps = 0.1, 91
    v = np.clip(10.0 - 2.5 * dt * np.maximum(np.arange(steps) - 30, 0), 0.0, None).astype(np.float32)
    x = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * dt)]).astype(np.float32)
    z = np.zeros_like(x)
    return SimpleNamespace(x=x[None], y=z[None], yaw=z[None], vel_x=v[None], vel_y=z[None],
                           valid=np.ones((1, steps), bool)), x, v


def test_place_reference_is_the_logged_state_nearest_the_position_not_the_time():
    from pidt.sim.agents import place_reference, tracking_action
    from pidt.sim.dynamics import BicycleModel, Kinematics, kinematics_at

    log, x, v = _braking_log()
    bike = BicycleModel()
    kin = lambda px, speed: Kinematics(*(np.float32([[a]]) for a in (px, 0.0, 0.0, speed, 0.0)),  # noqa: E731
                                       np.asarray([[True]]))
    t = lambda k: np.asarray([k], np.int32)  # noqa: E731
    # On the log at step 12: the place is the time.
    ref, nxt = place_reference(log, kin(x[12], v[12]), t(12), 30)
    np.testing.assert_allclose(ref.x, x[12])
    np.testing.assert_allclose(nxt.x, x[13])
    # Where the log is 5 steps later, at its speed: the time reference says brake
    # (e_x 5 m), the place reference says hold the log's speed there.
    now = kin(x[15], 10.0)
    ref, nxt = place_reference(log, now, t(10), 30)
    np.testing.assert_allclose(ref.x, x[15])
    place = tracking_action(now, ref, nxt, bike)[0][0, 0]
    timed = tracking_action(now, kinematics_at(log, 10), kinematics_at(log, 11), bike)[0][0, 0]
    assert abs(place[0]) < 1e-3 and timed[0] < -20.0
    # Early at the stop (step 50 of the log, which stands there from 70): the
    # first standing step is the reference, and the label is stay.
    now = kin(x[-1], 0.0)
    ref, nxt = place_reference(log, now, t(50), 30)
    np.testing.assert_allclose(ref.x, x[-1])
    np.testing.assert_allclose(nxt.vel_x, 0.0)
    assert abs(tracking_action(now, ref, nxt, bike)[0][0, 0, 0]) < 1e-4
    # Only steps within the window count: from step 0, the stop 50+ steps away is out of reach.
    ref, _ = place_reference(log, now, t(0), 30)
    np.testing.assert_allclose(ref.x, x[30])
    assert bool(ref.valid[0, 0])


def test_place_reference_matches_a_brute_force_search_over_objects_steps_and_gaps():
    from types import SimpleNamespace

    from pidt.sim.agents import place_reference
    from pidt.sim.dynamics import Kinematics

    rng = np.random.default_rng(0)
    objects, steps, times = 3, 91, 5
    field = lambda: rng.normal(size=(objects, steps)).astype(np.float32)  # noqa: E731
    log = SimpleNamespace(x=field(), y=field(), yaw=field(), vel_x=field(), vel_y=field(),
                          valid=rng.random((objects, steps)) > 0.2)
    now_field = lambda: rng.normal(size=(times, objects)).astype(np.float32)  # noqa: E731
    now = Kinematics(*(now_field() for _ in range(5)), np.ones((times, objects), bool))
    t = np.arange(times) * 10
    ref, nxt = place_reference(log, now, t, 30)
    for a in range(times):
        for o in range(objects):
            ok = [k for k in range(steps) if abs(k - t[a]) <= 30 and log.valid[o, k]]
            k = min(ok, key=lambda k: (log.x[o, k] - now.x[a, o]) ** 2 + (log.y[o, k] - now.y[a, o]) ** 2)
            after = k + 1 if k + 1 < steps and log.valid[o, k + 1] else k
            assert float(ref.x[a, o]) == log.x[o, k] and float(nxt.vel_x[a, o]) == log.vel_x[o, after]
