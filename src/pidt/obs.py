"""The policy's observation, built from a simulator state (layout: pidt.obs_types).

Two pure functions, both for one scenario (vmap for batches):

- `prepare(state, cfg)` once per scenario: the goal (the logged SDC's last
  valid position), the logged SDC path with its arc length (the route), and
  the roadgraph points that can ever matter — the
  `roadgraph_candidates` points nearest to the SDC's logged path — so the
  per-step search looks at ~2000 points instead of 20000.
- `observe(state, ctx, cfg)` at `state.timestep`: everything in the SDC frame
  at t.  It reads only steps <= t of `state.sim_trajectory`, so the
  observations of a finished rollout can be rebuilt for every t at once from
  the final state (`observe_rollout`).

Roadgraph grouping: the P*K nearest candidate points, put back in roadgraph
order (WOMD stores each polyline's points consecutively, in driving order),
cut into P runs of K consecutive points.  A run follows one polyline except
where it straddles a polyline end; the per-point features carry the
direction, so the polyline encoder still sees where a run turns.

Route: the logged SDC path (invalid steps filled with the last valid
position, so they add no length) is the navigation route.  At t the route is
the R points at arc lengths s* + spacing * (1..R), s* the arc length of the
path point nearest the SDC: where the route goes, not when (no timing), and
from wherever the SDC has drifted to.  Points past the path's end are masked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pidt.datatypes import RG_MAX_KNOWN_TYPE, NUM_TRAFFIC_LIGHT_STATES
from pidt.obs_types import NUM_RG_TYPES, ObsConfig, Observation
from pidt.sim.state import SimState

PATH_STRIDE = 1  # every logged SDC position counts for the candidate preselection


@struct.dataclass
class ObsContext:
    goal_xy: jnp.ndarray  # [2] world frame
    path_xy: jnp.ndarray  # [T, 2] logged SDC path, invalid steps filled (world frame)
    path_s: jnp.ndarray  # [T] arc length along path_xy (m), nondecreasing
    path_valid: jnp.ndarray  # [T] bool: steps logged valid (candidates for the nearest point)
    rg_xy: jnp.ndarray  # [M, 2]
    rg_dir: jnp.ndarray  # [M, 2]
    rg_type: jnp.ndarray  # [M] int32
    rg_valid: jnp.ndarray  # [M] bool


def obs_config(params_obs) -> ObsConfig:
    """ObsConfig from the `obs` section of params.yaml."""
    return ObsConfig(history=params_obs.history, num_objects=params_obs.num_objects,
                     num_polylines=params_obs.num_polylines,
                     points_per_polyline=params_obs.points_per_polyline,
                     roadgraph_stride=params_obs.roadgraph_stride,
                     route_points=params_obs.route_points, route_spacing_m=params_obs.route_spacing_m)


def prepare(state: SimState, cfg: ObsConfig = ObsConfig(), num_candidates: int = 2000) -> ObsContext:
    log, sdc = state.log_trajectory, state.sdc_index
    lx, ly, lv = log.x[sdc], log.y[sdc], log.valid[sdc]
    steps = jnp.arange(lx.shape[-1])
    last = jnp.max(jnp.where(lv, steps, 0))
    goal = jnp.stack([lx[last], ly[last]])
    path_xy, path_s = _filled_path(lx, ly, lv)

    rg = state.roadgraph_points
    px, py, pv = lx[::PATH_STRIDE], ly[::PATH_STRIDE], lv[::PATH_STRIDE]
    d2 = (rg.x[:, None] - px[None]) ** 2 + (rg.y[:, None] - py[None]) ** 2  # [N, S]
    d2 = jnp.min(jnp.where(pv[None], d2, jnp.inf), axis=1)
    d2 = jnp.where(rg.valid & polyline_stride_mask(rg.ids, cfg.roadgraph_stride), d2, jnp.inf)
    m = min(num_candidates, rg.x.shape[-1])
    _, idx = jax.lax.top_k(-d2, m)
    idx = jnp.sort(idx)  # back to roadgraph (polyline) order
    return ObsContext(
        goal_xy=goal, path_xy=path_xy, path_s=path_s, path_valid=lv,
        rg_xy=jnp.stack([rg.x[idx], rg.y[idx]], -1),
        rg_dir=jnp.stack([rg.dir_x[idx], rg.dir_y[idx]], -1),
        rg_type=rg.types[idx],
        rg_valid=rg.valid[idx] & jnp.isfinite(d2[idx]),
    )


def _filled_path(x, y, valid):
    """[T] logged positions -> ([T, 2] with each invalid step holding the last
    valid position before it (the first valid one before any), [T] arc length)."""
    steps = jnp.arange(x.shape[-1])
    first = jnp.argmax(valid)
    src = jax.lax.cummax(jnp.where(valid, steps, first))
    xy = jnp.stack([x[src], y[src]], -1)
    seg = jnp.sqrt(jnp.sum(jnp.square(xy[1:] - xy[:-1]), -1))
    return xy, jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])


def route_points(ctx: ObsContext, ox, oy, count: int, spacing: float):
    """World-frame route ahead of (ox, oy): [R, 2] points, [R] mask (module docstring)."""
    xy, s = ctx.path_xy, ctx.path_s
    d2 = jnp.where(ctx.path_valid, (xy[:, 0] - ox) ** 2 + (xy[:, 1] - oy) ** 2, jnp.inf)
    s0 = s[jnp.argmin(d2)]
    target = s0 + spacing * (1 + jnp.arange(count, dtype=s.dtype))  # [R]
    # Segment index by comparison (cheaper than searchsorted on XLA:CPU for T = 91).
    i = jnp.clip(jnp.sum(s[None, :] <= target[:, None], axis=1) - 1, 0, s.shape[0] - 2)
    s_lo, s_hi = s[i], s[i + 1]
    frac = jnp.clip((target - s_lo) / jnp.maximum(s_hi - s_lo, 1e-6), 0.0, 1.0)
    pts = xy[i] + frac[:, None] * (xy[i + 1] - xy[i])
    return pts, target <= s[-1]


def polyline_stride_mask(ids, stride: int):
    """[N] bool: the first point of each polyline (a run of equal ids) and
    every `stride`-th point after it."""
    if stride <= 1:
        return jnp.ones(ids.shape, bool)
    n = ids.shape[-1]
    idx = jnp.arange(n)
    start = jnp.concatenate([jnp.ones((1,), bool), ids[1:] != ids[:-1]])
    first = jax.lax.cummax(jnp.where(start, idx, 0))
    return (idx - first) % stride == 0


def _to_frame(x, y, ox, oy, c, s):
    dx, dy = x - ox, y - oy
    return c * dx + s * dy, -s * dx + c * dy


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def observe(state: SimState, ctx: ObsContext, cfg: ObsConfig = ObsConfig()) -> Observation:
    t = state.timestep
    traj = state.sim_trajectory
    sdc = state.sdc_index
    h = cfg.history
    num_steps = traj.x.shape[-1]
    hist_t = t - h + 1 + jnp.arange(h)  # oldest first
    in_log = hist_t >= 0
    hist_c = jnp.clip(hist_t, 0, num_steps - 1)

    ox, oy, oyaw = traj.x[sdc, t], traj.y[sdc, t], traj.yaw[sdc, t]
    c, s = jnp.cos(oyaw), jnp.sin(oyaw)

    def history(rows):  # rows [R] -> features [R, H, 6], mask [R, H]
        take = lambda a: a[rows][:, hist_c]
        x, y = _to_frame(take(traj.x), take(traj.y), ox, oy, c, s)
        yaw = _wrap(take(traj.yaw) - oyaw)
        speed = jnp.sqrt(take(traj.vel_x) ** 2 + take(traj.vel_y) ** 2)
        feats = jnp.stack([x, y, yaw, speed, take(traj.length), take(traj.width)], -1)
        mask = take(traj.valid) & in_log[None]
        return jnp.where(mask[..., None], feats, 0.0), mask

    sdc_feats, sdc_mask = history(sdc[None])

    # Obstacles: the N nearest other objects valid at t.
    num_obj = traj.x.shape[0]
    valid_t = traj.valid[:, t] & (jnp.arange(num_obj) != sdc)
    d2 = (traj.x[:, t] - ox) ** 2 + (traj.y[:, t] - oy) ** 2
    n = min(cfg.num_objects, num_obj - 1)
    _, near = jax.lax.top_k(jnp.where(valid_t, -d2, -jnp.inf), n)
    obj_feats, obj_mask = history(near)
    obj_mask = obj_mask & valid_t[near][:, None]
    obj_feats = jnp.where(obj_mask[..., None], obj_feats, 0.0)
    if n < cfg.num_objects:  # tiny scenes: pad the slots
        pad = cfg.num_objects - n
        obj_feats = jnp.pad(obj_feats, ((0, pad), (0, 0), (0, 0)))
        obj_mask = jnp.pad(obj_mask, ((0, pad), (0, 0)))

    # Roadgraph: the P*K nearest candidates, in roadgraph order.
    k_total = cfg.num_roadgraph_points
    m = ctx.rg_xy.shape[0]
    rd2 = (ctx.rg_xy[:, 0] - ox) ** 2 + (ctx.rg_xy[:, 1] - oy) ** 2
    kk = min(k_total, m)
    _, ridx = jax.lax.top_k(jnp.where(ctx.rg_valid, -rd2, -jnp.inf), kk)
    ridx = jnp.sort(ridx)
    rx, ry = _to_frame(ctx.rg_xy[ridx, 0], ctx.rg_xy[ridx, 1], ox, oy, c, s)
    dx = c * ctx.rg_dir[ridx, 0] + s * ctx.rg_dir[ridx, 1]
    dy = -s * ctx.rg_dir[ridx, 0] + c * ctx.rg_dir[ridx, 1]
    rtype = ctx.rg_type[ridx]
    onehot = jax.nn.one_hot(jnp.where(rtype <= RG_MAX_KNOWN_TYPE, rtype, -1), NUM_RG_TYPES)
    rmask = ctx.rg_valid[ridx]
    rfeats = jnp.where(rmask[:, None], jnp.concatenate([jnp.stack([rx, ry, dx, dy], -1), onehot], -1), 0.0)
    if kk < k_total:
        rfeats = jnp.pad(rfeats, ((0, k_total - kk), (0, 0)))
        rmask = jnp.pad(rmask, (0, k_total - kk))
    rfeats = rfeats.reshape(cfg.num_polylines, cfg.points_per_polyline, -1)
    rmask = rmask.reshape(cfg.num_polylines, cfg.points_per_polyline)

    # Traffic lights at t.
    tl = state.log_traffic_light
    lx, ly = _to_frame(tl.x[:, t], tl.y[:, t], ox, oy, c, s)
    lstate = jax.nn.one_hot(tl.state[:, t], NUM_TRAFFIC_LIGHT_STATES)
    lmask = tl.valid[:, t]
    lfeats = jnp.where(lmask[:, None], jnp.concatenate([jnp.stack([lx, ly], -1), lstate], -1), 0.0)
    lfeats, lmask = _fit_rows(lfeats, lmask, cfg.num_lights)

    gx, gy = _to_frame(ctx.goal_xy[0], ctx.goal_xy[1], ox, oy, c, s)
    route_w, route_mask = route_points(ctx, ox, oy, cfg.route_points, cfg.route_spacing_m)
    route = jnp.stack(_to_frame(route_w[:, 0], route_w[:, 1], ox, oy, c, s), -1)
    route = jnp.where(route_mask[:, None], route, 0.0)
    return Observation(
        sdc=sdc_feats[0], sdc_mask=sdc_mask[0], objects=obj_feats, objects_mask=obj_mask,
        roadgraph=rfeats, roadgraph_mask=rmask, lights=lfeats, lights_mask=lmask,
        goal=jnp.stack([gx, gy]).astype(jnp.float32),
        route=route.astype(jnp.float32), route_mask=route_mask,
    )


def _fit_rows(feats, mask, rows):
    have = feats.shape[0]
    if have >= rows:
        return feats[:rows], mask[:rows]
    return jnp.pad(feats, ((0, rows - have), (0, 0))), jnp.pad(mask, (0, rows - have))


def observe_rollout(final_state: SimState, ctx: ObsContext, timesteps, cfg: ObsConfig = ObsConfig()) -> Observation:
    """Observations at each of `timesteps` [S], rebuilt from a finished rollout."""
    return jax.vmap(lambda t: observe(final_state.replace(timestep=t), ctx, cfg))(timesteps)


def future_positions(state: SimState, timesteps, horizon: int):
    """The episode's own SDC positions at t+1..t+F in the SDC frame at t: [S, F, 2], mask [S, F].

    The PHNN's targets: the motion that actually followed (the simulated
    trajectory of a finished rollout), not the WOMD log — for expert episodes
    the two agree to the expert's drift (~0.2 m), but an exploration episode
    can be tens of metres off its log, and its own motion is what its actions
    produced."""
    traj, sdc = state.sim_trajectory, state.sdc_index
    log = traj
    num_steps = log.x.shape[-1]

    def one(t):
        ox, oy, oyaw = traj.x[sdc, t], traj.y[sdc, t], traj.yaw[sdc, t]
        ft = t + 1 + jnp.arange(horizon)
        fc = jnp.clip(ft, 0, num_steps - 1)
        x, y = _to_frame(log.x[sdc, fc], log.y[sdc, fc], ox, oy, jnp.cos(oyaw), jnp.sin(oyaw))
        mask = (ft < num_steps) & log.valid[sdc, fc]
        return jnp.where(mask[:, None], jnp.stack([x, y], -1), 0.0), mask

    return jax.vmap(one)(timesteps)
