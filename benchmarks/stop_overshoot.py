"""Where a policy stops when its log comes to a standstill (a diagnostic).

Run in a repository after `dvc repro` (or after `dvc repro train_dt` for stage one):

    python benchmarks/stop_overshoot.py models/stage_one/dt:0 models/stage_one/bc:0
    python benchmarks/stop_overshoot.py models/stage_two:0 --scenarios data/scenarios/validation
    python benchmarks/stop_overshoot.py .dev_lever/t2:0 --dev-count 64   # a dev_lever row's model

Each MODEL is DIR:SEED, the checkpoints of DIR/seed-SEED (stage one's variant read from
the path: "bc" in its last part = the BC variant; "stage_two" in it = stage two's params).
Closed loop, 80 steps against log playback (so no other agent moves the SDC), on the
scenarios whose logged SDC is valid to the last step and stands there (speed < 0.3 m/s):
the signed distance along the log's final heading from the logged stop to where the
policy stands at the last step (> 0: past it). Scenarios: the first --dev-count of the
generator's dev range (benchmarks/dev_lever.py's), or a scenario store (--scenarios).

Why: the learned policies' collisions vs IDM beyond the log expert's were, on dev, mostly
an SDC standing 2-4 m past the log's stop, where an IDM car runs into it (docs/model.md,
"Stopping past the log"). Last line: JSON {model: {"count", "mean_m", "median_m",
"share_past_1m", "share_past_2m"}}.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

STANDING_MPS = 0.3


def scenarios(args, params):
    if args.scenarios:
        from pidt.scenario_store import read_scenario_dir

        return list(itertools.islice(read_scenario_dir(Path(args.scenarios)), args.dev_count))
    sys.path.insert(0, str(Path(__file__).parent))
    import dev_lever

    return dev_lever.dev_scenarios(argparse.Namespace(dev=None, dev_count=args.dev_count), params)


def policy(spec: str, params):
    from pidt import adapt, closed_loop, runs
    from pidt.train import restore_model

    folder, _, seed = spec.rpartition(":")
    if not folder or not seed.isdigit():
        raise SystemExit(f"stop_overshoot: model {spec!r}: expected DIR:SEED")
    seed = int(seed)
    if "stage_two" in folder:
        p = adapt.stage_two_params(params, seed)
    else:
        p = runs.stage_one_params(params, "bc" if "bc" in Path(folder).name else "dt", seed)
    net = restore_model(Path(folder) / f"seed-{seed}" / "checkpoints", p)
    target = closed_loop.resolve_target_return(p.policy.target_return, Path("data/expert/manifest.json"))
    return closed_loop.dt_policy(net, p, target_return=target, precision=params.evaluate.precision)


def stop_offsets(parsed, res_xy, init_steps: int = 11) -> np.ndarray:
    """Signed distance (m) past the logged stop at the last step, for the standing logs."""
    out = []
    for p, xy in zip(parsed, res_xy):
        log = p.scenario.log_trajectory
        sdc = int(np.argmax(np.asarray(p.scenario.object_metadata.is_sdc)))
        valid = np.asarray(log.valid[sdc])
        last = valid.shape[0] - 1
        if not valid[last] or np.hypot(log.vel_x[sdc, last], log.vel_y[sdc, last]) >= STANDING_MPS:
            continue
        yaw = float(log.yaw[sdc, last])
        dx, dy = xy[-1, 0] - float(log.x[sdc, last]), xy[-1, 1] - float(log.y[sdc, last])
        out.append(dx * np.cos(yaw) + dy * np.sin(yaw))
    return np.asarray(out, float)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", metavar="DIR:SEED")
    ap.add_argument("--dev-count", type=int, default=64, help="scenarios (dev range, or the first of --scenarios)")
    ap.add_argument("--scenarios", help="a scenario store (e.g. data/scenarios/validation) instead of dev")
    args = ap.parse_args(argv)

    from pidt import evaluate as E
    from pidt.config import load_params

    params = load_params("params.yaml")
    parsed = scenarios(args, params)
    out = {}
    for spec in args.models:
        builder, weights = policy(spec, params)
        res = E.evaluate_scenarios(builder, weights, parsed, others="playback", keep_paths=True)
        past = stop_offsets(parsed, res["sdc_xy"])
        row = {"count": int(past.size), "mean_m": round(float(past.mean()), 2) if past.size else None,
               "median_m": round(float(np.median(past)), 2) if past.size else None,
               "share_past_1m": round(float(np.mean(past > 1.0)), 3) if past.size else None,
               "share_past_2m": round(float(np.mean(past > 2.0)), 3) if past.size else None}
        print(f"{spec}: {row}", flush=True)
        out[spec] = row
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
