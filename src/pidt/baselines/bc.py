"""Supervised rows on expert transitions (data/expert): BC Delta, BC Delta
(discrete) and the Wayformer-style trajectory predictor.

Each samples single steps uniformly from the expert episodes (no context:
the scene encoder sees one observation) and fits the label of that step:

  bc_delta           the realised motion of the step as a DeltaLocal action
                     (dx, dy, dyaw) (common.realised_delta), squared error in
                     units of spaces.DELTA_SCALE
  bc_delta_discrete  the same motion's nearest bin per dimension, summed
                     cross-entropy of three categorical heads
                     (optax.softmax_cross_entropy_with_integer_labels)
  wayformer          the episode's own next `horizon` SDC positions in the
                     frame at t (future_xy), mean squared error (m^2) over
                     the valid ones; the paper reads the Wayformer row as
                     "the same encoder predicting future positions, without
                     action or return tokens", driven through the Delta space
                     (policy.waypoints_to_delta).  One mode, no GMM: the
                     paper's Wayformer setup is not given.

The labels come from the expert's bicycle-driven episodes, so Delta rows
imitate the same motion the bicycle rows do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from pidt.baselines.common import ExpertData, sample_expert_steps, take_steps
from pidt.baselines.policy import split_logits
from pidt.baselines.replay import unpack_obs
from pidt.env.spaces import DELTA_SCALE, ActionSpace

BC_KINDS = {"bc_delta": "delta", "bc_delta_discrete": "delta_discrete", "wayformer": "waypoints"}


def out_dim(row: str, space: ActionSpace, horizon: int) -> int:
    return {"bc_delta": 3, "bc_delta_discrete": sum(space.head_sizes), "wayformer": 2 * horizon}[row]


def valid_steps(row: str, data: ExpertData, horizon: int):
    """[E, S] the steps that have the row's label."""
    if row == "wayformer":
        return data.future_mask[..., :horizon].any(-1)
    return data.delta_valid


def bc_loss(params, graphdef, row: str, space: ActionSpace, horizon: int, batch: dict):
    out = nnx.merge(graphdef, params)(unpack_obs(batch["obs"]))
    if row == "bc_delta":
        err = out - batch["delta"] / jnp.asarray(DELTA_SCALE, jnp.float32)
        loss = jnp.mean(err ** 2)
    elif row == "bc_delta_discrete":
        idx = space.to_index(batch["delta"])
        loss = sum(jnp.mean(optax.softmax_cross_entropy_with_integer_labels(lg, idx[:, i]))
                   for i, lg in enumerate(split_logits(out, space.head_sizes)))
    elif row == "wayformer":
        pred = out.reshape(out.shape[0], horizon, 2)
        m = batch["future_mask"][:, :horizon].astype(jnp.float32)
        se = jnp.sum((pred - batch["future_xy"][:, :horizon]) ** 2, -1)
        loss = jnp.sum(se * m) / jnp.maximum(m.sum(), 1.0)
    else:
        raise ValueError(f"not a supervised row: {row!r}; allowed: {', '.join(BC_KINDS)}")
    return loss, {"loss": loss}


@dataclass(frozen=True)
class BCLearner:
    graphdef: Any  # of a nets.EncoderHead
    row: str
    space: ActionSpace
    horizon: int
    batch_size: int
    lr: float
    steps: int
    warmup_steps: int = 20

    def tx(self):
        sched = optax.warmup_cosine_decay_schedule(0.0, self.lr, self.warmup_steps,
                                                   max(self.steps, self.warmup_steps + 1), 0.1 * self.lr)
        return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(sched))

    def init(self, params) -> dict:
        return {"params": params, "opt_state": self.tx().init(params), "step": jnp.zeros((), jnp.int32)}

    def learn(self, state: dict, data: ExpertData, valid, key, num_steps):
        """`num_steps` (traced) gradient steps; returns (state, mean metrics)."""
        tx = self.tx()

        def one(i, carry):
            st, total = carry
            ep, t = sample_expert_steps(jax.random.fold_in(key, i), data, self.batch_size, valid)
            batch = {"obs": take_steps(data.obs, ep, t), "delta": data.delta[ep, t],
                     "future_xy": data.future_xy[ep, t], "future_mask": data.future_mask[ep, t]}
            (_, m), g = jax.value_and_grad(bc_loss, has_aux=True)(st["params"], self.graphdef, self.row,
                                                                  self.space, self.horizon, batch)
            upd, opt = tx.update(g, st["opt_state"], st["params"])
            st = {"params": optax.apply_updates(st["params"], upd), "opt_state": opt, "step": st["step"] + 1}
            return st, total + m["loss"]

        state, total = jax.lax.fori_loop(0, num_steps, one, (state, jnp.zeros(())))
        return state, {"loss": total / jnp.maximum(num_steps, 1)}
