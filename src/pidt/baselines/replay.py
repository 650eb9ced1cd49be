"""On-device replay for the baselines: compact observations in flashbax buffers.

An Observation is 8814 float32 numbers per step, most of them one-hot
roadgraph and light types.  `pack_obs` stores the types as int8 codes (the
masked rows' all-zero one-hot as -1), so a step takes ~9 KB instead of
35 KB; `unpack_obs(pack_obs(o)) == o` exactly (tested).

Transitions are kept in a flashbax trajectory buffer: each training
iteration adds its `num_envs` episodes as [num_envs, steps] rows along the
time axis, and the learner samples windows of n+1 consecutive entries
(n-step returns; n = 1 for one-step targets).  Entry t holds (obs_t, a_t,
r_t, done_t); an episode's last entry has done = True, so a window that
runs into the next episode is cut there by the discount (no bootstrap past
an episode's end, as the 80-step episodes end for good).
"""

from __future__ import annotations

import flashbax as fbx
import jax
import jax.numpy as jnp
from flax import struct

from pidt.datatypes import NUM_TRAFFIC_LIGHT_STATES
from pidt.obs_types import NUM_RG_TYPES, Observation


@struct.dataclass
class PackedObs:
    sdc: jnp.ndarray  # [..., H, 6] float32
    sdc_mask: jnp.ndarray  # [..., H] bool
    objects: jnp.ndarray  # [..., N, H, 6] float32
    objects_mask: jnp.ndarray  # [..., N, H] bool
    roadgraph_xy: jnp.ndarray  # [..., P, K, 4] float32: x, y, dir_x, dir_y
    roadgraph_type: jnp.ndarray  # [..., P, K] int8: one-hot index, -1 = none
    roadgraph_mask: jnp.ndarray  # [..., P, K] bool
    lights_xy: jnp.ndarray  # [..., L, 2] float32
    lights_state: jnp.ndarray  # [..., L] int8
    lights_mask: jnp.ndarray  # [..., L] bool
    goal: jnp.ndarray  # [..., 2] float32
    route: jnp.ndarray  # [..., R, 2] float32
    route_mask: jnp.ndarray  # [..., R] bool


def _code(onehot):
    return jnp.where(onehot.any(-1), jnp.argmax(onehot, -1), -1).astype(jnp.int8)


def pack_obs(obs: Observation) -> PackedObs:
    return PackedObs(
        sdc=obs.sdc, sdc_mask=obs.sdc_mask, objects=obs.objects, objects_mask=obs.objects_mask,
        roadgraph_xy=obs.roadgraph[..., :4], roadgraph_type=_code(obs.roadgraph[..., 4:]),
        roadgraph_mask=obs.roadgraph_mask, lights_xy=obs.lights[..., :2],
        lights_state=_code(obs.lights[..., 2:]), lights_mask=obs.lights_mask, goal=obs.goal,
        route=obs.route, route_mask=obs.route_mask)


def unpack_obs(p: PackedObs) -> Observation:
    onehot = lambda code, n: jax.nn.one_hot(code.astype(jnp.int32), n, dtype=jnp.float32)  # -1 -> zeros
    return Observation(
        sdc=p.sdc, sdc_mask=p.sdc_mask, objects=p.objects, objects_mask=p.objects_mask,
        roadgraph=jnp.concatenate([p.roadgraph_xy, onehot(p.roadgraph_type, NUM_RG_TYPES)], -1),
        roadgraph_mask=p.roadgraph_mask,
        lights=jnp.concatenate([p.lights_xy, onehot(p.lights_state, NUM_TRAFFIC_LIGHT_STATES)], -1),
        lights_mask=p.lights_mask, goal=p.goal, route=p.route, route_mask=p.route_mask)


def transition_buffer(num_envs: int, steps_per_episode: int, capacity: int, batch_size: int,
                      window: int):
    """A flashbax trajectory buffer of `capacity` transitions (rounded down to
    whole episodes per env row) sampling `batch_size` windows of `window`
    consecutive entries."""
    per_row = max(capacity // num_envs, steps_per_episode + window)
    return fbx.make_trajectory_buffer(
        add_batch_size=num_envs, sample_batch_size=batch_size, sample_sequence_length=window,
        period=1, min_length_time_axis=window, max_length_time_axis=per_row)


def n_step_target(rewards, dones, bootstrap, discount: float):
    """n-step return of a window's first transition.

    rewards, dones [..., n] of entries 0..n-1, bootstrap [...] the value of the
    state after entry n-1: G = sum_k discount^k r_k + discount^n V, cut at the
    first done (rlax.n_step_bootstrapped_returns over the window)."""
    import rlax

    n = rewards.shape[-1]
    disc = discount * (1.0 - dones.astype(jnp.float32))
    v = jnp.zeros_like(rewards).at[..., -1].set(bootstrap)  # only the last entry's bootstrap is read for t = 0

    def one(r, d, v):
        return rlax.n_step_bootstrapped_returns(r, d, v, n)[0]

    flat = lambda a: a.reshape(-1, n)
    out = jax.vmap(one)(flat(rewards), flat(disc), flat(v))
    return out.reshape(rewards.shape[:-1])
