"""The baselines' networks: the DT's scene encoder with small heads.

Every policy network is an `EncoderHead`: pidt.models.encoder.SceneEncoder
(the DT's, same observation and size preset: model.size) turns one
observation step into a `width` token, and an MLP (width -> hidden ->
out_dim) reads it.  What the output means is the row's (pidt.baselines.policy):

  Q-values      out = number of discrete bicycle actions (DQN, DQfD)
  Gaussian      out = 2 x action_dim: mean and log std of a tanh-Gaussian
                (PPO, SAC, BC-SAC; distrax)
  delta         out = 3: (dx, dy, dyaw) in units of spaces.DELTA_SCALE (BC Delta)
  delta classes out = sum of the bins per dimension (BC Delta, discrete)
  waypoints     out = 2 x horizon: future SDC positions (Wayformer-style)

Critics are heads on the policy network's token (one encoder per row, the
cost that dominates on a CPU): PPO's value head, SAC's twin Q-heads.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from pidt.models.encoder import MLP, SceneEncoder
from pidt.obs_types import ObsConfig, Observation


class EncoderHead(nnx.Module):
    def __init__(self, width: int, point_width: int, hidden: int, out_dim: int,
                 obs_cfg: ObsConfig = ObsConfig(), *, position_encoding: str = "linear",
                 position_scale: float = 50.0, rngs: nnx.Rngs):
        # The DT's position encoding of the observation (model.position_encoding / _scale).
        self.encoder = SceneEncoder(width, point_width, obs_cfg, position_encoding=position_encoding,
                                    position_scale=position_scale, rngs=rngs)
        self.head = MLP(width, hidden, out_dim, rngs=rngs)

    def features(self, obs: Observation):
        return self.encoder(obs)

    def __call__(self, obs: Observation):
        return self.head(self.encoder(obs))


class ValueHead(nnx.Module):
    """V(s) from a token [..., width] -> [...]."""

    def __init__(self, width: int, hidden: int, *, rngs: nnx.Rngs):
        self.mlp = MLP(width, hidden, 1, rngs=rngs)

    def __call__(self, token):
        return self.mlp(token)[..., 0]


class TwinQ(nnx.Module):
    """SAC's two critics Q1, Q2(s, a) as MLP heads on [token, action / bound];
    the token is the policy network's encoder's (DrQ-style sharing: the
    critic loss trains the encoder, the actor's SAC loss does not)."""

    def __init__(self, width: int, hidden: int, action_dim: int, *, rngs: nnx.Rngs):
        self.q1 = MLP(width + action_dim, hidden, 1, rngs=rngs)
        self.q2 = MLP(width + action_dim, hidden, 1, rngs=rngs)

    def __call__(self, token, action_unit):
        x = jnp.concatenate([token, action_unit], axis=-1)
        return self.q1(x)[..., 0], self.q2(x)[..., 0]


class ActorCritic(nnx.Module):
    """PPO's network: the policy (EncoderHead) and a value head on its token."""

    def __init__(self, policy: EncoderHead, value: ValueHead):
        self.policy = policy
        self.value = value


class SoftActorCritic(nnx.Module):
    """SAC's network: the policy (EncoderHead) and twin Q-heads on its token."""

    def __init__(self, policy: EncoderHead, q: TwinQ):
        self.policy = policy
        self.q = q
