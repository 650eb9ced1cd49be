"""At-fault collisions of the SDC.

A collision starts at step t when the SDC's box overlaps a valid object's box
at t but not at t-1 (Waymax's overlap test).  The SDC is at fault for it when
it is moving (speed >= moving_speed) and

- the object is stationary (speed < moving_speed), or
- the contact is in the SDC's front zone: the `fault_zone` share of its length
  at the end it moves toward (the front when driving forward), or
- the contact is in neither the front nor the rear zone (a side contact) and
  the SDC closes in on the object faster than the object on the SDC (speeds
  along the line between the box centres).

So a standing SDC is never at fault, a rear-end collision is the fault of the
follower, and being side-swiped is not the SDC's fault (nuPlan's at-fault
classes: stopped ego, stopped track, active front, active rear, lateral).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pidt.sim import geometry


def _zone_corners(x, y, yaw, length, width, share, forward):
    """Corners [4, 2] of the zone box: `share` of the length at the front (forward) or the rear."""
    zl = share * length
    off = jnp.where(forward, 1.0, -1.0) * (length - zl) / 2
    return geometry.box_corners(x + off * jnp.cos(yaw), y + off * jnp.sin(yaw), yaw, zl, width)


def contacts_at(traj, i, t, share):
    """Object row i's contacts at step t: (hit, front, rear) [O] bool (row i False):
    box overlap with each valid object, and overlap of its front / rear zone
    (ends relative to its direction of motion)."""
    take = lambda a: a[..., t]
    x, y, yaw, length, width, valid = (take(traj.x), take(traj.y), take(traj.yaw), take(traj.length),
                                       take(traj.width), take(traj.valid))
    vx, vy = take(traj.vel_x), take(traj.vel_y)
    corners = geometry.box_corners(x, y, yaw, length, width)
    others = valid & (jnp.arange(x.shape[-1]) != i) & valid[i]
    forward = vx[i] * jnp.cos(yaw[i]) + vy[i] * jnp.sin(yaw[i]) >= 0
    zone = lambda front_end: _zone_corners(x[i], y[i], yaw[i], length[i], width[i], share, front_end)
    probes = jnp.stack([corners[i], zone(forward), zone(~forward)])
    hit, front, rear = geometry.probes_vs_all_overlap(corners, yaw, i, probes) & others
    return hit, front, rear


def at_fault_onsets(traj, i, timesteps, moving_speed, share):
    """[S, O] bool for consecutive timesteps [S+1] (t0 .. t0+S): a collision of
    row i with object j starts at timesteps[k+1] (overlap there, none at the
    step before) and row i is at fault for it."""
    hit, front, rear = jax.vmap(lambda t: contacts_at(traj, i, t, share))(timesteps)
    onset = hit[1:] & ~hit[:-1]
    at = lambda a: a[:, timesteps[1:]].T  # [O, T] -> [S, O]
    vx, vy, x, y = at(traj.vel_x), at(traj.vel_y), at(traj.x), at(traj.y)
    speed = jnp.hypot(vx, vy)
    mine = lambda a: a[:, i][:, None]  # [S, 1]: the SDC's column
    ex, ey = x - mine(x), y - mine(y)
    norm = jnp.maximum(jnp.hypot(ex, ey), 1e-6)
    ex, ey = ex / norm, ey / norm
    closing_mine = mine(vx) * ex + mine(vy) * ey  # the SDC toward j
    closing_theirs = -(vx * ex + vy * ey)  # j toward the SDC
    moving = mine(speed) >= moving_speed
    stationary_other = speed < moving_speed
    front, rear = front[1:], rear[1:]
    side = ~front & ~rear
    fault = stationary_other | front | (side & (closing_mine > closing_theirs))
    return onset & moving & fault
