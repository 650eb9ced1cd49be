"""Scores WOMD scenarios the way the reference numbers in shared/reference were
computed with the original Waymax, in the same JSON layout.

    python -m pidt.sim.reference FILES... --out DIR

For each scenario: metrics of the logged SDC (log replay), the bicycle inverse
of every logged SDC transition, and two 80-step closed-loop rollouts with the
SDC driven by the expert actor and the other objects by log playback or IDM.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np

from pidt import womd
from pidt.sim import agents, metrics as M
from pidt.sim.dynamics import BicycleModel, Kinematics
from pidt.sim.rollout import rollout
from pidt.sim.state import INIT_STEPS, count_road_edges, log_state, reset

ROLLOUT_STEPS = 80
METRICS = ("overlap", "offroad", "log_divergence", "kinematic_infeasibility")
CONVENTIONS = (
    "(all indices are into the 91-step log, 0..90, 10 Hz): log_replay.*[t] is the metric of "
    "the logged state at t (kinematic_infeasibility[t] tests t-1 -> t, null at t = 0); "
    "ik_actions_sdc.*[t] is the bicycle inverse of the logged SDC transition t -> t+1; "
    "rollout_*.*[k] is the metric at timestep 10+k (81 states); 'window' = timesteps 11..90; "
    "rates are means over the steps where the metric's valid flag is true (offroad also "
    "masked by object validity)."
)


def _round(x):
    x = float(x)
    return None if not math.isfinite(x) else float(f"{x:.7g}")


def _list(a):
    a = np.asarray(a)
    if a.dtype == bool:
        return [bool(v) for v in a]
    if np.issubdtype(a.dtype, np.integer):
        return [int(v) for v in a]
    return [_round(v) for v in a]


# ---------------------------------------------------------------------------
# Batched computation (one jit for a batch of scenarios)


def _compute(scenario, num_edges):
    dyn = BicycleModel()
    steps = jnp.arange(scenario.log_trajectory.x.shape[-1])

    def replay_at(t):
        return M.all_metrics(log_state(scenario, num_edges, t), METRICS)

    replay = jax.vmap(replay_at)(steps)  # [T, O]

    # Every logged transition t -> t+1 at once: fields [T-1, O].
    log = scenario.log_trajectory
    fields = lambda sl: Kinematics(*(getattr(log, f).T[sl] for f in
                                     ("x", "y", "yaw", "vel_x", "vel_y", "valid")))
    now, nxt = fields(slice(None, -1)), fields(slice(1, None))
    raw, ik_valid = dyn.inverse_raw(now, nxt)
    clipped, _ = dyn.inverse(now, nxt)

    state = reset(scenario, num_edges)
    expert = agents.expert_actor(dyn)
    with_log = rollout(state, agents.combine(expert, agents.log_playback_actor()), ROLLOUT_STEPS)
    with_idm = rollout(state, agents.combine(expert, agents.idm_actor()), ROLLOUT_STEPS)
    keep = lambda r: {"metrics": r.metrics, "traj": r.final_state.sim_trajectory,
                      "action": r.action, "action_valid": r.action_valid}
    return {"replay": replay, "ik_raw": raw, "ik_clipped": clipped, "ik_valid": ik_valid,
            "log": keep(with_log), "idm": keep(with_idm)}


_compute_batch = jax.jit(jax.vmap(_compute, in_axes=(0, None)), static_argnums=1)


# ---------------------------------------------------------------------------
# Summaries (numpy, per scenario)


def _rate(value, valid):
    n = int(valid.sum())
    return (_round(value[valid].mean()) if n else None), bool((value[valid] > 0).any()), n


def _sdc_summary(prefix, mets, i, window, offroad_mask):
    out = {}
    for key, name in (("overlap", "overlap"), ("offroad", "offroad"),
                      ("kinematic_infeasibility", "kim")):
        value = mets[key].value[:, i]
        valid = mets[key].valid[:, i]
        if key == "offroad":
            valid = valid & offroad_mask
        rate, anyv, n = _rate(value[window], valid[window])
        out[f"{prefix}_{name}_rate"] = rate
        out[f"{prefix}_{name}_any"] = anyv
        out[f"{prefix}_{name}_num_valid_steps"] = n
    return out


def _all_objects(mets, sim_valid, steps):
    """Object-step rates over every valid object at the given steps (rows of mets)."""
    out = {}
    for key in ("overlap", "offroad", "kinematic_infeasibility"):
        value = mets[key].value[steps]
        valid = mets[key].valid[steps]
        if key == "offroad":
            valid = valid & sim_valid[steps]
        n = int(valid.sum())
        out[f"{key}_object_step_rate"] = _round(value[valid].mean()) if n else None
        out[f"{key}_num_objects_any"] = int(((value > 0) & valid).any(axis=0).sum())
        out[f"{key}_num_object_steps_valid"] = n
    ld = mets["log_divergence"]
    v = ld.valid[steps]
    out["log_divergence_mean_over_object_steps"] = _round(ld.value[steps][v].mean()) if v.any() else None
    out["num_objects_considered"] = int(sim_valid[steps].any(axis=0).sum())
    return out


def _rollout_section(res, log_traj, i, dyn):
    mets = {k: M.MetricResult(np.asarray(v.value), np.asarray(v.valid))
            for k, v in res["metrics"].items()}
    traj = res["traj"]
    ts = np.arange(INIT_STEPS - 1, INIT_STEPS - 1 + ROLLOUT_STEPS + 1)
    sim_valid = np.asarray(traj.valid)[:, ts].T  # [81, O]
    window = np.arange(1, ROLLOUT_STEPS + 1)
    sec = {"timesteps": _list(ts)}
    for key in METRICS:
        sec[key] = _list(mets[key].value[:, i])
        sec[f"{key}_valid"] = _list(mets[key].valid[:, i])
    summary = _sdc_summary("window", mets, i, window, sim_valid[:, i])
    ld = mets["log_divergence"]
    ldv = ld.value[window, i][ld.valid[window, i]]
    summary["window_log_divergence_mean"] = _round(ldv.mean()) if ldv.size else None
    summary["window_log_divergence_max"] = _round(ldv.max()) if ldv.size else None
    summary["log_divergence_final"] = _round(ld.value[-1, i]) if ld.valid[-1, i] else None
    sec["summary"] = summary
    x, y, yaw = (np.asarray(getattr(traj, f))[i, ts] for f in ("x", "y", "yaw"))
    speed = np.hypot(np.asarray(traj.vel_x)[i, ts], np.asarray(traj.vel_y)[i, ts])
    sec.update(sdc_x=_list(x), sdc_y=_list(y), sdc_yaw=_list(yaw), sdc_speed=_list(speed),
               sdc_valid=_list(np.asarray(traj.valid)[i, ts]))
    act = np.asarray(res["action"])[:, i]
    sec["sdc_actions"] = {
        "accel": _list(act[:, 0]), "steering": _list(act[:, 1]),
        "valid": _list(np.asarray(res["action_valid"])[:, i]),
        "note": f"action applied at timestep 10+k (k=0..79), clipped to +-{dyn.max_accel:g} / "
                f"+-{dyn.max_steering:g}",
    }
    sec["all_objects_window"] = _all_objects(mets, sim_valid, window)
    # Other objects' displacement from their log over the window.
    log_valid = np.asarray(log_traj.valid)[:, ts].T
    both = sim_valid & log_valid
    both[:, i] = False
    both[0] = False
    disp = np.hypot(np.asarray(traj.x)[:, ts].T - np.asarray(log_traj.x)[:, ts].T,
                    np.asarray(traj.y)[:, ts].T - np.asarray(log_traj.y)[:, ts].T)
    sec["non_sdc_mean_displacement_from_log_window"] = _round(disp[both].mean()) if both.any() else None
    sec["non_sdc_num_valid_object_steps_window"] = int(both.sum())
    w_sim, w_log = sim_valid[window], log_valid[window]
    sec["num_object_steps_valid_in_sim_but_not_log"] = int((w_sim & ~w_log).sum())
    at_fill = (np.asarray(traj.x)[:, ts].T == -1) & (np.asarray(traj.y)[:, ts].T == -1)
    sec["num_object_steps_at_minus1_minus1"] = int((at_fill[window] & w_sim).sum())
    return sec, np.stack([np.asarray(traj.x)[:, ts], np.asarray(traj.y)[:, ts],
                          np.asarray(traj.yaw)[:, ts]]), np.asarray(traj.valid)[:, ts]


def _versions():
    out = {}
    for pkg in ("pidt", "jax", "jaxlib", "numpy", "flax"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def scenario_report(ps: womd.ParsedScenario, res: dict, full: bool = False) -> dict:
    """The reference-layout dict for one scenario from its slice of `_compute`."""
    sc = ps.scenario
    log = sc.log_trajectory
    meta = sc.object_metadata
    rg = sc.roadgraph_points
    dyn = BicycleModel()
    i = int(np.argmax(meta.is_sdc))
    valid = np.asarray(log.valid)
    types_valid = meta.object_types[meta.is_valid]
    rg_types = rg.types[rg.valid]
    speed = np.hypot(log.vel_x[i], log.vel_y[i])
    report = {
        "scenario_id": ps.scenario_id,
        "source_file": os.path.basename(ps.source),
        "record_index": ps.index,
        "versions": _versions(),
        "config": {
            "max_num_objects": int(log.x.shape[0]),
            "max_num_rg_points": int(rg.x.shape[0]),
            "init_steps": INIT_STEPS,
            "rollout_steps": ROLLOUT_STEPS,
            "dynamics": f"InvertibleBicycleModel(dt={dyn.dt}, max_accel={dyn.max_accel}, "
                        f"max_steering={dyn.max_steering})",
            "env": "pidt.sim planning rollout (controlled_object=SDC)",
        },
        "conventions": CONVENTIONS,
        "sdc_index": i,
        "num_object_slots": int(log.x.shape[0]),
        "num_valid_objects": int(meta.is_valid.sum()),
        "num_objects_valid_any_step": int(valid.any(axis=1).sum()),
        "num_objects_valid_at_t10": int(valid[:, INIT_STEPS - 1].sum()),
        "num_modeled_objects": int(meta.is_modeled.sum()),
        "object_type_counts_valid": {str(k): int(v) for k, v in
                                     zip(*np.unique(types_valid, return_counts=True))},
        "num_roadgraph_points": int(rg.x.shape[0]),
        "num_valid_roadgraph_points": int(rg.valid.sum()),
        "num_valid_road_edge_points": int((rg.valid & np.isin(rg.types, (15, 16))).sum()),
        "roadgraph_type_counts_valid": {str(k): int(v) for k, v in
                                        zip(*np.unique(rg_types, return_counts=True))},
        "sdc": {
            "object_id": int(meta.ids[i]), "object_type": int(meta.object_types[i]),
            "length": _round(log.length[i, 0]), "width": _round(log.width[i, 0]),
            "height": _round(log.height[i, 0]), "num_valid_steps": int(valid[i].sum()),
            "valid": _list(valid[i]), "log_x": _list(log.x[i]), "log_y": _list(log.y[i]),
            "log_yaw": _list(log.yaw[i]), "log_speed": _list(speed),
        },
    }

    # Log replay: sim := log at every step.
    rep = {k: M.MetricResult(np.asarray(v.value), np.asarray(v.valid))
           for k, v in res["replay"].items()}
    steps = np.arange(log.x.shape[1])
    kim = rep["kinematic_infeasibility"]
    kim_valid = kim.valid.copy()
    kim_valid[0] = False  # t = 0 would repeat 0 -> 1 (clamped slice); reported as null
    rep["kinematic_infeasibility"] = M.MetricResult(kim.value, kim_valid)
    lr = {"timesteps": _list(steps)}
    for key in METRICS:
        lr[key] = _list(rep[key].value[:, i])
        lr[f"{key}_valid"] = _list(rep[key].valid[:, i])
    lr["kinematic_infeasibility"][0] = None
    full_steps, window = steps, steps[INIT_STEPS:]
    summary = {}
    for prefix, sel in (("full", full_steps), ("window", window)):
        summary.update(_sdc_summary(prefix, rep, i, sel, valid[i]))
    ld = rep["log_divergence"]
    summary["window_log_divergence_mean"] = _round(ld.value[window, i][ld.valid[window, i]].mean())
    lr["summary"] = summary
    lr["all_objects_window"] = _all_objects(rep, valid.T, window)
    lr["all_objects_full"] = _all_objects(rep, valid.T, full_steps)
    report["log_replay"] = lr

    # Bicycle inverse of each logged SDC transition.
    raw = np.asarray(res["ik_raw"])[:, i]
    clipped = np.asarray(res["ik_clipped"])[:, i]
    ikv = np.asarray(res["ik_valid"])[:, i]
    infeasible = ((np.abs(raw[:, 0]) > M.INFEASIBLE_ACCEL + M.INFEASIBLE_EPS)
                  | (np.abs(raw[:, 1]) > M.INFEASIBLE_STEERING + M.INFEASIBLE_EPS)) & ikv
    win = np.arange(raw.shape[0]) >= INIT_STEPS - 1
    frac = lambda m: _round(m[ikv].mean()) if ikv.any() else None
    report["ik_actions_sdc"] = {
        "timesteps": _list(np.arange(raw.shape[0])), "valid": _list(ikv),
        "accel_raw": _list(raw[:, 0]), "steering_raw": _list(raw[:, 1]),
        "accel_clipped": _list(clipped[:, 0]), "steering_clipped": _list(clipped[:, 1]),
        "infeasible": _list(infeasible),
        "kinematic_infeasibility_rate_all": frac(infeasible),
        "kinematic_infeasibility_rate_window": (
            _round(infeasible[ikv & win].mean()) if (ikv & win).any() else None),
        "num_valid": int(ikv.sum()),
        "fraction_accel_clipped": frac(np.abs(raw[:, 0]) > dyn.max_accel),
        "fraction_steering_clipped": frac(np.abs(raw[:, 1]) > dyn.max_steering),
        "max_abs_accel_raw": _round(np.abs(raw[ikv, 0]).max()) if ikv.any() else None,
        "max_abs_steering_raw": _round(np.abs(raw[ikv, 1]).max()) if ikv.any() else None,
    }

    for name, key in (("rollout_expert_sdc_log_others", "log"),
                      ("rollout_expert_sdc_idm_others", "idm")):
        sec, xyyaw, sim_valid = _rollout_section(res[key], log, i, dyn)
        if full:
            sec["all_objects_sim"] = {
                "note": "arrays [object][k] for timesteps 10..90",
                "x": [_list(r) for r in xyyaw[0]], "y": [_list(r) for r in xyyaw[1]],
                "yaw": [_list(r) for r in xyyaw[2]], "valid": [_list(r) for r in sim_valid],
            }
        report[name] = sec
    return report


def compute_reports(parsed: list, batch_size: int = 8, full: bool = False):
    """Yields one report per parsed scenario; scenarios are scored in batches."""
    num_edges = max(1, max(count_road_edges(p.scenario.roadgraph_points) for p in parsed))
    num_edges = -(-num_edges // 512) * 512  # few distinct shapes, few compilations
    for start in range(0, len(parsed), batch_size):
        chunk = parsed[start:start + batch_size]
        pad = batch_size - len(chunk) if len(parsed) > batch_size else 0
        batch = womd.stack_scenarios([p.scenario for p in chunk] + [chunk[-1].scenario] * pad)
        res = jax.device_get(_compute_batch(batch, num_edges))
        for j, ps in enumerate(chunk):
            yield ps, scenario_report(ps, jax.tree_util.tree_map(lambda a: a[j], res), full)


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m pidt.sim.reference", description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", help="WOMD tf.Example TFRecord files or globs")
    parser.add_argument("--out", required=True, help="directory for <scenario_id>.json")
    parser.add_argument("--max-rg-points", type=int, default=20000,
                        help="pad/trim every roadgraph to this many points (default 20000)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--full", action="store_true",
                        help="also write every object's simulated x, y, yaw, valid")
    args = parser.parse_args(argv)
    parsed = list(womd.read_scenarios(args.files, max_num_rg_points=args.max_rg_points))
    os.makedirs(args.out, exist_ok=True)
    for ps, report in compute_reports(parsed, args.batch_size, args.full):
        path = os.path.join(args.out, f"{ps.scenario_id}.json")
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, path)
    print(f"wrote {len(parsed)} reports to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
