"""Waymax's route metrics of the SDC: progression, off-route and wrong-way.

They read the SDC's route paths (`SimState.sdc_paths`, WOMD `path_samples/*`),
which public WOMD v1.2 lacks; pidt's synthetic scenarios carry them.  The
definitions are Waymax's (metrics/route.py, metrics/roadgraph.py), with 2-D
distances from the SDC's centre to the path points:

- sdc_progression: the valid on-route path nearest to the SDC now is the
  reference; on it, the arc length of the point nearest to the SDC now, to the
  logged SDC at log step 0 and at the last log step give
  (now - start) / (end - start), or 1 when end == start.  Invalid (value 0)
  when the SDC is invalid now or no on-route path has a valid point.
- sdc_off_route: off route when the nearest on-route point is more than 5 m
  away, or more than 2 m farther than the nearest off-route point; value =
  that on-route distance when off route, else 0; invalid (0) when the distance
  is not finite (SDC invalid, or no valid on-route point).
- sdc_wrongway: distance to the nearest valid point of any path; value 0 when
  below 3.5 m, else that distance; invalid when no path point is valid (Waymax
  does not look at the SDC's validity here).

Each state-based metric returns a MetricResult [O] with the value on the SDC
row (invalid elsewhere), like `metrics.sdc_progress`; `route_over_time`
computes all three for a finished rollout, vectorised over its timesteps, with
one pass over the path points per step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pidt import datatypes as dt

MAX_DISTANCE_TO_ROUTE_PATH = 5.0  # m (off-route)
MAX_RELATIVE_DISTANCE_TO_OFF_ROUTE_PATH = 2.0  # m (off-route)
WRONG_WAY_THRESHOLD = 3.5  # m
FULL_PROGRESS = 1.0  # progress when the logged SDC does not move along the route

ROUTE_METRICS = ("sdc_progression", "sdc_off_route", "sdc_wrongway")


def _nearest_per_path(paths: dt.Paths, qx, qy):
    """(distance [P], index [P]) of each path's nearest valid point to (qx, qy); inf / 0 if none."""
    d = jnp.sqrt((paths.x - qx) ** 2 + (paths.y - qy) ** 2)
    d = jnp.where(paths.valid, d, jnp.inf)
    k = jnp.argmin(d, axis=-1)
    return jnp.take_along_axis(d, k[:, None], axis=-1)[:, 0], k


def _arc_at(paths: dt.Paths, k):
    """arc_length [P] at point k [P] of each path."""
    return jnp.take_along_axis(paths.arc_length, k[:, None], axis=-1)[:, 0]


def logged_route_ends(paths: dt.Paths, log_x, log_y):
    """Per path, the arc length nearest to the logged SDC at the first and the
    last log step: (start [P], end [P]).  log_x, log_y: the SDC's log [T]."""
    _, k0 = _nearest_per_path(paths, log_x[0], log_y[0])
    _, k1 = _nearest_per_path(paths, log_x[-1], log_y[-1])
    return _arc_at(paths, k0), _arc_at(paths, k1)


def route_at(paths: dt.Paths, qx, qy, q_valid, start, end) -> dict:
    """The three metrics for an SDC at (qx, qy) (valid q_valid), given the
    paths' logged start / end arc lengths [P]: {name: (value, valid)} scalars."""
    dist, k = _nearest_per_path(paths, qx, qy)
    on = paths.on_route[:, 0]
    # Progression and off-route only see a valid SDC.
    dist_sdc = jnp.where(q_valid, dist, jnp.inf)
    on_dist = jnp.where(on, dist_sdc, jnp.inf)
    off_dist = jnp.where(~on, dist_sdc, jnp.inf)
    ref = jnp.argmin(on_dist)
    min_on, min_off = on_dist[ref], jnp.min(off_dist)

    now = _arc_at(paths, k)[ref]
    s0, s1 = start[ref], end[ref]
    progress = jnp.where(s1 == s0, FULL_PROGRESS, (now - s0) / jnp.where(s1 == s0, 1.0, s1 - s0))
    prog_ok = jnp.isfinite(min_on)

    off = (min_on > MAX_DISTANCE_TO_ROUTE_PATH) | (min_on - min_off > MAX_RELATIVE_DISTANCE_TO_OFF_ROUTE_PATH)
    off_value = jnp.where(off, min_on, 0.0)
    off_ok = jnp.isfinite(off_value)

    nearest = jnp.min(dist)
    ww_ok = jnp.isfinite(nearest)
    ww = jnp.where((nearest < WRONG_WAY_THRESHOLD) | ~ww_ok, 0.0, nearest)
    f32 = lambda v: v.astype(jnp.float32)
    return {
        "sdc_progression": (f32(jnp.where(prog_ok, progress, 0.0)), prog_ok),
        "sdc_off_route": (f32(jnp.where(off_ok, off_value, 0.0)), off_ok),
        "sdc_wrongway": (f32(ww), ww_ok),
    }


