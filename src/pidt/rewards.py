"""Per-step reward (paper eqs. 3-5) and hindsight return relabeling.

r_t = imitation * [log divergence of the SDC < threshold]
      + offroad * [SDC off-road] + overlap * [SDC overlaps another object],
scored on the state reached by the step's action (s_{t+1}).  The imitation
term is only earned where the log is valid (log divergence has no meaning
past the end of the SDC's log).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pidt.sim import metrics as M
from pidt.sim.state import SimState

REWARD_METRICS = ("overlap", "offroad", "log_divergence")


def reward_from_metrics(metrics: dict, cfg, sdc) -> jnp.ndarray:
    """Reward from metric results (arrays [..., O]) for object row `sdc`."""
    at = lambda name: jnp.take(metrics[name].value, sdc, axis=-1)
    ok = lambda name: jnp.take(metrics[name].valid, sdc, axis=-1)
    imitation = ok("log_divergence") & (at("log_divergence") < cfg.imitation_threshold_m)
    offroad = ok("offroad") & (at("offroad") > 0)
    overlap = ok("overlap") & (at("overlap") > 0)
    return (cfg.imitation * imitation + cfg.offroad * offroad + cfg.overlap * overlap).astype(jnp.float32)


def state_reward(state: SimState, cfg) -> jnp.ndarray:
    """The SDC's reward at `state` (for closed-loop return-to-go updates)."""
    # The SDC's row only (one box against all, 4 offroad queries), not all objects.
    one = M.object_metrics(state, state.sdc_index, REWARD_METRICS)
    return reward_from_metrics({k: M.MetricResult(v.value[None], v.valid[None]) for k, v in one.items()}, cfg, 0)


def returns_to_go(rewards, mask=None, discount: float = 1.0):
    """Hindsight relabeling: g_t = sum_{k >= t} discount^(k-t) r_k over the last axis."""
    r = rewards if mask is None else jnp.where(mask, rewards, 0.0)

    def body(g, r_t):
        g = r_t + discount * g
        return g, g

    _, g = jax.lax.scan(body, jnp.zeros(r.shape[:-1], r.dtype), jnp.moveaxis(r, -1, 0), reverse=True)
    return jnp.moveaxis(g, 0, -1)
