"""Dynamics models with Waymax's semantics (see docs/sim.md).

Each model maps a current state and an action to the next controllable
fields (x, y, yaw, vel_x, vel_y); `inverse` recovers the action that takes a
state at t to a state at t+1.  The bicycle inverse is what the paper calls
"inverse kinematics" for expert actions.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from pidt.sim.geometry import wrap_angle

DT = 0.1
SPEED_LIMIT = 0.6  # below this speed the bicycle inverse reports zero curvature


@struct.dataclass
class Kinematics:
    """The controllable fields of one step, per object."""

    x: jnp.ndarray  # [..., O]
    y: jnp.ndarray  # [..., O]
    yaw: jnp.ndarray  # [..., O]
    vel_x: jnp.ndarray  # [..., O]
    vel_y: jnp.ndarray  # [..., O]
    valid: jnp.ndarray  # [..., O] bool

    @property
    def speed(self):
        return jnp.sqrt(self.vel_x**2 + self.vel_y**2)


def kinematics_at(traj, t) -> Kinematics:
    """Fields of a Trajectory [..., O, T] at step t (a traced int is fine)."""
    take = lambda a: jnp.take(a, t, axis=-1)
    return Kinematics(take(traj.x), take(traj.y), take(traj.yaw), take(traj.vel_x),
                      take(traj.vel_y), take(traj.valid))


@dataclasses.dataclass(frozen=True)
class BicycleModel:
    """InvertibleBicycleModel: action = (acceleration m/s^2, curvature 1/m)."""

    dt: float = DT
    max_accel: float = 6.0
    max_steering: float = 0.3
    normalize_actions: bool = False

    action_dim = 2

    def clip(self, action):
        bound = 1.0 if self.normalize_actions else jnp.array([self.max_accel, self.max_steering])
        action = jnp.clip(action, -bound, bound)
        if self.normalize_actions:
            action = action * jnp.array([self.max_accel, self.max_steering])
        return action

    def forward(self, state: Kinematics, action, action_valid) -> Kinematics:
        a, k = jnp.moveaxis(self.clip(action), -1, 0)
        dt = self.dt
        v = state.speed
        c, s = jnp.cos(state.yaw), jnp.sin(state.yaw)
        x = state.x + state.vel_x * dt + 0.5 * a * c * dt**2
        y = state.y + state.vel_y * dt + 0.5 * a * s * dt**2
        yaw = wrap_angle(state.yaw + k * (v * dt + 0.5 * a * dt**2))
        v_next = v + a * dt  # not floored at zero, as in Waymax
        return Kinematics(x, y, yaw, v_next * jnp.cos(yaw), v_next * jnp.sin(yaw),
                          state.valid & action_valid)

    def inverse_raw(self, now: Kinematics, nxt: Kinematics):
        """Unclipped (accel, curvature) [..., 2] and valid [...] for now -> nxt."""
        dt = self.dt
        v0, v1 = now.speed, nxt.speed
        accel = (v1 - v0) / dt
        # Target heading is the velocity direction at t+1 (box yaw when slow).
        target = jnp.where(v1 <= SPEED_LIMIT, wrap_angle(nxt.yaw), jnp.arctan2(nxt.vel_y, nxt.vel_x))
        delta = wrap_angle(target - wrap_angle(now.yaw))
        travel = v0 * dt + 0.5 * accel * dt**2
        slow = (v0 < SPEED_LIMIT) | (v1 < SPEED_LIMIT)
        steering = jnp.where(slow, 0.0, delta / jnp.where(slow, 1.0, travel))
        valid = now.valid & nxt.valid
        action = jnp.stack([accel, steering], axis=-1)
        return jnp.where(valid[..., None], action, 0.0), valid

    def inverse(self, now: Kinematics, nxt: Kinematics):
        action, valid = self.inverse_raw(now, nxt)
        if self.normalize_actions:
            action = action / jnp.array([self.max_accel, self.max_steering])
            return jnp.clip(action, -1.0, 1.0), valid
        return jnp.clip(action, -jnp.array([self.max_accel, self.max_steering]),
                        jnp.array([self.max_accel, self.max_steering])), valid


@dataclasses.dataclass(frozen=True)
class DeltaGlobal:
    """Action = (dx, dy, dyaw) in the world frame."""

    dt: float = DT
    max_dx: float = 6.0
    max_dy: float = 6.0
    max_dyaw: float = jnp.pi

    action_dim = 3

    def forward(self, state: Kinematics, action, action_valid) -> Kinematics:
        dx, dy, dyaw = jnp.moveaxis(action, -1, 0)
        return Kinematics(state.x + dx, state.y + dy, state.yaw + dyaw, dx / self.dt,
                          dy / self.dt, state.valid & action_valid)

    def inverse(self, now: Kinematics, nxt: Kinematics):
        valid = now.valid & nxt.valid
        dx = jnp.clip(jnp.where(valid, nxt.x - now.x, 0.0), -self.max_dx, self.max_dx)
        dy = jnp.clip(jnp.where(valid, nxt.y - now.y, 0.0), -self.max_dy, self.max_dy)
        dyaw = wrap_angle(jnp.where(valid, nxt.yaw - now.yaw, 0.0))
        return jnp.stack([dx, dy, dyaw], axis=-1), valid


@dataclasses.dataclass(frozen=True)
class DeltaLocal:
    """Action = (dx, dy, dyaw) with (dx, dy) in the object's own frame at t."""

    dt: float = DT
    max_dx: float = 6.0
    max_dy: float = 6.0
    max_dyaw: float = jnp.pi

    action_dim = 3

    def _glob(self):
        return DeltaGlobal(self.dt, self.max_dx, self.max_dy, self.max_dyaw)

    def forward(self, state: Kinematics, action, action_valid) -> Kinematics:
        dx_l, dy_l, dyaw = jnp.moveaxis(action, -1, 0)
        c, s = jnp.cos(state.yaw), jnp.sin(state.yaw)
        world = jnp.stack([c * dx_l - s * dy_l, s * dx_l + c * dy_l, dyaw], -1)
        return self._glob().forward(state, world, action_valid & state.valid)

    def inverse(self, now: Kinematics, nxt: Kinematics):
        glob, valid = self._glob().inverse(now, nxt)
        c, s = jnp.cos(now.yaw), jnp.sin(now.yaw)
        dx, dy, dyaw = glob[..., 0], glob[..., 1], glob[..., 2]
        local_x = jnp.clip(c * dx + s * dy, -self.max_dx, self.max_dx)
        local_y = jnp.clip(-s * dx + c * dy, -self.max_dy, self.max_dy)
        local = jnp.stack([local_x, local_y, wrap_angle(dyaw)], axis=-1)
        return jnp.where(valid[..., None], local, 0.0), valid


def make_dynamics(name: str, **kwargs):
    models = {"bicycle": BicycleModel, "delta": DeltaGlobal, "delta_local": DeltaLocal}
    if name not in models:
        raise ValueError(f"unknown dynamics '{name}'; known: {sorted(models)}")
    return models[name](**kwargs)
