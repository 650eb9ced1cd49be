"""From a baseline network's output to the SDC's action, in training and in
the closed-loop evaluation (the same `greedy_action` in both).

Output kinds (pidt.baselines.nets):

  q               argmax over the discrete bicycle actions
  gaussian        tanh(mean) x the bicycle bounds (the tanh-Gaussian's mode
                  direction; the evaluation is deterministic)
  delta           the (dx, dy, dyaw) regression x spaces.DELTA_SCALE, clipped
  delta_discrete  the most likely bin per dimension
  waypoints       Wayformer-style: the first predicted future position is the
                  step's (dx, dy); its heading is that of the chord from the
                  current position to the second predicted position (the
                  central difference at t+1), kept when that chord is shorter
                  than WAYPOINT_MIN_CHORD (a stopped car keeps its heading)

`BaselinePolicy(...)(params)` is a pidt.sim Actor (an ActorBuilder for
pidt.evaluate), a frozen dataclass so that jit caches compile once per
network architecture and output kind; `RandomPolicy` draws uniformly from
an action space (the reference every RL row must beat).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from pidt import obs as O
from pidt.env.spaces import DELTA_SCALE, ActionSpace
from pidt.obs_types import ObsConfig
from pidt.sim.agents import Actor, dynamics_output, sdc_mask

KINDS = ("q", "gaussian", "delta", "delta_discrete", "waypoints")
WAYPOINT_MIN_CHORD = 0.2  # m: below it the predicted motion says nothing about the heading
LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0


def gaussian_params(out):
    """Network output [..., 2A] -> (mean [..., A], std [..., A]) of the pre-tanh Gaussian."""
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.exp(jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))


def split_logits(out, sizes):
    cuts = [sum(sizes[:i + 1]) for i in range(len(sizes) - 1)]
    return jnp.split(out, cuts, axis=-1)


def waypoints_to_delta(xy):
    """Predicted future positions [..., F, 2] (frame at t) -> DeltaLocal action [..., 3]."""
    p1, p2 = xy[..., 0, :], xy[..., 1, :]
    chord = jnp.linalg.norm(p2, axis=-1)
    dyaw = jnp.where(chord > WAYPOINT_MIN_CHORD, jnp.arctan2(p2[..., 1], p2[..., 0]), 0.0)
    return jnp.concatenate([p1, dyaw[..., None]], axis=-1)


def greedy_action(kind: str, space: ActionSpace, out):
    """Network output [..., out_dim] -> dynamics action [..., action_dim]."""
    if kind == "q":
        return space.to_action(jnp.argmax(out, axis=-1))
    if kind == "gaussian":
        mean, _ = gaussian_params(out)
        return jnp.tanh(mean) * space.bound
    if kind == "delta":
        return space.clip(out * jnp.asarray(DELTA_SCALE, jnp.float32))
    if kind == "delta_discrete":
        idx = jnp.stack([jnp.argmax(lg, axis=-1) for lg in split_logits(out, space.head_sizes)], axis=-1)
        return space.to_action(idx)
    if kind == "waypoints":
        return space.clip(waypoints_to_delta(out.reshape(out.shape[:-1] + (-1, 2))))
    raise ValueError(f"unknown output kind {kind!r}; allowed: {', '.join(KINDS)}")


def _sdc_output(state, space: ActionSpace, action):
    controlled = sdc_mask(state)
    per_object = jnp.where(controlled[:, None], action[None, :], 0.0)
    return dynamics_output(state, space.dynamics, per_object, controlled, controlled)


@dataclass(frozen=True)
class BaselinePolicy:
    graphdef: Any  # nnx graphdef of a pidt.baselines.nets.EncoderHead
    kind: str  # one of KINDS
    space: ActionSpace
    obs_cfg: ObsConfig
    num_candidates: int

    def __call__(self, params) -> Actor:
        def init(state):
            return O.prepare(state, self.obs_cfg, self.num_candidates)

        def step(state, ctx):
            net = nnx.merge(self.graphdef, params)
            obs = jax.tree.map(lambda a: a[None], O.observe(state, ctx, self.obs_cfg))
            action = greedy_action(self.kind, self.space, net(obs))[0]
            return _sdc_output(state, self.space, action), ctx

        return Actor(init, step)


@dataclass(frozen=True)
class RandomPolicy:
    """Uniform over the space: a random bin (discrete) or uniform within the
    bounds (continuous), drawn afresh each step.  Its "weights" are the seed
    (an int32 array, so that every seed runs one compiled function); each
    scenario gets its own stream (the seed folded with its SDC's first
    logged position)."""

    space: ActionSpace

    def __call__(self, seed) -> Actor:
        space = self.space

        def init(state):
            sdc = state.sdc_index
            salt = jax.lax.bitcast_convert_type(state.log_trajectory.x[sdc, 0], jnp.int32)
            return jax.random.fold_in(jax.random.key(seed), salt)

        def step(state, key):
            key, k = jax.random.split(key)
            if space.name == "bicycle_discrete":
                action = space.to_action(jax.random.randint(k, (), 0, space.num_actions))
            elif space.name == "delta_discrete":
                ks = jax.random.split(k, 3)
                action = space.to_action(jnp.stack([jax.random.randint(ks[i], (), 0, n)
                                                    for i, n in enumerate(space.head_sizes)]))
            else:
                action = jax.random.uniform(k, space.bound.shape, minval=-1.0, maxval=1.0) * space.bound
            return _sdc_output(state, space, action), key

        return Actor(init, step)
