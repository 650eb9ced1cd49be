"""Closed-loop monitoring during training: every train.monitor_every steps
the current network drives the held-out monitor scenarios
(data/scenarios/monitor: training-split scenarios outside the training
subset, never validation) against IDM agents, and off-road, collision,
failure and ADE are logged with dvclive against the training step, so the
learning curves show driving, not only the loss.

The monitor's policy settings are fixed (return-to-go target =
model.return_scale, the DT's own actions without PHNN refinement, 8 scenarios
per batch) so that changing evaluation-only params (policy.*, evaluate.*)
never makes DVC retrain a model."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pidt import closed_loop
from pidt import evaluate as E

MONITOR_DIR = Path("data/scenarios/monitor")
MONITOR_KEYS = ("offroad", "collision", "failure", "ade")
BATCH = 8


class ClosedLoopMonitor:
    """`monitor(net)` -> {offroad, collision, failure (% of scenarios), ade (m)}."""

    def __init__(self, params, scenario_dir: Path = MONITOR_DIR, others: str = "idm"):
        from pidt.config import Policy
        from pidt.scenario_store import read_scenario_dir

        policy = Policy(target_return=params.model.return_scale, refine=False)
        self.params = dataclasses.replace(params, policy=policy)
        self.others = others
        self.parsed = list(read_scenario_dir(scenario_dir))
        if not self.parsed:
            raise FileNotFoundError(f"{scenario_dir}: no monitor scenarios (rerun stages/extract.py)")

    def __call__(self, net) -> dict[str, float]:
        builder, weights = closed_loop.dt_policy(net, self.params)
        sim = self.params.sim
        res = E.evaluate_scenarios(builder, weights, self.parsed, others=self.others, batch_size=BATCH,
                                   init_steps=sim.init_steps, num_steps=sim.rollout_steps)
        agg = E.aggregate(res)
        return {k: agg[k] for k in MONITOR_KEYS}


def maybe_monitor(params, scenario_dir: Path = MONITOR_DIR):
    """A ClosedLoopMonitor when train.monitor_every > 0, else None."""
    if not params.train.monitor_every:
        return None
    return ClosedLoopMonitor(params, scenario_dir)
