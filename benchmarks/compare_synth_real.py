"""Compares synthetic scenarios with real WOMD ones: a markdown table, then JSON.

    python benchmarks/compare_synth_real.py
    python benchmarks/compare_synth_real.py --real '/data/womd/*.tfrecord' \
        --synth 'data/synth/validation/*.tfrecord'

Defaults: the real scenarios in ../shared/data/womd beside the checkout, and
the default validation split (params.yaml's `synth` section: num_validation,
seed) generated in memory, so the table always describes the current
generator.  Each row is defined in pidt.womd.synth.stats: shares as shares,
the others as median (p10-p90) over scenarios.  The "accepted" column is
issue 14's bar: a share within 0.10 of the real one (the > 45 degree turn
share also inside 0.25-0.40), a median inside the real p25-p75.

Last line: {"rows": {name: {"real": {...}, "synthetic": {...}}}, "accepted": {name: bool}}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pidt.womd import parse_example, read_scenarios, synth
from pidt.womd.synth import stats

REPO = Path(__file__).resolve().parent.parent
DEFAULT_REAL = REPO.parent / "shared" / "data" / "womd" / "*.tfrecord"


def synthetic_default():
    """Parsed scenarios of the default validation split, generated in memory."""
    from pidt.config import Params, load_params

    params = REPO / "params.yaml"
    p = load_params(params).synth if params.exists() else Params().synth
    for k, i in enumerate(synth.split_indices("validation", p.num_validation)):
        yield parse_example(synth.generate(p.seed, i), f"synth:{p.seed}:{i}", k)


def _fmt(x: float) -> str:
    if abs(x) >= 1000:
        return f"{x / 1000:.1f}k"
    if abs(x) >= 10:
        return f"{x:.0f}"
    if abs(x) >= 1:
        return f"{x:.1f}"
    return f"{x:.3f}"


def cell(row: dict) -> str:
    if "share" in row:
        return f"{row['share']:.2f}"
    return f"{_fmt(row['median'])} ({_fmt(row['p10'])}-{_fmt(row['p90'])})"


def bar(name: str, real: dict) -> str:
    if "share" in real:
        lo, hi = real["share"] - 0.10, real["share"] + 0.10
        if "45 deg" in name:
            lo, hi = max(lo, 0.25), min(hi, 0.40)
        return f"share in {max(lo, 0.0):.2f}-{min(hi, 1.0):.2f}"
    return f"median in {_fmt(real['p25'])}-{_fmt(real['p75'])}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--real", default=str(DEFAULT_REAL),
                        help="glob of real WOMD tf.Example files (default: %(default)s)")
    parser.add_argument("--synth", default=None,
                        help="glob of synthetic files (default: the default validation split, "
                             "generated in memory)")
    args = parser.parse_args(argv)
    try:
        real_scenarios = read_scenarios(args.real)
        real = stats.summarize([stats.scenario_stats(p.scenario) for p in real_scenarios])
        syn_scenarios = read_scenarios(args.synth) if args.synth else synthetic_default()
        syn = stats.summarize([stats.scenario_stats(p.scenario) for p in syn_scenarios])
    except FileNotFoundError as e:
        print(f"compare_synth_real: {e}", file=sys.stderr)
        return 2
    n_real = next(iter(real.values()))["n"]
    n_syn = next(iter(syn.values()))["n"]
    accepted = {name: stats.accepted(name, real[name], syn[name]) for name in real}
    print(f"| statistic (per scenario; median (p10-p90)) | real WOMD ({n_real}) | "
          f"synthetic ({n_syn}) | accepted if | ok |")
    print("|---|---|---|---|---|")
    for name in real:
        print(f"| {name} | {cell(real[name])} | {cell(syn[name])} | {bar(name, real[name])} | "
              f"{'yes' if accepted[name] else 'NO'} |")
    print(json.dumps({"rows": {name: {"real": real[name], "synthetic": syn[name]} for name in real},
                      "accepted": accepted}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
