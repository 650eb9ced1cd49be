import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pidt import sim
from pidt.models import PolicyNet
from pidt.models.dt import DTConfig
from pidt.models.phnn import PhnnConfig
from pidt.obs_types import ObsConfig, zeros_observation
from pidt.policy import policy_actor
from pidt.sim.scene import straight_road
from pidt.sim.state import count_road_edges

OBS = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
CFG = DTConfig(width=16, blocks=2, heads=2, point_width=8, context=3, dropout=0.0)


def _state():
    sc = straight_road([(0, 0, 5, 4, 2), (30, 0, 8, 4, 2)])
    return sim.reset(sc, count_road_edges(sc.roadgraph_points))


def observe(state, ctx):
    """Stand-in observation: the SDC's current kinematics and a goal ahead."""
    cur = state.current
    row = jnp.stack([cur.x[0], cur.y[0], cur.yaw[0], cur.speed[0], 4.0, 2.0])
    obs = zeros_observation(OBS)
    return obs.replace(sdc=jnp.broadcast_to(row, obs.sdc.shape), sdc_mask=jnp.ones_like(obs.sdc_mask),
                       goal=jnp.array([ctx - cur.x[0], -cur.y[0]]))


def reward_fn(state):
    return 1.0 + 0.1 * state.current.x[0]


def _run(net, steps, refine=True, discount=1.0):
    """Steps the actor by hand, recording what the policy saw."""
    actor = policy_actor(net, observe, reward_fn, target_return=50.0, prepare=lambda s: 100.0,
                         refine=refine, discount=discount)
    step = jax.jit(actor.step)
    state, carry = _state(), actor.init(_state())
    seen = []
    for _ in range(steps):
        out, carry = step(state, carry)
        seen.append((observe(state, 100.0), carry.rtg, carry.prev_action, reward_fn(state)))
        state = sim.step(state, out.update, out.controlled)
    return state, seen


def test_cached_policy_matches_full_recompute_and_conditions_on_return():
    net = PolicyNet(CFG, None, OBS, rngs=nnx.Rngs(1))
    final, seen = _run(net, 6)  # 6 steps > context 3
    obs = jax.tree.map(lambda *a: jnp.stack(a)[None], *[s[0] for s in seen])
    rtg = jnp.stack([s[1] for s in seen])[None]
    applied = jnp.stack([s[2] for s in seen])[None]
    rewards = [float(s[3]) for s in seen]
    # g_0 = target; then g_t = g_{t-1} - r_t (reward received on arriving in state t).
    np.testing.assert_allclose(rtg[0], 50.0 - np.concatenate([[0.0], np.cumsum(rewards[1:])]), rtol=1e-5)
    full = nnx.jit(lambda m, *a: m(*a))(net.dt, obs, rtg, applied, jnp.arange(6)[None], jnp.ones((1, 6), bool))
    np.testing.assert_allclose(applied[0], full[0], atol=1e-5)  # no PHNN: applied = DT action
    # The SDC moved by the bicycle model under those actions; the other object replays its log.
    assert float(final.current.x[0]) > 2.0
    np.testing.assert_allclose(final.current.x[1], final.log_trajectory.x[1, 16], atol=1e-5)


def test_return_to_go_update_inverts_the_discounted_relabeling():
    """reward.discount < 1: g_t = r_t + discount * g_{t+1}, so the closed loop
    conditions on g_{t+1} = (g_t - r_t) / discount, as the training returns
    were labeled."""
    net = PolicyNet(CFG, None, OBS, rngs=nnx.Rngs(1))
    _, seen = _run(net, 4, discount=0.5)
    rtg = [float(s[1]) for s in seen]
    rewards = [float(s[3]) for s in seen]  # reward of the transition into each step's state
    want = [50.0]
    for r in rewards[1:]:
        want.append((want[-1] - r) / 0.5)
    np.testing.assert_allclose(rtg, want, rtol=1e-5)


def test_conditioned_rtg_is_what_the_closed_loop_fed():
    """adapt.explore_rtg conditioned labels an exploration with the return-to-go
    its policy read at each step: buffers.conditioned_rtg of the episode's
    rewards (r_t scored on the state step t reached) must equal the actor's own
    conditioning, discount included."""
    from pidt.buffers import conditioned_rtg

    net = PolicyNet(CFG, None, OBS, rngs=nnx.Rngs(1))
    _, seen = _run(net, 5, discount=0.5)
    fed = [float(s[1]) for s in seen]
    reward = np.array([float(s[3]) for s in seen[1:]] + [7.0], np.float32)  # the last reward is never read
    np.testing.assert_allclose(conditioned_rtg(reward, np.ones(5, bool), 50.0, 0.5), fed, rtol=1e-5)


def _nontrivial_phnn(seed=2):
    net = PolicyNet(CFG, PhnnConfig(horizon=2, hidden=8), OBS, rngs=nnx.Rngs(seed))
    net.phnn.out.kernel[...] = jnp.ones_like(net.phnn.out.kernel[...])  # a learned, non-zero energy correction
    return net


