"""Closed-loop evaluation: the log-expert baseline against Waymax's numbers,
the aggregation over scenarios and seeds, and the evaluate stage's outputs."""

import csv
import dataclasses
import json
import os

import numpy as np
import pytest

from pidt import evaluate as E
from pidt.config import Params
from pidt.womd import read_scenarios

REF_KEYS = {"collision": "window_overlap_any", "offroad": "window_offroad_any",
            "kinematic_infeasibility": "window_kim_any"}


@pytest.fixture(scope="module")
def real(womd_dir):
    return list(read_scenarios(str(womd_dir / "*.tfrecord"), 20000))


def _progress_along_log(qx, qy, log_x, log_y):
    """Route progress by its definition (docs/sim.md), in numpy: arc length of
    the projection of (qx, qy) on the polyline through the logged positions,
    end segments extended, over the polyline's length; 1 if it has none."""
    p = np.stack([log_x, log_y], -1)
    seg = np.diff(p, axis=0)
    length = np.hypot(*seg.T)
    keep = length > 1e-6
    a, seg, length = p[:-1][keep], seg[keep], length[keep]
    if not len(length):
        return 1.0
    start = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    u = ((np.array([qx, qy]) - a) * seg).sum(-1) / length**2
    lo = np.where(np.arange(len(u)) == 0, -np.inf, 0.0)
    hi = np.where(np.arange(len(u)) == len(u) - 1, np.inf, 1.0)
    u = np.clip(u, lo, hi)
    d = np.hypot(*(a + u[:, None] * seg - np.array([qx, qy])).T)
    k = np.argmin(d)
    return (start[k] + u[k] * length[k]) / length.sum(), length.sum()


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
    # Per scenario: the final displacement from the log, and route progress of the
    # reference rollout's last position along the logged path (Waymax's own
    # progress metric needs routes public WOMD lacks; docs/sim.md).
    moving = 0
    for i, p in enumerate(real):
        ref = json.loads((reference_dir / f"{p.scenario_id}.json").read_text())
        roll, sdc = ref[key], ref["sdc"]
        assert per["final_displacement"][i] == pytest.approx(roll["summary"]["log_divergence_final"], abs=0.02), \
            p.scenario_id
        want, length = _progress_along_log(roll["sdc_x"][-1], roll["sdc_y"][-1], sdc["log_x"], sdc["log_y"])
        after_start = np.hypot(np.diff(sdc["log_x"][10:]), np.diff(sdc["log_y"][10:])).sum()
        if after_start < E.MIN_ROUTE_M:  # no route: progress undefined (a standing SDC)
            assert np.isnan(per["route_progress"][i]), p.scenario_id
            continue
        # Our rollout ends within a few cm of Waymax's (test_expert): compare the
        # arc lengths in metres (a near-stationary log makes the ratio itself noisy).
        assert abs(per["route_progress"][i] - want) * length < 0.05, (p.scenario_id, per["route_progress"][i], want)
        moving += length > 10.0
    assert moving > len(real) // 2


def test_aggregate_and_seed_statistics():
    per = {k: np.array([0.0, 1.0, 1.0, 0.0]) for k in E.SCENARIO_KEYS}
    per["ade"] = np.array([1.0, 2.0, 3.0, 4.0])
    per["route_progress"] = np.array([1.0, 0.5, np.nan, 1.5])
    per["final_displacement"] = np.array([0.5, np.nan, 1.5, 1.0])
    agg = E.aggregate(per)
    assert agg["collision"] == 50.0 and agg["ade"] == 2.5 and agg["route_progress"] == 100.0
    assert agg["offroad_step_rate"] == 50.0 and agg["final_displacement"] == 1.0  # m, not %
    ms = E.mean_std([{"a": 1.0}, {"a": 3.0}])
    assert ms["a"] == {"mean": 2.0, "std": 1.0}
    # Three seeds, every metric: mean and population std per metric.
    seeds = [{"ade": 1.0, "collision": 10.0}, {"ade": 2.0, "collision": 40.0}, {"ade": 6.0, "collision": 10.0}]
    ms = E.mean_std(seeds)
    assert ms["ade"]["mean"] == 3.0 and ms["ade"]["std"] == pytest.approx(np.sqrt(14 / 3))
    assert ms["collision"] == {"mean": 20.0, "std": pytest.approx(np.sqrt(200))}


