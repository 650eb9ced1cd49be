"""One lever of docs/model.md's tables: stage one on the pipeline's training data, scored on the dev split.

    python benchmarks/dev_lever.py s1 --seeds 0,1,2 -S rollout.noise.speed=1.0
    python benchmarks/dev_lever.py q1 --row dqn_idm -S baselines.dqn.iterations_idm=16
    python benchmarks/dev_lever.py p1 --stage-two -S adapt.lr=3e-5

Run in a repository after `dvc repro` (it reads data/scenarios/train and data/expert).
Each -S key=value overrides params.yaml (dotted keys, YAML values). Where one touches
what the expert episodes hold (rollout.*, obs.*, reward.*, sim.*), the rollout stage's
work is redone into .dev_lever/expert-<hash>/ (kept for the next row with the same
overrides); otherwise data/expert is used as it is. Then, per seed, the stage-one
variant (model.variant, default dt) is trained into .dev_lever/<tag>/seed-N (resumed
like train_dt; the closed-loop monitor off unless -S train.monitor_every=N) and driven
closed loop, 80 steps, on the dev scenarios against IDM and log playback. With --row
ROW, the baseline row ROW (baselines.rows) is trained instead, by its own algorithm
(pidt.baselines, into .dev_lever/<tag>/models), and its greedy policy scored the same
way; --row random_bicycle_discrete (or random_bicycle) scores the uniform-random
reference of that action space, and --row log_expert (or constant_velocity) the
evaluate stage's one-seed reference (no network, nothing trained: the imitation
ceiling on the dev scenarios). With --stage-two, stage two (pidt.adapt) is run from the
pipeline's own stage-one DT (models/stage_one/dt/seed-N; --stage-one DIR: DIR/seed-N, e.g.
an earlier row's .dev_lever/<tag>) with the overrides, into .dev_lever/<tag>/seed-N, and
the stage-two policy is scored. With --pipeline-models
nothing is trained: the pipeline's own models (models/stage_one/<model.variant>, or
models/stage_two with --stage-two) are scored under the overrides, which then should
touch evaluation-only params (policy.*, e.g. -S policy.target_return=expert).

Dev scenarios: the first --dev-count (64) of the synthetic generator's dev range
(indices disjoint from train and validation), generated once into .dev_lever/dev/;
--dev-start N takes --dev-count of them from the N-th on instead (a second range, to
confirm on scenarios no lever was chosen on; its files are per_scenario-<count>-from-N.csv);
--dev GLOB scores WOMD tf.Example files instead. Never the validation split: the
levers are chosen here.

Each scenario's result goes to .dev_lever/<tag>/per_scenario-<count>.csv (policy = the tag),
which `benchmarks/paired.py` compares between rows on the same scenarios.

Last line: {"tag", "sets", "seeds", "idm": {metric: {"mean", "std", "per_seed"}}, "playback": ..., "train_s",
"per_scenario"}.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np
import yaml

from pidt.io import atomic_write

WORK = Path(".dev_lever")
DATA_KEYS = ("rollout", "obs", "reward", "sim")  # sections the expert episodes depend on
METRICS = ("offroad", "collision", "failure", "ade", "route_progress")


def apply_sets(raw: dict, sets: list[str]) -> dict:
    for item in sets:
        key, _, value = item.partition("=")
        if not _:
            raise SystemExit(f"dev_lever: -S {item!r}: expected key=value")
        node, parts = raw, key.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise SystemExit(f"dev_lever: -S {key}: no section {part!r} in params.yaml")
            node = node[part]
        if parts[-1] not in node:
            raise SystemExit(f"dev_lever: -S {key}: no parameter {parts[-1]!r} in params.yaml")
        node[parts[-1]] = yaml.safe_load(value)
    return raw


def dev_scenarios(args, params) -> list:
    from pidt import extract
    from pidt.scenario_store import read_scenario_dir
    from pidt.womd import synth

    pattern = args.dev
    if pattern is None:
        tf_dir = WORK / "dev" / f"synth-{args.dev_count}{dev_suffix(args)}"
        if not tf_dir.exists():
            tmp = tf_dir.with_suffix(".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            synth.write_split(tmp, "dev", args.dev_count, 8, params.synth.seed, first=args.dev_start)
            tmp.rename(tf_dir)
        pattern = str(tf_dir / "*.tfrecord")
    out = WORK / "dev" / ("scenarios-" + hashlib.sha256(pattern.encode()).hexdigest()[:12])
    if not out.exists():
        extract.extract_split(pattern, out, 1.0, workers=params.extract.workers,
                              max_num_rg_points=params.data.max_num_rg_points, on_error=params.data.on_error,
                              desc="dev_lever extract")
    return list(read_scenario_dir(out))


def dev_suffix(args) -> str:
    """'' for the dev range from its first scenario (the names the tables cite) and for --dev
    (main refuses it with --dev-start), else '-from-N'."""
    return f"-from-{args.dev_start}" if args.dev_start else ""


def expert_dir(params, sets: list[str]) -> Path:
    from pidt import expert

    data_sets = sorted(s for s in sets if s.split(".")[0] in DATA_KEYS)
    if not data_sets:
        return Path("data/expert")
    out = WORK / ("expert-" + hashlib.sha256("\n".join(data_sets).encode()).hexdigest()[:12])
    if not (out / "manifest.json").exists():
        tmp = out.with_suffix(".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        manifest = expert.run_expert_dataset(Path("data/scenarios/train"), tmp, params)
        (tmp / "manifest.json").write_text(json.dumps(manifest))
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tag")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("-S", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--dev", metavar="GLOB", help="score these WOMD tf.Example files instead of synthetic dev")
    ap.add_argument("--dev-count", type=int, default=64)
    ap.add_argument("--dev-start", type=int, default=0,
                    help="the dev range from this scenario on (e.g. 1024: a second range to confirm a lever)")
    ap.add_argument("--row", help="a baseline row of baselines.rows (or a random reference) instead of stage one")
    ap.add_argument("--stage-two", action="store_true", help="stage two from models/stage_one/dt instead of stage one")
    ap.add_argument("--stage-one", metavar="DIR", default="models/stage_one/dt",
                    help="with --stage-two: the stage-one DT runs (DIR/seed-N) it starts from, e.g. .dev_lever/d0")
    ap.add_argument("--pipeline-models", action="store_true",
                    help="score the pipeline's own models (models/...) under the overrides; train nothing")
    args = ap.parse_args(argv)
    if args.dev and args.dev_start:
        raise SystemExit("dev_lever: --dev-start picks synthetic dev scenarios; --dev scores files as given")

    from pidt import evaluate as E
    from pidt.baselines.rows import RANDOM_REFERENCES, ROWS
    from pidt.pipeline_eval import REFERENCES

    if args.row and args.row not in (*ROWS, *RANDOM_REFERENCES, *REFERENCES):
        raise SystemExit(f"dev_lever: --row {args.row}: not a row "
                         f"({', '.join([*ROWS, *RANDOM_REFERENCES, *REFERENCES])})")
    from pidt.config import Params, from_dict

    raw = yaml.safe_load(Path("params.yaml").read_text())
    raw["train"]["monitor_every"] = 0  # -S train.monitor_every=N turns the monitor back on
    params = from_dict(Params, apply_sets(raw, args.sets))
    seeds = [int(s) for s in args.seeds.split(",")]
    dev = dev_scenarios(args, params)
    edir = expert_dir(params, args.sets)
    variant = params.model.variant
    per_seed = {"idm": [], "playback": []}
    train_s = []
    if args.pipeline_models and args.row:
        raise SystemExit("dev_lever: --pipeline-models scores stage one or (--stage-two) stage two, not --row")
    if args.row in REFERENCES:  # one seed: nothing is random
        seeds = [None]
    policies = (_pipeline_policies(params, variant, seeds, args.stage_two) if args.pipeline_models
                else _reference_policies(args.row) if args.row in REFERENCES
                else _baseline_policies(args.row, params, seeds, edir, args.tag) if args.row
                else _stage_two_policies(params, seeds, edir, args.tag, Path(args.stage_one)) if args.stage_two
                else _stage_one_policies(params, variant, seeds, edir, args.tag))
    scenario_rows = []  # per (seed, agents, scenario): what benchmarks/paired.py compares
    for seed, builder, weights, seconds in policies:
        train_s.append(seconds)
        for others in per_seed:
            r = E.evaluate_scenarios(builder, weights, dev, others=others)
            row = {k: v for k, v in E.aggregate(r).items() if k in METRICS}  # % and m, as evaluate reports
            per_seed[others].append(row)
            scenario_rows += [{"policy": args.tag, "seed": seed, "others": others, "scenario_id": s.scenario_id,
                               **{k: float(r[k][i]) for k in E.SCENARIO_KEYS if k in r}} for i, s in enumerate(dev)]
            print(f"{args.tag} seed {seed} vs {others}: " + ", ".join(f"{k} {v:.1f}" for k, v in row.items()),
                  flush=True)
    out = {"tag": args.tag, "sets": args.sets, "row": args.row, "stage_two": args.stage_two, "seeds": seeds, "num_dev": len(dev),
           "dev_start": args.dev_start, "train_s": train_s}
    for others, rows in per_seed.items():
        out[others] = {k: {"mean": round(v["mean"], 2), "std": round(v["std"], 2),
                           "per_seed": [round(r[k], 2) for r in rows]} for k, v in E.mean_std(rows).items()}
    rows_path = WORK / args.tag / f"per_scenario-{len(dev)}{dev_suffix(args)}.csv"
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(rows_path) as f:
        writer = csv.DictWriter(f, fieldnames=list(scenario_rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(scenario_rows)
    out["per_scenario"] = str(rows_path)
    print(json.dumps(out))
    return 0


def _stage_one_policies(params, variant, seeds, edir, tag):
    from pidt import closed_loop, runs
    from pidt.train import restore_model

    for seed in seeds:
        run_dir = WORK / tag / f"seed-{seed}"
        t0 = time.time()
        runs.train_stage_one(params, variant, seed, run_dir, WORK / tag / f"live-{seed}", expert_dir=edir)
        seconds = round(time.time() - t0, 1)
        p = runs.stage_one_params(params, variant, seed)
        net = restore_model(run_dir / "checkpoints", p)
        target = closed_loop.resolve_target_return(p.policy.target_return, edir / "manifest.json")
        builder, weights = closed_loop.dt_policy(net, p, target_return=target, precision=params.evaluate.precision)
        yield seed, builder, weights, seconds


def _pipeline_policies(params, variant, seeds, stage_two: bool):
    """The pipeline's own trained models, loaded as the evaluate stage loads them (under params)."""
    import dataclasses

    from pidt.pipeline_eval import policies

    name = "pidt" if stage_two else variant  # the evaluate stage's names: bc, dt, pidt
    params = dataclasses.replace(params, evaluate=dataclasses.replace(params.evaluate, seeds=list(seeds)))
    ((_, _, entries),) = policies(params, Path("models"), names={name})
    for seed, builder, weights in entries:
        yield seed, builder, weights, 0.0


