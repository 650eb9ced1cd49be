"""Every field metric of one closed-loop episode, from the finished rollout
(SDC row only, vectorised over its timesteps; runs inside the evaluation's
jit(vmap) over scenarios)."""

from __future__ import annotations

import jax.numpy as jnp

from pidt.fieldmetrics import collision, comfort, intention, rules, score, ttc
from pidt.sim import route

# Per-scenario keys, besides the arrival_<pct> of the configured thresholds.
ROUTE_KEYS = ("route_paths", "route_progress_log", "sdc_progression", "off_route", "off_route_step_rate",
              "wrong_way", "wrong_way_step_rate")
RULE_KEYS = ("red_light", "at_fault_collision", "min_ttc", "ttc_violation", "ttc_step_rate",
             "comfort_violation", "comfort_step_rate", "direction_compliance", "against_direction_m",
             "making_progress", "score")
# Reported as a share of scenarios (or of steps), in %; the others in their unit.
NOT_PERCENT = ("min_ttc", "against_direction_m")


def field_keys(cfg) -> tuple:
    """Every per-scenario field metric for config `cfg` (pidt.config.FieldMetrics)."""
    return (ROUTE_KEYS + tuple(score.arrival_key(x) for x in cfg.arrival_thresholds)
            + ("arrival_mean",) + RULE_KEYS)


def _any(v, ok):
    return jnp.any(v & ok).astype(jnp.float32)


def _rate(v, ok):
    return jnp.sum(v & ok) / jnp.maximum(jnp.sum(ok), 1)


def field_summary(final, i, timesteps, m: dict, paper: dict, cfg, init_steps: int, dt: float = 0.1,
                  log_route_ok=True) -> dict:
    """Field metrics of row i (the SDC) over `timesteps` [S+1] (the reset state,
    then each simulated step) of a finished rollout.

    m: the SDC's per-step metrics over `timesteps` (needs "sdc_progress");
    paper: its paper-metric summary (offroad, collision 0/1);
    log_route_ok: the logged path is long enough to measure progress along
    (pidt.evaluate.MIN_ROUTE_M).  Without route paths and without that, route
    progress, the arrival rates, making progress and the score are undefined
    (NaN: left out of the means, which count the scenarios they are over).
    Returns per-scenario scalars (field_keys(cfg), "intention", and the
    route progress the reports use: "route_progress")."""
    traj, log = final.sim_trajectory, final.log_trajectory
    nan = jnp.float32(jnp.nan)
    out = {"intention": intention.classify(log.x[i], log.y[i], log.yaw[i], log.vel_x[i], log.vel_y[i],
                                           log.valid[i], init_steps - 1, cfg.intention)}

    # Route progress: Waymax's progression where the scenario has route paths,
    # else along the logged SDC path (pidt.sim.metrics.sdc_progress).
    log_prog, log_ok = m["sdc_progress"].value, m["sdc_progress"].valid & log_route_ok
    if final.sdc_paths is not None:
        r = route.route_over_time(final, i, timesteps)
        paths = final.sdc_paths
        has = jnp.any(paths.valid & paths.on_route)
        prog, prog_ok = r["sdc_progression"]
        (off, off_ok), (ww, ww_ok) = r["sdc_off_route"], r["sdc_wrongway"]
        sim = lambda a: a[1:]
        out.update({
            "route_paths": has.astype(jnp.float32),
            "sdc_progression": jnp.where(has & prog_ok[-1], prog[-1], nan),
            "off_route": jnp.where(has, _any(sim(off) > 0, sim(off_ok)), nan),
            "off_route_step_rate": jnp.where(has, _rate(sim(off) > 0, sim(off_ok)), nan),
            "wrong_way": jnp.where(has, _any(sim(ww) > 0, sim(ww_ok)), nan),
            "wrong_way_step_rate": jnp.where(has, _rate(sim(ww) > 0, sim(ww_ok)), nan),
        })
        progress = jnp.where(has, prog, log_prog)
        progress_ok = jnp.where(has, prog_ok, log_ok)
        defined = has | log_route_ok
    else:
        out.update({"route_paths": jnp.float32(0.0), **{k: nan for k in ROUTE_KEYS[2:]}})
        progress, progress_ok = log_prog, log_ok
        defined = jnp.asarray(log_route_ok)
    out["route_progress_log"] = jnp.where(log_ok[-1], log_prog[-1], nan)
    final_progress = jnp.where(progress_ok[-1], progress[-1], nan)
    out["route_progress"] = final_progress
    arrivals = score.arrivals(progress[1:], progress_ok[1:], paper["offroad"], paper["collision"],
                              cfg.arrival_thresholds)
    out.update({k: jnp.where(defined, v, nan) for k, v in arrivals.items()})

    sim_steps = timesteps[1:]
    sdc_ok = traj.valid[i, sim_steps]
    out["red_light"] = jnp.any(rules.red_light_violations(final, i, timesteps, cfg)).astype(jnp.float32)
    faults = collision.at_fault_onsets(traj, i, timesteps, cfg.moving_speed, cfg.fault_zone)
    out["at_fault_collision"] = jnp.any(faults).astype(jnp.float32)
    t = ttc.ttc_over_time(traj, i, sim_steps, cfg.moving_speed)
    out["min_ttc"] = jnp.minimum(jnp.min(jnp.where(sdc_ok, t, jnp.inf)), cfg.ttc_horizon_s)
    under = t < cfg.ttc_bound_s
    out["ttc_violation"], out["ttc_step_rate"] = _any(under, sdc_ok), _rate(under, sdc_ok)
    bad, scored = comfort.comfort_violations(traj, i, sim_steps, cfg.comfort, dt)
    out["comfort_violation"], out["comfort_step_rate"] = _any(bad, scored), _rate(bad, scored)
    out["direction_compliance"], out["against_direction_m"] = rules.direction_compliance(final, i, timesteps, cfg)
    out["making_progress"] = jnp.where(defined, score.making_progress(final_progress, cfg.min_progress), nan)
    out["score"] = jnp.where(defined, score.aggregate_score(
        at_fault_collision=out["at_fault_collision"], offroad=paper["offroad"], red_light=out["red_light"],
        direction_compliance=out["direction_compliance"], progress=final_progress,
        ttc_violation=out["ttc_violation"], comfort_violation=out["comfort_violation"],
        min_progress=cfg.min_progress, weights=cfg.score), nan)
    return {k: jnp.asarray(v, jnp.int32 if k == "intention" else jnp.float32) for k, v in out.items()}
