"""Evaluate: every policy closed loop on every validation scenario, against IDM and log-playback agents.

Writes metrics/eval_idm.json and metrics/eval_playback.json (DVC metrics),
reports/per_scenario.csv, reports/benchmark.md and reports/worst/ (PNG + GIF
of the worst scenarios of the stage-two policy).
"""

from pathlib import Path

from pidt import pipeline_eval
from pidt.stage import stage_main


def run(params, args):
    pipeline_eval.run_evaluation(params, Path("data/scenarios/validation"), Path("models"),
                                 Path("metrics"), Path("reports"))


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
