"""The baselines' losses and returns on tiny cases with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import rlax

from pidt.baselines import dqn, gaussian, ppo, sac
from pidt.baselines.replay import n_step_target

GAMMA = 0.9


# -- Q losses: a two-state chain s0 -(r=1)-> s1 -(r=2)-> end --------------------

def test_double_q_target_uses_online_argmax_and_target_value():
    q_s0 = jnp.array([[0.5, 0.0]])  # Q(s0, .), action 0 taken
    online_s1 = jnp.array([[0.0, 5.0]])  # online picks action 1 in s1 ...
    target_s1 = jnp.array([[3.0, 1.0]])  # ... whose target value is 1 (plain Q-learning would take 3)
    td = dqn.one_step_td(q_s0, jnp.array([0]), jnp.array([1.0]), jnp.array([GAMMA]), target_s1, online_s1)
    np.testing.assert_allclose(td, [1.0 + GAMMA * 1.0 - 0.5], rtol=1e-6)
    np.testing.assert_allclose(dqn.double_q_bootstrap(target_s1, online_s1), [1.0])
    # The episode's last step: no bootstrap.
    td_end = dqn.one_step_td(jnp.array([[0.25, 0.0]]), jnp.array([0]), jnp.array([2.0]), jnp.array([0.0]),
                             target_s1, online_s1)
    np.testing.assert_allclose(td_end, [1.75])


def test_tabular_double_q_on_the_chain_converges_to_the_true_values():
    """Minimising the Huber TD loss over the chain's transitions (target copied
    every 20 steps) reaches Q*(s1, .) = 2, Q*(s0, .) = 1 + gamma * 2."""
    # Transitions (s, a, r, discount, s'): every action in each state.
    s = jnp.array([0, 0, 1, 1])
    a = jnp.array([0, 1, 0, 1])
    r = jnp.array([1.0, 1.0, 2.0, 2.0])
    disc = jnp.array([GAMMA, GAMMA, 0.0, 0.0])
    s_next = jnp.array([1, 1, 1, 1])  # s1's successor is masked by discount 0

    def loss(q, target):
        td = dqn.one_step_td(q[s], a, r, disc, target[s_next], q[s_next])
        return jnp.mean(rlax.huber_loss(td, 1.0))

    opt = optax.sgd(0.5)

    def step(i, carry):
        q, target, st = carry
        u, st = opt.update(jax.grad(loss)(q, target), st)
        q = optax.apply_updates(q, u)
        return q, optax.periodic_update(q, target, i + 1, 20), st

    q0 = jnp.zeros((2, 2))
    q, _, _ = jax.jit(lambda q: jax.lax.fori_loop(0, 400, step, (q, q, opt.init(q))))(q0)
    np.testing.assert_allclose(q, [[2.8, 2.8], [2.0, 2.0]], atol=1e-3)


def test_dqfd_large_margin_loss():
    q = jnp.array([[1.0, 2.0, 0.5], [3.0, 2.0, 0.5], [3.0, 2.5, 0.0]])
    a_e = jnp.array([0, 0, 0])
    # Row 0: another action beats the expert's: 2 + 0.8 - 1. Row 1: the expert's
    # leads by more than the margin: 0. Row 2: by less: 2.5 + 0.8 - 3.
    np.testing.assert_allclose(dqn.large_margin(q, a_e, 0.8), [1.8, 0.0, 0.3], rtol=1e-6)


def test_n_step_return_cut_at_the_episode_end():
    r = jnp.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    done = jnp.array([[0, 0, 0], [0, 1, 0]], bool)
    g = n_step_target(r, done, jnp.array([10.0, 10.0]), 0.5)
    # Full window: 1 + .5 + .25 + .125 * 10. Done at entry 1: no more reward, no bootstrap.
    np.testing.assert_allclose(g, [3.0, 1.5], rtol=1e-6)


def _q_batch(obs_cfg, m: int, window: int, key):
    """m replay windows of `window` steps: random goals and SDC histories (the
    encoder reads both; every other field masked), random actions and rewards."""
    from pidt.baselines.replay import pack_obs
    from pidt.obs_types import zeros_observation

    k_goal, k_sdc, k_a, k_r = jax.random.split(key, 4)
    obs = zeros_observation(obs_cfg, (m, window))
    obs = obs.replace(goal=jax.random.normal(k_goal, obs.goal.shape) * 20.0,
                      sdc=jax.random.normal(k_sdc, obs.sdc.shape), sdc_mask=jnp.ones_like(obs.sdc_mask))
    return {"obs": pack_obs(obs), "action": jax.random.randint(k_a, (m, window), 0, 5),
            "reward": jax.random.normal(k_r, (m, window)), "done": jnp.zeros((m, window), bool)}


def test_n_step_target_alone_reads_no_step_one_bootstrap():
    """one_step_weight 0 (Rainbow's multi-step target alone): the loss is the
    n-step TD loss, with no one-step term, and the observations of step 1 (the
    one-step bootstrap the default's two extra forward passes are for) do not
    enter it; with weight 1 the loss is the sum of both terms and reads them."""
    import dataclasses

    from flax import nnx

    from pidt.baselines.nets import EncoderHead
    from pidt.obs_types import ObsConfig

    obs_cfg = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=2, num_lights=1)
    graphdef, state = nnx.split(EncoderHead(8, 4, 8, 5, obs_cfg, rngs=nnx.Rngs(0)))
    params = nnx.to_pure_dict(state)
    target = jax.tree.map(lambda a: a * 0.5, params)
    both = dqn.QConfig(batch_size=6, discount=0.9, reward_scale=1.0, target_every=10, n_step=3, n_step_weight=1.0)
    alone = dataclasses.replace(both, one_step_weight=0.0)
    m = 6
    batch = _q_batch(obs_cfg, m, both.window, jax.random.key(0))
    # The same windows with other step-1 observations.
    other = _q_batch(obs_cfg, m, both.window, jax.random.key(1))
    moved = dict(batch, obs=jax.tree.map(lambda a, b: a.at[:, 1].set(b[:, 1]), batch["obs"], other["obs"]))
    loss = lambda cfg, b: dqn.q_loss(params, target, graphdef, b, jnp.zeros(m), jnp.ones(m), cfg)

    l_alone, m_alone = loss(alone, batch)
    assert "td_loss" not in m_alone
    np.testing.assert_allclose(l_alone, m_alone["n_step_loss"], rtol=1e-6)
    np.testing.assert_allclose(loss(alone, moved)[0], l_alone, rtol=1e-6)
    l_both, m_both = loss(both, batch)
    np.testing.assert_allclose(l_both, m_both["td_loss"] + m_both["n_step_loss"], rtol=1e-6)
    np.testing.assert_allclose(m_both["n_step_loss"], m_alone["n_step_loss"], rtol=1e-6)
    assert abs(float(loss(both, moved)[0] - l_both)) > 1e-4


# -- PPO ------------------------------------------------------------------------

def test_ppo_clipped_surrogate_on_a_fixed_batch():
    ratio = jnp.array([0.5, 1.0, 1.5, 1.5])
    adv = jnp.array([1.0, -1.0, 1.0, -1.0])
    behaviour = jnp.zeros(4)
    loss, clipped = ppo.clipped_policy_loss(jnp.log(ratio), behaviour, adv, 0.2)
    # min(r A, clip(r) A): 0.5 (the unclipped is smaller), -1, 1.2 (clipped), -1.5
    np.testing.assert_allclose(loss, -(0.5 - 1.0 + 1.2 - 1.5) / 4, rtol=1e-6)
    np.testing.assert_allclose(clipped, 0.75)
    # No gradient through the clipped sample with positive advantage.
    g = jax.grad(lambda lp: ppo.clipped_policy_loss(lp, behaviour, adv, 0.2)[0])(jnp.log(ratio))
    assert g[2] == 0.0 and g[0] != 0.0 and g[3] != 0.0


def test_gae_on_a_known_episode():
    r = jnp.array([[1.0, 0.0, 2.0]])
    v = jnp.array([[0.5, 1.0, 1.5]])
    done = jnp.array([[0, 0, 1]], bool)
    lam, g = 0.5, 0.9
    d2 = 2.0 - 1.5  # last step: no bootstrap
    d1 = 0.0 + g * 1.5 - 1.0
    d0 = 1.0 + g * 1.0 - 0.5
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    np.testing.assert_allclose(ppo.gae(r, done, v, g, lam), [[a0, a1, a2]], rtol=1e-5)


# -- SAC --------------------------------------------------------------------------

@pytest.mark.parametrize("logp, direction", [(1.0, -1.0), (3.0, 1.0)])
def test_sac_temperature_update(logp, direction):
    """Target entropy -2: entropy -1 (log pi = 1) is above it, alpha falls;
    entropy -3 below it, alpha rises. d loss / d log alpha = -(log pi + target)."""
    log_alpha = jnp.log(0.1)
    g = jax.grad(sac.temperature_loss)(log_alpha, jnp.full(8, logp), -2.0)
    np.testing.assert_allclose(g, -(logp - 2.0), rtol=1e-6)
    opt = optax.sgd(0.1)
    u, _ = opt.update(g, opt.init(log_alpha))
    new = optax.apply_updates(log_alpha, u)
    assert np.sign(float(new - log_alpha)) == direction
    np.testing.assert_allclose(new, log_alpha + 0.1 * (logp - 2.0), rtol=1e-6)


def test_tanh_gaussian_log_prob():
    out = jnp.array([[0.3, -0.2, jnp.log(0.5), jnp.log(2.0)]])  # mean (0.3, -0.2), std (0.5, 2)
    u = jnp.array([[0.1, 0.4]])
    mean, std = jnp.array([0.3, -0.2]), jnp.array([0.5, 2.0])
    normal = -0.5 * ((u - mean) / std) ** 2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi)
    want = jnp.sum(normal - jnp.log(1 - jnp.tanh(u) ** 2), -1)
    np.testing.assert_allclose(gaussian.log_prob_u(out, u), want, rtol=1e-5)
    # The squashed action's density read back from tanh(u) is the same.
    np.testing.assert_allclose(gaussian.log_prob_unit(out, jnp.tanh(u)), want, rtol=1e-4)