def explore_dir(params) -> Path:
    """Stage two's held-out exploration scenarios (adapt.explore_pool held_out):
    data/scenarios/explore when the pipeline's extract wrote as many as
    extract.explore_scenarios asks, else extracted as the stage does into
    .dev_lever/explore-<count>/ (kept for the next row)."""
    from pidt import extract

    e = params.extract
    manifest = json.loads(Path("data/scenarios/manifest.json").read_text())
    if manifest["splits"].get("explore", {}).get("num_scenarios", 0) >= e.explore_scenarios:
        return Path("data/scenarios/explore")
    out = WORK / f"explore-{e.explore_scenarios}"
    if not out.exists():
        tmp = out.with_suffix(".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        extract.extract_explore(params.data.womd.train, tmp, e.train_fraction, e.explore_scenarios,
                                manifest["splits"].get("monitor", {}).get("scenario_ids", ()),
                                max_num_rg_points=params.data.max_num_rg_points, on_error=params.data.on_error)
        tmp.rename(out)
    return out


def _stage_two_policies(params, seeds, edir, tag, stage_one: Path):
    from pidt import adapt, closed_loop
    from pidt.train import restore_model

    pool = explore_dir(params) if params.adapt.explore_pool == "held_out" else adapt.EXPLORE_DIR
    for seed in seeds:
        run_dir = WORK / tag / f"seed-{seed}"
        t0 = time.time()
        adapt.run_adapt(params, seed, stage_one / f"seed-{seed}", run_dir, WORK / tag / f"live-{seed}",
                        expert_dir=edir, explore_dir=pool)
        seconds = round(time.time() - t0, 1)
        p = adapt.stage_two_params(params, seed)
        net = restore_model(run_dir / "checkpoints", p)
        target = closed_loop.resolve_target_return(p.policy.target_return, edir / "manifest.json")
        builder, weights = closed_loop.dt_policy(net, p, target_return=target, precision=params.evaluate.precision)
        yield seed, builder, weights, seconds


