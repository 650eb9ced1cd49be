"""Synthetic WOMD scenarios: format equal to the real files, determinism, and a
logged SDC that pidt.sim's own metrics find on-road, collision-free and
kinematically feasible."""

import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tensorflow_datasets.proto import tf_example_pb2

from pidt import datatypes as dt
from pidt import womd
from pidt.config import ConfigError, Params, from_dict
from pidt.sim import metrics as M
from pidt.sim.state import count_road_edges, log_state
from pidt.womd import synth

NUM_SCENARIOS = 100
NEAREST = 32  # objects kept around the SDC for the overlap check


def _layout(payload: bytes) -> dict:
    ex = tf_example_pb2.Example()
    ex.ParseFromString(payload)
    out = {}
    for key, value in ex.features.feature.items():
        kind = value.WhichOneof("kind")
        out[key] = (kind, len(getattr(value, kind).value))
    return out


@pytest.fixture(scope="module")
def records():
    return [synth.generate(0, i) for i in range(NUM_SCENARIOS)]


@pytest.fixture(scope="module")
def parsed(records, tmp_path_factory):
    path = tmp_path_factory.mktemp("synth") / "synth.tfrecord"
    womd.write_records(path, records)
    return list(womd.read_scenarios(path))  # on_error="raise": any bad key fails here


def test_every_real_key_with_same_length_and_kind(official_file, womd_dir):
    real = _layout(next(womd.iter_records(official_file)))
    # Every record of every real file has the same layout (20000 roadgraph points).
    for path in sorted(womd_dir.glob("*.tfrecord"))[:5]:
        assert _layout(next(womd.iter_records(path))) == real
    assert len(real) == 72
    # Plus the SDC route paths of WOMD >= 1.3.1 (Waymax's spec: 45 paths x 800 points).
    paths = {"path_samples/xyz": ("float_list", 45 * 800 * 3), "path_samples/valid": ("int64_list", 45 * 800),
             "path_samples/id": ("int64_list", 45 * 800), "path_samples/arc_length": ("float_list", 45 * 800),
             "path_samples/on_route": ("int64_list", 45)}
    for kind in synth.MAP_KINDS:
        assert _layout(synth.generate(1, 0, kind)) == {**real, **paths}, kind
    assert {k: v for k, v in synth.RECORD_SPEC.items()} == {**real, **paths}


def test_reader_parses_every_map_kind(parsed):
    assert len(parsed) == NUM_SCENARIOS
    ids = [p.scenario_id for p in parsed]
    assert len(set(ids)) == NUM_SCENARIOS and all(len(i) == 16 for i in ids)
    lights = np.array([p.scenario.log_traffic_light.valid.any() for p in parsed])
    assert 0.2 < lights.mean() < 0.8  # junction maps have signals, the others none
    for p in parsed:
        sc = p.scenario
        meta, log, rg = sc.object_metadata, sc.log_trajectory, sc.roadgraph_points
        assert meta.is_sdc.sum() == 1
        i = int(np.argmax(meta.is_sdc))
        assert log.valid[i].all() and meta.is_modeled[i]
        assert rg.x.shape == (20000,) and not rg.valid[rg.valid.sum():].any()
        assert np.isin(rg.types[rg.valid], [1, 2, 6, 7, 8, 9, 10, 11, 12, 13, 15, 16, 17, 18]).all()
        assert set(np.unique(meta.object_types[meta.is_valid])) <= {1, 2, 3}
        # Rows past the objects are empty (-1), as in WOMD.
        n = int(meta.is_valid.sum())
        assert meta.is_valid[:n].all() and not meta.is_valid[n:].any()
        assert log.valid[:n].any(axis=1).all()
        assert np.isin(sc.log_traffic_light.state[sc.log_traffic_light.valid], range(9)).all()


