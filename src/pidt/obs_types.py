"""The policy's observation and the training window: shapes shared by the
observation builder (pidt.obs), the data pipeline (pidt.data), the models
(pidt.models) and the closed-loop policy (pidt.policy).

Everything is in the SDC frame at the observation's time step t: origin at the
SDC's position, +x along its heading, metres and radians.  Leading batch /
time dimensions, when present, come first.

Per step, with the defaults (H=10 history steps, N=15 obstacles, P=30
polylines of K=10 points = the paper's 300 roadgraph elements, L=16 lights):

  field            shape           features
  sdc              [H, 6]          x, y, yaw, speed, length, width (oldest first)
  sdc_mask         [H]
  objects          [N, H, 6]       same features, nearest first at t
  objects_mask     [N, H]
  roadgraph        [P, K, 24]      x, y, dir_x, dir_y, one-hot type (codes 0..19)
  roadgraph_mask   [P, K]
  lights           [L, 11]         x, y, one-hot state (codes 0..8)
  lights_mask      [L]
  goal             [2]             logged final SDC position, x, y
  route            [R, 2]          the logged SDC path ahead, x, y every
                                   `route_spacing_m` along it (R = route_points;
                                   0 = the paper's observation, no route)
  route_mask       [R]             false past the logged path's end

Flattened with one mask value per step/point/light this is
10*7 + 15*10*7 + 300*25 + 16*12 + 2 = 8814 numbers per step without the route,
against the paper's 8892 (whose breakdown the paper does not give); the
route adds 3 per point (30 at the pipeline's R = 10).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from flax import struct

from pidt.datatypes import NUM_TRAFFIC_LIGHT_STATES, RG_MAX_KNOWN_TYPE

OBJECT_FEATURES = 6  # x, y, yaw, speed, length, width
NUM_RG_TYPES = RG_MAX_KNOWN_TYPE + 1  # one-hot over codes 0..19; unknown (-1) is all zeros
ROADGRAPH_FEATURES = 4 + NUM_RG_TYPES
LIGHT_FEATURES = 2 + NUM_TRAFFIC_LIGHT_STATES
ACTION_DIM = 2  # bicycle model: acceleration (m/s^2), curvature (1/m)


@dataclass(frozen=True)
class ObsConfig:
    history: int = 10  # H
    num_objects: int = 15  # N
    num_polylines: int = 30  # P
    points_per_polyline: int = 10  # K
    num_lights: int = 16  # L
    # Every k-th point of each roadgraph polyline (and its first) is eligible:
    # WOMD samples polylines every 0.5 m, so the 300 nearest points of the
    # full roadgraph reach only ~10 m around the SDC; stride 4 reaches ~40 m.
    roadgraph_stride: int = 1
    # Route conditioning (docs/observation.md): R points of the logged SDC path
    # ahead of the point nearest the SDC, spaced along it.  0 = none (the paper).
    route_points: int = 0
    route_spacing_m: float = 4.0

    @property
    def num_roadgraph_points(self) -> int:
        return self.num_polylines * self.points_per_polyline

    @property
    def flat_size(self) -> int:
        h, n, l = self.history, self.num_objects, self.num_lights
        return (h * (OBJECT_FEATURES + 1) + n * h * (OBJECT_FEATURES + 1)
                + self.num_roadgraph_points * (ROADGRAPH_FEATURES + 1)
                + l * (LIGHT_FEATURES + 1) + 2 + 3 * self.route_points)


@struct.dataclass
class Observation:
    sdc: jnp.ndarray  # [..., H, 6] float32
    sdc_mask: jnp.ndarray  # [..., H] bool
    objects: jnp.ndarray  # [..., N, H, 6] float32
    objects_mask: jnp.ndarray  # [..., N, H] bool
    roadgraph: jnp.ndarray  # [..., P, K, 24] float32
    roadgraph_mask: jnp.ndarray  # [..., P, K] bool
    lights: jnp.ndarray  # [..., L, 11] float32
    lights_mask: jnp.ndarray  # [..., L] bool
    goal: jnp.ndarray  # [..., 2] float32
    route: jnp.ndarray  # [..., R, 2] float32
    route_mask: jnp.ndarray  # [..., R] bool


def zeros_observation(cfg: ObsConfig = ObsConfig(), batch_shape: tuple = ()) -> Observation:
    """An all-masked observation (for shape inference and model init)."""
    b = tuple(batch_shape)
    h, n, p, k, l = cfg.history, cfg.num_objects, cfg.num_polylines, cfg.points_per_polyline, cfg.num_lights
    f32 = jnp.float32
    return Observation(
        sdc=jnp.zeros(b + (h, OBJECT_FEATURES), f32), sdc_mask=jnp.zeros(b + (h,), bool),
        objects=jnp.zeros(b + (n, h, OBJECT_FEATURES), f32), objects_mask=jnp.zeros(b + (n, h), bool),
        roadgraph=jnp.zeros(b + (p, k, ROADGRAPH_FEATURES), f32), roadgraph_mask=jnp.zeros(b + (p, k), bool),
        lights=jnp.zeros(b + (l, LIGHT_FEATURES), f32), lights_mask=jnp.zeros(b + (l,), bool),
        goal=jnp.zeros(b + (2,), f32),
        route=jnp.zeros(b + (cfg.route_points, 2), f32), route_mask=jnp.zeros(b + (cfg.route_points,), bool),
    )


@struct.dataclass
class Window:
    """A batch of training context windows (B windows of C = 10 steps)."""

    obs: Observation  # leaves [B, C, ...]
    action: jnp.ndarray  # [B, C, 2] the executed action (accel, curvature): the a_t tokens
    target: jnp.ndarray  # [B, C, 2] the action to predict, unclipped: the expert's label at the
    #   visited state (equal to `action` except for noisy expert episodes, rollout.noise)
    rtg: jnp.ndarray  # [B, C] float32 return-to-go g_t
    reward: jnp.ndarray  # [B, C] float32 r_t
    timestep: jnp.ndarray  # [B, C] int32, 0..79 index of the control step
    mask: jnp.ndarray  # [B, C] bool: real steps (windows near an episode start are left-padded)
    # PHNN targets: the episode's own SDC positions at t+1 .. t+F in the SDC frame at t
    # (F = the PHNN horizon), invalid past the end of the log.
    future_xy: jnp.ndarray  # [B, C, F, 2] float32
    future_mask: jnp.ndarray  # [B, C, F] bool
