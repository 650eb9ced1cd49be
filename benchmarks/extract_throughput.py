"""Extract throughput against raw read+parse of the same files.

    python benchmarks/extract_throughput.py --files '../shared/data/womd/*.tfrecord'

raw: pidt.womd.read_scenarios over every file in this process (the reader's
own rate); extract: pidt.extract.extract_split of every scenario
(--fraction 1.0 by default, so both do the same parsing) into a temporary
directory, including encoding, zstd compression and shard writing, with
--workers processes.  Best of --repeats.  Last line: JSON.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from pidt import extract
from pidt.womd import expand_paths, read_scenarios


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", default="../shared/data/womd/*.tfrecord")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fraction", type=float, default=1.0)
    ap.add_argument("--max-rg-points", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    files = expand_paths(args.files)

    raw, ext, n_raw, n_ext = [], [], 0, 0
    for _ in range(args.repeats):
        t = time.perf_counter()
        n_raw = sum(1 for _ in read_scenarios(files, args.max_rg_points))
        raw.append(time.perf_counter() - t)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            m = extract.extract_split(files, Path(tmp) / "out", args.fraction, workers=args.workers,
                                      max_num_rg_points=args.max_rg_points)
            ext.append(time.perf_counter() - t)
            n_ext = m["num_scenarios"]
    raw_rate, ext_rate = n_raw / min(raw), n_ext / min(ext)
    print(f"files: {len(files)}  scenarios: {n_raw}  extracted: {n_ext}  workers: {args.workers}")
    print(f"raw read+parse: {raw_rate:.1f} scenarios/s   extract: {ext_rate:.1f} scenarios/s "
          f"({100 * ext_rate / raw_rate:.0f}% of raw)")
    print(json.dumps({"extract_scenarios_per_s": round(ext_rate, 2), "raw_parse_scenarios_per_s": round(raw_rate, 2)}))


if __name__ == "__main__":
    main()
