"""The trained network as a closed-loop simulator policy (a pidt.sim Actor).

Each control step: the reward received for the previous transition is
subtracted from the return-to-go (as in the Decision Transformer paper), the
observation is built, the DT makes one cached step (encoder on this step
only, transformer on the new tokens only, see DecisionTransformer.step), the
PHNN refines the action when present, and the SDC moves by the bicycle
model.  The applied action is what the next step feeds back as a_{t-1}.

The observation and reward functions are arguments, so the policy does not
depend on how pidt.obs / pidt.rewards build them:
  prepare(state) -> ctx          once, in Actor.init (e.g. roadgraph preselection)
  observe(state, ctx) -> Observation   unbatched leaves, SDC frame
  reward_fn(state) -> scalar     the SDC's reward at `state` (for the step into it)

Weights: the actor closes over the network's parameters.  Build the actor
inside the jitted function that runs the rollout, from parameters passed as
an argument (`nnx.merge(graphdef, params)` there), or jit embeds the weights
as constants:

    @jax.jit
    def run(params, states):
        actor = policy_actor(nnx.merge(graphdef, params), ...)
        return jax.vmap(lambda s: rollout(s, actor, 80))(states)
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import nnx, struct

from pidt.models.build import PolicyNet
from pidt.models.dt import KVCache
from pidt.obs_types import Observation
from pidt.sim.agents import Actor, dynamics_output, sdc_mask
from pidt.sim.dynamics import BicycleModel


@struct.dataclass
class PolicyCarry:
    ctx: Any  # what prepare(state) returned
    cache: KVCache  # batch of one
    rtg: jnp.ndarray  # [] return-to-go for the current step
    count: jnp.ndarray  # [] int32 control steps taken so far
    prev_action: jnp.ndarray  # [2] the action applied at the previous step


def control_step(net: PolicyNet, cache: KVCache, obs: Observation, rtg, timestep, prev_action,
                 refine: bool = True, dynamics: BicycleModel = BicycleModel(), layers=None):
    """One batched control step: (applied action [B, 2], DT action [B, 2], cache).
    layers: optional `net.dt.blocks.layer_weights()`, prepared once (faster)."""
    action, cache = net.dt.step(cache, obs, rtg, timestep, prev_action, layers=layers)
    applied = action
    if refine and net.phnn is not None:
        speed = obs.sdc[..., -1, 3]
        applied = net.phnn.refine_action(speed, action, dynamics)
    return applied, action, cache


def policy_actor(net: PolicyNet, observe: Callable[[Any, Any], Observation],
                 reward_fn: Callable[[Any], jnp.ndarray], *, target_return: float,
                 prepare: Callable[[Any], Any] = lambda state: (), refine: bool = True,
                 dynamics: BicycleModel = BicycleModel(), controlled_fn=sdc_mask) -> Actor:
    """Actor driving the SDC with `net` conditioned on `target_return`."""
    graphdef, params = nnx.split(net)
    add_batch = lambda tree: jax.tree.map(lambda a: a[None], tree)

    def init(state):
        return PolicyCarry(prepare(state), net.dt.init_cache(1),
                           jnp.asarray(target_return, jnp.float32), jnp.zeros((), jnp.int32),
                           jnp.zeros((2,), jnp.float32))

    def step(state, carry: PolicyCarry):
        model = nnx.merge(graphdef, params)
        rtg = jnp.where(carry.count > 0, carry.rtg - reward_fn(state), carry.rtg)
        obs = add_batch(observe(state, carry.ctx))
        applied, _, cache = control_step(model, carry.cache, obs, rtg[None], carry.count[None],
                                         carry.prev_action[None], refine, dynamics)
        applied = dynamics.clip(applied[0])
        controlled = controlled_fn(state)
        per_object = jnp.where(controlled[:, None], applied[None, :], 0.0)
        out = dynamics_output(state, dynamics, per_object, controlled, controlled)
        return out, PolicyCarry(carry.ctx, cache, rtg, carry.count + 1, applied)

    return Actor(init, step)
