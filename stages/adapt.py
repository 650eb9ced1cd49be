"""Adapt (stage two): online imitative RL with hybrid experience sampling and PHNN refinement, one run per seed.

Starts from models/stage_one/dt/seed-N; writes models/stage_two/seed-N
(checkpoints, loop state, policy episodes; resumed after an interruption)
and dvclive curves per round in metrics/adapt/seed-N.
"""

from pathlib import Path

from pidt import adapt, parallel
from pidt.stage import stage_main


def run(params, args):
    jobs = [(params, seed, Path(f"models/stage_one/dt/seed-{seed}"), Path(f"models/stage_two/seed-{seed}"),
             Path(f"metrics/adapt/seed-{seed}")) for seed in params.evaluate.seeds]

    def report(job, s):
        print(f"seed {job[1]}: {s['round']} rounds, {s['train_step']} training steps, "
              f"{s['traj_episodes']} episodes in D_traj; last round {s['last']}", flush=True)

    # in_worker: at parallel_runs 1 the seeds still run in a worker process, whose
    # malloc keeps XLA's per-step temporaries' pages (pidt.malloc); the same numbers.
    # shared_cores: each of the parallel_runs workers on every core (the numbers of
    # parallel_runs 1; the system fills one seed's Python gaps with another's work).
    parallel.run_parallel(adapt.adapt_summary, jobs, params.adapt.parallel_runs, on_result=report, in_worker=True,
                          shared_cores=params.adapt.shared_cores)


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
