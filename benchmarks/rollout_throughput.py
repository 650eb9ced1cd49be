"""Expert-rollout throughput: scenarios per second of the rollout stage's work.

    python benchmarks/rollout_throughput.py --files '../shared/data/womd/*.tfrecord'

Per batch of --batch-size scenarios: reset, the 80-step closed-loop expert
rollout (others: --others), SDC metrics and rewards, return-to-go,
observations at every step and the PHNN targets — one jit(vmap) call —
then encoding every episode into its record (zstd compression included, as
the stage writes).  Reading/parsing the input is excluded (see
extract_throughput.py).  Compilation is excluded; best of --repeats passes
over the files.  Last line: JSON.
"""

import argparse
import json
import time

from pidt import episodes, expert
from pidt.config import Params
from pidt.records import ARRAY_RECORD_OPTIONS
from pidt.womd import read_scenarios, stack_scenarios


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", default="../shared/data/womd/*.tfrecord")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--others", default="playback", choices=["playback", "idm"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import dataclasses

    base = Params()
    params = dataclasses.replace(base, rollout=dataclasses.replace(base.rollout, batch_size=args.batch_size,
                                                                    others=args.others))
    parsed = list(read_scenarios(args.files, 20000))
    b = args.batch_size
    batches = [parsed[i:i + b] for i in range(0, len(parsed) - b + 1, b)]  # full batches only
    stacked = [stack_scenarios([p.scenario for p in batch]) for batch in batches]
    from array_record.python.array_record_module import ArrayRecordWriter
    import tempfile, os

    def one_pass():
        with tempfile.TemporaryDirectory() as tmp:
            w = ArrayRecordWriter(os.path.join(tmp, "x.array_record"), ARRAY_RECORD_OPTIONS)
            for batch, sc in zip(batches, stacked):
                out = expert.expert_episodes(sc, params)
                for p, ep in zip(batch, episodes.split_batch(out, len(batch))):
                    w.write(episodes.encode_episode(ep, p.scenario_id))
            w.close()

    t = time.perf_counter()
    one_pass()  # compiles (one shape per edge-table size)
    first = time.perf_counter() - t
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        one_pass()
        times.append(time.perf_counter() - t)
    n = len(batches) * b
    rate = n / min(times)
    print(f"scenarios: {n} in {len(batches)} batches of {b}, others {args.others}; first pass (compile) {first:.1f} s")
    print(f"expert rollout + episode encoding: {rate:.1f} scenarios/s ({min(times) / n * 1e3:.1f} ms each)")
    print(json.dumps({"scenarios_per_s": round(rate, 2)}))


if __name__ == "__main__":
    main()
