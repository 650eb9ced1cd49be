"""Closed-loop evaluation: every policy on every scenario, 80 steps (sim.rollout_steps), no early
termination, other agents IDM or log playback (paper Tables II-III).

Per scenario (SDC only, steps t0+1 .. t0+80, i.e. the simulated states):
  offroad        1 if the SDC is off-road at any step (Waymax offroad metric)
  collision      1 if its box overlaps a valid object at any step
  kinematic_infeasibility  1 if any transition exceeds the bicycle bounds
  failure        collision or offroad
  ade            mean distance to its logged position over steps where both are valid
  route_progress SDC route progress at the last step: Waymax's sdc_progression
                 where the scenario has route paths, else along its logged path
                 (docs/sim.md); route_paths says which (1 = paths).  Without
                 paths it is undefined (NaN, left out of the mean and counted)
                 where the logged path after the start is shorter than
                 MIN_ROUTE_M: a ratio over a standing SDC's centimetres of
                 jitter means nothing
plus the matching step rates.  Rates in the reports are the share of
scenarios (in %), as Waymax's benchmark reports episodes with an event.

With `field_fn` (pidt.fieldmetrics.evaluation.field_fn(cfg, init_steps), what
the evaluate stage passes) the metrics other benchmarks report are added per
scenario (docs/metrics.md): route (sdc_progression, off_route, wrong_way),
arrival rates, red-light running, at-fault collision, time to collision,
comfort, driving-direction compliance, the aggregate score, and the SDC's
intention class.  This module does not import them, so the training stages'
closed-loop monitor (paper metrics only) does not depend on their code.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from pidt.expert import edge_table_size, others_actor
from pidt.sim import agents
from pidt.sim.rollout import object_metrics_over_time, rollout
from pidt.sim.state import reset

EVAL_METRICS = ("overlap", "offroad", "log_divergence", "kinematic_infeasibility", "sdc_progress")
SCENARIO_KEYS = ("offroad", "collision", "kinematic_infeasibility", "failure", "ade", "route_progress",
                 "offroad_step_rate", "collision_step_rate", "final_displacement")
# Route progress needs a route: the logged SDC path from the start of the
# simulated segment on must be at least a car length (it averages 0.6 m/s
# over the 8 s); shorter ones (a standing SDC) are excluded and counted.
MIN_ROUTE_M = 5.0

# actor_builder(policy_params) -> Actor controlling the SDC; built inside jit
# so that learned weights are arguments, not constants.
ActorBuilder = Callable[[Any], agents.Actor]
# field_fn(final, paper) -> {metric: [B]}: extra per-scenario metrics of a
# batch of finished rollouts (final: {"state", "timesteps", "metrics",
# "log_route_ok"}, batched; paper: {"offroad", "collision"} [B]).
FieldFn = Callable[[dict, dict], dict]


def logged_path_length(log, sdc, t0):
    """Arc length (m) of the SDC's valid logged positions from step t0 on."""
    x, y, v = log.x[sdc], log.y[sdc], log.valid[sdc]
    keep = v & (jnp.arange(x.shape[-1]) >= t0)
    seg = jnp.sqrt(jnp.diff(x) ** 2 + jnp.diff(y) ** 2)
    return jnp.sum(jnp.where(keep[1:] & keep[:-1], seg, 0.0))


def scenario_summary(m: dict, sdc_valid, route_length=jnp.inf) -> dict:
    """Per-scenario numbers from SDC metrics [S+1] (index 0 = the start state);
    route_length: the logged path length after the start (logged_path_length)."""
    sim = lambda name: (m[name].value[1:], m[name].valid[1:])
    ov, ov_ok = sim("overlap")
    off, _ = sim("offroad")
    off_ok = sdc_valid[1:]  # offroad's own flag is always true (Waymax quirk)
    kim, kim_ok = sim("kinematic_infeasibility")
    div, div_ok = sim("log_divergence")
    prog, prog_ok = m["sdc_progress"].value[-1], m["sdc_progress"].valid[-1]
    anyv = lambda v, ok: jnp.any((v > 0) & ok).astype(jnp.float32)
    rate = lambda v, ok: jnp.sum((v > 0) & ok) / jnp.maximum(jnp.sum(ok), 1)
    collision, offroad = anyv(ov, ov_ok), anyv(off, off_ok)
    last_ok = jnp.max(jnp.where(div_ok, jnp.arange(div.shape[0]), -1))
    return {
        "offroad": offroad,
        "collision": collision,
        "kinematic_infeasibility": anyv(kim, kim_ok),
        "failure": jnp.maximum(offroad, collision),
        "ade": jnp.sum(jnp.where(div_ok, div, 0.0)) / jnp.maximum(jnp.sum(div_ok), 1),
        "route_progress": jnp.where(prog_ok & (route_length >= MIN_ROUTE_M), prog, jnp.nan),
        "offroad_step_rate": rate(off, off_ok),
        "collision_step_rate": rate(ov, ov_ok),
        "final_displacement": jnp.where(last_ok >= 0, div[jnp.maximum(last_ok, 0)], jnp.nan),
    }


