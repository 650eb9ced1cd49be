"""Extract: WOMD tf.Example files -> data/scenarios/{train,validation}/*.array_record + manifest.json.

Keeps a deterministic `extract.train_fraction` subset of the training files
(by a hash of the scenario id) and all validation scenarios; held-out
training-split scenarios (outside the subset) go to data/scenarios/monitor
(the training curves) and data/scenarios/explore (stage two's explorations
with adapt.explore_pool held_out).
"""

from pathlib import Path

from pidt import extract
from pidt.io import atomic_dir, write_json
from pidt.stage import stage_main

OUT = Path("data/scenarios")


def run(params, args):
    d, e = params.data, params.extract
    manifest = {"record_layout": extract.record_layout(), "splits": {}}
    with atomic_dir(OUT) as tmp:
        for split, patterns, fraction in (("train", d.womd.train, e.train_fraction),
                                          ("validation", d.womd.validation, 1.0)):
            try:
                manifest["splits"][split] = extract.extract_split(
                    patterns, tmp / split, fraction, workers=e.workers,
                    max_num_rg_points=d.max_num_rg_points, on_error=d.on_error, desc=f"extract {split}")
            except FileNotFoundError as exc:
                raise SystemExit(f"data.womd.{split}: {exc}") from None
        if e.monitor_scenarios:
            # Held-out training-split scenarios (outside the training subset)
            # for the closed-loop curves logged during training.
            manifest["splits"]["monitor"] = extract.extract_monitor(
                d.womd.train, tmp / "monitor", e.train_fraction, e.monitor_scenarios,
                max_num_rg_points=d.max_num_rg_points, on_error=d.on_error)
        if e.explore_scenarios:
            # Where stage two's explorations drive with adapt.explore_pool held_out.
            manifest["splits"]["explore"] = extract.extract_explore(
                d.womd.train, tmp / "explore", e.train_fraction, e.explore_scenarios,
                manifest["splits"].get("monitor", {}).get("scenario_ids", ()),
                max_num_rg_points=d.max_num_rg_points, on_error=d.on_error)
        write_json(tmp / "manifest.json", manifest)
    for split, m in manifest["splits"].items():
        print(f"{split}: {m['num_scenarios']} scenarios from {m['num_files']} files "
              f"({m['num_records_read']} records, {m['num_skipped']} skipped)")


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
