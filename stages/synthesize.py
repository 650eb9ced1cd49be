"""Synthesize: procedurally generated WOMD-format scenarios -> data/synth/{train,validation}/*.tfrecord.

Roads, junctions with traffic lights and merges, IDM traffic, pedestrians,
cyclists and parked cars, written as tf.Example records with every key of
the real WOMD files (pidt.womd.synth).  Same `synth` parameters ->
byte-identical files; train and validation use disjoint generator seeds.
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
    written = {}
    with atomic_dir(OUT) as tmp, tqdm(total=sum(counts.values()), desc="synthesize",
                                      unit="scenario") as bar:
        for split, count in counts.items():
            (tmp / split).mkdir()
            written[split] = synth.write_split(tmp / split, split, count,
                                               p.scenarios_per_file, p.seed, bar)
    for split, files in written.items():
        print(f"{split}: {counts[split]} scenarios in {len(files)} files under {OUT / split}")


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
