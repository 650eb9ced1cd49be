"""The extract stage: exact round trip, stable subset, deterministic shards."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from pidt import extract, records, scenario_store
from pidt.womd import read_scenarios
from pidt.womd.tfrecord import iter_records, write_records


def _assert_same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def stage_run(tmp_path_factory, womd_dir, repo_root):
    """Runs stages/extract.py on the real files (train fraction 0.2, 2 workers)."""
    work = tmp_path_factory.mktemp("extract")
    pattern = str(womd_dir / "*.tfrecord")
    (work / "params.yaml").write_text(
        f"data:\n  womd:\n    train: '{pattern}'\n    validation: '{pattern}'\n"
        "extract:\n  train_fraction: 0.2\n  workers: 2\n  explore_scenarios: 96\n")
    subprocess.run([sys.executable, str(repo_root / "stages" / "extract.py")], cwd=work, check=True,
                   capture_output=True)
    return work


def test_round_trip_equals_reader(stage_run, womd_dir):
    out = stage_run / "data" / "scenarios"
    from_shards = {p.scenario_id: p for p in scenario_store.read_scenario_dir(out / "validation")}
    from_reader = {p.scenario_id: p for p in read_scenarios(str(womd_dir / "*.tfrecord"), 20000)}
    assert from_shards.keys() == from_reader.keys() and len(from_reader) == 53
    for sid, parsed in from_reader.items():
        got = from_shards[sid]
        assert (got.source, got.index) == (parsed.source, parsed.index)
        _assert_same(got.scenario, parsed.scenario)


def test_manifest_and_subset(stage_run):
    manifest = json.loads((stage_run / "data" / "scenarios" / "manifest.json").read_text())
    train, val = manifest["splits"]["train"], manifest["splits"]["validation"]
    assert val["num_scenarios"] == 53 and val["num_skipped"] == 0
    assert train["scenario_ids"] == [s for s in val["scenario_ids"] if scenario_store.in_subset(s, 0.2)]
    assert 0 < train["num_scenarios"] < 53
    assert manifest["record_layout"]["version"] == scenario_store.SCENARIO_VERSION
    shards = sorted(p.name for p in (stage_run / "data" / "scenarios" / "train").iterdir())
    assert shards == sorted(s["shard"] for s in train["sources"] if s["shard"])
    # The monitor split: held-out training-split scenarios, none in the training subset,
    # taken from the first files until extract.monitor_scenarios (16) are found.
    monitor = manifest["splits"]["monitor"]
    assert monitor["num_scenarios"] >= 16 and not set(monitor["scenario_ids"]) & set(train["scenario_ids"])
    assert set(monitor["scenario_ids"]) < set(val["scenario_ids"])  # (both globs are the same files here)
    held_out = [s for s in val["scenario_ids"] if not scenario_store.in_subset(s, 0.2)]
    assert monitor["scenario_ids"] == held_out[:len(monitor["scenario_ids"])]
    # The explore split (extract.explore_scenarios 96, more than these files hold out):
    # every other held-out scenario, none of the monitor's.
    explore = manifest["splits"]["explore"]
    assert sorted(explore["scenario_ids"]) == sorted(set(held_out) - set(monitor["scenario_ids"]))


def test_monitor_without_held_out_scenarios_uses_training_ones(tmp_path, womd_dir):
    # train_fraction 1 holds nothing out: the monitor drives the first training
    # scenarios (from the first files, until `count` are found) instead of none.
    files = sorted(womd_dir.glob("*.tfrecord"))[:6]
    m = extract.extract_monitor([str(f) for f in files], tmp_path / "monitor", 1.0, 3)
    ids = [p.scenario_id for p in scenario_store.read_scenario_dir(tmp_path / "monitor")]
    assert m["num_scenarios"] == len(ids) >= 3 and ids == m["scenario_ids"]
    assert m["num_files"] < len(files)


def test_explore_pool_is_held_out_from_the_last_files_and_not_the_monitors(tmp_path, womd_dir):
    # extract.explore_scenarios: held-out scenarios like the monitor's, but from
    # the last files in sorted order and never one of the monitor's, so
    # stage two's explorations and the training curves share no scenario.
    files = [str(f) for f in sorted(womd_dir.glob("*.tfrecord"))[:12]]
    extract.extract_split(files, tmp_path / "all", 1.0)
    every = [s.scenario_id for s in scenario_store.read_scenario_dir(tmp_path / "all")]
    held_out = [s for s in every if not scenario_store.in_subset(s, 0.2)]
    monitor = extract.extract_monitor(files, tmp_path / "monitor", 0.2, 3)
    explore = extract.extract_explore(files, tmp_path / "explore", 0.2, 3, monitor["scenario_ids"])
    ids = [s.scenario_id for s in scenario_store.read_scenario_dir(tmp_path / "explore")]
    assert sorted(ids) == sorted(explore["scenario_ids"]) and len(ids) >= 3
    assert set(ids) <= set(held_out) and not set(ids) & set(monitor["scenario_ids"])
    last_first = held_out[::-1]
    assert set(ids) == set(last_first[:len(ids)])  # the last files' held-out scenarios
    # An excluded scenario is left out and the count is still reached.
    some = extract.extract_monitor(files, tmp_path / "explore2", 0.2, 2, from_end=True,
                                   exclude=frozenset(last_first[:1]))
    assert last_first[0] not in some["scenario_ids"] and len(some["scenario_ids"]) >= 2
    # train_fraction 1 holds nothing out: training scenarios, the monitor's allowed (as the monitor then drives).
    both = extract.extract_explore(files[-2:], tmp_path / "explore3", 1.0, 3, every)
    assert both["scenario_ids"] and set(both["scenario_ids"]) <= set(every)


def test_subset_is_stable_under_reordering_and_resharding(tmp_path, womd_dir):
    payloads = [p for f in sorted(womd_dir.glob("*.tfrecord"))[:12] for p in iter_records(f)]
    # Layout A: one file per record; layout B: the records reversed, in 3 files of 4.
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    for i, p in enumerate(payloads):
        write_records(a / f"{i:02d}.tfrecord", [p])
    rev = payloads[::-1]
    for j in range(3):
        write_records(b / f"part{j}.tfrecord", rev[4 * j:4 * j + 4])
    ma = extract.extract_split(str(a / "*.tfrecord"), tmp_path / "out_a", 0.5)
    mb = extract.extract_split(str(b / "*.tfrecord"), tmp_path / "out_b", 0.5, workers=2)
    assert sorted(ma["scenario_ids"]) == sorted(mb["scenario_ids"])
    assert 0 < ma["num_scenarios"] < 12


def test_rerun_gives_byte_identical_shards(tmp_path, womd_dir):
    files = sorted(womd_dir.glob("*.tfrecord"))[:4]
    outs = []
    for k in range(2):
        extract.extract_split([str(f) for f in files], tmp_path / f"run{k}", 1.0)
        outs.append({p.name: p.read_bytes() for p in sorted((tmp_path / f"run{k}").iterdir())})
    assert len(outs[0]) == 4 and outs[0] == outs[1]


def test_bad_records_are_skipped_and_reported(tmp_path, womd_dir):
    good = next(iter_records(sorted(womd_dir.glob("*.tfrecord"))[0]))
    write_records(tmp_path / "mixed.tfrecord", [good, b"not a tf.Example", good])
    with pytest.raises(Exception, match="record 1"):
        extract.extract_split(str(tmp_path / "mixed.tfrecord"), tmp_path / "o1", 1.0)
    m = extract.extract_split(str(tmp_path / "mixed.tfrecord"), tmp_path / "o2", 1.0, on_error="skip")
    assert m["num_scenarios"] == 2 and m["num_skipped"] == 1
    assert m["skipped"][0]["index"] == 1 and "mixed.tfrecord" in m["skipped"][0]["reason"]


def test_wrong_layout_version_is_named(tmp_path):
    blob = records.encode("scenario", 99, {"x": np.zeros(3, np.float32)})
    with pytest.raises(records.RecordLayoutError, match=r"shard-7: record 2.*v99"):
        scenario_store.decode_scenario(blob, "shard-7: record 2")


def test_missing_input_names_the_param(tmp_path, repo_root):
    (tmp_path / "params.yaml").write_text("data:\n  womd:\n    train: 'nowhere/*.tfrecord'\n")
    r = subprocess.run([sys.executable, str(repo_root / "stages" / "extract.py")], cwd=tmp_path,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "data.womd.train" in r.stderr and "nowhere" in r.stderr
    assert not (tmp_path / "data" / "scenarios").exists()