def test_phnn_refinement_changes_the_applied_action():
    """With a PHNN (and policy.refine), the action applied is the PHNN-refined
    DT action, in one control step and in closed loop; refine=False applies
    the DT's own action."""
    from pidt.models.synthetic import random_observation
    from pidt.policy import control_step

    net = _nontrivial_phnn()
    obs = jax.tree.map(jnp.asarray, random_observation(OBS, (2,), np.random.default_rng(0)))
    obs = obs.replace(sdc=obs.sdc.at[..., -1, 3].set(jnp.array([6.0, 12.0])))  # speeds
    args = (net.dt.init_cache(2), obs, jnp.full((2,), 30.0), jnp.zeros((2,), jnp.int32), jnp.zeros((2, 2)))
    applied, action, _ = control_step(net, *args)
    refined = net.phnn.refine_action(obs.sdc[..., -1, 3], action)
    np.testing.assert_allclose(applied, refined, atol=1e-6)
    assert float(jnp.abs(applied - action).max()) > 1e-3
    plain, action2, _ = control_step(net, *args, refine=False)
    np.testing.assert_array_equal(plain, action2)
    np.testing.assert_allclose(action2, action, atol=1e-6)
    # Closed loop: the refinement moves the SDC.
    with_refine, seen = _run(net, 4)
    without, seen_plain = _run(net, 4, refine=False)
    assert abs(float(with_refine.current.x[0]) - float(without.current.x[0])) > 1e-3
    assert float(jnp.abs(seen[1][2] - seen_plain[1][2]).max()) > 1e-3  # the a_{t-1} fed back


def test_phnn_refined_policy_runs_inside_a_jitted_rollout():
    net = PolicyNet(CFG, PhnnConfig(horizon=2, hidden=8), OBS, rngs=nnx.Rngs(2))
    graphdef, params = nnx.split(net)

    @jax.jit
    def run(params, state):
        actor = policy_actor(nnx.merge(graphdef, params), observe, reward_fn, target_return=50.0,
                             prepare=lambda s: 100.0)
        return sim.rollout(state, sim.combine(sim.log_playback_actor(), actor), 5, ())

    out = run(params, _state())
    assert out.action.shape == (5, 2, 2) and bool(out.controlled[:, 0].all())
    assert not bool(out.controlled[:, 1].any())
    # At initialisation the PHNN is the identity, so the refined action is the DT's
    # (through the bicycle inverse), and the SDC follows it.
    assert np.all(np.isfinite(np.asarray(out.action)))
    assert np.all(np.abs(np.asarray(out.action[:, 0])) <= np.float32([6.0, 0.3]))


def test_split_layer_weights_give_the_same_step():
    """control_step with prepared per-layer weights (the fast inference path) == stacked."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from pidt.models import PolicyNet, preset
    from pidt.models.phnn import PhnnConfig
    from pidt.models.synthetic import random_observation
    from pidt.obs_types import ObsConfig
    from pidt.policy import control_step

    cfg = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
    net = PolicyNet(preset("tiny", dropout=0.0, width=16, blocks=2, heads=2, point_width=8), PhnnConfig(hidden=8),
                    cfg, rngs=nnx.Rngs(0))
    cache = net.dt.init_cache(1)
    obs = jax.tree.map(jnp.asarray, random_observation(cfg, (1,), np.random.default_rng(0)))
    args = (cache, obs, jnp.full((1,), 10.0), jnp.zeros((1,), jnp.int32), jnp.zeros((1, 2)))
    a, _, c1 = control_step(net, *args)
    b, _, c2 = control_step(net, *args, layers=net.dt.blocks.layer_weights())
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(c1.k, c2.k, atol=1e-6)


def test_controller_precisions():
    """The deployed controller: float32 is control_step exactly; bfloat16 and int8
    (transformer and the large encoder layers packed) stay close to it over an
    episode of cached steps, and int8 is not bit-identical (it really is packed)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from pidt.models import PolicyNet, preset
    from pidt.models.phnn import PhnnConfig
    from pidt.models.quant import PackedLinear
    from pidt.models.synthetic import random_observation
    from pidt.obs_types import ObsConfig
    from pidt.policy import Controller, control_step

    cfg = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
    net = PolicyNet(preset("tiny", dropout=0.0, width=32, blocks=2, heads=2, point_width=8, context=3),
                    PhnnConfig(hidden=8), cfg, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(1)
    obs = [jax.tree.map(jnp.asarray, random_observation(cfg, (1,), rng)) for _ in range(6)]

    def episode(step):
        cache, prev, out = net.dt.init_cache(1), jnp.zeros((1, 2)), []
        for i, o in enumerate(obs):
            prev, action, cache = step(cache, o, jnp.full((1,), 30.0 - i), jnp.full((1,), i, jnp.int32), prev)
            out.append(np.asarray(action[0]))
        return np.stack(out)

    reference = episode(jax.jit(lambda *a: control_step(net, *a)))
    np.testing.assert_allclose(episode(Controller(net, "float32")), reference, atol=1e-5)
    bounds = np.float32([6.0, 0.3])
    for precision, tol in [("bfloat16", 0.02), ("int8", 0.05)]:
        ctrl = Controller(net, precision, min_size=32 * 32)
        assert isinstance(ctrl.net.dt.encoder.fuse.fc2, PackedLinear)  # 32x32 reaches min_size
        err = np.abs(episode(ctrl) - reference) / bounds
        assert err.max() < tol, (precision, err.max())
        assert err.max() > 0, precision


def test_expert_target_return_is_the_noise_free_experts_mean(tmp_path):
    import json

    import pytest

    from pidt.closed_loop import resolve_target_return

    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"return_to_go_0": {"per_episode": [70.0, -5.0, 60.0, 10.0]},
                                    "noise_copy": [0, 1, 0, 1]}))
    assert resolve_target_return("expert", manifest) == 65.0  # the noisy copies' returns are left out
    assert resolve_target_return(42, manifest) == 42.0
    with pytest.raises(FileNotFoundError, match="manifest"):
        resolve_target_return("expert", tmp_path / "missing.json")
