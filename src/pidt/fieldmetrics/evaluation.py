"""The field metrics in the closed-loop evaluation: the jitted per-batch
function `pidt.evaluate` runs on the finished rollouts, and the breakdown of
the scenario means by the SDC's intention class."""

from __future__ import annotations

import functools

import jax
import numpy as np

from pidt.fieldmetrics.intention import CLASSES
from pidt.fieldmetrics.summary import field_summary


@functools.lru_cache(maxsize=8)
def field_fn(cfg, init_steps: int):
    """jit(vmap) of field_summary over a batch of finished rollouts, as
    pidt.evaluate's `field_fn` (cfg: pidt.config.FieldMetrics).  Apart from the
    rollout's jit, so it compiles once for every policy and agent kind: it
    reads only the rollout's output, not who drove."""
    def run(final, paper):
        state = final["state"]
        return field_summary(state, state.sdc_index, final["timesteps"], final["metrics"], paper, cfg,
                             init_steps, log_route_ok=final["log_route_ok"])

    return jax.jit(jax.vmap(run))


def aggregate_by_intention(per_scenario: dict) -> dict:
    """{class: {"num_scenarios": n, metric: mean}} for every intention class
    (CLASSES) with at least one scenario (means as pidt.evaluate.aggregate)."""
    from pidt.evaluate import aggregate

    cls = np.asarray(per_scenario["intention"])
    return {name: {"num_scenarios": int((cls == c).sum()), **aggregate(per_scenario, cls == c)}
            for c, name in enumerate(CLASSES) if (cls == c).any()}
