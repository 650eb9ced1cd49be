"""pidt.env: the discrete bins round-trip, and the env's per-step reward and
observation equal those of the expert rollout (pidt.expert, another code
path: pidt.sim.rollout + metrics over time) when the env replays the
expert's own actions on real scenarios."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import expert
from pidt import rewards as R
from pidt.config import Params, from_dict
from pidt.env import make_env, make_space
from pidt.sim import metrics as M
from pidt.womd import read_scenarios, stack_scenarios

SMALL_OBS = {"history": 3, "num_objects": 4, "num_polylines": 6, "points_per_polyline": 5,
             "roadgraph_candidates": 300}


def test_bicycle_bins_round_trip():
    space = make_space("bicycle_discrete")
    i = jnp.arange(space.num_actions)
    a = space.to_action(i)
    assert a.shape == (space.num_actions, 2)
    np.testing.assert_array_equal(space.to_index(a), i)
    # Every (accel, curvature) pair appears once: the product space.
    pairs = {tuple(map(float, x)) for x in np.asarray(a)}
    assert pairs == set(itertools.product(map(float, np.float32(space.accel_bins)),
                                          map(float, np.float32(space.curvature_bins))))


def test_delta_bins_round_trip_and_nearest():
    space = make_space("delta_discrete")
    grids = [jnp.arange(n) for n in space.head_sizes]
    idx = jnp.stack([g.ravel() for g in jnp.meshgrid(*grids, indexing="ij")], -1)
    np.testing.assert_array_equal(space.to_index(space.to_action(idx)), idx)
    # A continuous action maps to the nearest bin centre in each dimension.
    rng = np.random.default_rng(0)
    a = rng.uniform([-0.5, -0.05, -0.2], [3.5, 0.05, 0.2], (200, 3)).astype(np.float32)
    got = np.asarray(space.to_index(jnp.asarray(a)))
    for d, bins in enumerate((space.dx_bins, space.dy_bins, space.dyaw_bins)):
        want = np.argmin(np.abs(a[:, d:d + 1] - np.float32(bins)[None]), axis=1)
        np.testing.assert_array_equal(got[:, d], want)


def test_bad_bins_are_one_clear_error():
    from pidt.env.spaces import ActionSpace
    from pidt.sim.dynamics import BicycleModel

    with pytest.raises(ValueError, match="baselines.bins.accel"):
        ActionSpace("bicycle_discrete", BicycleModel(), accel_bins=(1.0, 0.0))


@pytest.fixture(scope="module")
def scenes(womd_dir):
    files = sorted(womd_dir.glob("*.tfrecord"))[:3]
    parsed = [next(read_scenarios(f, 20000)) for f in files]
    return stack_scenarios([p.scenario for p in parsed])


@pytest.mark.parametrize("others", ["playback", "idm"])
def test_env_replaying_the_expert_matches_the_expert_rollout(scenes, others):
    params = from_dict(Params, {"obs": SMALL_OBS, "sim": {"rollout_steps": 20}})
    ep = expert.expert_episodes(scenes, params, others=others)
    env = make_env(params, make_space("bicycle", params.sim.dynamics), others, scenes.roadgraph_points)

    def episode(scenario, actions):
        state, obs0 = env.reset(scenario)

        def body(state, a):
            state, obs, reward, done, info = env.step(state, a)
            return state, (obs, reward, done, info)

        _, (obs, reward, done, info) = jax.lax.scan(body, state, jnp.swapaxes(actions, 0, 1))
        return obs0, obs, reward, done, info

    obs0, obs, reward, done, info = jax.jit(episode)(scenes, jnp.asarray(ep["action"]))
    reward = np.asarray(reward).T  # [B, S]
    np.testing.assert_array_equal(reward, ep["reward"])
    # The observation before step t: reset's, then each step's new one.
    first = np.asarray(obs0.sdc)[:, None]
    sdc_obs = np.concatenate([first, np.swapaxes(np.asarray(obs.sdc), 0, 1)[:, :-1]], axis=1)
    np.testing.assert_allclose(sdc_obs, np.asarray(ep["obs"].sdc), atol=1e-4)
    np.testing.assert_allclose(np.swapaxes(np.asarray(obs.roadgraph), 0, 1)[:, :-1], np.asarray(ep["obs"].roadgraph)[:, 1:],
                               atol=1e-4)
    assert np.asarray(done)[-1].all() and not np.asarray(done)[:-1].any()
    off = np.swapaxes(np.asarray(info.offroad), 0, 1)
    np.testing.assert_array_equal(off, ep["metric.offroad"][:, 1:] > 0)


def test_env_reward_equals_pidt_rewards_off_the_log(scenes):
    """Random actions leave the log (off-road, overlaps, no imitation bonus):
    each step's reward is pidt.rewards' on the state it reached, scored with
    every object's metrics (pidt.sim.metrics.all_metrics)."""
    params = from_dict(Params, {"obs": SMALL_OBS, "sim": {"rollout_steps": 20}})
    space = make_space("bicycle", params.sim.dynamics)
    env = make_env(params, space, "playback", scenes.roadgraph_points)
    b = scenes.log_trajectory.x.shape[0]

    def episode(scenario, key):
        state, _ = env.reset(scenario)

        def body(state, k):
            a = jax.random.uniform(k, (b, 2), minval=-1.0, maxval=1.0) * space.bound
            state, _, reward, _, _ = env.step(state, a)
            full = jax.vmap(lambda s: R.reward_from_metrics(
                M.all_metrics(s, R.REWARD_METRICS), params.reward, s.sdc_index))(state.sim)
            return state, (reward, full)

        return jax.lax.scan(body, state, jax.random.split(key, env.num_steps))[1]

    reward, full = jax.jit(episode)(scenes, jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(reward), np.asarray(full))
    # Random driving must earn something other than the imitation bonus, or
    # this test would not exercise the penalties.
    assert (np.asarray(reward) < 1.0).mean() > 0.2
