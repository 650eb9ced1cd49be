"""Time to collision of the SDC under constant velocities.

At step t every box keeps its yaw and moves with its velocity at t.  Two boxes
overlap while, on each of the four separating axes (two per box), their
projected intervals overlap; a constant relative velocity shifts one
interval linearly in time, so each axis gives an open time window and the
pair collides in the intersection of the four (exact, no time sampling).  The
SDC's TTC at t is the earliest future start of such a window over the valid
objects ahead of it (centre ahead along its heading) that it does not already
overlap; infinite when there is none or the SDC stands (speed below
`moving_speed`).  nuPlan's time-to-collision metric, without its time grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pidt.sim import geometry

_EPS = 1e-9


def _window(a_lo, a_hi, b_lo, b_hi, rate):
    """Times (lo, hi) when [b_lo, b_hi] + rate * tau strictly overlaps [a_lo, a_hi]."""
    now = (jnp.minimum(a_hi, b_hi) - jnp.maximum(a_lo, b_lo)) > 0
    safe = jnp.where(jnp.abs(rate) > _EPS, rate, 1.0)
    t1, t2 = (a_lo - b_hi) / safe, (a_hi - b_lo) / safe
    moving = jnp.abs(rate) > _EPS
    lo = jnp.where(moving, jnp.minimum(t1, t2), jnp.where(now, -jnp.inf, jnp.inf))
    hi = jnp.where(moving, jnp.maximum(t1, t2), jnp.where(now, jnp.inf, -jnp.inf))
    return lo, hi


def _axes(yaw):
    """The two unit axes [..., 2, 2] (along, across) of boxes with heading yaw."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)


def ttc_at(traj, i, t, moving_speed):
    """Row i's time to collision (s, inf if none) at step t."""
    take = lambda a: a[..., t]
    x, y, yaw, length, width, valid = (take(traj.x), take(traj.y), take(traj.yaw), take(traj.length),
                                       take(traj.width), take(traj.valid))
    vel = jnp.stack([take(traj.vel_x), take(traj.vel_y)], -1)  # [O, 2]
    corners = geometry.box_corners(x, y, yaw, length, width)  # [O, 4, 2]
    rel = vel - vel[i]  # the others' velocity relative to the SDC
    axes = jnp.concatenate([jnp.broadcast_to(_axes(yaw[i]), (x.shape[-1], 2, 2)), _axes(yaw)], -2)  # [O, 4, 2]
    proj_mine = jnp.einsum("ck,oak->oac", corners[i], axes)  # [O, 4 axes, 4 corners]
    proj_theirs = jnp.einsum("ock,oak->oac", corners, axes)
    rate = jnp.einsum("ok,oak->oa", rel, axes)
    lo, hi = _window(proj_mine.min(-1), proj_mine.max(-1), proj_theirs.min(-1), proj_theirs.max(-1), rate)
    start, end = lo.max(-1), hi.min(-1)  # [O]
    heading = jnp.stack([jnp.cos(yaw[i]), jnp.sin(yaw[i])])
    ahead = (jnp.stack([x - x[i], y - y[i]], -1) @ heading) > 0
    future = (start >= 0) & (start < end)
    eligible = valid & valid[i] & (jnp.arange(x.shape[-1]) != i) & ahead & future
    ttc = jnp.min(jnp.where(eligible, start, jnp.inf))
    moving = jnp.hypot(vel[i, 0], vel[i, 1]) >= moving_speed
    return jnp.where(moving, ttc, jnp.inf)


def ttc_over_time(traj, i, timesteps, moving_speed):
    """[S] time to collision of row i at each timestep."""
    return jax.vmap(lambda t: ttc_at(traj, i, t, moving_speed))(timesteps)