def test_field_aggregates_by_intention_on_hand_made_inputs():
    per = {k: np.array([0.0, 1.0, 1.0, 0.0]) for k in E.SCENARIO_KEYS}
    per.update(intention=np.array([1, 1, 2, 0]), score=np.array([0.5, 1.0, 0.0, 0.25]),
               min_ttc=np.array([3.0, 1.0, 2.0, 0.5]), sdc_progression=np.array([1.0, np.nan, 0.5, np.nan]))
    agg = E.aggregate(per)
    assert agg["score"] == pytest.approx(43.75) and agg["min_ttc"] == pytest.approx(1.625)  # %, s
    assert agg["sdc_progression"] == pytest.approx(75.0)  # scenarios without route paths left out
    assert "intention" not in agg
    from pidt.fieldmetrics.evaluation import aggregate_by_intention

    by = aggregate_by_intention(per)
    assert list(by) == ["stationary", "straight", "left"]  # classes without scenarios left out
    assert by["straight"]["num_scenarios"] == 2 and by["straight"]["score"] == pytest.approx(75.0)
    assert by["left"]["collision"] == 100.0 and np.isnan(by["stationary"]["sdc_progression"])


def test_field_report_on_a_hand_made_result():
    from pidt import report
    from pidt.config import Adapt

    def res(score, n_straight):
        keys = ("route_progress", "sdc_progression", "off_route", "wrong_way", "arrival_75", "arrival_95",
                "arrival_mean") + report.RULE_TABLE + ("offroad", "collision", "kinematic_infeasibility", "ade",
                                                        "failure")
        out = {k: _ms(10.0, 1.0) for k in keys}
        out["score"] = _ms(score, 2.0)
        out["sdc_progression"] = _ms(float("nan"), float("nan"))
        out["by_intention"] = {"straight": dict(out, num_scenarios=n_straight), "u_turn": dict(out, num_scenarios=1)}
        return out

    results = {o: {"dt": res(55.5, 4), "pidt": res(66.25, 4)} for o in ("idm", "playback")}
    labels = {"dt": "DT (stage one)", "pidt": "PiDT"}
    text = report.render_field_metrics(results, labels, 3, 5)
    assert "Waymax's `sdc_progression` on the 3 of 5 scenarios with route paths, the logged SDC path" in text
    assert "| AR75 % | AR95 % | mAR % |" in text
    assert "| PiDT | 10.00 ± 1.00 | — |" in text  # no route paths: blank, not nan
    assert "| 66.25 ± 2.00 |" in text and text.count("### ") == 4
    by = report.render_by_intention(results, labels, Adapt())
    assert "straight 4, u-turn 1 scenarios" in by
    assert "| Straight (4) | DT (stage one) | 10.00 ± 1.00 |" in by and "| U-turn (1) | PiDT |" in by
    assert by.count("### ") == 7  # Tables I-III and the two field tables vs IDM and vs playback


def _ms(mean, std):
    return {"mean": mean, "std": std}


def test_report_rows_on_a_hand_made_result():
    from pidt import report
    from pidt.config import Adapt, Hes

    res = {k: _ms(1.0, 0.5) for k in ("offroad", "collision", "kinematic_infeasibility", "ade",
                                       "route_progress", "failure")}
    dt = dict(res, offroad=_ms(12.5, 1.25), ade=_ms(3.0, 0.25))
    pidt = dict(res, collision=_ms(2.0, 0.1), failure=_ms(7.0, 0.7), route_progress=_ms(96.5, 3.5))
    results = {"idm": {"dt": dt, "pidt": pidt}, "playback": {"dt": dt, "pidt": pidt}}
    labels = {"dt": "DT (stage one)", "pidt": "PiDT + OIRL"}
    adapt = Adapt(hes=Hes(enabled=False), phnn=False)
    text = report.render(results, labels, adapt, 7, (0, 1, 2), "Note.", rollout_steps=40)
    table1 = text[text.index("## Table I "):text.index("## Table II")]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in table1.splitlines() if line.startswith("| ")}
    assert "7 validation scenarios, 40 steps" in text and "seeds [0, 1, 2]" in text
    # Table I: stage one's DT and this run's ablation row, (off-road, collision, ADE) then the paper's.
    assert rows["PiDT (DT, stage one)"].startswith("| PiDT (DT, stage one) | 12.50 ± 1.25 | 1.00 ± 0.50 | 3.00 ± 0.25 | 6.21 ± 0.35")
    assert rows["PiDT + OIRL"].startswith("| PiDT + OIRL | 1.00 ± 0.50 | 2.00 ± 0.10 | 1.00 ± 0.50 | 4.32 ± 0.27")
    assert "not in this run" in rows["PiDT + OIRL + HES"]
    # Table II (vs IDM): off-road, collision, KI, ADE, progress; Table III: failure, progress.
    table2 = text[text.index("## Table II"):text.index("## Table III")]
    assert "| DT (stage one) | 12.50 ± 1.25 | 1.00 ± 0.50 | 1.00 ± 0.50 | 3.00 ± 0.25 | 1.00 ± 0.50 | 6.21 / 3.62 / 0.00 / 8.32 / 116.78 |" in table2
    table3 = text[text.index("## Table III"):]
    assert "| PiDT + OIRL | 7.00 ± 0.70 | 96.50 ± 3.50 | 3.17 ± 0.22 | 104.63 ± 2.63 |" in table3


