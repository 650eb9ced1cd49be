"""SAC and BC-SAC over continuous bicycle actions.

SAC (Haarnoja et al.): tanh-Gaussian actor (pidt.baselines.gaussian), twin
Q critics with Polyak-averaged targets, automatic entropy tuning towards
target entropy -action_dim:

    critic   0.5 sum_i (Q_i(s, a) - y)^2,  y = r + discount (1 - done) (min_i Q'_i(s', a') - alpha log pi(a'|s'))
    actor    alpha log pi(a~|s) - min_i Q_i(s, a~),  a~ ~ pi(.|s) reparameterised
    alpha    -log alpha (log pi(a~|s) + target_entropy)   (optimised on log alpha)

The critics are heads on the policy network's encoder token (DrQ-style:
the critic loss trains the encoder, the actor loss sees the token through a
stop-gradient), the cheapest correct sharing on a CPU.  The target critic
is a Polyak copy of the encoder and the Q-heads.

BC-SAC (Lu et al. 2022): the same plus a behaviour-cloning term on expert
transitions (data/expert), bc_weight * -log pi(a_E | s_E), which also
trains the encoder.  Rewards enter multiplied by baselines.reward_scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from pidt.baselines.gaussian import log_prob_unit, sample_u
from pidt.baselines.replay import transition_buffer, unpack_obs


def temperature_loss(log_alpha, logp, target_entropy: float):
    """SAC's entropy-tuning loss: -log alpha * (log pi + target entropy), logp stop-gradient."""
    return -log_alpha * jnp.mean(jax.lax.stop_gradient(logp) + target_entropy)


def sac_losses(params, log_alpha, target, graphdef, batch: dict, key, cfg: "SACLearner", expert=None):
    """Loss (critic + actor + BC) and metrics; target = Polyak copy {"encoder", "q"}.

    batch: replay windows [M, 2] (obs packed, action = pre-tanh u, reward, done);
    expert: None or {"obs": packed [E], "action_unit": [E, A]}."""
    net = nnx.merge(graphdef, params)
    tgt_q = nnx.merge(nnx.graphdef(net.q), target["q"])
    tgt_enc = nnx.merge(nnx.graphdef(net.policy.encoder), target["encoder"])
    alpha = jnp.exp(log_alpha)
    k1, k2 = jax.random.split(key)
    obs0 = unpack_obs(jax.tree.map(lambda a: a[:, 0], batch["obs"]))
    obs1 = unpack_obs(jax.tree.map(lambda a: a[:, 1], batch["obs"]))
    y0 = jnp.tanh(batch["action"][:, 0])
    r = batch["reward"][:, 0] * cfg.reward_scale
    not_done = 1.0 - batch["done"][:, 0].astype(jnp.float32)

    token0 = net.policy.features(obs0)
    token1 = jax.lax.stop_gradient(net.policy.features(obs1))
    u1, logp1 = sample_u(net.policy.head(token1), k1)
    q1t, q2t = tgt_q(tgt_enc(obs1), jnp.tanh(u1))
    y = jax.lax.stop_gradient(r + cfg.discount * not_done * (jnp.minimum(q1t, q2t) - alpha * logp1))
    q1, q2 = net.q(token0, y0)
    critic = 0.5 * jnp.mean((q1 - y) ** 2 + (q2 - y) ** 2)

    t0 = jax.lax.stop_gradient(token0)
    u, logp = sample_u(net.policy.head(t0), k2)
    frozen_q = nnx.merge(nnx.graphdef(net.q), jax.lax.stop_gradient(nnx.state(net.q)))
    qa1, qa2 = frozen_q(t0, jnp.tanh(u))
    actor = jnp.mean(jax.lax.stop_gradient(alpha) * logp - jnp.minimum(qa1, qa2))
    loss = critic + actor
    metrics = {"critic_loss": critic, "actor_loss": actor, "q": jnp.mean(q1), "entropy": -jnp.mean(logp),
               "alpha": alpha}
    if expert is not None and cfg.bc_weight > 0:
        out_e = net.policy(unpack_obs(expert["obs"]))
        bc = -jnp.mean(log_prob_unit(out_e, expert["action_unit"]))
        loss = loss + cfg.bc_weight * bc
        metrics["bc_loss"] = bc
    alpha_loss = temperature_loss(log_alpha, logp, cfg.target_entropy)
    metrics["loss"] = loss
    return loss + alpha_loss, metrics


