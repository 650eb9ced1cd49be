"""Teacher-forced vs closed-loop actions of a trained stage-one DT (a diagnostic).

Run in a repository where `dvc repro` has produced data/expert and
models/stage_one:

    python benchmarks/policy_consistency.py [--episode 0] [--seed 0]

Prints, for one training episode, the DT's prediction on the episode's own
windows ending at steps k (teacher forcing: the expert's previous actions as
tokens) beside the expert's action, and the actions the closed-loop policy
takes on the same scenario (others: log playback).  The first closed-loop
step sees exactly the episode's first observation, so its action must equal
the k=0 prediction; later steps show how far closed-loop driving departs.
Last line: JSON.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from pidt import closed_loop, episodes, expert, runs
from pidt.config import load_params
from pidt.data.loader import make_window, to_window
from pidt.scenario_store import read_scenario_dir
from pidt.train import restore_model
from pidt.womd.reader import stack_scenarios


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, nargs="+", default=[0, 1, 5, 20])
    args = ap.parse_args()
    params = load_params("params.yaml")
    p = runs.with_seed(params, args.seed, variant="dt", phnn=False)
    net = restore_model(Path(f"models/stage_one/dt/seed-{args.seed}/checkpoints"), p)
    eps = list(episodes.iter_episodes(sorted(Path("data/expert").glob("*.array_record"))))
    ep, meta = eps[args.episode]
    c, h = p.model.context, p.model.phnn.horizon
    forced = []
    for k in args.steps:
        w = to_window({key: v[None] for key, v in make_window(ep, k, c, h).items()})
        forced.append(np.asarray(net.dt(w.obs, w.rtg, w.action, w.timestep, w.mask))[0, -1])
    scenario = next(s for s in read_scenario_dir("data/scenarios/train") if s.scenario_id == meta["scenario_id"])
    builder, weights = closed_loop.dt_policy(net, p, target_return=float(ep["rtg"][0]))
    size = p.rollout.batch_size
    out = expert.expert_episodes(stack_scenarios([scenario.scenario] * size), p, builder, weights, others="playback")
    first_obs_equal = bool(np.array_equal(out["obs"].sdc[0, 0], ep["obs.sdc"][0])
                           and np.array_equal(out["obs"].roadgraph[0, 0], ep["obs.roadgraph"][0]))
    print(f"scenario {meta['scenario_id']}, first closed-loop observation equal to the episode's: {first_obs_equal}")
    print("k   expert (accel, curv)      teacher-forced DT        closed-loop DT")
    for k, f in zip(args.steps, forced):
        e, cl = ep["action"][k], out["action"][0, k]
        print(f"{k:<3} {e[0]:8.3f} {e[1]:8.4f}   {f[0]:8.3f} {f[1]:8.4f}   {cl[0]:8.3f} {cl[1]:8.4f}")
    print(f"closed loop: return {out['reward'][0].sum():.1f} (expert {ep['reward'].sum():.1f}), "
          f"final log divergence {out['metric.log_divergence'][0, -1]:.2f} m")
    print(json.dumps({"first_obs_equal": first_obs_equal,
                      "k0_forced_minus_closed_loop": float(np.abs(forced[0] - out["action"][0, 0]).max()),
                      "closed_loop_return": float(out["reward"][0].sum()), "expert_return": float(ep["reward"].sum())}))


if __name__ == "__main__":
    main()
