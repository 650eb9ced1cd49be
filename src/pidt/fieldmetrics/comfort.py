"""Comfort of the SDC's motion: nuPlan's bounds on acceleration, jerk and yaw.

From the simulated trajectory at 10 Hz: longitudinal speed v (velocity along
the heading) and unwrapped yaw; each derivative is the least-squares slope
over `window` steps centred on the step (Savitzky-Golay's first-derivative
filter; nuPlan smooths the same way), applied once for acceleration and yaw
rate and again for yaw acceleration and, over `jerk_window` steps (nuPlan's
15: jerk amplifies the logs' velocity noise most), for jerk; lateral
acceleration is v times the yaw rate.  A step is uncomfortable when any of
them is out of bounds where it is defined (every sample its filters read is
valid); it is scored where acceleration and yaw rate are, so the last
`window // 2` steps of an episode are not scored, and jerk and yaw
acceleration are not checked in the last few more.
"""

from __future__ import annotations

import jax.numpy as jnp


def _slope(f, ok, half, dt):
    """Least-squares slope of f [T] over [t - half, t + half], and where every sample is valid."""
    T = f.shape[-1]
    idx = jnp.arange(T)
    ks = jnp.arange(-half, half + 1)
    pos = idx[:, None] + ks[None, :]  # [T, W]
    inside = (pos >= 0) & (pos < T)
    pos = jnp.clip(pos, 0, T - 1)
    slope = (f[pos] * ks).sum(-1) / (jnp.sum(ks ** 2) * dt)
    return slope, (ok[pos] & inside).all(-1)


def comfort_violations(traj, i, timesteps, cfg, dt: float = 0.1):
    """(violation [S], scored [S]) of row i at each timestep (pidt.config.Comfort bounds)."""
    half = cfg.window // 2
    yaw = jnp.unwrap(traj.yaw[i])
    valid = traj.valid[i]
    v = traj.vel_x[i] * jnp.cos(traj.yaw[i]) + traj.vel_y[i] * jnp.sin(traj.yaw[i])
    accel, ok_a = _slope(v, valid, half, dt)
    jerk, ok_j = _slope(accel, ok_a, cfg.jerk_window // 2, dt)
    rate, ok_r = _slope(yaw, valid, half, dt)
    yaw_accel, ok_ya = _slope(rate, ok_r, half, dt)
    lat = v * rate
    bad = ((((accel < cfg.min_lon_accel) | (accel > cfg.max_lon_accel)) & ok_a)
           | ((jnp.abs(lat) > cfg.max_lat_accel) & ok_r) | ((jnp.abs(jerk) > cfg.max_lon_jerk) & ok_j)
           | ((jnp.abs(rate) > cfg.max_yaw_rate) & ok_r) | ((jnp.abs(yaw_accel) > cfg.max_yaw_accel) & ok_ya))
    scored = ok_a & ok_r
    return (bad & scored)[timesteps], scored[timesteps]