@dataclass(frozen=True)
class SACLearner:
    graphdef: Any  # of a nets.SoftActorCritic
    num_envs: int
    steps_per_episode: int
    capacity: int
    batch_size: int
    lr: float
    alpha_lr: float
    discount: float
    tau: float
    init_temperature: float
    target_entropy: float
    reward_scale: float
    bc_weight: float = 0.0
    bc_batch_size: int = 0
    bound: tuple = (6.0, 0.3)  # the bicycle bounds (sim.dynamics) expert actions are divided by

    def buffer(self):
        return transition_buffer(self.num_envs, self.steps_per_episode, self.capacity, self.batch_size, 2)

    def tx(self):
        return optax.chain(optax.clip_by_global_norm(10.0), optax.adam(self.lr))

    def alpha_tx(self):
        return optax.adam(self.alpha_lr)

    @staticmethod
    def target_of(params) -> dict:
        return {"encoder": params["policy"]["encoder"], "q": params["q"]}

    def init(self, params, example_step: dict) -> dict:
        log_alpha = jnp.log(jnp.asarray(self.init_temperature, jnp.float32))
        return {"params": params, "target": jax.tree.map(jnp.copy, self.target_of(params)), "opt_state": self.tx().init(params),
                "log_alpha": log_alpha, "alpha_opt": self.alpha_tx().init(log_alpha),
                "buffer": self.buffer().init(example_step)}

    def add(self, state: dict, tr) -> dict:
        item = {"obs": tr.obs, "action": tr.action, "reward": tr.reward, "done": tr.done}
        return dict(state, buffer=self.buffer().add(state["buffer"], item))

    def learn(self, state: dict, key, num_updates, expert=None):
        """`num_updates` (traced) steps; expert: None or (ExpertData, valid [E, S])
        for the BC term.  Returns (state, mean metrics)."""
        from pidt.baselines.common import sample_expert_steps, take_steps

        buf, tx, atx = self.buffer(), self.tx(), self.alpha_tx()

        def expert_batch(k):
            if expert is None or self.bc_weight <= 0:
                return None
            data, valid = expert
            ep, t = sample_expert_steps(k, data, self.bc_batch_size, valid)
            return {"obs": take_steps(data.obs, ep, t),
                    "action_unit": data.action[ep, t] / jnp.asarray(self.bound, jnp.float32)}

        def one(i, carry):
            st, sums = carry
            k_s, k_l, k_e = jax.random.split(jax.random.fold_in(key, i), 3)
            batch = buf.sample(st["buffer"], k_s).experience
            grad_fn = jax.value_and_grad(sac_losses, argnums=(0, 1), has_aux=True)
            (_, m), (g, g_alpha) = grad_fn(st["params"], st["log_alpha"], st["target"], self.graphdef, batch, k_l,
                                           self, expert_batch(k_e))
            upd, opt = tx.update(g, st["opt_state"], st["params"])
            params = optax.apply_updates(st["params"], upd)
            aupd, aopt = atx.update(g_alpha, st["alpha_opt"], st["log_alpha"])
            target = optax.incremental_update(self.target_of(params), st["target"], self.tau)
            st = dict(st, params=params, opt_state=opt, log_alpha=optax.apply_updates(st["log_alpha"], aupd),
                      alpha_opt=aopt, target=target)
            return st, jax.tree.map(jnp.add, sums, m)

        _, zero = jax.eval_shape(lambda: sac_losses(
            state["params"], state["log_alpha"], state["target"], self.graphdef,
            jax.tree.map(lambda a: a[:1, :2], state["buffer"].experience), key, self,
            None if expert is None or self.bc_weight <= 0 else jax.tree.map(lambda a: a[:1], expert_batch(key))))
        sums0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zero)
        state, sums = jax.lax.fori_loop(0, num_updates, one, (state, sums0))
        return state, jax.tree.map(lambda s: s / jnp.maximum(num_updates, 1), sums)