@functools.lru_cache(maxsize=32)
def _compiled(actor_builder: ActorBuilder, others: str, init_steps: int, num_steps: int, max_edge: int,
              keep_paths: bool, keep_final: bool = False):
    """jit(vmap) of one closed-loop run: (per-scenario results, the finished
    rollout for the field metrics when keep_final, else None)."""
    def run(scenario, policy_params):
        state = reset(scenario, max_edge, init_steps)
        actor = agents.combine(actor_builder(policy_params), others_actor(others))
        out = rollout(state, actor, num_steps, (), init_steps)
        sdc = state.sdc_index
        m = object_metrics_over_time(out.final_state, sdc, out.timesteps, EVAL_METRICS, init_steps)
        traj = out.final_state.sim_trajectory
        res = scenario_summary(m, traj.valid[sdc, out.timesteps],
                               logged_path_length(state.log_trajectory, sdc, init_steps - 1))
        if keep_paths:
            res["sdc_xy"] = jnp.stack([traj.x[sdc, out.timesteps], traj.y[sdc, out.timesteps]], -1)
            res["overlap_steps"] = m["overlap"].value
            res["offroad_steps"] = m["offroad"].value
            # Every object's simulated pose [O, T], so a render draws the other
            # agents where they were (IDM moves them off their log), not where the log had them.
            for k in ("x", "y", "yaw", "valid"):
                res[f"objects_{k}"] = getattr(traj, k)
        final = {"state": out.final_state, "timesteps": out.timesteps, "metrics": m,
                 "log_route_ok": logged_path_length(state.log_trajectory, sdc, init_steps - 1) >= MIN_ROUTE_M
                 } if keep_final else None
        return res, final

    return jax.jit(jax.vmap(run, in_axes=(0, None)))


def evaluate_batch(actor_builder: ActorBuilder, policy_params, batch_scenario, *, others: str,
                   init_steps: int = 11, num_steps: int = 80, keep_paths: bool = False,
                   field_fn: FieldFn | None = None, max_edge_points: int | None = None) -> dict:
    """Per-scenario results (numpy [B]) for one batched Scenario: the paper's
    metrics, and field_fn's where given (see FieldFn).  max_edge_points: the
    road-edge table's static size (default: the batch's own, edge_table_size);
    a larger table only adds empty chunks, so the results do not change."""
    if max_edge_points is None:
        max_edge_points = edge_table_size(batch_scenario.roadgraph_points)
    fn = _compiled(actor_builder, others, init_steps, num_steps, max_edge_points, keep_paths,
                   field_fn is not None)
    res, final = fn(batch_scenario, policy_params)
    if field_fn is not None:
        res = {**res, **field_fn(final, {k: res[k] for k in ("offroad", "collision")})}
    return jax.tree_util.tree_map(np.asarray, res)


def evaluate_scenarios(actor_builder: ActorBuilder, policy_params, parsed: list, *, others: str,
                       batch_size: int = 8, init_steps: int = 11, num_steps: int = 80,
                       keep_paths: bool = False, field_fn: FieldFn | None = None) -> dict:
    """Runs every scenario (list of ParsedScenario); returns arrays [num_scenarios]."""
    from pidt.womd.reader import stack_scenarios

    # One road-edge table size for the whole list: each batch's own would
    # compile the closed-loop program once per distinct size (two on the
    # default's 64 validation scenarios), per policy and agent kind.
    max_edge = max(edge_table_size(p.scenario.roadgraph_points) for p in parsed)
    parts = []
    for i in range(0, len(parsed), batch_size):
        chunk = parsed[i:i + batch_size]
        padded = chunk + [chunk[-1]] * (batch_size - len(chunk))
        res = evaluate_batch(actor_builder, policy_params, stack_scenarios([p.scenario for p in padded]),
                             others=others, init_steps=init_steps, num_steps=num_steps, keep_paths=keep_paths,
                             field_fn=field_fn, max_edge_points=max_edge)
        parts.append({k: v[:len(chunk)] for k, v in res.items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# Per-scenario arrays that are not metrics to average.
_NOT_METRICS = ("intention", "sdc_xy", "overlap_steps", "offroad_steps",
                "objects_x", "objects_y", "objects_yaw", "objects_valid")
# Averaged in their unit, not as a share in %: metres, and the field metrics'
# seconds and metres (pidt.fieldmetrics.NOT_PERCENT; a test keeps them equal).
_NOT_PERCENT = ("ade", "final_displacement", "min_ttc", "against_direction_m")


def metric_keys(per_scenario: dict) -> list:
    """The metrics of a result, in order: the paper's (SCENARIO_KEYS), then the field metrics."""
    rest = [k for k in per_scenario if k not in SCENARIO_KEYS and k not in _NOT_METRICS]
    return [k for k in SCENARIO_KEYS if k in per_scenario] + rest


def aggregate(per_scenario: dict, mask=None) -> dict:
    """Scenario means (of the scenarios in `mask`, default all): event rates and
    shares in %, ADE / displacement in m, route progress in %, min TTC in s;
    NaN entries (e.g. route metrics without route paths) are left out."""
    out = {}
    for k in metric_keys(per_scenario):
        v = np.asarray(per_scenario[k], np.float64)
        if mask is not None:
            v = v[np.asarray(mask, bool)]
        mean = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        out[k] = mean if k in _NOT_PERCENT else 100.0 * mean
    # How many scenarios the route-progress mean is over (the others have no route).
    prog = np.asarray(per_scenario["route_progress"], np.float64)
    out["route_progress_scenarios"] = float(np.isfinite(prog if mask is None else prog[np.asarray(mask, bool)]).sum())
    return out


def mean_std(runs: list[dict]) -> dict:
    """Across training seeds: {metric: {"mean": .., "std": ..}} (population std; 0 for one seed)."""
    return {k: {"mean": float(np.mean([r[k] for r in runs])), "std": float(np.std([r[k] for r in runs]))}
            for k in runs[0]}


# Non-learned policies (their builders ignore the params argument).
def log_expert(_params) -> agents.Actor:
    return agents.expert_actor()


def constant_velocity(_params) -> agents.Actor:
    return agents.constant_velocity_actor()
