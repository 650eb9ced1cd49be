"""The SDC's intention class, from its logged trajectory.

Classes (LatentDriver's breakdown of the Waymax benchmark): stationary,
straight, turning left, turning right, U-turn.  The rule is WOMD's trajectory
type (motion metrics), collapsed to these five: between the first and the last
valid step from `start` on,

- stationary: both end speeds below `stationary_speed` and the displacement
  below `stationary_displacement_m`;
- straight: |heading change| below `straight_heading_deg` (WOMD's straight,
  straight-left and straight-right: lane changes and gentle bends);
- U-turn: otherwise, when the end lies more than `uturn_behind_m` behind the
  start along the start heading;
- right: otherwise, when the heading turned clockwise and the end lies to the
  right of the start; left: everything else.

Thresholds: pidt.config.Intention (evaluate.field_metrics.intention).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from pidt.sim.geometry import wrap_angle

STATIONARY, STRAIGHT, LEFT, RIGHT, U_TURN = range(5)
CLASSES = ("stationary", "straight", "left", "right", "u_turn")
LABELS = {"stationary": "Stationary", "straight": "Straight", "left": "Turning left",
          "right": "Turning right", "u_turn": "U-turn"}


def classify(x, y, yaw, vel_x, vel_y, valid, start: int, cfg):
    """Intention class (int32 scalar) of one logged trajectory [T] from step
    `start` on; a trajectory with no valid step there is stationary."""
    idx = jnp.arange(x.shape[-1])
    ok = valid & (idx >= start)
    first = jnp.argmax(ok)
    last = jnp.max(jnp.where(ok, idx, -1))
    last = jnp.maximum(last, first)
    dx, dy = x[last] - x[first], y[last] - y[first]
    h0 = yaw[first]
    dh = wrap_angle(yaw[last] - h0)
    lon = jnp.cos(h0) * dx + jnp.sin(h0) * dy
    lat = -jnp.sin(h0) * dx + jnp.cos(h0) * dy
    speed = jnp.maximum(jnp.hypot(vel_x[first], vel_y[first]), jnp.hypot(vel_x[last], vel_y[last]))
    stationary = ((speed < cfg.stationary_speed) & (jnp.hypot(dx, dy) < cfg.stationary_displacement_m)) | ~ok.any()
    straight = jnp.abs(dh) < math.radians(cfg.straight_heading_deg)
    uturn = lon < -cfg.uturn_behind_m
    right = (dh < 0) & (lat < 0)
    cls = jnp.where(stationary, STATIONARY,
                    jnp.where(straight, STRAIGHT, jnp.where(uturn, U_TURN, jnp.where(right, RIGHT, LEFT))))
    return cls.astype(jnp.int32)
