"""The tanh-Gaussian policy of PPO, SAC and BC-SAC (continuous bicycle actions).

The network (pidt.baselines.nets.EncoderHead, out = 2 x action_dim) gives
the mean and log std of a diagonal Gaussian over a pre-tanh variable u; the
action is tanh(u) x the bicycle bounds.  Rollouts store u (so log-probs are
exact, with no atanh of a saturated action) and its log-probability

    log pi(a | s) = log N(u; mean, std) - sum log(1 - tanh(u)^2)

(distrax: MultivariateNormalDiag and the Tanh bijector's log-determinant).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import distrax
import jax
import jax.numpy as jnp
from flax import nnx

from pidt.baselines.policy import gaussian_params
from pidt.env.spaces import ActionSpace

# Expert actions on the bounds (tanh = +-1) have no pre-image: BC-SAC's
# likelihood of an expert action clips it to this fraction of the bound.
UNIT_CLIP = 1.0 - 1e-3


def base_dist(out) -> distrax.MultivariateNormalDiag:
    mean, std = gaussian_params(out)
    return distrax.MultivariateNormalDiag(mean, std)


def log_prob_u(out, u):
    """log pi of the squashed action tanh(u), from the pre-tanh sample u."""
    return base_dist(out).log_prob(u) - jnp.sum(distrax.Tanh().forward_log_det_jacobian(u), axis=-1)


def sample_u(out, key):
    """(u, log pi(tanh u)): a reparameterised sample (gradients reach out)."""
    u = base_dist(out).sample(seed=key)
    return u, log_prob_u(out, u)


def log_prob_unit(out, y):
    """log pi of a squashed action y in (-1, 1) (BC-SAC's expert term)."""
    dist = distrax.Transformed(base_dist(out), distrax.Block(distrax.Tanh(), 1))
    return dist.log_prob(jnp.clip(y, -UNIT_CLIP, UNIT_CLIP))


@dataclass(frozen=True)
class GaussianAct:
    """Collect `act`: explore = 1 samples u, 0 takes the mean (greedy checks)."""

    graphdef: Any
    space: ActionSpace

    def __call__(self, params, obs, key, explore):
        out = nnx.merge(self.graphdef, params)(obs)
        mean, _ = gaussian_params(out)
        u = jnp.where(explore > 0, base_dist(out).sample(seed=key), mean)
        return jnp.tanh(u) * self.space.bound, u, log_prob_u(out, u)
