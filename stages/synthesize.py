"""Synthesize: procedurally generated WOMD-format scenarios -> data/synth/{train,validation}/*.tfrecord.

Urban maps dense with junctions (4-way, T, skewed, offset, multi-lane;
signals, all-way and two-way stops), SDCs that turn at a junction in about a
third of the scenarios and stop at red lights, stop signs and queues in about
a sixth, IDM traffic, parked cars, pedestrians and cyclists, written as
tf.Example records with every key of the real WOMD files
(pidt.womd.synth, docs/data.md).  Same `synth` parameters -> byte-identical
files; train and validation use disjoint generator seeds.
"""

from pathlib import Path

from tqdm import tqdm

from pidt.io import atomic_dir
from pidt.stage import stage_main
from pidt.womd import synth

OUT = Path("data/synth")


def run(params, args):
    p = params.synth
    counts = {"train": p.num_train, "validation": p.num_validation}
    if p.num_dev:
        counts["dev"] = p.num_dev
    written = {}
    with atomic_dir(OUT) as tmp, tqdm(total=sum(counts.values()), desc="synthesize",
                                      unit="scenario") as bar:
        for split, count in counts.items():
            (tmp / split).mkdir()
            written[split] = synth.write_split(tmp / split, split, count,
                                               p.scenarios_per_file, p.seed, bar, workers=p.workers)
    for split, files in written.items():
        print(f"{split}: {counts[split]} scenarios in {len(files)} files under {OUT / split}")


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
