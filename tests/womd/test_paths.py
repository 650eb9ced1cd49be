"""SDC route paths (`path_samples/*`): the synthetic generator writes them, the
reader reads them into Paths beside the scenario (records without them keep
working), and the extract and rollout stages carry them."""

import numpy as np
import pytest
from tensorflow_datasets.proto import tf_example_pb2

from pidt import scenario_store, womd
from pidt.womd import ScenarioFormatError, parse_example, stack_scenarios, synth
from pidt.womd.features import NUM_PATH_POINTS, NUM_PATHS

INDEX = synth.VALIDATION_OFFSET + 3


@pytest.fixture(scope="module")
def record():
    return synth.generate(0, INDEX)


def test_synthetic_paths_follow_the_lanes_and_the_logged_route(record):
    sc = parse_example(record).scenario
    p = sc.sdc_paths
    assert (p.num_paths, p.num_points) == (NUM_PATHS, NUM_PATH_POINTS) and p.on_route.shape == (NUM_PATHS, 1)
    used = p.valid.any(-1)
    on = p.on_route[:, 0]
    assert on.any() and not (on & ~used).any() and used.sum() >= 2  # its route and an alternative
    rg = sc.roadgraph_points
    lane_ids = set(rg.ids[rg.valid & (rg.types <= 3)].tolist())
    for k in np.nonzero(used)[0]:
        n = int(p.valid[k].sum())
        assert p.valid[k, :n].all() and not p.valid[k, n:].any()  # valid, then (if it ends) invalid
        np.testing.assert_allclose(p.arc_length[k, :n], np.arange(n) * 0.5, atol=1e-3)
        np.testing.assert_allclose(np.hypot(np.diff(p.x[k, :n]), np.diff(p.y[k, :n])), 0.5, atol=0.02)
        assert set(p.ids[k, :n].tolist()) <= lane_ids
    # Every logged SDC position lies near an on-route path (at most half a lane
    # away, midway through a lane change).
    i = int(np.argmax(sc.object_metadata.is_sdc))
    log = sc.log_trajectory
    d = np.hypot(p.x[on][None] - log.x[i][:, None, None], p.y[on][None] - log.y[i][:, None, None])
    d = np.where(p.valid[on][None], d, np.inf).min(axis=(1, 2))
    assert d.max() < 2.0 and np.median(d) < 0.3


def _edit(payload: bytes, drop=(), replace=None) -> bytes:
    ex = tf_example_pb2.Example()
    ex.ParseFromString(payload)
    for key in drop:
        del ex.features.feature[key]
    for key, values in (replace or {}).items():
        ex.features.feature[key].int64_list.value[:] = values
    return ex.SerializeToString()


def test_records_without_paths_and_bad_path_keys(record, official_file):
    real = next(womd.read_scenarios(official_file))
    assert real.scenario.sdc_paths is None  # public WOMD v1.2: no path_samples
    keys = ("path_samples/xyz", "path_samples/valid", "path_samples/id", "path_samples/arc_length",
            "path_samples/on_route")
    assert parse_example(_edit(record, drop=keys)).scenario.sdc_paths is None
    with pytest.raises(ScenarioFormatError, match="path_samples/arc_length.*missing"):
        parse_example(_edit(record, drop=["path_samples/arc_length"]), "f.tfrecord", 4)
    with pytest.raises(ScenarioFormatError, match=r"f.tfrecord: record 4: key 'path_samples/valid'"):
        parse_example(_edit(record, replace={"path_samples/valid": [1] * 7}), "f.tfrecord", 4)
    # Fewer paths in a record: P from on_route, K from the rest.
    ex = tf_example_pb2.Example()
    ex.ParseFromString(record)
    f = ex.features.feature
    for key, per in (("xyz", 3 * NUM_PATH_POINTS), ("valid", NUM_PATH_POINTS), ("id", NUM_PATH_POINTS),
                     ("arc_length", NUM_PATH_POINTS), ("on_route", 1)):
        values = getattr(f[f"path_samples/{key}"], "float_list" if key in ("xyz", "arc_length") else "int64_list")
        values.value[:] = list(values.value[:3 * per])
    small = parse_example(ex.SerializeToString()).scenario.sdc_paths
    full = parse_example(record).scenario.sdc_paths
    assert small.x.shape == (3, NUM_PATH_POINTS)
    np.testing.assert_array_equal(small.x, full.x[:3])


def test_store_extract_batch_and_reset_carry_paths(record, official_file, tmp_path):
    from pidt import extract
    from pidt.sim.state import reset

    parsed = parse_example(record, "synth.tfrecord", 0)
    real = next(womd.read_scenarios(official_file))
    # Scenario records v2: paths round-trip, a scenario without them stays without.
    back = scenario_store.decode_scenario(scenario_store.encode_scenario(parsed))
    np.testing.assert_array_equal(back.scenario.sdc_paths.arc_length, parsed.scenario.sdc_paths.arc_length)
    np.testing.assert_array_equal(back.scenario.sdc_paths.on_route, parsed.scenario.sdc_paths.on_route)
    assert scenario_store.decode_scenario(scenario_store.encode_scenario(real)).scenario.sdc_paths is None
    # The extract stage's shards.
    womd.write_records(tmp_path / "s.tfrecord", [record])
    extract.extract_split([str(tmp_path / "s.tfrecord")], tmp_path / "out", 1.0, max_num_rg_points=20000)
    (got,) = scenario_store.read_scenario_dir(tmp_path / "out")
    np.testing.assert_array_equal(got.scenario.sdc_paths.x, parsed.scenario.sdc_paths.x)
    # A batch with and without paths: the one without gets paths with no valid point.
    batch = stack_scenarios([parsed.scenario, real.scenario])
    assert batch.sdc_paths.x.shape == (2, NUM_PATHS, NUM_PATH_POINTS)
    assert batch.sdc_paths.valid[0].any() and not batch.sdc_paths.valid[1].any()
    assert stack_scenarios([real.scenario, real.scenario]).sdc_paths is None
    # The simulator state (what the rollout and evaluation stages run on) holds them.
    state = reset(parsed.scenario, 4096)
    np.testing.assert_array_equal(np.asarray(state.sdc_paths.y), parsed.scenario.sdc_paths.y)
    assert reset(real.scenario, 4096).sdc_paths is None
