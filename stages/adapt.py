"""Adapt (stage two): online imitative RL with hybrid experience sampling and PHNN refinement, one run per seed.

Starts from models/stage_one/dt/seed-N; writes models/stage_two/seed-N
(checkpoints, loop state, policy episodes; resumed after an interruption)
and dvclive curves per round in metrics/adapt/seed-N.
"""

from pathlib import Path

from pidt import adapt
from pidt.stage import stage_main


def run(params, args):
    for seed in params.evaluate.seeds:
        st = adapt.run_adapt(params, seed, Path(f"models/stage_one/dt/seed-{seed}"),
                             Path(f"models/stage_two/seed-{seed}"), Path(f"metrics/adapt/seed-{seed}"))
        last = st.history[-1] if st.history else {}
        print(f"seed {seed}: {st.round} rounds, {st.train_step} training steps, "
              f"{len(st.traj.get('uids', []))} episodes in D_traj; last round {last}")


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
