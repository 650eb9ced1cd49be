"""The trained network as a closed-loop simulator policy (a pidt.sim Actor).

Each control step: the reward received for the previous transition is
subtracted from the return-to-go (as in the Decision Transformer paper; with
reward.discount < 1 the inverse of the relabeling g_t = r_t + discount *
g_{t+1}, i.e. g_{t+1} = (g_t - r_t) / discount), the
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
from pidt.models.quant import check_precision, pack_linears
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


def pack_policy(net: PolicyNet, precision: str, *, parts: int = 1, min_size: int = 16384):
    """(copy of `net` with its nnx.Linear layers of >= min_size weights packed,
    per-layer transformer weights `net.dt.blocks.layer_weights(precision)`):
    what the deployed controller runs (pidt.models.quant)."""
    return (pack_linears(net, precision, min_size=min_size, parts=parts),
            net.dt.blocks.layer_weights(precision, parts))


class Controller:
    """The deployed batch-1 controller: `control_step` compiled once over
    inference weights prepared once.

    What makes one step fast (benchmarks/policy_latency.py, docs/model.md):
      - the weights are read once per step, so `precision` "int8" (default)
        or "bfloat16" packs the transformer's and the encoder's large
        matrices (pidt.models.quant), a quarter or half of float32's bytes;
      - each block's weights sit in their own buffers (`Blocks.layer_weights`);
      - the compiled step takes the weights as a flat list of arrays: jit
        dispatch of the nested nnx.State costs milliseconds per call.
    "float32" gives exactly `control_step`'s actions; the others differ by
    the rounding of the weights and, for int8, of the activations
    (tests/test_policy.py bounds it).  Transformer matrices are always
    packed; other nnx.Linear layers from `min_size` weights up.

        ctrl = Controller(net)
        cache = ctrl.init_cache()
        applied, dt_action, cache = ctrl(cache, obs, rtg, timestep, prev_action)
    """

    def __init__(self, net: PolicyNet, precision: str = "int8", refine: bool = True,
                 dynamics: BicycleModel = BicycleModel(), parts: int = 1,
                 min_size: int = 16384):
        self.precision = check_precision(precision)
        packed, layers = pack_policy(net, precision, parts=parts, min_size=min_size)
        self.net = packed  # the network as it runs (its large Linear layers packed)
        graphdef, state = nnx.split(packed)
        leaves, treedef = jax.tree.flatten((state, layers))
        self.weights = leaves  # list of arrays: cheap to pass to jit

        def step(weights, cache, obs, rtg, timestep, prev_action):
            state, layers = jax.tree.unflatten(treedef, weights)
            return control_step(nnx.merge(graphdef, state), cache, obs, rtg, timestep, prev_action,
                                refine, dynamics, layers=layers)

        self._step = jax.jit(step)

    def init_cache(self, batch: int = 1) -> KVCache:
        return self.net.dt.init_cache(batch)

    def __call__(self, cache: KVCache, obs: Observation, rtg, timestep, prev_action):
        """(applied action [B, 2], DT action [B, 2], new cache); see control_step."""
        return self._step(self.weights, cache, obs, rtg, timestep, prev_action)


def policy_actor(net: PolicyNet, observe: Callable[[Any, Any], Observation],
                 reward_fn: Callable[[Any], jnp.ndarray], *, target_return: float,
                 prepare: Callable[[Any], Any] = lambda state: (), refine: bool = True,
                 dynamics: BicycleModel = BicycleModel(), controlled_fn=sdc_mask,
                 layers=None, discount: float = 1.0) -> Actor:
    """Actor driving the SDC with `net` conditioned on `target_return`.
    layers: optional `net.dt.blocks.layer_weights(...)` (e.g. packed weights).
    discount: reward.discount, as the training returns-to-go were labeled."""
    if not 0.0 < discount <= 1.0:
        raise ValueError(f"discount {discount}: allowed 0 < discount <= 1")
    graphdef, params = nnx.split(net)
    add_batch = lambda tree: jax.tree.map(lambda a: a[None], tree)

    def init(state):
        return PolicyCarry(prepare(state), net.dt.init_cache(1),
                           jnp.asarray(target_return, jnp.float32), jnp.zeros((), jnp.int32),
                           jnp.zeros((2,), jnp.float32))

    def step(state, carry: PolicyCarry):
        model = nnx.merge(graphdef, params)
        rtg = jnp.where(carry.count > 0, (carry.rtg - reward_fn(state)) / discount, carry.rtg)
        obs = add_batch(observe(state, carry.ctx))
        applied, _, cache = control_step(model, carry.cache, obs, rtg[None], carry.count[None],
                                         carry.prev_action[None], refine, dynamics, layers=layers)
        applied = dynamics.clip(applied[0])
        controlled = controlled_fn(state)
        per_object = jnp.where(controlled[:, None], applied[None, :], 0.0)
        out = dynamics_output(state, dynamics, per_object, controlled, controlled)
        return out, PolicyCarry(carry.ctx, cache, rtg, carry.count + 1, applied)

    return Actor(init, step)
