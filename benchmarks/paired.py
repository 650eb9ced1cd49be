"""Paired differences between policies on the same scenarios, from per-scenario rows.

    python benchmarks/paired.py reports/per_scenario.csv                  # the report's pairs
    python benchmarks/paired.py .dev_lever/bc0/per_scenario-128.csv .dev_lever/dt0/per_scenario-128.csv \
        --pairs bc0:dt0                                                    # two dev_lever rows
    python benchmarks/paired.py .dev_lever/{pidt0,c5}/per_scenario-1024.csv --pairs c5:pidt0 \
        --scenarios 256:1024                                               # scenarios 256..1023 only
    python benchmarks/paired.py .dev_lever/{ho,dt0}/per_scenario-1024.csv .dev_lever/{ho,dt0b}/per_scenario-1024-from-1024.csv \
        --rename dt0b:dt0 --pairs dt0:ho                                   # both dev ranges as one set

Reads one or more per-scenario CSVs (the evaluate stage's reports/per_scenario.csv, a
dev_lever row's .dev_lever/<tag>/per_scenario-<count>.csv, where the policy is the tag) and
gives, for each pair a:b, the difference of a's and b's rates on the same scenarios with
its 95 % percentile-bootstrap interval over scenarios (pidt.stats.paired, the same numbers
as benchmark.md's section). Without --pairs: the report's pairs (BC - DT, DT - PiDT,
BC - PiDT, constant velocity - PiDT, PiDT - log expert) that the rows hold. --rename
OLD:NEW counts policy OLD's rows as NEW's (a row's files of two dev ranges, scored under two
tags, joined). Each policy of the pairs also gets its rate per seed and their mean +- std
(population std, as the evaluate stage's).

Last line: {"metric", "pairs": [{"a", "b", "others", "mean", "low", "high", "discordant",
"num_scenarios", "excludes_zero"}], "policies": [{"policy", "others", "mean", "std", "per_seed"}]}.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path


def scenario_range(rows: list[dict], spec: str) -> list[dict]:
    """The rows of the scenarios at positions LO..HI-1 (`spec` "LO:HI"), in the
    order the rows first name them."""
    lo, _, hi = spec.partition(":")
    if not (lo.isdigit() and hi.isdigit() and int(lo) < int(hi)):
        raise SystemExit(f"paired: --scenarios {spec!r}: expected LO:HI with LO < HI")
    chosen = set(list(dict.fromkeys(r["scenario_id"] for r in rows))[int(lo):int(hi)])
    if not chosen:
        raise SystemExit(f"paired: --scenarios {spec!r}: the rows hold fewer scenarios")
    return [r for r in rows if r["scenario_id"] in chosen]


def seed_rates(rows: list[dict], policy: str, others: str, metric: str) -> dict:
    """`policy`'s rate of `metric` (%) vs `others` per seed over its scenarios, with mean and std."""
    import numpy as np

    from pidt.evaluate import mean_std

    seeds = list(dict.fromkeys(r["seed"] for r in rows if r["policy"] == policy and r["others"] == others))
    per_seed = [100.0 * float(np.mean([float(r[metric]) for r in rows
                                       if r["policy"] == policy and r["others"] == others and r["seed"] == s]))
                for s in seeds]
    ms = mean_std([{"rate": x} for x in per_seed])["rate"]
    return {"policy": policy, "others": others, "mean": round(ms["mean"], 2), "std": round(ms["std"], 2),
            "per_seed": [round(x, 2) for x in per_seed]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", nargs="+", type=Path, help="per-scenario CSV files")
    ap.add_argument("--pairs", help="a:b[,c:d...] policy names (default: the report's pairs)")
    ap.add_argument("--others", default="idm,playback", help="agent kinds (default idm,playback)")
    ap.add_argument("--metric", default="failure")
    ap.add_argument("--scenarios", help="LO:HI: only the scenarios at positions LO..HI-1, in the order the "
                                        "rows first name them (e.g. the dev scenarios past those a lever was chosen on)")
    ap.add_argument("--rename", help="OLD:NEW[,...]: policy OLD's rows count as NEW's (e.g. a second dev range's tag)")
    args = ap.parse_args(argv)

    from pidt import report
    from pidt.stats import paired_from_rows

    rows = []
    for path in args.rows:
        if not path.is_file():
            raise SystemExit(f"paired: {path}: no such file")
        with path.open() as f:
            got = list(csv.DictReader(f))
        if got and args.metric not in got[0]:
            raise SystemExit(f"paired: {path}: no column {args.metric!r}")
        rows += got
    if args.rename:
        rename = dict(tuple(p.split(":", 1)) for p in args.rename.split(",") if ":" in p)
        if len(rename) != len(args.rename.split(",")):
            raise SystemExit(f"paired: --rename {args.rename!r}: expected OLD:NEW[,...]")
        rows = [{**r, "policy": rename.get(r["policy"], r["policy"])} for r in rows]
    if args.scenarios:
        rows = scenario_range(rows, args.scenarios)
    pairs = (tuple(p.split(":", 1)) for p in args.pairs.split(",")) if args.pairs else report.PAIRED_ROWS
    pairs = [tuple(p) for p in pairs]
    if any(len(p) != 2 or not all(p) for p in pairs):
        raise SystemExit(f"paired: --pairs {args.pairs!r}: expected a:b[,c:d...]")
    known = {r["policy"] for r in rows}
    if args.pairs and (missing := sorted({x for p in pairs for x in p} - known)):
        raise SystemExit(f"paired: no rows of policy {', '.join(missing)} (the rows hold {', '.join(sorted(known))})")
    out = []
    for others in args.others.split(","):
        try:
            diffs = paired_from_rows(rows, pairs, others, args.metric)
        except ValueError as exc:  # rows of different scenario sets
            raise SystemExit(f"paired: {exc}") from None
        for d in diffs:
            print(f"{d.a} - {d.b} vs {others}: {d.mean:+.2f} pp [{d.low:+.2f}, {d.high:+.2f}], "
                  f"{d.discordant} of {d.num_scenarios} scenarios differ")
            out.append({"a": d.a, "b": d.b, "others": others, "mean": round(d.mean, 2), "low": round(d.low, 2),
                        "high": round(d.high, 2), "discordant": d.discordant, "num_scenarios": d.num_scenarios,
                        "excludes_zero": d.excludes_zero})
    named = list(dict.fromkeys(x for p in pairs for x in p if x in known))
    per_policy = [seed_rates(rows, name, others, args.metric) for others in args.others.split(",") for name in named]
    for r in per_policy:
        print(f"{r['policy']} vs {r['others']}: {r['mean']:.2f} +- {r['std']:.2f} "
              f"({', '.join(f'{x:.2f}' for x in r['per_seed'])})")
    print(json.dumps({"metric": args.metric, "pairs": out, "policies": per_policy}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
