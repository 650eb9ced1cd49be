"""Closed-loop rollouts as one lax.scan over time (vmap over scenarios)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pidt.sim import metrics as M
from pidt.sim.agents import Actor
from pidt.sim.state import SimState, step

DEFAULT_METRICS = ("overlap", "offroad", "log_divergence", "kinematic_infeasibility")


@struct.dataclass
class RolloutOutput:
    final_state: SimState  # sim_trajectory holds every simulated step
    timesteps: jnp.ndarray  # [S+1] int32: t0 .. t0+S
    metrics: dict  # name -> MetricResult with arrays [S+1, O]
    action: jnp.ndarray  # [S, O, A] action applied at timesteps[k]
    action_valid: jnp.ndarray  # [S, O]
    controlled: jnp.ndarray  # [S, O]


def _metrics(state, names, init_steps):
    out = M.all_metrics(state, names)
    if "kinematic_infeasibility" in out:
        # Like Waymax's planning environment: no infeasibility (value 0,
        # invalid) before the first simulated transition.
        kim = out["kinematic_infeasibility"]
        simulated = state.timestep >= init_steps
        out["kinematic_infeasibility"] = M.MetricResult(jnp.where(simulated, kim.value, 0.0),
                                                        kim.valid & simulated)
    return out


def rollout(state: SimState, actor: Actor, num_steps: int,
            metric_names=DEFAULT_METRICS, init_steps: int = 11) -> RolloutOutput:
    """Runs `num_steps` steps of `actor` from `state`, scoring every state.

    Metrics are computed for the start state and after each step (S+1 entries),
    like Waymax's rollout; pass metric_names=() to skip them.
    """
    carry0 = actor.init(state)

    def body(loop, _):
        s, c = loop
        out, c = actor.step(s, c)
        nxt = step(s, out.update, out.controlled)
        return (nxt, c), (_metrics(nxt, metric_names, init_steps), out.action,
                          out.action_valid, out.controlled, nxt.timestep)

    first = _metrics(state, metric_names, init_steps)
    (final, _), (mets, action, action_valid, controlled, ts) = jax.lax.scan(
        body, (state, carry0), None, length=num_steps)
    mets = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, mets)
    return RolloutOutput(final, jnp.concatenate([state.timestep[None], ts]), mets, action,
                         action_valid, controlled)


def object_metrics_over_time(final_state: SimState, i, timesteps, metric_names=DEFAULT_METRICS,
                             init_steps: int = 11) -> dict:
    """Object row i's metrics at each of `timesteps` [S], rebuilt from a
    finished rollout (a metric at t reads only steps <= t of the simulated
    trajectory).  Equals rollout(...).metrics[name][:, i] with far less work
    when only one object (the SDC) is scored."""

    def at(t):
        state = final_state.replace(timestep=t)
        out = M.object_metrics(state, i, metric_names)
        if "kinematic_infeasibility" in out:
            kim = out["kinematic_infeasibility"]
            simulated = t >= init_steps
            out["kinematic_infeasibility"] = M.MetricResult(jnp.where(simulated, kim.value, 0.0),
                                                            kim.valid & simulated)
        return out

    return jax.vmap(at)(timesteps)
