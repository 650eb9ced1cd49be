"""Simulator state, reset and the step rule shared by every agent.

The state is a frozen pytree; `step` is a pure function.  Timing follows
Waymax: reset copies log steps 0..init_steps-1 and sets timestep to
init_steps-1 (10), each step writes column t+1, and an episode is done when
t+1 reaches the log length (91), i.e. after 80 steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pidt import datatypes as dt
from pidt.sim.dynamics import Kinematics, kinematics_at

INIT_STEPS = 11


@struct.dataclass
class RoadEdges:
    """The road-edge points (types 15, 16) of a roadgraph, gathered to the front.

    Offroad only ever looks at road edges, so searching these E points instead
    of all N gives the same nearest point with a fraction of the work.  For
    each kept point we also keep what offroad reads from the point before it in
    the full roadgraph (its direction and whether it is on the same polyline).
    Slots past the scenario's edge count are invalid; slot 0 holds roadgraph
    point 0 when there are no edges, as Waymax falls back to index 0.
    """

    x: jnp.ndarray  # [E]
    y: jnp.ndarray  # [E]
    z: jnp.ndarray  # [E]
    dir_x: jnp.ndarray  # [E]
    dir_y: jnp.ndarray  # [E]
    prev_dir_x: jnp.ndarray  # [E] direction of the preceding roadgraph point
    prev_dir_y: jnp.ndarray  # [E]
    same_id_as_prev: jnp.ndarray  # [E] bool
    valid: jnp.ndarray  # [E] bool
    # Consecutive slots grouped in chunks of EDGE_CHUNK points (polylines are
    # stored in order, so a chunk is a short stretch of road edge), each with
    # a bounding sphere in the offroad metric (z stretched): nearest-point
    # queries skip chunks that cannot hold the nearest point.
    chunk_x: jnp.ndarray  # [E / EDGE_CHUNK]
    chunk_y: jnp.ndarray
    chunk_z: jnp.ndarray
    chunk_radius: jnp.ndarray  # -inf for chunks without a valid point


def is_road_edge(rg: dt.RoadgraphPoints):
    return rg.valid & ((rg.types == 15) | (rg.types == 16))


def count_road_edges(rg: dt.RoadgraphPoints) -> int:
    """Host-side: the most road-edge points of any scenario in a (batched) roadgraph."""
    import numpy as np

    edges = np.asarray(rg.valid) & np.isin(np.asarray(rg.types), (15, 16))
    return int(edges.sum(axis=-1).max()) if edges.size else 0


EDGE_CHUNK = 32
Z_STRETCH = 2.0  # offroad's nearest-point metric multiplies z differences by 2


def chunk_bounds(x, y, z, valid):
    """Bounding spheres (centre x, y, z, radius) [C] of consecutive chunks of
    EDGE_CHUNK points [C * EDGE_CHUNK], in the metric with z stretched by
    Z_STRETCH; radius -inf for a chunk without a valid point."""
    chunks = lambda a: a.reshape(-1, EDGE_CHUNK)
    cv = chunks(valid)
    count = jnp.maximum(cv.sum(-1), 1)
    mean = lambda a: jnp.where(cv, chunks(a), 0.0).sum(-1) / count
    cx, cy, cz = mean(x), mean(y), mean(z)
    dist = jnp.sqrt((chunks(x) - cx[:, None]) ** 2 + (chunks(y) - cy[:, None]) ** 2
                    + ((chunks(z) - cz[:, None]) * Z_STRETCH) ** 2)
    return cx, cy, cz, jnp.max(jnp.where(cv, dist, -jnp.inf), axis=-1)


@struct.dataclass
class PointTable:
    """Points with chunk bounding spheres, for `metrics.nearest_point` (the
    road-edge table's search, on any point set: e.g. route path samples)."""

    x: jnp.ndarray  # [E], E a multiple of EDGE_CHUNK
    y: jnp.ndarray
    z: jnp.ndarray
    valid: jnp.ndarray  # [E] bool
    chunk_x: jnp.ndarray  # [E / EDGE_CHUNK]
    chunk_y: jnp.ndarray
    chunk_z: jnp.ndarray
    chunk_radius: jnp.ndarray


def point_table(x, y, z, valid) -> PointTable:
    """A PointTable of points [N] in their order (padded with invalid slots to whole chunks)."""
    pad = -x.shape[-1] % EDGE_CHUNK
    grow = lambda a, fill: jnp.concatenate([a, jnp.full((pad,), fill, a.dtype)]) if pad else a
    x, y, z, valid = grow(x, 0.0), grow(y, 0.0), grow(z, 0.0), grow(valid, False)
    return PointTable(x, y, z, valid, *chunk_bounds(x, y, z, valid))


def road_edges(rg: dt.RoadgraphPoints, max_points: int) -> RoadEdges:
    """Road-edge table with max_points slots (rounded up to whole chunks)."""
    size = -(-max(max_points, 1) // EDGE_CHUNK) * EDGE_CHUNK
    edge = is_road_edge(rg)
    order = jnp.argsort(~edge, stable=True)
    if size > order.shape[0]:
        order = jnp.concatenate([order, jnp.zeros(size - order.shape[0], order.dtype)])
        in_range = jnp.arange(size) < rg.x.shape[-1]
    else:
        order = order[:size]
        in_range = jnp.ones(size, bool)
    prev = jnp.maximum(order - 1, 0)
    valid = edge[order] & in_range
    x, y, z = rg.x[order], rg.y[order], rg.z[order]

    cx, cy, cz, radius = chunk_bounds(x, y, z, valid)
    return RoadEdges(
        x=x, y=y, z=z,
        dir_x=rg.dir_x[order], dir_y=rg.dir_y[order],
        prev_dir_x=rg.dir_x[prev], prev_dir_y=rg.dir_y[prev],
        same_id_as_prev=rg.ids[order] == rg.ids[prev],
        valid=valid,
        chunk_x=cx, chunk_y=cy, chunk_z=cz, chunk_radius=radius,
    )


@struct.dataclass
class SimState:
    sim_trajectory: dt.Trajectory  # [O, T]
    log_trajectory: dt.Trajectory  # [O, T]
    object_metadata: dt.ObjectMetadata  # [O]
    roadgraph_points: dt.RoadgraphPoints  # [N]
    log_traffic_light: dt.TrafficLights  # [L, T]
    road_edges: RoadEdges  # [E]
    timestep: jnp.ndarray  # [] int32: index of the current step in the log
    # The SDC's route paths [P, K] (Waymax's SimulatorState.sdc_paths), None
    # when the scenario has none; the route metrics (pidt.sim.route) read them.
    sdc_paths: dt.Paths | None = None

    @property
    def num_steps(self) -> int:
        return self.log_trajectory.x.shape[-1]

    @property
    def remaining_steps(self):
        return self.num_steps - self.timestep - 1

    @property
    def is_done(self):
        return self.timestep + 1 >= self.num_steps

    @property
    def current(self) -> Kinematics:
        return kinematics_at(self.sim_trajectory, self.timestep)

    @property
    def sdc_index(self):
        return jnp.argmax(self.object_metadata.is_sdc)


def _fill_like(traj: dt.Trajectory) -> dt.Trajectory:
    return jax.tree_util.tree_map(
        lambda a: jnp.full_like(a, False if a.dtype == jnp.bool_ else -1), traj)


def reset(scenario: dt.Scenario, max_edge_points: int, init_steps: int = INIT_STEPS) -> SimState:
    """Initial state: log steps 0..init_steps-1 copied, everything later -1/invalid.

    max_edge_points: static size of the road-edge table; use
    `count_road_edges` on the host (a smaller value would drop edges).
    """
    log = jax.tree_util.tree_map(jnp.asarray, scenario.log_trajectory)
    steps = jnp.arange(log.x.shape[-1])
    copied = steps < init_steps
    sim = jax.tree_util.tree_map(lambda f, l: jnp.where(copied, l, f), _fill_like(log), log)
    rg = jax.tree_util.tree_map(jnp.asarray, scenario.roadgraph_points)
    return SimState(
        sim_trajectory=sim,
        log_trajectory=log,
        object_metadata=jax.tree_util.tree_map(jnp.asarray, scenario.object_metadata),
        roadgraph_points=rg,
        log_traffic_light=jax.tree_util.tree_map(jnp.asarray, scenario.log_traffic_light),
        road_edges=road_edges(rg, max(max_edge_points, 1)),
        timestep=jnp.asarray(init_steps - 1, jnp.int32),
        sdc_paths=None if scenario.sdc_paths is None else jax.tree_util.tree_map(jnp.asarray, scenario.sdc_paths),
    )


def log_state(scenario: dt.Scenario, max_edge_points: int, timestep) -> SimState:
    """The logged scenario scored as if simulated (sim := log) at `timestep`."""
    state = reset(scenario, max_edge_points)
    return state.replace(sim_trajectory=state.log_trajectory,
                         timestep=jnp.asarray(timestep, jnp.int32))


def step(state: SimState, update: Kinematics, controlled) -> SimState:
    """Writes step t+1: `update` for controlled objects, the log for the rest.

    Validity follows Waymax with object injection: a controlled object valid
    at t stays valid while its update is valid (even after its log ends); any
    other object takes the log's validity at t+1.  z, length, width and height
    are copied from step t, so z stays frozen at its reset value (a Waymax
    quirk kept for comparable numbers).
    """
    t = state.timestep
    sim, log = state.sim_trajectory, state.log_trajectory
    now = kinematics_at(sim, t)
    nxt_log = kinematics_at(log, t + 1)
    pick = lambda mine, theirs: jnp.where(controlled, mine, theirs)
    valid = jnp.where(controlled & now.valid, update.valid, nxt_log.valid)
    column = {
        "x": pick(update.x, nxt_log.x),
        "y": pick(update.y, nxt_log.y),
        "yaw": pick(update.yaw, nxt_log.yaw),
        "vel_x": pick(update.vel_x, nxt_log.vel_x),
        "vel_y": pick(update.vel_y, nxt_log.vel_y),
        "valid": valid,
        "z": sim.z[..., t],
        "length": sim.length[..., t],
        "width": sim.width[..., t],
        "height": sim.height[..., t],
        "timestamp_micros": log.timestamp_micros[..., t + 1],
    }
    new_sim = sim.replace(**{
        k: jax.lax.dynamic_update_index_in_dim(getattr(sim, k), v.astype(getattr(sim, k).dtype),
                                               t + 1, axis=-1)
        for k, v in column.items()
    })
    return state.replace(sim_trajectory=new_sim, timestep=t + 1)
