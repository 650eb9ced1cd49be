"""Scenario arrays shared by the reader, the simulator and the learners.

Frozen pytrees of arrays (numpy on the host, jax.Array inside jit), with the
conventions of Waymax: objects on the leading axis, time on the last axis.
Shapes use O = object slots (128), T = log steps (91), N = roadgraph points,
L = traffic lights (16), P = SDC route paths (45) of K points (800).  A batch
dimension, when present, comes first.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

Array = Any  # numpy or jax array

# Object type codes (Waymax object_state.py).
OBJECT_UNSET, OBJECT_VEHICLE, OBJECT_PEDESTRIAN, OBJECT_CYCLIST, OBJECT_OTHER = range(5)

# Roadgraph type codes used by the simulator; the full table is in docs/sim.md.
RG_LANE_TYPES = (0, 1, 2, 3)
RG_ROAD_LINE_TYPES = tuple(range(5, 14))
RG_ROAD_EDGE_TYPES = (15, 16)  # 14 (road edge unknown) is not a road edge in Waymax
RG_STOP_SIGN, RG_CROSSWALK, RG_SPEED_BUMP = 17, 18, 19
RG_UNKNOWN = -1
RG_MAX_KNOWN_TYPE = 19

# Traffic-light state codes (0 unknown .. 8 flashing caution).
NUM_TRAFFIC_LIGHT_STATES = 9

FILL_VALUE = -1.0  # what WOMD stores in invalid slots


@struct.dataclass
class Trajectory:
    """Per-object, per-step kinematic state."""

    x: Array  # [..., O, T] float32
    y: Array  # [..., O, T] float32
    z: Array  # [..., O, T] float32
    vel_x: Array  # [..., O, T] float32
    vel_y: Array  # [..., O, T] float32
    yaw: Array  # [..., O, T] float32, wrapped to [-pi, pi)
    length: Array  # [..., O, T] float32, mean over valid steps
    width: Array  # [..., O, T] float32
    height: Array  # [..., O, T] float32
    valid: Array  # [..., O, T] bool
    timestamp_micros: Array  # [..., O, T] int32

    @property
    def xy(self) -> Array:
        return jnp.stack([self.x, self.y], axis=-1)

    @property
    def speed(self) -> Array:
        # Recomputed from velocity, as Waymax does (the file's speed is ignored).
        return jnp.sqrt(self.vel_x**2 + self.vel_y**2)

    @property
    def vel_yaw(self) -> Array:
        return jnp.arctan2(self.vel_y, self.vel_x)

    @property
    def num_steps(self) -> int:
        return self.x.shape[-1]


@struct.dataclass
class ObjectMetadata:
    ids: Array  # [..., O] int32
    object_types: Array  # [..., O] int32, codes above; unknown -> OBJECT_OTHER
    is_sdc: Array  # [..., O] bool
    is_modeled: Array  # [..., O] bool (tracks_to_predict == 1)
    is_valid: Array  # [..., O] bool (tracks_to_predict != -1)
    objects_of_interest: Array  # [..., O] bool


@struct.dataclass
class RoadgraphPoints:
    x: Array  # [..., N] float32
    y: Array  # [..., N] float32
    z: Array  # [..., N] float32
    dir_x: Array  # [..., N] float32, unit direction to the next point
    dir_y: Array  # [..., N] float32
    dir_z: Array  # [..., N] float32
    types: Array  # [..., N] int32; unknown codes -> RG_UNKNOWN
    ids: Array  # [..., N] int32 polyline id
    valid: Array  # [..., N] bool


@struct.dataclass
class TrafficLights:
    x: Array  # [..., L, T] float32
    y: Array  # [..., L, T] float32
    z: Array  # [..., L, T] float32
    state: Array  # [..., L, T] int32
    lane_ids: Array  # [..., L, T] int32
    valid: Array  # [..., L, T] bool


@struct.dataclass
class Paths:
    """The SDC's route paths (WOMD `path_samples/*`, Waymax `datatypes.Paths`):
    polylines along the lanes the SDC can drive from its start, each flagged
    whether it follows the logged route.  Waymax's route metrics
    (sdc_progression, sdc_off_route, sdc_wrongway) read them."""

    x: Array  # [..., P, K] float32
    y: Array  # [..., P, K] float32
    z: Array  # [..., P, K] float32
    ids: Array  # [..., P, K] int32: roadgraph lane id of each point
    valid: Array  # [..., P, K] bool
    arc_length: Array  # [..., P, K] float32: metres from the path's first point
    on_route: Array  # [..., P, 1] bool: the path follows the logged route

    @property
    def num_paths(self) -> int:
        return self.x.shape[-2]

    @property
    def num_points(self) -> int:
        return self.x.shape[-1]


@struct.dataclass
class Scenario:
    """One logged scenario as the simulator consumes it.

    sdc_paths: the SDC's route paths where the record has them (synthetic
    scenarios, WOMD >= 1.3.1), else None (public WOMD v1.2: route progress is
    then measured along the logged SDC path)."""

    log_trajectory: Trajectory
    object_metadata: ObjectMetadata
    roadgraph_points: RoadgraphPoints
    log_traffic_light: TrafficLights
    sdc_paths: Paths | None = None

    @property
    def num_objects(self) -> int:
        return self.log_trajectory.x.shape[-2]
