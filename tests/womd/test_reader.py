"""The WOMD reader: conventions on a real file and every error path."""

import numpy as np
import pytest
from tensorflow_datasets.proto import tf_example_pb2

from pidt import womd
from pidt.womd import features as F


def _payload(path):
    return next(womd.iter_records(path))


def _example(path):
    ex = tf_example_pb2.Example()
    ex.ParseFromString(_payload(path))
    return ex


def test_shapes_and_conventions(official_scenario):
    sc = official_scenario.scenario
    log = sc.log_trajectory
    assert official_scenario.scenario_id == "a3bb37c25ce56418"
    assert log.x.shape == (128, 91) and log.valid.dtype == bool
    assert sc.roadgraph_points.x.shape == (20000,)
    assert sc.log_traffic_light.state.shape == (16, 91)
    assert sc.object_metadata.is_sdc.sum() == 1
    assert np.all(log.yaw >= -np.pi) and np.all(log.yaw < np.pi)
    # Box sizes are the per-object mean over valid steps, constant in time.
    assert np.all(log.length == log.length[:, :1])
    valid_any = log.valid.any(axis=1)
    assert np.all(log.length[~valid_any] == -1)


def test_sizes_are_mean_over_valid_steps(official_file, official_scenario):
    ex = _example(official_file)
    raw = np.concatenate([
        np.asarray(ex.features.feature[f"state/{p}/length"].float_list.value).reshape(128, n)
        for p, n in F.PERIODS], axis=1)
    valid = official_scenario.scenario.log_trajectory.valid
    i = int(np.argmax(valid.sum(1)))
    assert official_scenario.scenario.log_trajectory.length[i, 0] == pytest.approx(
        raw[i][valid[i]].mean(), rel=1e-6)


def test_roadgraph_pad_and_trim(official_file):
    payload = _payload(official_file)
    padded = womd.parse_example(payload, max_num_rg_points=20500).scenario.roadgraph_points
    trimmed = womd.parse_example(payload, max_num_rg_points=100).scenario.roadgraph_points
    assert padded.x.shape == (20500,) and not padded.valid[20000:].any()
    assert np.all(padded.x[20000:] == -1)
    assert trimmed.x.shape == (100,)


def test_flipped_byte_is_a_crc_error(official_file, tmp_path):
    data = bytearray(official_file.read_bytes())
    data[5000] ^= 0x40
    bad = tmp_path / "flipped.tfrecord"
    bad.write_bytes(bytes(data))
    with pytest.raises(womd.RecordError, match=r"flipped.tfrecord: record 0: payload CRC"):
        list(womd.read_scenarios(bad))


def test_corrupt_length_is_a_header_error(official_file, tmp_path):
    data = bytearray(official_file.read_bytes())
    data[2] ^= 0x01
    bad = tmp_path / "header.tfrecord"
    bad.write_bytes(bytes(data))
    with pytest.raises(womd.RecordError, match="record 0: length CRC"):
        list(womd.read_scenarios(bad))


def test_truncated_file(official_file, tmp_path):
    bad = tmp_path / "short.tfrecord"
    payload = _payload(official_file)
    bad.write_bytes(womd.frame(payload) + womd.frame(payload)[:-100])
    with pytest.raises(womd.RecordError, match=r"short.tfrecord: record 1: truncated payload"):
        list(womd.read_scenarios(bad))


def _write_modified(official_file, tmp_path, mutate, name):
    ex = _example(official_file)
    mutate(ex)
    path = tmp_path / name
    womd.write_records(path, [ex.SerializeToString()])
    return path


def test_missing_key_is_named(official_file, tmp_path):
    path = _write_modified(official_file, tmp_path,
                           lambda ex: ex.features.feature.pop("state/future/velocity_x"),
                           "missing.tfrecord")
    with pytest.raises(womd.ScenarioFormatError,
                       match=r"missing.tfrecord: record 0: key 'state/future/velocity_x': missing"):
        list(womd.read_scenarios(path))


def test_wrong_length_is_named(official_file, tmp_path):
    def mutate(ex):
        ex.features.feature["state/past/x"].float_list.value.pop()

    path = _write_modified(official_file, tmp_path, mutate, "short_key.tfrecord")
    with pytest.raises(womd.ScenarioFormatError,
                       match=r"key 'state/past/x': has 1279 values, expected 1280"):
        list(womd.read_scenarios(path))


def test_nan_where_valid_is_named_and_nan_where_invalid_is_not(official_file, tmp_path):
    ex = _example(official_file)
    feats = ex.features.feature
    valid = np.asarray(feats["state/future/valid"].int64_list.value).reshape(128, 80)
    obj, step = (int(i) for i in np.argwhere(valid == 1)[0])
    obj_off, step_off = (int(i) for i in np.argwhere(valid == 0)[0])

    def poison(ex, i, t):
        ex.features.feature["state/future/y"].float_list.value[i * 80 + t] = float("nan")

    path = _write_modified(official_file, tmp_path, lambda ex: poison(ex, obj, step), "nan_valid.tfrecord")
    with pytest.raises(womd.ScenarioFormatError,
                       match=rf"nan_valid.tfrecord: record 0: key 'state/future/y': non-finite value nan "
                             rf"for object {obj} at step {step}, which is marked valid"):
        list(womd.read_scenarios(path))
    path = _write_modified(official_file, tmp_path, lambda ex: poison(ex, obj_off, step_off), "nan_off.tfrecord")
    assert np.isnan(next(womd.read_scenarios(path)).scenario.log_trajectory.y[obj_off, 10 + 1 + step_off])

    def poison_road(ex):
        rg_valid = np.asarray(ex.features.feature["roadgraph_samples/valid"].int64_list.value)
        ex.features.feature["roadgraph_samples/xyz"].float_list.value[3 * int(np.argmax(rg_valid))] = float("inf")

    path = _write_modified(official_file, tmp_path, poison_road, "inf_road.tfrecord")
    with pytest.raises(womd.ScenarioFormatError, match=r"key 'roadgraph_samples/xyz': non-finite value"):
        list(womd.read_scenarios(path))


def test_unknown_types_become_other(official_file, tmp_path):
    def mutate(ex):
        ex.features.feature["state/type"].float_list.value[0] = 9.0
        ex.features.feature["roadgraph_samples/type"].int64_list.value[0] = 20

    path = _write_modified(official_file, tmp_path, mutate, "types.tfrecord")
    sc = next(womd.read_scenarios(path)).scenario
    assert sc.object_metadata.object_types[0] == 4
    assert sc.roadgraph_points.types[0] == -1


def test_skip_counts_bad_records(official_file, tmp_path):
    payload = _payload(official_file)
    broken = bytearray(womd.frame(payload))
    broken[100] ^= 0xFF
    path = tmp_path / "mixed.tfrecord"
    path.write_bytes(bytes(broken) + womd.frame(payload) + womd.frame(b"not an example"))
    report = womd.SkipReport()
    got = list(womd.read_scenarios(path, on_error="skip", report=report))
    assert [g.index for g in got] == [1]
    assert report.count == 2
    assert [s[1] for s in report.skipped] == [0, 2]
    with pytest.raises(womd.RecordError):
        list(womd.read_scenarios(path))


def test_glob_matching_nothing_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no WOMD files match"):
        list(womd.read_scenarios(str(tmp_path / "*.tfrecord")))
