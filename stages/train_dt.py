"""Train DT (stage one): the Decision Transformer and the BC baseline on expert episodes, one run per seed.

Reads data/expert; writes models/stage_one/{dt,bc}/seed-N (orbax checkpoints,
resumed after an interruption) and dvclive curves in metrics/train_dt/.
"""

from pathlib import Path

from pidt import parallel, runs
from pidt.stage import stage_main

OUT = Path("models/stage_one")
LIVE = Path("metrics/train_dt")


def run(params, args):
    # Seed-major (dt-0, bc-0, dt-1, ...): the two workers start on different networks, so
    # no program is compiled twice at once; later seeds load it from the compilation cache.
    jobs = [(params, variant, seed, OUT / f"{variant}/seed-{seed}", LIVE / f"{variant}-seed-{seed}")
            for seed in params.evaluate.seeds for variant in ("dt", "bc")]

    def report(job, s):
        print(f"{job[1]}/seed-{job[2]}: {s['step']} steps, final loss {s['loss']:.4f}"
              + (f" (resumed from step {s['resumed_from']})" if s["resumed_from"] else ""), flush=True)

    parallel.run_parallel(runs.stage_one_summary, jobs, params.train.parallel_runs, on_result=report)


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
