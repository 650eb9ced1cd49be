"""Baselines: the other rows of the paper's Tables II-III (Wayformer-style, BC Delta / Delta discrete, DQN vs IDM
and vs playback, PPO, DQfD, SAC, BC-SAC), each trained by its own algorithm, one run per (row, seed).

Reads data/scenarios/train (the RL env's scenarios) and data/expert; writes models/baselines/<row>/seed-N
(policy weights, resumed after an interruption) and dvclive curves in metrics/baselines/ (per run, and
metrics/baselines/curves/<row>-<metric>.tsv with the seeds side by side).  Which rows: baselines.rows.
"""

from pidt.stage import stage_main


def run(params, args):
    from pidt.baselines.run import run_baselines

    for s in run_baselines(params):
        last = s.get("last", {})
        extra = "".join(f", {k} {last[k]:.1f}" for k in ("return", "greedy/failure") if k in last)
        print(f"{s['row']} seed {s['seed']}: {s['env_steps']} env steps, {s['gradient_steps']} gradient steps, "
              f"{s['wall_s']} s{extra}")


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
