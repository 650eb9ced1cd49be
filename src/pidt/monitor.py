"""Closed-loop monitoring during training: the current network drives a fixed
handful of held-out scenarios (data/scenarios/monitor: training-split
scenarios outside the training subset, never validation) against IDM
agents, so the learning curves show driving, not only the loss."""

from __future__ import annotations

from pathlib import Path

from pidt import closed_loop
from pidt import evaluate as E

MONITOR_DIR = Path("data/scenarios/monitor")
MONITOR_KEYS = ("offroad", "collision", "failure", "ade")


class ClosedLoopMonitor:
    """`monitor(net)` -> {offroad, collision, failure (% of scenarios), ade (m)}."""

    def __init__(self, params, scenario_dir: Path = MONITOR_DIR, others: str = "idm"):
        from pidt.scenario_store import read_scenario_dir

        self.params, self.others = params, others
        self.parsed = list(read_scenario_dir(scenario_dir))[: params.extract.monitor_scenarios]

    def __call__(self, net) -> dict[str, float]:
        builder, weights = closed_loop.dt_policy(net, self.params)
        sim = self.params.sim
        res = E.evaluate_scenarios(builder, weights, self.parsed, others=self.others,
                                   batch_size=self.params.evaluate.batch_size,
                                   init_steps=sim.init_steps, num_steps=sim.rollout_steps)
        agg = E.aggregate(res)
        return {k: agg[k] for k in MONITOR_KEYS}


def maybe_monitor(params, scenario_dir: Path = MONITOR_DIR):
    """A ClosedLoopMonitor when train.monitor_every and extract.monitor_scenarios are on, else None."""
    if not params.train.monitor_every or not params.extract.monitor_scenarios:
        return None
    return ClosedLoopMonitor(params, scenario_dir)