def test_run_evaluation_writes_seed_statistics_rows_and_reports(tmp_path, womd_dir):
    """The evaluate stage's aggregation on a hand-made policy list: a "pidt"
    whose two seeds are the log expert and constant velocity, so its mean ±
    std is known from running each alone; sim.init_steps / rollout_steps
    reach every closed-loop run."""
    from pidt import extract, pipeline_eval
    from pidt.config import Params, from_dict
    from pidt.fieldmetrics.evaluation import field_fn
    from pidt.scenario_store import read_scenario_dir

    names = ["a3bb37c25ce56418.tfrecord", "1c365f15b70ebdbf.tfrecord"]
    extract.extract_split([str(womd_dir / n) for n in names], tmp_path / "val", 1.0, max_num_rg_points=20000)
    params = from_dict(Params, {"sim": {"init_steps": 21, "rollout_steps": 20},
                                "evaluate": {"seeds": [0, 1], "batch_size": 2, "worst_n": 1}})
    pols = [("log_expert", "Log expert", [(None, E.log_expert, None)]),
            ("pidt", "PiDT + OIRL + HES + PHNN", [(0, E.log_expert, None), (1, E.constant_velocity, None)])]
    out = pipeline_eval.run_evaluation(params, tmp_path / "val", tmp_path / "models", tmp_path / "metrics",
                                       tmp_path / "reports", pols=pols)
    parsed = list(read_scenario_dir(tmp_path / "val"))
    ids = [p.scenario_id for p in parsed]
    # Each alone, with the stage's field metrics: the programs run_evaluation
    # compiled run again (its own batch size and settings), nothing compiles anew.
    fields = field_fn(params.evaluate.field_metrics, params.sim.init_steps)
    for others in ("idm", "playback"):
        written = json.loads((tmp_path / "metrics" / f"eval_{others}.json").read_text())
        assert written == json.loads(json.dumps(out[others]))
        runs = [E.evaluate_scenarios(b, None, parsed, others=others, batch_size=2, init_steps=21, num_steps=20,
                                     field_fn=fields)
                for b in (E.log_expert, E.constant_velocity)]
        agg = [E.aggregate(r) for r in runs]
        for k in E.SCENARIO_KEYS:
            vals = [a[k] for a in agg]
            assert written["pidt"][k]["mean"] == pytest.approx(np.mean(vals), nan_ok=True), k
            assert written["pidt"][k]["std"] == pytest.approx(np.std(vals), nan_ok=True), k
            assert written["log_expert"][k] == {"mean": pytest.approx(agg[0][k], nan_ok=True), "std": 0.0}
        # 20 controlled steps from t = 20: the expert covers well under half of its logged path.
        assert written["log_expert"]["route_progress"]["mean"] < 50.0
    with open(tmp_path / "reports" / "per_scenario.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == (1 + 2) * 2 * len(ids)  # (policy, seed) x others x scenarios
    head = ["policy", "seed", "others", "scenario_id", "intention", *E.SCENARIO_KEYS]
    assert list(rows[0])[:len(head)] == head
    assert {"score", "arrival_mean", "at_fault_collision", "min_ttc"} <= set(rows[0])
    assert {r["intention"] for r in rows} <= {"stationary", "straight", "left", "right", "u_turn"}
    cv = [r for r in rows if r["policy"] == "pidt" and r["seed"] == "1" and r["others"] == "playback"]
    assert [r["scenario_id"] for r in cv] == ids
    np.testing.assert_allclose([float(r["ade"]) for r in cv], runs[1]["ade"], rtol=1e-6)
    assert {r["seed"] for r in rows if r["policy"] == "log_expert"} == {""}
    md = (tmp_path / "reports" / "benchmark.md").read_text()
    assert "2 validation scenarios, 20 steps" in md and "| PiDT + OIRL + HES + PHNN |" in md
    # Field metrics beside the paper's, and every table by intention class with its
    # scenario count; real WOMD v1.2 has no route paths, and the report says so.
    written = json.loads((tmp_path / "metrics" / "eval_idm.json").read_text())
    assert {"score", "arrival_75", "arrival_95", "arrival_mean", "red_light", "ttc_step_rate",
            "comfort_violation", "direction_compliance"} <= set(written["pidt"])
    classes = written["pidt"]["by_intention"]
    assert sum(c["num_scenarios"] for c in classes.values()) == len(ids)
    assert "## Field metrics" in md and "the logged SDC path (no scenario has route paths" in md
    for table in ("Table I by intention", "Table II by intention", "Table III by intention",
                  "Field metrics by intention: route and arrival — vs IDM agents",
                  "Field metrics by intention: rules and score — vs log-playback agents"):
        assert f"### {table}" in md, table
    some = next(iter(classes))
    from pidt.fieldmetrics import LABELS
    assert f"| {LABELS[some]} ({classes[some]['num_scenarios']}) | PiDT + OIRL + HES + PHNN |" in md
    assert len(list((tmp_path / "reports" / "worst").glob("*.png"))) == 1
    # The paired difference over the same scenarios: PiDT (its seeds' mean) minus the log expert.
    paired = md[md.index("## Paired differences over scenarios (failure %)"):]
    row = next(line for line in paired.splitlines()
               if line.startswith("| PiDT − Log expert | vs IDM agents |"))
    diff = written["pidt"]["failure"]["mean"] - written["log_expert"]["failure"]["mean"]
    assert f"| {diff:+.2f} |" in row and f" of {len(ids)} |" in row


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_policies_side_by_side_come_back_in_order_with_the_one_process_numbers(tmp_path, womd_dir):
    """evaluate.parallel_runs 2: one worker per policy (pidt.parallel), the references
    last; the results come back in the run's order with the numbers of one process.
    `names` picks the policies (in the run's order, whatever order they are given in)."""
    from pidt import extract, pipeline_eval
    from pidt.config import from_dict

    files = ["a3bb37c25ce56418.tfrecord", "1c365f15b70ebdbf.tfrecord"]
    extract.extract_split([str(womd_dir / n) for n in files], tmp_path / "val", 1.0, max_num_rg_points=20000)
    out, written = {}, {}
    for workers in (1, 2):  # the same settings as the test above: its programs, in one process
        params = from_dict(Params, {"sim": {"init_steps": 21, "rollout_steps": 20},
                                    "evaluate": {"seeds": [0, 1], "batch_size": 2, "worst_n": 1,
                                                 "parallel_runs": workers}})
        out[workers] = pipeline_eval.run_evaluation(
            params, tmp_path / "val", tmp_path / "models", tmp_path / f"metrics-{workers}",
            tmp_path / f"reports-{workers}", names=["constant_velocity", "log_expert"])
        written[workers] = [(tmp_path / f"reports-{workers}" / "per_scenario.csv").read_text(),
                         *((tmp_path / f"metrics-{workers}" / f"eval_{o}.json").read_text() for o in ("idm", "playback"))]
    for others in ("idm", "playback"):
        assert list(out[2][others]) == ["log_expert", "constant_velocity"] == list(out[1][others])
    assert written[2] == written[1]  # every number as written (NaN included), in the same order
    with pytest.raises(pipeline_eval.UnknownPolicy, match="no policy dtt, pid: this run has log_expert, "):
        pipeline_eval.chosen_names(params, ["pidt", "dtt", "pid"])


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


def test_route_progress_leaves_out_a_standing_sdc():
    """A standing SDC has no logged route: its route progress is undefined
    (NaN, left out of the mean and counted), however far a policy drives;
    a moving SDC's progress counts."""
    from pidt.sim.scene import straight_road
    from pidt.womd import stack_scenarios

    standing = straight_road([(0, 0, 0.0, 4, 2), (30, 3, 5.0, 4, 2)])
    moving = straight_road([(0, 0, 8.0, 4, 2), (30, 3, 5.0, 4, 2)])
    res = E.evaluate_batch(E.constant_velocity, None, stack_scenarios([standing, moving]), others="playback")
    assert np.isnan(res["route_progress"][0])
    np.testing.assert_allclose(res["route_progress"][1], 1.0, atol=0.02)  # constant velocity = its log here
    agg = E.aggregate(res)
    assert agg["route_progress_scenarios"] == 1.0
    np.testing.assert_allclose(agg["route_progress"], 100.0 * res["route_progress"][1], rtol=1e-6)


def test_worst_renders_draw_the_agents_where_the_closed_loop_put_them():
    """keep_paths keeps every object's simulated pose: an IDM car whose log
    drives through a standing SDC stops behind it instead, and the worst
    scenario's render inputs (and image) have it there, not at its logged place."""
    from pidt import pipeline_eval, viz
    from pidt.sim.scene import straight_road
    from pidt.womd import stack_scenarios

    sc = straight_road([(20.0, 0.0, 0.0, 4.5, 2.0), (0.0, 0.0, 10.0, 4.5, 2.0)])
    res = E.evaluate_batch(E.log_expert, None, stack_scenarios([sc]), others="idm", keep_paths=True)
    x = res["objects_x"][0]  # [O, T]
    log_x = np.asarray(sc.log_trajectory.x)
    assert log_x[1, -1] > 80.0 and x[1, -1] < 20.0 - 4.5  # logged far ahead, simulated behind the SDC
    np.testing.assert_allclose(x[0, 10:], res["sdc_xy"][0][:, 0], atol=1e-5)
    steps = np.arange(10, 10 + res["sdc_xy"].shape[1])
    inputs = pipeline_eval.worst_scene(sc, res, 0, steps)
    np.testing.assert_array_equal(inputs["sim"].x, x)
    scenario = inputs.pop("scenario")
    drawn, _ = viz.render_array(scenario, t=90, **inputs)
    inputs.pop("sim")
    at_log, _ = viz.render_array(scenario, t=90, **inputs)
    assert (drawn != at_log).any()
    assert not any(k.startswith("objects_") for k in E.metric_keys(res))  # poses, not metrics


def test_one_edge_table_size_per_evaluation(real):
    """evaluate_scenarios sizes the road-edge table once for its whole list, so
    batches with different road-edge counts share one compiled program; the
    larger table of a batch changes none of its results."""
    from pidt.expert import edge_table_size

    by_size = sorted(real, key=lambda p: edge_table_size(p.scenario.roadgraph_points))
    small, large = by_size[0], by_size[-1]
    sizes = [edge_table_size(p.scenario.roadgraph_points) for p in (small, large)]
    assert sizes[0] < sizes[1]
    E._compiled.cache_clear()
    both = E.evaluate_scenarios(E.constant_velocity, None, [small, large], others="playback", batch_size=1,
                                num_steps=20)
    assert E._compiled.cache_info().misses == 1  # one program for both batches
    own = E.evaluate_scenarios(E.constant_velocity, None, [small], others="playback", batch_size=1, num_steps=20)
    assert E._compiled.cache_info().misses == 2  # the small batch alone: its own, smaller table
    for k in both:
        np.testing.assert_array_equal(both[k][:1], own[k], err_msg=k)


def test_pidt_label_names_how_the_explorations_depart_from_the_paper():
    from pidt.pipeline_eval import exploration_note

    paper = Params().adapt
    assert exploration_note(paper) == ""  # one deterministic drive per scenario, policy labels
    a = dataclasses.replace(paper, explore_labels="expert", explore_candidates=4,
                            explore_noise=dataclasses.replace(paper.explore_noise, accel=1.0, copies=4))
    note = exploration_note(a)
    for part in ("4x the scenarios", "4 noisy per scenario", "DAgger"):
        assert part in note
    assert "IDM" not in note and "explore_rtg" not in note and "explore_ratio" not in note
    note = exploration_note(dataclasses.replace(paper, explore_rtg="conditioned", explore_ratio=0.25))
    assert "adapt.explore_rtg" in note and "0.25 of each batch (adapt.explore_ratio)" in note
