"""Synthetic scenario generator throughput (pidt.womd.synth), one process.

    python benchmarks/synth_throughput.py [--count 200] [--split validation]

Generates `count` scenarios of the split (seed 0) to serialized records in
memory, as the synthesize stage does, and reports scenarios/s by wall clock
and by this process's CPU time, with the machine's load average (other
processes on a shared machine slow the wall-clock figure; the CPU figure
less so).  Target (issue 14): at least 20 scenarios/s.

Last line: {"scenarios": N, "per_s_wall": ..., "per_s_cpu": ..., "ms_per_scenario_cpu": ...,
"mb_per_record": ..., "load_1min": ..., "cpus": ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from pidt.womd import synth


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--split", default="validation", choices=("train", "validation"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.count < 1:
        parser.error("--count must be >= 1")
    indices = list(synth.split_indices(args.split, args.count))
    synth.generate(args.seed, indices[0])  # imports and first-call setup
    load = os.getloadavg()[0]
    wall, cpu = time.perf_counter(), time.process_time()
    size = sum(len(synth.generate(args.seed, i)) for i in indices)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    out = {"scenarios": args.count, "per_s_wall": round(args.count / wall, 1),
           "per_s_cpu": round(args.count / cpu, 1),
           "ms_per_scenario_cpu": round(1000 * cpu / args.count, 1),
           "mb_per_record": round(size / args.count / 1e6, 2),
           "load_1min": round(max(load, os.getloadavg()[0]), 2), "cpus": os.cpu_count()}
    print(f"{args.count} {args.split} scenarios: {out['per_s_wall']}/s wall, "
          f"{out['per_s_cpu']}/s CPU ({out['ms_per_scenario_cpu']} ms each), "
          f"{out['mb_per_record']} MB per record, load {out['load_1min']} on {out['cpus']} CPUs")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
