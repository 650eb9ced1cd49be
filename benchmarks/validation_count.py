"""The pipeline's learned policies on more validation scenarios than the default's 64: does the count resolve the ordering?

    python benchmarks/validation_count.py --count 256     # in a repository after `dvc repro`

Issue 15 asks for the failure ordering BC > DT > PiDT vs IDM with each gap larger than the
larger seed std of the pair, on as many validation scenarios as that needs. This scores the
pipeline's own models (models/stage_one/{bc,dt}, models/stage_two; nothing is trained) and the
two references, closed loop against IDM and log playback, on the first --count scenarios of the
synthetic generator's validation range (the first 64 are the pipeline's own validation split:
the same generator seed, the same indices), through the evaluate stage's own code
(pidt.pipeline_eval.run_evaluation). Validation only reports: nothing here chooses a lever.

The scenarios and the full report (benchmark.md, per_scenario.csv, eval_*.json) go to --out
(default .validation_count/<count>-seed<synth.seed>-rg<data.max_num_rg_points>/, kept for the
next call). Only for the synthetic default (data.womd.validation the generator's files): real
WOMD has its own count.

--models DIR scores another run's models in the same layout (DIR/stage_one/{bc,dt}/seed-N,
DIR/stage_two/seed-N, e.g. a folder of links to a dev_lever row's stage two) on the same
scenarios; its report goes to --out/models-<DIR's name>/.

Last line: {"count", "seeds", "idm": {policy: {metric: {"mean", "std"}}}, "playback": ...,
"ordering": {"bc>dt": {"gap", "larger_std", "resolved", "interval_95", "discordant",
"interval_excludes_0"}, "dt>pidt": ...}, "wall_s"}.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path

POLICIES = ("log_expert", "constant_velocity", "bc", "dt", "pidt")
METRICS = ("offroad", "collision", "failure")
SYNTH_VALIDATION = "data/synth/validation/*.tfrecord"


def ordering(res: dict, per_scenario: Path) -> dict:
    """Each adjacent pair of BC > DT > PiDT (failure vs IDM): the gap, the larger seed std,
    resolved (gap > std), and the paired scenario-bootstrap interval of the gap (pidt.stats)."""
    from pidt.stats import paired_from_rows

    with per_scenario.open() as f:
        diffs = {(d.a, d.b): d for d in paired_from_rows(csv.DictReader(f), (("bc", "dt"), ("dt", "pidt")), "idm")}
    out = {}
    for hi, lo in (("bc", "dt"), ("dt", "pidt")):
        a, b = res[hi]["failure"], res[lo]["failure"]
        gap, std, d = a["mean"] - b["mean"], max(a["std"], b["std"]), diffs[hi, lo]
        out[f"{hi}>{lo}"] = {"gap": round(gap, 2), "larger_std": round(std, 2), "resolved": bool(gap > std),
                             "interval_95": [round(d.low, 2), round(d.high, 2)], "discordant": d.discordant,
                             "interval_excludes_0": d.excludes_zero}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=256, help="validation scenarios, from the first")
    ap.add_argument("--out", type=Path, help="default .validation_count/<count>-seed<S>-rg<N>")
    ap.add_argument("--models", type=Path, default=Path("models"), help="the run's models (default: the pipeline's)")
    args = ap.parse_args(argv)

    from pidt import extract, pipeline_eval
    from pidt.config import load_params
    from pidt.womd.synth.records import write_split

    params = load_params("params.yaml")
    if params.data.womd.validation != SYNTH_VALIDATION:
        raise SystemExit(f"validation_count: data.womd.validation is {params.data.womd.validation!r}, not the "
                         f"synthetic generator's {SYNTH_VALIDATION!r}: more scenarios of it cannot be generated")
    if args.count < 1:
        raise SystemExit(f"validation_count: --count {args.count}: must be >= 1")
    if not (args.models / "stage_two").is_dir():
        raise SystemExit(f"validation_count: --models {args.models}: no stage_two/ there (run dvc repro first)")
    # The folder names what the scenarios depend on, so that another generator seed or
    # extraction setting never reuses scenarios generated under the old one.
    made_by = f"{args.count}-seed{params.synth.seed}-rg{params.data.max_num_rg_points}"
    out = args.out or Path(".validation_count") / made_by
    t0 = time.perf_counter()
    tf_dir, scenarios = out / "tfrecords", out / "scenarios"
    if not scenarios.exists():  # generated once per count (renamed into place when complete)
        shutil.rmtree(out, ignore_errors=True)
        tf_dir.mkdir(parents=True)
        s = params.synth
        write_split(tf_dir, "validation", args.count, s.scenarios_per_file, s.seed, workers=s.workers)
        tmp = out / "scenarios.tmp"
        extract.extract_split(str(tf_dir / "*.tfrecord"), tmp, 1.0, workers=params.extract.workers,
                              max_num_rg_points=params.data.max_num_rg_points, on_error=params.data.on_error,
                              desc="validation_count extract")
        tmp.rename(scenarios)
    # another run's report beside the pipeline's, never inside the scenarios' folders
    report = out if args.models == Path("models") else out / f"models-{args.models.resolve().name}"
    pols = pipeline_eval.policies(params, args.models, names=set(POLICIES))
    res = pipeline_eval.run_evaluation(params, scenarios, args.models, report / "metrics", report / "reports",
                                       pols=pols, source=f"the first {args.count} synthetic validation scenarios")
    summary = {kind: {name: {m: {k: round(v, 2) for k, v in res[kind][name][m].items()} for m in METRICS}
                      for name in POLICIES} for kind in res}
    for kind in summary:  # from the unrounded figures (rounding twice can move the last digit)
        for name in POLICIES:
            row = res[kind][name]
            print(f"{kind:8s} {name:18s}", " / ".join(f"{row[m]['mean']:.1f} ± {row[m]['std']:.1f}" for m in METRICS))
    order = ordering(summary["idm"], report / "reports" / "per_scenario.csv")
    print(json.dumps({"count": args.count, "models": str(args.models), "seeds": list(params.evaluate.seeds), **summary,
                      "ordering": order, "wall_s": round(time.perf_counter() - t0, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
