"""Waymax's route metrics (pidt.sim.route): sdc_progression, sdc_off_route and
sdc_wrongway on hand-made paths with known answers (a path that ends, the
relative off-route rule, an invalid SDC), and on synthetic scenarios with
path samples equal to Waymax's definitions written out in numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import datatypes as dt
from pidt.sim import agents, route
from pidt.sim import metrics as M
from pidt.sim.rollout import rollout
from pidt.sim.scene import straight_road
from pidt.sim.state import count_road_edges, log_state, reset

STEPS = np.arange(10, 91)


def waymax_route(paths, qx, qy, q_valid, log_x, log_y):
    """Waymax's three route metrics for one SDC state, from their definitions
    (../shared/docs/waymax-semantics.md (c)), in numpy float32: {name: (value, valid)}."""
    f = np.float32
    px, py, pv = (np.asarray(a) for a in (paths.x, paths.y, paths.valid))
    arc, on = np.asarray(paths.arc_length), np.asarray(paths.on_route)[:, 0]
    dist = lambda x, y: np.sqrt((px - f(x)) ** 2 + (py - f(y)) ** 2)
    d = np.where(pv, dist(qx, qy), np.inf)
    # Progression: the valid on-route path nearest to the SDC is the reference.
    dp = np.where(on[:, None] & q_valid, d, np.inf)
    ref = int(np.argmin(dp.min(-1)))
    on_path = lambda x, y: arc[ref, np.argmin(np.where(pv[ref], dist(x, y)[ref], np.inf))]
    start, end, now = on_path(log_x[0], log_y[0]), on_path(log_x[-1], log_y[-1]), on_path(qx, qy)
    ok = bool(np.isfinite(dp.min()))
    progress = 1.0 if end == start else (now - start) / (end - start)
    # Off-route.
    dv = np.where(q_valid, d, np.inf)
    d_on, d_off = dv[on].min(initial=np.inf), dv[~on].min(initial=np.inf)
    with np.errstate(invalid="ignore"):
        off = (d_on > 5.0) | (d_on - d_off > 2.0)
    off_value = d_on if off else 0.0
    # Wrong-way: nearest valid path point, the SDC's validity not looked at.
    near = d.min()
    ww_ok = bool(np.isfinite(near))
    return {"sdc_progression": (progress if ok else 0.0, ok),
            "sdc_off_route": (off_value if np.isfinite(off_value) else 0.0, bool(np.isfinite(off_value))),
            "sdc_wrongway": (0.0 if near < 3.5 or not ww_ok else near, ww_ok)}


def make_paths(polylines, on_route, num_points):
    """Paths from polylines [n_i, 2] (sampled as given), padded with invalid points."""
    P = len(polylines)
    x, y, arc = (np.full((P, num_points), -1.0, np.float32) for _ in range(3))
    valid = np.zeros((P, num_points), bool)
    for p, xy in enumerate(polylines):
        n = len(xy)
        if not n:
            continue
        x[p, :n], y[p, :n] = xy[:, 0], xy[:, 1]
        arc[p, :n] = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        valid[p, :n] = True
    return dt.Paths(x=x, y=y, z=np.zeros_like(x), ids=np.where(valid, 1, -1).astype(np.int32), valid=valid,
                    arc_length=arc, on_route=np.asarray(on_route, bool)[:, None])


def line(x0, x1, y):
    xs = np.arange(x0, x1 + 1e-9, 0.5)
    return np.stack([xs, np.full_like(xs, y)], -1)


def scene_state(paths, sim_x, sim_y, sim_valid=None):
    """A finished episode on a straight road: the SDC logged at 5 m/s from x = 0
    (log end x = 45), simulated at (sim_x, sim_y) [91]."""
    sc = straight_road([(0.0, 0.0, 5.0, 4.5, 2.0)]).replace(sdc_paths=paths)
    state = log_state(sc, 32, 90)
    sim = state.sim_trajectory
    valid = np.ones(91, bool) if sim_valid is None else sim_valid
    return state.replace(sim_trajectory=sim.replace(
        x=jnp.asarray(np.where(valid, sim_x, -1.0)[None], jnp.float32),
        y=jnp.asarray(np.where(valid, sim_y, -1.0)[None], jnp.float32),
        valid=jnp.asarray(valid[None])))


_over_time = jax.jit(lambda s: route.route_over_time(s, s.sdc_index, jnp.asarray(STEPS)))
_state_based = jax.jit(lambda s: jax.vmap(lambda t: M.object_metrics(s.replace(timestep=t), s.sdc_index,
                                                                     route.ROUTE_METRICS))(jnp.asarray(STEPS)))


def all_three(state):
    """(over time, state-based registry at every step, numpy reference) for the SDC."""
    sim, log = state.sim_trajectory, state.log_trajectory
    i = int(state.sdc_index)
    ref = [waymax_route(state.sdc_paths, sim.x[i, t], sim.y[i, t], bool(sim.valid[i, t]), np.asarray(log.x[i]),
                        np.asarray(log.y[i])) for t in STEPS]
    return _over_time(state), _state_based(state), ref


def check_equal(over, at, ref, atol=1e-5):
    for name in route.ROUTE_METRICS:
        want_v = np.array([r[name][0] for r in ref], np.float32)
        want_ok = np.array([r[name][1] for r in ref])
        np.testing.assert_array_equal(np.asarray(over[name][1]), want_ok, err_msg=name)
        np.testing.assert_allclose(np.asarray(over[name][0]), want_v, atol=atol, err_msg=name)
        np.testing.assert_array_equal(np.asarray(at[name].valid), want_ok, err_msg=name)
        np.testing.assert_allclose(np.asarray(at[name].value), want_v, atol=atol, err_msg=name)


def test_a_path_that_ends():
    """One on-route path along y = 0 from x = 0 to 50, padded to 120 points; the
    SDC drives on along it at 10 m/s (x = t at step t) past its end."""
    paths = make_paths([line(0.0, 50.0, 0.0)], [True], 120)
    t = np.arange(91, dtype=np.float64)
    over, at, ref = all_three(scene_state(paths, t, np.zeros(91)))
    check_equal(over, at, ref)
    prog, ok = (np.asarray(a) for a in over["sdc_progression"])
    assert ok.all()
    np.testing.assert_allclose(prog, np.minimum(STEPS, 50) / 45.0, atol=1e-6)  # log: 0 -> 45 m
    beyond = STEPS - 50.0
    np.testing.assert_allclose(np.asarray(over["sdc_wrongway"][0]), np.where(beyond >= 3.5, beyond, 0.0), atol=1e-5)
    np.testing.assert_allclose(np.asarray(over["sdc_off_route"][0]), np.where(beyond > 5.0, beyond, 0.0), atol=1e-5)


def test_relative_off_route_rule_and_an_invalid_sdc():
    """On-route y = 0 and off-route y = 3: off route when 2 m closer to the
    off-route path or more than 5 m from the route; an invalid SDC has no
    progression or off-route value, while wrong-way (as in Waymax) still
    measures from the fill position."""
    paths = make_paths([line(0.0, 100.0, 0.0), line(0.0, 100.0, 3.0), line(0.0, 1.0, 50.0)[:0]],
                       [True, False, False], 220)
    y = np.zeros(91)
    y[20:30], y[30:40], y[40:50] = 2.4, 2.8, -5.5
    valid = np.ones(91, bool)
    valid[60:62] = False
    over, at, ref = all_three(scene_state(paths, np.arange(91.0) * 0.5 + 5.0, y, valid))
    check_equal(over, at, ref)
    off = np.asarray(over["sdc_off_route"][0])
    k = lambda t: t - 10
    assert off[k(25)] == 0.0  # 2.4 m from the route, 0.6 m from the other: 1.8 < 2
    assert off[k(35)] == pytest.approx(2.8)  # 2.8 vs 0.2: 2.6 > 2
    assert off[k(45)] == pytest.approx(5.5)  # beyond 5 m
    assert np.asarray(over["sdc_wrongway"][0])[k(45)] == pytest.approx(5.5)
    assert not np.asarray(over["sdc_progression"][1])[k(60)] and not np.asarray(over["sdc_off_route"][1])[k(60)]
    assert np.asarray(over["sdc_wrongway"][1])[k(60)]  # from (-1, -1), 1.4 m from the route


def test_without_on_route_paths_or_paths():
    paths = make_paths([line(0.0, 100.0, 3.0)], [False], 220)
    over, at, ref = all_three(scene_state(paths, np.arange(91.0), np.zeros(91)))
    check_equal(over, at, ref)
    assert not np.asarray(over["sdc_progression"][1]).any() and not np.asarray(over["sdc_off_route"][1]).any()
    state = log_state(straight_road([(0.0, 0.0, 5.0, 4.5, 2.0)]), 32, 90)
    with pytest.raises(ValueError, match="sdc_paths required"):
        route.sdc_progression(state)


@pytest.fixture(scope="module")
def synth_episodes():
    """Three synthetic validation scenarios (with path samples) driven by a
    constant-velocity SDC, which leaves its route in turns."""
    from pidt.womd import parse_example, stack_scenarios, synth

    parsed = [parse_example(synth.generate(0, synth.VALIDATION_OFFSET + i)) for i in (2, 5, 7)]
    batch = stack_scenarios([p.scenario for p in parsed])
    edges = count_road_edges(batch.roadgraph_points)

    def run(sc):
        state = reset(sc, edges)
        actor = agents.combine(agents.constant_velocity_actor(), agents.log_playback_actor())
        return rollout(state, actor, 80, ()).final_state

    finals = jax.jit(jax.vmap(run))(batch)
    return parsed, [jax.tree_util.tree_map(lambda a: a[b], finals) for b in range(len(parsed))]


def test_synthetic_paths_match_waymax_definitions(synth_episodes):
    parsed, finals = synth_episodes
    left_route = 0
    for p, state in zip(parsed, finals):
        assert state.sdc_paths is not None and bool(np.asarray(state.sdc_paths.on_route).any())
        over, at, ref = all_three(state)
        check_equal(over, at, ref, atol=1e-4)
        left_route += int((np.asarray(over["sdc_off_route"][0]) > 0).any())
        # The logged SDC itself: on its route, never wrong-way, progression 0 -> 1.
        logged = jax.tree_util.tree_map(jnp.asarray, state.replace(sim_trajectory=state.log_trajectory))
        r = _over_time(logged)
        assert not np.asarray(r["sdc_off_route"][0]).any() and not np.asarray(r["sdc_wrongway"][0]).any()
        assert np.asarray(r["sdc_progression"][1]).all() and float(r["sdc_progression"][0][-1]) == 1.0
    assert left_route >= 1  # constant velocity leaves the route somewhere
