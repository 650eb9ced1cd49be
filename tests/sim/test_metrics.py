import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import sim
from pidt.sim import metrics as M
from pidt.sim.scene import straight_road
from pidt.sim.state import count_road_edges


def _state(objects, t=10, **kw):
    sc = straight_road(objects, **kw)
    return sim.log_state(sc, count_road_edges(sc.roadgraph_points), t)


def test_offroad_sides_of_the_edge():
    st = _state([(0, 0, 5, 4, 2), (0, 4.5, 5, 4, 2), (0, -7, 5, 4, 2), (0, 8, 5, 4, 2)])
    np.testing.assert_array_equal(M.offroad(st).value, [0, 1, 1, 1])
    assert M.offroad(st).valid.all()  # Waymax's always-true flag


def test_overlap_pairs_and_validity():
    st = _state([(0, 0, 5, 4, 2), (3, 0.5, 5, 4, 2), (30, 0, 5, 4, 2)])
    np.testing.assert_array_equal(M.overlap(st).value, [1, 1, 0])
    traj = st.sim_trajectory
    st2 = st.replace(sim_trajectory=traj.replace(valid=traj.valid.at[1].set(False)))
    np.testing.assert_array_equal(M.overlap(st2).value, [0, 1, 0])  # 1 invalid: counts for none
    np.testing.assert_array_equal(M.overlap(st2).valid, [True, False, True])


def test_log_divergence_and_infeasibility():
    st = _state([(0, 0, 5, 4, 2), (20, 0, 5, 4, 2)])
    traj = st.sim_trajectory
    moved = traj.replace(y=traj.y.at[0, 10].add(0.3), vel_y=traj.vel_y.at[0, 10].set(2.0))
    st = st.replace(sim_trajectory=moved)
    np.testing.assert_allclose(M.log_divergence(st).value, [0.3, 0.0], atol=1e-6)
    # Turning the velocity 0.38 rad within 0.5 m of travel needs a curvature
    # of about 0.76 1/m, beyond the 0.3 limit.
    np.testing.assert_array_equal(M.kinematic_infeasibility(st).value, [1, 0])


def test_sdc_progress_along_the_log():
    sc = straight_road([(0, 0, 5, 4, 2)])
    edges = count_road_edges(sc.roadgraph_points)
    prog = jax.vmap(lambda t: M.sdc_progress(sim.log_state(sc, edges, t)).value[0])(jnp.arange(91))
    np.testing.assert_allclose(prog, np.arange(91) / 90, atol=1e-5)
    st = sim.log_state(sc, edges, 90)
    ahead = st.sim_trajectory.replace(x=st.sim_trajectory.x.at[0, 90].add(4.5))
    over = M.sdc_progress(st.replace(sim_trajectory=ahead)).value[0]
    assert over == pytest.approx(1.1, abs=1e-4)
    # A log that does not move: full progress (valid), wherever the SDC is.
    standing = straight_road([(0, 0, 0, 4, 2)])
    st = sim.log_state(standing, edges, 90)
    moved = st.sim_trajectory.replace(x=st.sim_trajectory.x.at[0, 90].add(3.0))
    for s in (st, st.replace(sim_trajectory=moved)):
        r = M.sdc_progress(s)
        assert float(r.value[0]) == 1.0 and bool(r.valid[0])


def test_chunked_nearest_edge_equals_exhaustive(official_scenario):
    sc = official_scenario.scenario
    st = sim.reset(sc, count_road_edges(sc.roadgraph_points))
    rng = np.random.default_rng(1)
    sdc = int(np.argmax(sc.object_metadata.is_sdc))
    cx, cy = sc.log_trajectory.x[sdc, 10], sc.log_trajectory.y[sdc, 10]
    # Near the road, far away (fill-position objects) and on top of edge points.
    q = np.concatenate([
        rng.normal([cx, cy], 40.0, (600, 2)),
        rng.uniform(-2000, 2000, (100, 2)),
        np.stack([st.road_edges.x[:50], st.road_edges.y[:50]], -1),
    ]).astype(np.float32)
    qz = rng.normal(float(sc.log_trajectory.z[sdc, 10]), 2.0, q.shape[0]).astype(np.float32)
    fast = jax.jit(M.nearest_edge)(st, q[:, 0], q[:, 1], qz)
    e = st.road_edges
    d2 = ((q[:, :1] - e.x) ** 2 + (q[:, 1:] - e.y) ** 2 + ((qz[:, None] - e.z) * 2) ** 2)
    brute = np.argmin(np.where(e.valid, d2, np.inf), axis=-1)
    np.testing.assert_array_equal(np.asarray(fast), brute)


def test_nearest_edge_of_a_few_queries_equals_exhaustive(official_scenario):
    # 4 queries (the SDC's corners, as rewards and the evaluation ask) take
    # the path without the unconditional exhaustive pass.
    sc = official_scenario.scenario
    st = sim.reset(sc, count_road_edges(sc.roadgraph_points))
    rng = np.random.default_rng(2)
    sdc = int(np.argmax(sc.object_metadata.is_sdc))
    cx, cy = sc.log_trajectory.x[sdc, 10], sc.log_trajectory.y[sdc, 10]
    q = np.concatenate([rng.normal([cx, cy], 30.0, (60, 2)), rng.uniform(-2000, 2000, (8, 2)),
                        np.stack([st.road_edges.x[:4], st.road_edges.y[:4]], -1)]).astype(np.float32)
    qz = np.full(q.shape[0], float(sc.log_trajectory.z[sdc, 10]), np.float32)
    quads = lambda a: a.reshape(-1, 4, *a.shape[1:])
    fast = jax.jit(jax.vmap(lambda x, y, z: M.nearest_edge(st, x, y, z)))(
        quads(q[:, 0]), quads(q[:, 1]), quads(qz)).reshape(-1)
    e = st.road_edges
    d2 = ((q[:, :1] - e.x) ** 2 + (q[:, 1:] - e.y) ** 2 + ((qz[:, None] - e.z) * 2) ** 2)
    np.testing.assert_array_equal(np.asarray(fast), np.argmin(np.where(e.valid, d2, np.inf), axis=-1))