def _require_paths(state):
    if state.sdc_paths is None:
        raise ValueError("SimState.sdc_paths required for the route metrics (the scenario has no "
                         "path_samples; route progress falls back to metrics.sdc_progress)")
    return state.sdc_paths


def _sdc_state_metric(state, name):
    from pidt.sim.metrics import MetricResult

    paths = _require_paths(state)
    i = state.sdc_index
    sim, log = state.sim_trajectory, state.log_trajectory
    t = state.timestep
    start, end = logged_route_ends(paths, log.x[i], log.y[i])
    value, valid = route_at(paths, sim.x[i, t], sim.y[i, t], sim.valid[i, t], start, end)[name]
    is_sdc = jnp.arange(log.x.shape[0]) == i
    return MetricResult(jnp.where(is_sdc, value, 0.0), is_sdc & valid)


def sdc_progression(state):
    """Waymax's route progression of the SDC at the current timestep."""
    return _sdc_state_metric(state, "sdc_progression")


def sdc_off_route(state):
    """Waymax's off-route distance of the SDC (0 while on route)."""
    return _sdc_state_metric(state, "sdc_off_route")


def sdc_wrongway(state):
    """Waymax's wrong-way distance of the SDC (0 within 3.5 m of a path)."""
    return _sdc_state_metric(state, "sdc_wrongway")


def route_over_time(final_state, i, timesteps) -> dict:
    """Row i's (the SDC's) route metrics at each of `timesteps` [S] of a finished
    rollout: {name: (value [S], valid [S])}, equal to the state-based metrics at
    those timesteps.

    Every metric needs only two nearest points per step: the nearest valid
    on-route point (its path is progression's reference path, its arc length
    the SDC's) and the nearest valid off-route point; both come from the
    chunk-bounded search of the road-edge table (metrics.nearest_point, 2-D
    here), so each step reads a few hundred of the P x K points, not all."""
    from pidt.sim.metrics import nearest_point
    from pidt.sim.state import point_table

    paths = _require_paths(final_state)
    sim, log = final_state.sim_trajectory, final_state.log_trajectory
    start, end = logged_route_ends(paths, log.x[i], log.y[i])
    num_paths, num_points = paths.x.shape
    flat = lambda a: jnp.broadcast_to(a, (num_paths, num_points)).reshape(-1)
    px, py, valid, on = flat(paths.x), flat(paths.y), flat(paths.valid), flat(paths.on_route)
    zero = jnp.zeros_like(px)
    qx, qy, q_valid = sim.x[i, timesteps], sim.y[i, timesteps], sim.valid[i, timesteps]
    qz = jnp.zeros_like(qx)

    def nearest(mask):
        k = nearest_point(point_table(px, py, zero, valid & mask), qx, qy, qz, settle_empty=False)
        d = jnp.sqrt((qx - px[k]) ** 2 + (qy - py[k]) ** 2)
        return k, jnp.where(valid[k] & mask[k], d, jnp.inf)

    k_on, d_on = nearest(on)
    _, d_off = nearest(~on)
    ref = k_on // num_points
    now = flat(paths.arc_length)[k_on]
    s0, s1 = start[ref], end[ref]

    min_on = jnp.where(q_valid, d_on, jnp.inf)
    min_off = jnp.where(q_valid, d_off, jnp.inf)
    progress = jnp.where(s1 == s0, FULL_PROGRESS, (now - s0) / jnp.where(s1 == s0, 1.0, s1 - s0))
    prog_ok = jnp.isfinite(min_on)
    off = (min_on > MAX_DISTANCE_TO_ROUTE_PATH) | (min_on - min_off > MAX_RELATIVE_DISTANCE_TO_OFF_ROUTE_PATH)
    off_value = jnp.where(off, min_on, 0.0)
    off_ok = jnp.isfinite(off_value)
    nearest_any = jnp.minimum(d_on, d_off)  # wrong-way ignores the SDC's validity, as Waymax
    ww_ok = jnp.isfinite(nearest_any)
    f32 = lambda v: v.astype(jnp.float32)
    return {
        "sdc_progression": (f32(jnp.where(prog_ok, progress, 0.0)), prog_ok),
        "sdc_off_route": (f32(jnp.where(off_ok, off_value, 0.0)), off_ok),
        "sdc_wrongway": (f32(jnp.where((nearest_any < WRONG_WAY_THRESHOLD) | ~ww_ok, 0.0, nearest_any)), ww_ok),
    }
