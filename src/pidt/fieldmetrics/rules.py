"""Traffic rules: red-light running and driving-direction compliance.

Red-light running.  Each traffic-light slot names the lane it controls and
a stop point (WOMD: where that lane must stop; the synthetic scenes put it
at the start of the junction connector).  The lane's direction there is the
chord over its first roadgraph points.  The SDC runs the light at step t
when its front bumper crosses the line through the stop point across that
direction between t-1 and t (within `red_light_lateral_m` of the point across
the lane, heading within 60 degrees of the lane's), the light is valid and in
a stop state (4 stop, 1 arrow stop; flashing stop 7 is a stop sign and not
counted), and the lane the SDC follows afterwards is that light's lane: of
the lights sharing the stop point (left, straight and right movements of one
approach do), the one whose lane points are nearest to the SDC on average
over the next `red_light_follow_steps` steps.

Driving-direction compliance (nuPlan).  At each step the SDC's displacement
is projected on the direction of the lane point nearest to it (lane types
0-3, within `direction_lane_radius_m`; none: no contribution); these are
summed over windows of `direction_window_steps`.  The most it went against
the lane in one window scores 1.0 below `direction_ok_m`, 0.5 below
`direction_bad_m`, else 0.0.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

RED_STATES = (1, 4)  # arrow stop, stop
LANE_POINTS = 64  # roadgraph points kept per controlled lane (32 m at WOMD's 0.5 m spacing)
SAME_STOP_POINT_M = 1.0
HEADING_TOLERANCE = math.radians(60.0)
_CHORD = 4  # lane points spanned by the chord that gives the lane's direction


def _lane_points(rg, lane_id):
    """The first LANE_POINTS roadgraph points [M] (by index) of lane `lane_id`: (index, valid)."""
    n = rg.x.shape[-1]
    mask = rg.valid & (rg.types >= 0) & (rg.types <= 3) & (rg.ids == lane_id)
    score = jnp.where(mask, -jnp.arange(n, dtype=jnp.float32), -jnp.float32(n + 1))
    _, idx = jax.lax.top_k(score, min(LANE_POINTS, n))
    return jnp.sort(idx), mask[jnp.sort(idx)]


def red_light_violations(final, i, timesteps, cfg):
    """[S] bool: row i runs a red light between timesteps[k] and timesteps[k+1]."""
    tl, rg, traj = final.log_traffic_light, final.roadgraph_points, final.sim_trajectory
    first = jnp.argmax(tl.valid, axis=-1)  # [L] first valid step of each light
    take_first = lambda a: jnp.take_along_axis(a, first[:, None], axis=-1)[:, 0]
    lane_id, sx, sy = take_first(tl.lane_ids), take_first(tl.x), take_first(tl.y)
    idx, pvalid = jax.vmap(lambda lid: _lane_points(rg, lid))(lane_id)  # [L, M]
    px, py = rg.x[idx], rg.y[idx]
    count = pvalid.sum(-1)
    found = tl.valid.any(-1) & (count >= 2)
    j = jnp.clip(jnp.minimum(_CHORD, count - 1), 0, None)
    ux = jnp.take_along_axis(px, j[:, None], -1)[:, 0] - px[:, 0]
    uy = jnp.take_along_axis(py, j[:, None], -1)[:, 0] - py[:, 0]
    norm = jnp.maximum(jnp.hypot(ux, uy), 1e-6)
    ux, uy = ux / norm, uy / norm  # [L] lane direction at its start

    # The SDC's front bumper and centre at each timestep.
    at = lambda a: a[i, timesteps]
    x, y, yaw, length, valid = at(traj.x), at(traj.y), at(traj.yaw), at(traj.length), at(traj.valid)
    fx, fy = x + length / 2 * jnp.cos(yaw), y + length / 2 * jnp.sin(yaw)
    rx, ry = fx[None] - sx[:, None], fy[None] - sy[:, None]  # [L, S+1]
    along = rx * ux[:, None] + ry * uy[:, None]
    across = jnp.abs(-rx * uy[:, None] + ry * ux[:, None])
    aligned = jnp.cos(yaw[None] - jnp.arctan2(uy, ux)[:, None]) > math.cos(HEADING_TOLERANCE)
    state = tl.state[:, timesteps[1:]]
    red = tl.valid[:, timesteps[1:]] & ((state == RED_STATES[0]) | (state == RED_STATES[1]))
    cross = ((along[:, :-1] < 0) & (along[:, 1:] >= 0) & (across[:, 1:] < cfg.red_light_lateral_m)
             & aligned[:, 1:] & valid[None, :-1] & valid[None, 1:] & found[:, None])

    # Which lane it follows: mean distance from its centre to each lane's
    # points over the next steps (cumulative sums over the timesteps).
    d = jnp.sqrt((x[None, :, None] - px[:, None, :]) ** 2 + (y[None, :, None] - py[:, None, :]) ** 2)
    d = jnp.min(jnp.where(pvalid[:, None, :], d, jnp.inf), axis=-1)  # [L, S+1]
    d = jnp.where(valid[None], jnp.minimum(d, 1e6), 0.0)
    csum = jnp.concatenate([jnp.zeros_like(d[:, :1]), jnp.cumsum(d, -1)], -1)
    ccnt = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(valid.astype(jnp.float32))])
    k = jnp.arange(1, timesteps.shape[0])
    end = jnp.minimum(k + cfg.red_light_follow_steps, timesteps.shape[0] - 1)
    follow = (csum[:, end + 1] - csum[:, k]) / jnp.maximum(ccnt[end + 1] - ccnt[k], 1.0)[None]  # [L, S]
    same = (jnp.hypot(sx[:, None] - sx[None], sy[:, None] - sy[None]) < SAME_STOP_POINT_M) & (
        ux[:, None] * ux[None] + uy[:, None] * uy[None] > math.cos(math.radians(45.0))) & found[:, None] & found[None]
    best = jnp.min(jnp.where(same[:, :, None], follow[None], jnp.inf), axis=1)  # [L, S]
    chosen = follow <= best + 1e-3
    return jnp.any(cross & red & chosen, axis=0)


def direction_compliance(final, i, timesteps, cfg):
    """(score, most metres against the lane direction in one window) of row i."""
    rg, traj = final.roadgraph_points, final.sim_trajectory
    lane = rg.valid & (rg.types >= 0) & (rg.types <= 3)
    x, y, valid = traj.x[i, timesteps], traj.y[i, timesteps], traj.valid[i, timesteps]

    def along_best_lane(qx, qy, dx, dy):
        # The step's displacement along the best-aligned lane point within
        # the radius: against traffic only when every lane centre there runs
        # against the motion (at intersections lanes of many directions overlap).
        near = lane & ((rg.x - qx) ** 2 + (rg.y - qy) ** 2 < cfg.direction_lane_radius_m ** 2)
        along = jnp.where(near, dx * rg.dir_x + dy * rg.dir_y, -jnp.inf)
        return jnp.where(near.any(), jnp.max(along), 0.0)

    move = jax.vmap(along_best_lane)(x[1:], y[1:], x[1:] - x[:-1], y[1:] - y[:-1])
    move = jnp.where(valid[1:] & valid[:-1], move, 0.0)
    c = jnp.concatenate([jnp.zeros(1), jnp.cumsum(move)])
    w = cfg.direction_window_steps
    k = jnp.arange(1, c.shape[0])
    window = c[k] - c[jnp.maximum(k - w, 0)]
    against = jnp.maximum(0.0, jnp.max(-window))
    score = jnp.where(against < cfg.direction_ok_m, 1.0, jnp.where(against < cfg.direction_bad_m, 0.5, 0.0))
    return score, against
