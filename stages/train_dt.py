"""Train DT (stage one): the Decision Transformer and the BC baseline on expert episodes, one run per seed.

Reads data/expert; writes models/stage_one/{dt,bc}/seed-N (orbax checkpoints,
resumed after an interruption) and dvclive curves in metrics/train_dt/.
"""

from pathlib import Path

from pidt import runs
from pidt.stage import stage_main

OUT = Path("models/stage_one")
LIVE = Path("metrics/train_dt")


def run(params, args):
    for variant in ("dt", "bc"):
        for seed in params.evaluate.seeds:
            name = f"{variant}/seed-{seed}"
            result = runs.train_stage_one(params, variant, seed, OUT / name, LIVE / f"{variant}-seed-{seed}")
            print(f"{name}: {result.step} steps, final loss {result.metrics.get('loss', float('nan')):.4f}"
                  + (f" (resumed from step {result.resumed_from})" if result.resumed_from else ""))


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