def test_roadgraph_sampling_and_directions(parsed):
    rg = parsed[0].scenario.roadgraph_points
    n = int(rg.valid.sum())
    xy = np.stack([rg.x[:n], rg.y[:n]], 1).astype(np.float64)
    d = np.stack([rg.dir_x[:n], rg.dir_y[:n]], 1)
    same = rg.ids[1:n] == rg.ids[:n - 1]
    seg = xy[1:] - xy[:-1]
    norm = np.linalg.norm(seg, axis=1)
    lanes = same & np.isin(rg.types[:n - 1], [1, 2])
    assert 0.4 < norm[lanes].min() and norm[lanes].max() < 0.6  # about every 0.5 m
    # dir = unit vector to the next point of the same polyline, 0 at a polyline's end.
    np.testing.assert_allclose(d[:-1][same], seg[same] / norm[same][:, None], atol=2e-3)
    assert np.all(d[:-1][~same] == 0) and np.all(d[n - 1] == 0)


def test_scenarios_vary(parsed):
    counts = np.array([p.scenario.object_metadata.is_valid.sum() for p in parsed])
    types = np.concatenate([p.scenario.object_metadata.object_types[
        p.scenario.object_metadata.is_valid] for p in parsed])
    assert counts.min() >= 5 and counts.std() > 3
    assert {1, 2, 3} <= set(types.tolist())
    # Lights change state within a scenario somewhere (green -> yellow -> red cycles).
    changes = [np.any(np.diff(p.scenario.log_traffic_light.state, axis=1) != 0)
               for p in parsed if p.scenario.log_traffic_light.valid.any()]
    assert any(changes)
    # Some SDCs stop (red light, queue or goal), most move.
    speeds = np.array([np.hypot(p.scenario.log_trajectory.vel_x, p.scenario.log_trajectory.vel_y)[
        int(np.argmax(p.scenario.object_metadata.is_sdc))] for p in parsed])
    assert (speeds.min(axis=1) < 0.5).any() and (speeds.max(axis=1) > 5).mean() > 0.7


def test_deterministic_and_splits_disjoint(records, tmp_path):
    assert synth.generate(0, 3) == records[3]
    assert synth.generate(0, 3) != synth.generate(1, 3)
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    fa = synth.write_split(a, "train", 3, 2, seed=5)
    done = []  # shards written side by side in two worker processes: the same bytes, counted in shard order
    fb = synth.write_split(b, "train", 3, 2, seed=5, workers=2, progress=SimpleNamespace(update=done.append))
    assert done == [2, 1]
    assert [p.rsplit("/", 1)[1] for p in fa] == ["train-00000-of-00002.tfrecord",
                                                "train-00001-of-00002.tfrecord"]
    assert all(open(x, "rb").read() == open(y, "rb").read() for x, y in zip(fa, fb))
    val = synth.write_split(b, "validation", 3, 8, seed=5)
    ids = lambda files: {p.scenario_id for p in womd.read_scenarios(files)}
    assert not ids(fa) & ids(val) and len(ids(fa)) == 3
    # A later range of a split continues it: the scenarios after the first, not new ones.
    c = tmp_path / "c"
    c.mkdir()
    later = synth.write_split(c, "train", 2, 8, seed=5, first=1)
    assert ids(later) == {synth.scenario_id(5, 1), synth.scenario_id(5, 2)} and ids(later) < ids(fa)
    with pytest.raises(ValueError, match="at most"):
        synth.split_indices("dev", 2, synth.VALIDATION_OFFSET - 1)
    with pytest.raises(ValueError, match="first must be >= 0"):
        synth.split_indices("dev", 2, -1)


def test_bad_parameters_are_named():
    with pytest.raises(ConfigError, match=r"synth\.num_train"):
        from_dict(Params, {"synth": {"num_train": 0}})
    with pytest.raises(ConfigError, match=r"synth\.scenarios_per_file"):
        from_dict(Params, {"synth": {"scenarios_per_file": "8"}})
    with pytest.raises(ValueError, match="scenarios_per_file"):
        synth.write_split(".", "train", 1, 0, 0)
    with pytest.raises(ValueError, match="split"):
        synth.split_indices("test", 1)
    with pytest.raises(ValueError, match="map kind"):
        synth.generate(0, 0, "roundabout")