def _reference_policies(name):
    """The evaluate stage's reference `name` (log_expert, constant_velocity): one seed, no weights."""
    from pidt import evaluate as E

    yield None, getattr(E, name), None, 0.0


def _baseline_policies(row, params, seeds, edir, tag):
    import dataclasses

    from pidt.baselines.rows import RANDOM_REFERENCES
    from pidt.baselines.run import evaluation_policies, run_baselines

    random = row in RANDOM_REFERENCES
    params = dataclasses.replace(params, baselines=dataclasses.replace(params.baselines, rows=[] if random else [row]),
                                 evaluate=dataclasses.replace(params.evaluate, seeds=list(seeds)))
    models = WORK / tag / "models"
    t0 = time.time()
    if not random:
        run_baselines(params, models=models, live_root=models.parent / "live", expert_dir=edir)
    seconds = round((time.time() - t0) / len(seeds), 1)
    if random:  # the reference has no weights: its "weights" are the seed (pidt.baselines.policy)
        from pidt.baselines.policy import RandomPolicy
        from pidt.env import make_space

        space = make_space(RANDOM_REFERENCES[row][0], params.sim.dynamics, params.baselines.bins)
        for seed in seeds:
            yield seed, RandomPolicy(space), np.asarray(seed, np.int32), 0.0
        return
    for name, _, entries in evaluation_policies(params, models):
        if name == row:
            for seed, builder, weights in entries:
                yield seed, builder, weights, seconds


if __name__ == "__main__":
    raise SystemExit(main())
