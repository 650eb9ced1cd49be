"""The observation: frame, nearest obstacles, roadgraph selection, goal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import obs as O
from pidt.obs_types import ObsConfig
from pidt.sim.scene import straight_road
from pidt.sim.state import reset

CFG = ObsConfig(num_objects=3, num_polylines=4, points_per_polyline=5)


@pytest.fixture(scope="module")
def observe():
    return jax.jit(lambda s: O.observe(s, O.prepare(s, CFG, 400), CFG))


def _state(objects):
    return reset(straight_road(objects), 2048)


def test_object_ahead_is_at_plus_x(observe):
    # SDC at x=0 driving +x at 10 m/s; a car 20 m ahead in the same lane, one
    # 8 m behind and 3 m to the left.
    o = observe(_state([(0, 0, 10, 4.5, 2), (20, 0, 10, 4, 2), (-8, 3, 10, 4, 2)]))
    assert bool(o.sdc_mask.all())
    np.testing.assert_allclose(o.sdc[-1, :2], 0.0, atol=1e-5)  # SDC at the origin at t
    np.testing.assert_allclose(o.sdc[0, 0], -9 * 1.0, atol=1e-4)  # 9 steps ago: 9 m behind
    # Nearest first: the car behind-left (8.5 m) before the car ahead (20 m).
    np.testing.assert_allclose(o.objects[0, -1, :2], [-8, 3], atol=1e-4)
    np.testing.assert_allclose(o.objects[1, -1, :2], [20, 0], atol=1e-4)
    np.testing.assert_allclose(o.objects[1, -1, 3:], [10, 4, 2], atol=1e-4)  # speed, length, width
    assert bool(o.objects_mask[:2].all()) and not bool(o.objects_mask[2].any())  # third slot empty
    assert float(o.goal[0]) == pytest.approx(80.0, abs=1e-3)  # logged end 8 s later at 10 m/s


def test_frame_rotates_with_the_sdc(observe):
    s = _state([(0, 0, 10, 4.5, 2), (20, 0, 10, 4, 2)])
    traj = s.sim_trajectory
    # Turn the whole scene (SDC heading +90 degrees): the car ahead stays at +x.
    rot = lambda x, y: (-y, x)
    x, y = rot(traj.x, traj.y)
    turned = s.replace(sim_trajectory=traj.replace(x=x, y=y, yaw=traj.yaw + jnp.pi / 2))
    o = observe(turned)
    np.testing.assert_allclose(o.objects[0, -1, :3], [20, 0, 0], atol=1e-4)


def test_roadgraph_points_are_the_nearest_edges(observe):
    o = observe(_state([(0, 0, 10, 4.5, 2)]))
    pts = np.asarray(o.roadgraph[..., :2]).reshape(-1, 2)[np.asarray(o.roadgraph_mask).reshape(-1)]
    assert len(pts) == 20
    np.testing.assert_allclose(np.abs(pts[:, 1]), 5.0, atol=1e-4)  # both road edges, |y| = 5
    assert np.abs(pts[:, 0]).max() <= 2.6  # the 20 nearest: within 2.5 m along x
    types = np.asarray(o.roadgraph[..., 4:]).reshape(-1, 20)[np.asarray(o.roadgraph_mask).reshape(-1)]
    assert (types.argmax(-1) == 15).all() and np.allclose(types.sum(-1), 1)


def test_observe_rollout_matches_stepwise(observe):
    s = _state([(0, 0, 10, 4.5, 2), (20, 0, 8, 4, 2)])
    final = s.replace(sim_trajectory=s.log_trajectory)
    ctx = O.prepare(s, CFG, 400)
    many = O.observe_rollout(final, ctx, jnp.array([10, 30]), CFG)
    one = observe(final.replace(timestep=jnp.int32(30)))
    np.testing.assert_allclose(many.objects[1], one.objects, atol=1e-5)


def test_polyline_stride_keeps_each_polylines_first_and_every_kth_point():
    import jax.numpy as jnp

    from pidt.obs import polyline_stride_mask

    ids = jnp.array([7, 7, 7, 7, 7, 3, 9, 9, 9, 9])  # polylines of 5, 1 and 4 points
    np.testing.assert_array_equal(polyline_stride_mask(ids, 2),
                                  [1, 0, 1, 0, 1, 1, 1, 0, 1, 0])
    np.testing.assert_array_equal(polyline_stride_mask(ids, 4), [1, 0, 0, 0, 1, 1, 1, 0, 0, 0])
    assert bool(polyline_stride_mask(ids, 1).all())


def test_roadgraph_stride_reaches_further(official_scenario):
    """The 300 nearest points of the full 0.5 m-sampled roadgraph span ~10 m
    around the SDC; every 4th point of each polyline spans about 4x that."""
    import jax

    from pidt import obs as O
    from pidt.obs_types import ObsConfig
    from pidt.sim.state import count_road_edges, reset

    state = reset(official_scenario.scenario, count_road_edges(official_scenario.scenario.roadgraph_points))
    reach = {}
    for stride in (1, 4):
        cfg = ObsConfig(roadgraph_stride=stride)
        o = jax.jit(lambda s: O.observe(s, O.prepare(s, cfg), cfg))(state)
        xy = np.asarray(o.roadgraph[..., :2])[np.asarray(o.roadgraph_mask)]
        reach[stride] = np.abs(xy).max()
    assert reach[4] > 1.6 * reach[1]


ROUTE = ObsConfig(num_objects=3, num_polylines=4, points_per_polyline=5, route_points=25, route_spacing_m=4.0)


def _route(state):
    return jax.jit(lambda s: O.observe(s, O.prepare(s, ROUTE, 400), ROUTE))(state)


def test_route_follows_the_logged_path_ahead_and_ends_with_it():
    # Logged SDC: x = 0 .. 90 m at 10 m/s; at t = 10 it is at x = 10, 80 m from the end.
    o = _route(_state([(0, 0, 10, 4.5, 2)]))
    mask = np.asarray(o.route_mask)
    assert mask[:20].all() and not mask[20:].any()  # 4 m steps up to the log's end at 80 m
    np.testing.assert_allclose(o.route[:20, 0], 4.0 * np.arange(1, 21), atol=1e-3)
    np.testing.assert_allclose(o.route[:20, 1], 0.0, atol=1e-4)
    assert not np.asarray(o.route[20:]).any()  # masked points are zeros


def test_route_leads_back_from_a_drifted_sdc_and_turns_with_the_log():
    s = _state([(0, 0, 10, 4.5, 2)])
    t, steps = int(s.timestep), np.arange(s.log_trajectory.x.shape[-1])
    # The log turns left at x = 40 (step 40) and drives on along +y; the
    # simulated SDC at t (x = 10) is 2 m to the right of where the log was.
    lx = np.where(steps <= 40, steps * 1.0, 40.0)
    ly = np.where(steps <= 40, 0.0, steps - 40.0)
    log = s.log_trajectory
    s = s.replace(log_trajectory=log.replace(x=log.x.at[0].set(lx), y=log.y.at[0].set(ly)),
                  sim_trajectory=s.sim_trajectory.replace(y=s.sim_trajectory.y.at[0, t].set(-2.0)))
    o = _route(s)
    r = np.asarray(o.route)
    np.testing.assert_allclose(r[:7], np.stack([4.0 * np.arange(1, 8), np.full(7, 2.0)], -1), atol=1e-3)
    # Past the corner (30 m along the path from the SDC): x stays 30, y grows.
    np.testing.assert_allclose(r[7:10], [[30, 2 + 2], [30, 2 + 6], [30, 2 + 10]], atol=1e-3)


def test_a_standing_sdc_has_no_route():
    o = _route(_state([(0, 0, 0.0, 4.5, 2), (20, 0, 10, 4, 2)]))
    assert not bool(o.route_mask.any()) and not np.asarray(o.route).any()