def _around_sdc(sc: dt.Scenario) -> dt.Scenario:
    """The SDC (row 0) and the NEAREST-1 objects closest to it; asserts that every
    object left out stays > 15 m from the SDC, so it cannot overlap it."""
    log = sc.log_trajectory
    i = int(np.argmax(sc.object_metadata.is_sdc))
    dist = np.hypot(log.x - log.x[i], log.y - log.y[i])
    dist = np.where(log.valid & log.valid[i], dist, np.inf).min(axis=1)
    dist[i] = -1.0
    order = np.argsort(dist, kind="stable")
    assert dist[order[NEAREST]] > 15.0
    rows = order[:NEAREST]
    take = lambda a: a[rows]
    return sc.replace(log_trajectory=jax.tree_util.tree_map(take, log),
                      object_metadata=jax.tree_util.tree_map(take, sc.object_metadata))


def test_logged_sdc_is_onroad_collision_free_and_feasible(parsed):
    batch = womd.stack_scenarios([_around_sdc(p.scenario) for p in parsed])
    edges = -(-count_road_edges(batch.roadgraph_points) // 512) * 512

    def scenario_metrics(sc):
        def at(t):
            state = log_state(sc, edges, t)
            i = state.sdc_index
            out = (M.overlap(state), M.offroad(state, strict=True),
                   M.kinematic_infeasibility(state, strict=True))
            return tuple((r.value[i], r.valid[i]) for r in out)

        return jax.vmap(at)(jnp.arange(1, 91))  # valid steps t = 1..90

    res = jax.device_get(jax.jit(lambda b: jax.lax.map(scenario_metrics, b))(batch))
    for name, (value, valid) in zip(("overlap", "offroad", "kinematic_infeasibility"), res):
        assert valid.all(), name  # the SDC is valid at every step
        bad = np.nonzero((value > 0).any(axis=1))[0]
        assert bad.size == 0, f"{name} in scenarios {[parsed[k].scenario_id for k in bad]}"


def test_logged_sdc_yaw_and_bicycle_bounds(parsed):
    for p in parsed:
        log = p.scenario.log_trajectory
        i = int(np.argmax(p.scenario.object_metadata.is_sdc))
        vx, vy, yaw = (np.asarray(a[i], np.float64) for a in (log.vel_x, log.vel_y, log.yaw))
        speed = np.hypot(vx, vy)
        moving = speed > 0.1
        heading_err = np.angle(np.exp(1j * (np.arctan2(vy, vx) - yaw)))
        assert np.abs(heading_err[moving]).max() < 1e-3
        accel = np.diff(speed) / 0.1
        assert np.abs(accel).max() < 6.0
        fast = (speed[:-1] > 0.6) & (speed[1:] > 0.6)
        travel = 0.05 * (speed[:-1] + speed[1:])
        curvature = np.angle(np.exp(1j * np.diff(yaw))) / np.where(fast, travel, 1.0)
        assert np.abs(curvature[fast]).max() < 0.3


def test_stage_writes_both_splits(repo_root, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("synth:\n  num_train: 3\n  num_validation: 2\n  scenarios_per_file: 2\n")
    run = subprocess.run([sys.executable, str(repo_root / "stages" / "synthesize.py"),
                          "--params", str(params)], cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    train = sorted((tmp_path / "data/synth/train").glob("*.tfrecord"))
    val = sorted((tmp_path / "data/synth/validation").glob("*.tfrecord"))
    assert len(train) == 2 and len(val) == 1
    assert len(list(womd.read_scenarios([str(p) for p in train]))) == 3
    assert train[0].read_bytes()[:1000] == b"".join(
        womd.frame(synth.generate(0, i)) for i in range(2))[:1000]
    bad = tmp_path / "bad.yaml"
    bad.write_text("synth:\n  num_validation: -1\n")
    run = subprocess.run([sys.executable, str(repo_root / "stages" / "synthesize.py"),
                          "--params", str(bad)], cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 2 and "synth.num_validation" in run.stderr


# ---------------------------------------------------------------------------
# The scene mix (issue 14): WOMD's turns, stops and map density


@pytest.fixture(scope="module")
def sample_stats(parsed):
    from pidt.womd.synth import stats

    return [stats.scenario_stats(p.scenario) for p in parsed]


def test_turn_and_stop_shares_like_womd(sample_stats):
    from pidt.womd.synth import stats

    turn = np.mean([s["turn_deg"] > 45 for s in sample_stats])
    turn20 = np.mean([s["turn_deg"] > 20 for s in sample_stats])
    stopped = np.mean([s["stopped_fraction"] > 0.2 for s in sample_stats])
    assert 0.25 <= turn <= 0.40 and abs(turn - stats.REAL_TURN_SHARE) <= 0.10, turn
    assert turn20 >= turn
    assert abs(stopped - stats.REAL_STOP_SHARE) <= 0.10, stopped
    # Junction-dense maps: nearly every scene has crossing lanes.
    assert np.mean([s["junction"] for s in sample_stats]) > 0.85


def test_sample_matches_real_womd(sample_stats, womd_dir):
    """Every row of the comparison (benchmarks/compare_synth_real.py) within
    issue 14's bar for this 100-scenario sample, and the real shares the
    sample test holds to are the real files' shares."""
    from pidt.womd.synth import stats

    real = stats.summarize([stats.scenario_stats(p.scenario)
                            for p in womd.read_scenarios(str(womd_dir / "*.tfrecord"))])
    syn = stats.summarize(sample_stats)
    failed = {k: (real[k], syn[k]) for k in real if not stats.accepted(k, real[k], syn[k])}
    assert not failed, failed
    assert abs(real["SDC heading change > 45 deg (share)"]["share"]
               - stats.REAL_TURN_SHARE) < 0.01
    assert abs(real["SDC stopped in > 20 % of steps (share)"]["share"]
               - stats.REAL_STOP_SHARE) < 0.01


def test_acceptance_rule():
    from pidt.womd.synth import stats

    name = "SDC heading change > 45 deg (share)"
    real = {"share": 0.30, "n": 53}
    assert stats.accepted(name, real, {"share": 0.38, "n": 64})
    assert not stats.accepted(name, real, {"share": 0.22, "n": 64})  # within 0.10, below 0.25
    assert not stats.accepted("scenes with a junction (share)", {"share": 0.96},
                              {"share": 0.85})
    real = {"median": 5.0, "p10": 1.0, "p25": 3.0, "p75": 8.0, "p90": 16.0}
    assert stats.accepted("SDC mean speed (m/s)", real, {"median": 7.9})
    assert not stats.accepted("SDC mean speed (m/s)", real, {"median": 8.1})


def test_writer_matches_protobuf():
    for index in (0, 7):
        values = synth.record_values(synth.build_scene(3, index), 3, index)
        assert synth.serialize(values) == synth.serialize_protobuf(values)


def test_lane_graph_continuations():
    """The SDC's route is a walk in the lane graph, and `continuations` lists
    every legal route from a lane: the raw material of WOMD path samples."""
    scene = synth.build_scene(0, 2, "junction4")
    m, route = scene.map, scene.sdc_route
    assert all(b in m.lanes[a].successors for a, b in zip(route[:-1], route[1:]))
    approach = next(i for i, ln in enumerate(m.lanes) if not ln.connector
                    and len(ln.successors) > 1)
    routes = synth.continuations(m, approach, 120.0)
    firsts = {r[1] for r in routes}
    assert firsts == set(m.lanes[approach].successors)  # one per movement at least
    for r in routes:
        assert r[0] == approach
        assert all(b in m.lanes[a].successors for a, b in zip(r[:-1], r[1:]))
        length = sum(m.lanes[k].length for k in r)
        assert length >= 120.0 or not m.lanes[r[-1]].successors
    assert {m.lanes[r[1]].movement for r in routes} >= {"S"}
