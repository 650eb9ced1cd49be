"""The field metrics on real WOMD scenarios: a plausibility check.

    python benchmarks/field_metrics_real.py [--womd ../shared/data/womd] [--batch-size 8]

Runs the log expert and constant velocity closed loop (80 steps) against IDM
and against log-playback agents on every record of --womd/*.tfrecord, with
the field metrics (pidt.fieldmetrics defaults), and prints a markdown table
of scenario means (rates and shares in %, min TTC in s), the intention class
counts, and how many scenarios have route paths (public WOMD v1.2 has none:
route progress is then along the logged SDC path, and Waymax's route metrics
are not defined).  What to expect: the log expert near 100 % route progress
and arrival, no red-light running, no at-fault collision, full direction
compliance; constant velocity far worse in turns.  Last line: JSON.
"""

import argparse
import json
import os
import time

COLUMNS = (("route_progress", "progress %"), ("arrival_mean", "mAR"), ("arrival_95", "AR95"),
           ("offroad", "off-road"), ("collision", "collision"), ("at_fault_collision", "at-fault"),
           ("red_light", "red light"), ("min_ttc", "min TTC s"), ("ttc_violation", "TTC<0.95 s"),
           ("comfort_violation", "comfort viol."), ("direction_compliance", "direction"),
           ("making_progress", "making progress"), ("score", "score"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--womd", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "womd"))
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--max-rg-points", type=int, default=20000)
    args = ap.parse_args()

    import numpy as np

    from pidt import evaluate as E
    from pidt.config import FieldMetrics
    from pidt.fieldmetrics import CLASSES
    from pidt.fieldmetrics.evaluation import field_fn
    from pidt.womd import read_scenarios

    parsed = list(read_scenarios(os.path.join(args.womd, "*.tfrecord"), args.max_rg_points))
    if not parsed:
        raise SystemExit(f"field_metrics_real: no records in {args.womd}/*.tfrecord")
    out = {"num_scenarios": len(parsed), "route_paths": sum(p.scenario.sdc_paths is not None for p in parsed),
           "load_start": os.getloadavg()[0], "results": {}}
    t0 = time.perf_counter()
    per_class = None
    for name, builder in (("log_expert", E.log_expert), ("constant_velocity", E.constant_velocity)):
        for others in ("idm", "playback"):
            per = E.evaluate_scenarios(builder, None, parsed, others=others, batch_size=args.batch_size,
                                       field_fn=field_fn(FieldMetrics(), 11))
            agg = E.aggregate(per)
            out["results"][f"{name}/{others}"] = {k: round(v, 3) for k, v in agg.items()}
            if per_class is None:
                cls = np.asarray(per["intention"])
                per_class = {c: int((cls == k).sum()) for k, c in enumerate(CLASSES)}
    out["intention_counts"] = per_class
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["load_end"] = os.getloadavg()[0]

    print(f"{out['num_scenarios']} scenarios from {args.womd}; with route paths: {out['route_paths']}; "
          f"intention classes: {per_class}")
    print("| policy / others | " + " | ".join(label for _, label in COLUMNS) + " |")
    print("|---|" + "---:|" * len(COLUMNS))
    for key, agg in out["results"].items():
        cells = [f"{agg[k]:.2f}" if k == "min_ttc" else f"{agg[k]:.1f}" for k, _ in COLUMNS]
        print(f"| {key} | " + " | ".join(cells) + " |")
    print(f"({out['wall_s']} s; load {out['load_start']:.1f} -> {out['load_end']:.1f})")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
