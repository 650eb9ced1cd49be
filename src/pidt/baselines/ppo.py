"""PPO (clipped surrogate, GAE) over continuous bicycle actions.

On-policy: each iteration plays num_envs whole episodes with the current
tanh-Gaussian policy (pidt.baselines.gaussian), computes advantages with
GAE (rlax.truncated_generalized_advantage_estimation; the 80-step episodes
end for good, so the value after the last step is 0), then runs `epochs`
passes of shuffled minibatches over the batch:

    loss = clipped surrogate (rlax.clipped_surrogate_pg_loss, advantages
           normalised per batch)
         + value_weight * 0.5 (V(s) - return)^2
         - entropy_weight * entropy of the pre-tanh Gaussian

The value head reads the policy's encoder token (one encoder, trained by
both terms).  Rewards enter multiplied by baselines.reward_scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
import rlax
from flax import nnx

from pidt.baselines.gaussian import base_dist, log_prob_u
from pidt.baselines.replay import unpack_obs


def gae(rewards, dones, values, discount: float, lam: float):
    """Advantages [B, T] of whole episodes: values [B, T] at each step, 0 after a done."""

    def one(r, d, v):
        disc = discount * (1.0 - d)
        return rlax.truncated_generalized_advantage_estimation(r, disc, lam, jnp.concatenate([v, jnp.zeros(1)]))

    return jax.vmap(one)(rewards, dones.astype(jnp.float32), values)


def clipped_policy_loss(logp, behaviour_logp, adv, clip: float):
    """(clipped surrogate loss, share of samples whose ratio is outside 1 +- clip):
    -mean min(ratio A, clip(ratio, 1 - clip, 1 + clip) A), ratio = pi / pi_behaviour
    (rlax.clipped_surrogate_pg_loss)."""
    ratio = jnp.exp(logp - behaviour_logp)
    pg = rlax.clipped_surrogate_pg_loss(ratio, adv, clip)
    return pg, jnp.mean((jnp.abs(ratio - 1.0) > clip).astype(jnp.float32))


def ppo_loss(params, graphdef, batch: dict, clip: float, value_weight: float, entropy_weight: float):
    """batch: obs (packed) [M], u [M, A], logp [M] (behaviour), adv [M] (normalised), ret [M]."""
    ac = nnx.merge(graphdef, params)
    policy, value_head = ac.policy, ac.value
    token = policy.features(unpack_obs(batch["obs"]))
    out = policy.head(token)
    logp = log_prob_u(out, batch["u"])
    pg, clipped = clipped_policy_loss(logp, batch["logp"], batch["adv"], clip)
    v = value_head(token)
    vl = 0.5 * jnp.mean((v - batch["ret"]) ** 2)
    ent = jnp.mean(base_dist(out).entropy())
    loss = pg + value_weight * vl - entropy_weight * ent
    return loss, {"loss": loss, "policy_loss": pg, "value_loss": vl, "entropy": ent, "clip_fraction": clipped,
                  "approx_kl": jnp.mean(batch["logp"] - logp)}


@dataclass(frozen=True)
class PPOLearner:
    graphdef: Any  # of a nets.ActorCritic
    lr: float
    discount: float
    gae_lambda: float
    clip: float
    value_weight: float
    entropy_weight: float
    epochs: int
    minibatch_size: int
    reward_scale: float

    def tx(self):
        return optax.chain(optax.clip_by_global_norm(0.5), optax.adam(self.lr))

    def init(self, params) -> dict:
        return {"params": params, "opt_state": self.tx().init(params)}

    def values(self, params, obs):
        ac = nnx.merge(self.graphdef, params)
        return ac.value(ac.policy.features(unpack_obs(obs)))

    def learn(self, state: dict, tr, key):
        """One PPO update on Transitions [B, T] collected with state's policy."""
        b, t = tr.reward.shape
        flat = lambda a: a.reshape((b * t,) + a.shape[2:])
        obs = jax.tree.map(flat, tr.obs)
        v = jax.lax.map(lambda o: self.values(state["params"], o),
                        jax.tree.map(lambda a: a.reshape((b, -1) + a.shape[1:]), obs)).reshape(b, t)
        adv = gae(tr.reward * self.reward_scale, tr.done, v, self.discount, self.gae_lambda)
        ret = adv + v
        data = {"obs": obs, "u": flat(tr.action), "logp": flat(tr.logp), "adv": flat(adv), "ret": flat(ret)}
        n = b * t
        mb = self.minibatch_size
        per_epoch = n // mb
        tx = self.tx()

        def epoch(carry, k):
            def minibatch(carry, idx):
                st, = carry
                batch = jax.tree.map(lambda a: a[idx], data)
                batch["adv"] = (batch["adv"] - batch["adv"].mean()) / (batch["adv"].std() + 1e-8)
                (_, m), g = jax.value_and_grad(ppo_loss, has_aux=True)(
                    st["params"], self.graphdef, batch, self.clip, self.value_weight, self.entropy_weight)
                upd, opt = tx.update(g, st["opt_state"], st["params"])
                return ({"params": optax.apply_updates(st["params"], upd), "opt_state": opt},), m

            perm = jax.random.permutation(k, n)[:per_epoch * mb].reshape(per_epoch, mb)
            carry, m = jax.lax.scan(minibatch, carry, perm)
            return carry, m

        (state,), m = jax.lax.scan(epoch, (state,), jax.random.split(key, self.epochs))
        metrics = jax.tree.map(jnp.mean, m)
        metrics["value_mean"] = jnp.mean(v)
        return state, metrics
