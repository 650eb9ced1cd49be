"""Closed-loop evaluation: the log-expert baseline against Waymax's numbers."""

import json

import numpy as np
import pytest

from pidt import evaluate as E
from pidt.womd import read_scenarios

REF_KEYS = {"collision": "window_overlap_any", "offroad": "window_offroad_any",
            "kinematic_infeasibility": "window_kim_any"}


@pytest.fixture(scope="module")
def real(womd_dir):
    return list(read_scenarios(str(womd_dir / "*.tfrecord"), 20000))


@pytest.mark.parametrize("others,key", [("playback", "rollout_expert_sdc_log_others"),
                                        ("idm", "rollout_expert_sdc_idm_others")])
def test_log_expert_reproduces_reference_rates(real, reference_dir, others, key):
    per = E.evaluate_scenarios(E.log_expert, None, real, others=others, batch_size=8)
    got = E.aggregate(per)
    refs = [json.loads((reference_dir / f"{p.scenario_id}.json").read_text())[key]["summary"] for p in real]
    for ours, theirs in REF_KEYS.items():
        want = 100.0 * np.mean([r[theirs] for r in refs])
        assert abs(got[ours] - want) <= 0.5, (ours, got[ours], want)
    # Step rates and the mean log divergence (our ADE) too.
    want_step = 100.0 * np.mean([r["window_overlap_rate"] for r in refs])
    assert abs(got["collision_step_rate"] - want_step) <= 0.5
    want_ade = np.mean([r["window_log_divergence_mean"] for r in refs])
    assert got["ade"] == pytest.approx(want_ade, abs=1e-3)
    if others == "idm":
        assert got["collision"] > 0  # IDM agents run into the expert in some scenarios


def test_aggregate_and_seed_statistics():
    per = {k: np.array([0.0, 1.0, 1.0, 0.0]) for k in E.SCENARIO_KEYS}
    per["ade"] = np.array([1.0, 2.0, 3.0, 4.0])
    per["route_progress"] = np.array([1.0, 0.5, np.nan, 1.5])
    agg = E.aggregate(per)
    assert agg["collision"] == 50.0 and agg["ade"] == 2.5 and agg["route_progress"] == 100.0
    ms = E.mean_std([{"a": 1.0}, {"a": 3.0}])
    assert ms["a"] == {"mean": 2.0, "std": 1.0}


def test_packed_precisions_run_closed_loop(real):
    """evaluate.precision: the int8 / bfloat16 weights of the deployed controller go
    through the batched closed loop and drive close to the float32 network (same
    weights), but not identically (the packing is really in use)."""
    from pidt import closed_loop
    from pidt.config import Params, from_dict
    from pidt.models.build import build_model

    p = from_dict(Params, {
        "obs": {"history": 3, "num_objects": 3, "num_polylines": 4, "points_per_polyline": 5,
                "roadgraph_candidates": 200},
        "model": {"tiny": {"width": 32, "blocks": 1, "heads": 2, "point_width": 8}, "phnn": {"hidden": 8}}})
    net = build_model(p)
    scen = real[:4]
    paths = {}
    for precision in ("float32", "bfloat16", "int8"):
        builder, weights = closed_loop.dt_policy(net, p, precision=precision)
        per = E.evaluate_scenarios(builder, weights, scen, others="playback", batch_size=4, keep_paths=True)
        paths[precision] = per["sdc_xy"]
        assert np.isfinite(per["ade"]).all()
    for precision, tol in (("bfloat16", 0.1), ("int8", 0.2)):  # metres over 80 steps
        gap = np.abs(paths[precision] - paths["float32"]).max()
        assert 0 < gap < tol, (precision, gap)
