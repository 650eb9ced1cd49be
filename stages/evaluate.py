"""Evaluate: every policy closed loop on every validation scenario, against IDM and log-playback agents.

Writes metrics/eval_idm.json and metrics/eval_playback.json (DVC metrics),
reports/per_scenario.csv, reports/benchmark.md and reports/worst/ (PNG + GIF
of the worst scenarios of the stage-two policy).

Transfer: `python stages/evaluate.py --womd '../shared/data/womd/*.tfrecord'`
scores the same trained models on other WOMD tf.Example files (e.g. real
scenarios): transfer/benchmark.md and transfer/per_scenario.csv (--out),
metrics/transfer/eval_*.json. reports/ is this stage's DVC output, so the
transfer report lives beside it; the pipeline's own outputs are untouched.
With --womd, `--policies pidt,constant_velocity` scores only those policies.
"""

import tempfile
from pathlib import Path

from pidt import pipeline_eval
from pidt.stage import stage_main


def add_arguments(parser):
    parser.add_argument("--womd", metavar="GLOB",
                        help="evaluate on these WOMD tf.Example files instead of data/scenarios/validation")
    parser.add_argument("--out", type=Path, default=Path("transfer"),
                        help="with --womd: folder for its report (default transfer; metrics go to metrics/transfer)")
    parser.add_argument("--policies", metavar="NAMES",
                        help="with --womd: only these policies, comma-separated (e.g. pidt,constant_velocity; "
                             "default every policy of the run)")


def run(params, args):
    if args.policies and not args.womd:  # the stage's own metrics hold every policy
        raise SystemExit("--policies needs --womd (the pipeline's evaluation scores every policy)")
    if not args.womd:
        pipeline_eval.run_evaluation(params, Path("data/scenarios/validation"), Path("models"),
                                     Path("metrics"), Path("reports"))
        return
    from pidt import extract

    names = None
    if args.policies is not None:  # checked before the extraction, which takes a while
        try:
            names = pipeline_eval.chosen_names(params, [n.strip() for n in args.policies.split(",") if n.strip()])
        except pipeline_eval.UnknownPolicy as exc:
            raise SystemExit(f"--policies: {exc}") from None
    with tempfile.TemporaryDirectory() as tmp:
        scenarios = Path(tmp) / "scenarios"
        try:
            extract.extract_split(args.womd, scenarios, 1.0, workers=params.extract.workers,
                                  max_num_rg_points=params.data.max_num_rg_points, on_error=params.data.on_error,
                                  desc="extract --womd")
        except FileNotFoundError as exc:
            raise SystemExit(f"--womd: {exc}") from None
        pipeline_eval.run_evaluation(params, scenarios, Path("models"), Path("metrics") / args.out.name, args.out,
                                     source=args.womd, names=names)


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run, add_arguments=add_arguments))
