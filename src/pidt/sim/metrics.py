"""Per-object metrics of the state at its current timestep, as in Waymax.

Each metric returns MetricResult(value [O] float32, valid [O] bool).  Waymax's
route metrics (sdc_progression, sdc_off_route, sdc_wrongway) live in
pidt.sim.route and are registered here under their Waymax names.  Rates in
reports are means of `value` over entries where `valid` is true; for offroad
the caller also masks with object validity (Waymax's offroad flag is always
true, a quirk kept here; `strict=True` masks it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pidt.sim import geometry
from pidt.sim.dynamics import BicycleModel, kinematics_at
from pidt.sim.state import EDGE_CHUNK, Z_STRETCH, SimState

INFEASIBLE_ACCEL = 10.4
INFEASIBLE_STEERING = 0.3
INFEASIBLE_EPS = 1e-3
OFFROAD_Z_STRETCH = Z_STRETCH


@struct.dataclass
class MetricResult:
    value: jnp.ndarray  # [O] float32
    valid: jnp.ndarray  # [O] bool


def _boxes_at(state: SimState, t):
    traj = state.sim_trajectory
    take = lambda a: jnp.take(a, t, axis=-1)
    return (take(traj.x), take(traj.y), take(traj.yaw), take(traj.length), take(traj.width),
            take(traj.valid))


def overlap(state: SimState) -> MetricResult:
    """1.0 where a valid other object's box overlaps this one at t."""
    x, y, yaw, length, width, valid = _boxes_at(state, state.timestep)
    corners = geometry.box_corners(x, y, yaw, length, width)
    pairs = geometry.pairwise_overlap(corners, yaw)
    pairs = pairs & valid[:, None] & ~jnp.eye(x.shape[-1], dtype=bool)
    return MetricResult(pairs.any(axis=0).astype(jnp.float32), valid)


CANDIDATE_CHUNKS = 16
UNSURE_BUDGET = 16  # queries per scenario per pass of the exhaustive search
_BOUND_MARGIN = 0.05  # m; far above float32 rounding of the chunk bounds


def _squared_distances(e, qx, qy, qz, idx):
    """Offroad's nearest-point metric from queries [Q] to edge slots idx [Q, C]."""
    dx = qx[:, None] - e.x[idx]
    dy = qy[:, None] - e.y[idx]
    dz = (qz[:, None] - e.z[idx]) * OFFROAD_Z_STRETCH
    return jnp.where(e.valid[idx], dx * dx + dy * dy + dz * dz, jnp.inf)


def nearest_edge(state: SimState, qx, qy, qz):
    """Index [Q] of the nearest road-edge slot for each query point (`nearest_point`
    on the state's road-edge table)."""
    return nearest_point(state.road_edges, qx, qy, qz)


def nearest_point(e, qx, qy, qz, settle_empty: bool = True):
    """Index [Q] of the nearest valid slot of table `e` (a RoadEdges or
    state.PointTable) for each query point, z differences stretched by 2.

    Identical to an argmin over every slot (ties go to the lowest slot), with
    a fraction of the work: exact distances are computed only in the
    CANDIDATE_CHUNKS chunks with the smallest lower bound.  A query is settled
    when the best distance found is below the next chunk's bound; the rest are
    searched over every slot, UNSURE_BUDGET at a time.  settle_empty=False
    skips that search when the table has no valid slot (the index is then
    meaningless; offroad keeps Waymax's fallback to slot 0).
    """
    num_q = qx.shape[0]
    num_chunks = e.chunk_x.shape[0]
    k = min(CANDIDATE_CHUNKS, num_chunks)

    def full_search(ix):  # argmin over every slot for the queries ix [F]
        dx = qx[ix][:, None] - e.x
        dy = qy[ix][:, None] - e.y
        dz = (qz[ix][:, None] - e.z) * OFFROAD_Z_STRETCH
        return jnp.argmin(jnp.where(e.valid, dx * dx + dy * dy + dz * dz, jnp.inf), axis=-1)

    if k == num_chunks:
        return full_search(jnp.arange(num_q))
    center = jnp.sqrt((qx[:, None] - e.chunk_x) ** 2 + (qy[:, None] - e.chunk_y) ** 2
                      + ((qz[:, None] - e.chunk_z) * OFFROAD_Z_STRETCH) ** 2)
    bound = jnp.where(jnp.isfinite(e.chunk_radius), jnp.maximum(center - e.chunk_radius, 0.0),
                      jnp.inf)  # [Q, chunks]
    # Only top_k's indices are used: consuming its values and indices together
    # makes XLA:CPU fall back to a full sort, many times slower.
    _, chunk = jax.lax.top_k(-bound, k)
    # Candidate slots in increasing order, so argmin's first-minimum rule picks
    # the lowest slot among ties, as the exhaustive argmin would.
    first = jnp.sort(chunk, axis=-1)
    slots = (first[:, :, None] * EDGE_CHUNK + jnp.arange(EDGE_CHUNK)).reshape(num_q, -1)
    d2 = _squared_distances(e, qx, qy, qz, slots)
    pos = jnp.argmin(d2, axis=-1)
    slot = jnp.take_along_axis(slots, pos[:, None], axis=-1)[:, 0]
    best = jnp.take_along_axis(d2, pos[:, None], axis=-1)[:, 0]
    # Smallest bound among the chunks not searched (ties with the largest
    # searched bound count as not searched).
    kth = jnp.max(jnp.take_along_axis(bound, chunk, axis=-1), axis=-1)
    tied = (bound <= kth[:, None]).sum(axis=-1) > k
    beyond = jnp.min(jnp.where(bound > kth[:, None], bound, jnp.inf), axis=-1)
    next_bound = jnp.where(tied, kth, beyond)
    unsure = ~(jnp.sqrt(best) < next_bound - _BOUND_MARGIN)
    if not settle_empty:
        unsure = unsure & e.valid.any()

    # Settle the unsure queries UNSURE_BUDGET at a time with the exhaustive
    # search; one pass almost always settles all of them, so the loop (which
    # under vmap runs until every scenario of the batch is settled) rarely
    # runs more than once.
    budget = min(UNSURE_BUDGET, num_q)

    def settle(carry):
        slot, unsure = carry
        ix = jnp.argsort(~unsure, stable=True)[:budget]
        todo = unsure[ix]
        slot = slot.at[ix].set(jnp.where(todo, full_search(ix), slot[ix]))
        return slot, unsure.at[ix].set(False)

    carry = (slot, unsure)
    if num_q > budget:
        # Many queries (every object's corners): some are almost always
        # unsure, so one pass outside the loop is usually all it takes.  With
        # a few (the SDC's 4 corners) they almost never are, and that pass
        # would be an exhaustive search every step (2.6x the cost).
        carry = settle(carry)
    slot, _ = jax.lax.while_loop(lambda c: c[1].any(), settle, carry)
    return slot


def signed_distance_to_edges(state: SimState, qx, qy, qz):
    """Signed distance [Q] of query points to the road edge; positive = offroad.

    Nearest edge point P by 3-D distance with z stretched by 2; the sign is the
    side of P's direction (or of the previous point's, if on the same polyline
    and more to the left), as in Waymax's offroad metric.
    """
    e = state.road_edges
    nearest = nearest_edge(state, qx, qy, qz)
    rx, ry = qx - e.x[nearest], qy - e.y[nearest]
    cross_p = rx * e.dir_y[nearest] - ry * e.dir_x[nearest]
    cross_q = rx * e.prev_dir_y[nearest] - ry * e.prev_dir_x[nearest]
    use_q = e.same_id_as_prev[nearest] & (cross_q < cross_p)
    sign = jnp.sign(jnp.where(use_q, cross_q, cross_p))
    return jnp.sqrt(rx * rx + ry * ry) * sign


def offroad(state: SimState, strict: bool = False) -> MetricResult:
    """1.0 where any box corner lies off the road (right of a road edge)."""
    x, y, yaw, length, width, valid = _boxes_at(state, state.timestep)
    z = jnp.take(state.sim_trajectory.z, state.timestep, axis=-1)
    corners = geometry.box_corners(x, y, yaw, length, width)  # [O, 4, 2]
    num = x.shape[-1]
    qz = jnp.broadcast_to(z[:, None], (num, 4)).reshape(-1)
    dist = signed_distance_to_edges(state, corners[..., 0].reshape(-1),
                                    corners[..., 1].reshape(-1), qz).reshape(num, 4)
    value = (dist > 0.0).any(axis=-1).astype(jnp.float32)
    return MetricResult(value, valid if strict else jnp.ones_like(valid))


def log_divergence(state: SimState) -> MetricResult:
    t = state.timestep
    sim = kinematics_at(state.sim_trajectory, t)
    log = kinematics_at(state.log_trajectory, t)
    dist = jnp.sqrt((sim.x - log.x) ** 2 + (sim.y - log.y) ** 2)
    return MetricResult(dist, sim.valid & log.valid)


def kinematic_infeasibility(state: SimState, dynamics: BicycleModel = BicycleModel(),
                            strict: bool = False) -> MetricResult:
    """1.0 where the bicycle inverse of t-1 -> t exceeds 10.4 m/s^2 or 0.3 1/m.

    At t = 0 Waymax clamps the start of the slice and tests 0 -> 1 again; that
    is kept unless `strict`, which marks t = 0 invalid.
    """
    t = state.timestep
    prev = jnp.maximum(t - 1, 0)
    cur = jnp.where(t == 0, 1, t)
    action, valid = dynamics.inverse_raw(kinematics_at(state.sim_trajectory, prev),
                                         kinematics_at(state.sim_trajectory, cur))
    bad = (jnp.abs(action[..., 0]) > INFEASIBLE_ACCEL + INFEASIBLE_EPS) | (
        jnp.abs(action[..., 1]) > INFEASIBLE_STEERING + INFEASIBLE_EPS)
    if strict:
        valid = valid & (t > 0)
    return MetricResult(bad.astype(jnp.float32), valid)


def _path_arc_length(px, py, pvalid):
    """Cumulative arc length [T] of the valid points of a logged path."""
    seg = jnp.sqrt(jnp.diff(px) ** 2 + jnp.diff(py) ** 2)
    seg = jnp.where(pvalid[1:] & pvalid[:-1], seg, 0.0)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])


def project_on_path(qx, qy, px, py, pvalid):
    """Arc length of the projection of (qx, qy) on the polyline through the valid
    points (px, py); past either end it extrapolates along the end segment."""
    s = _path_arc_length(px, py, pvalid)
    # Segments join consecutive valid points; the first and last segment extend
    # to infinity so overshooting the logged end keeps counting.
    idx = jnp.arange(px.shape[-1])
    ax, ay, bx, by = px[:-1], py[:-1], px[1:], py[1:]
    seg_ok = pvalid[:-1] & pvalid[1:]
    vx, vy = bx - ax, by - ay
    seg_len2 = vx * vx + vy * vy
    good = seg_ok & (seg_len2 > 1e-12)
    u = ((qx - ax) * vx + (qy - ay) * vy) / jnp.where(good, seg_len2, 1.0)
    first = jnp.argmax(good)
    last = good.shape[-1] - 1 - jnp.argmax(good[::-1])
    lo = jnp.where(idx[:-1] == first, -jnp.inf, 0.0)
    hi = jnp.where(idx[:-1] == last, jnp.inf, 1.0)
    u_c = jnp.clip(u, lo, hi)
    cx, cy = ax + u_c * vx, ay + u_c * vy
    d2 = jnp.where(good, (qx - cx) ** 2 + (qy - cy) ** 2, jnp.inf)
    k = jnp.argmin(d2)
    return s[k] + u_c[k] * jnp.sqrt(seg_len2[k]), good.any()


def sdc_progress(state: SimState) -> MetricResult:
    """Route progress ratio of the SDC along its own logged path.

    Public WOMD has no SDC route, so the route is the logged SDC path:
    progress = arc length of the SDC's projection on that path, divided by
    the path's length from its first to its last valid point (1.0 if the log
    does not move).  Above 1 when the SDC overshoots the logged end.
    Value on the SDC row, invalid elsewhere.
    """
    i = state.sdc_index
    log = state.log_trajectory
    px, py, pv = log.x[i], log.y[i], log.valid[i]
    now = kinematics_at(state.sim_trajectory, state.timestep)
    s_now, moves = project_on_path(now.x[i], now.y[i], px, py, pv)
    total = _path_arc_length(px, py, pv)[-1]
    # A log without a segment to project on (it does not move) is full
    # progress, and valid, as Waymax's sdc_progression when end == start.
    progress = jnp.where(moves, s_now / jnp.where(moves, total, 1.0), 1.0)
    is_sdc = jnp.arange(log.x.shape[0]) == i
    value = jnp.where(is_sdc, progress, 0.0).astype(jnp.float32)
    return MetricResult(value, is_sdc & pv.any() & now.valid[i])


def object_metrics(state: SimState, i, names=("overlap", "offroad", "log_divergence",
                                               "kinematic_infeasibility")) -> dict:
    """The metrics of object row `i` only: scalar MetricResults equal to
    `all_metrics(state)[name]` at row i, at a fraction of the cost (one box
    against all for overlap, 4 offroad queries) — what SDC-only consumers
    (rewards, evaluation) need."""
    t = state.timestep
    out = {}
    x, y, yaw, length, width, valid = _boxes_at(state, t)
    if "overlap" in names:
        corners = geometry.box_corners(x, y, yaw, length, width)
        hit = geometry.one_vs_all_overlap(corners, yaw, i) & valid
        hit = hit & (jnp.arange(x.shape[-1]) != i)
        out["overlap"] = MetricResult(hit.any().astype(jnp.float32), valid[i])
    if "offroad" in names:
        corners = geometry.box_corners(x[i], y[i], yaw[i], length[i], width[i])  # [4, 2]
        z = jnp.broadcast_to(state.sim_trajectory.z[i, t], (4,))
        dist = signed_distance_to_edges(state, corners[:, 0], corners[:, 1], z)
        out["offroad"] = MetricResult((dist > 0.0).any().astype(jnp.float32), jnp.asarray(True))
    row_metrics = {"log_divergence": log_divergence, "kinematic_infeasibility": kinematic_infeasibility,
                   "sdc_progress": sdc_progress, **_route_table()}
    for name, fn in row_metrics.items():
        if name in names:
            r = fn(state)
            out[name] = MetricResult(r.value[i], r.valid[i])
    unknown = set(names) - set(out)
    if unknown:
        raise ValueError(f"unknown metrics {sorted(unknown)}")
    return {name: out[name] for name in names}


def _route_table() -> dict:
    """Waymax's route metrics (pidt.sim.route; they need state.sdc_paths)."""
    from pidt.sim import route

    return {"sdc_progression": route.sdc_progression, "sdc_off_route": route.sdc_off_route,
            "sdc_wrongway": route.sdc_wrongway}


def all_metrics(state: SimState, names=("overlap", "offroad", "log_divergence",
                                        "kinematic_infeasibility")) -> dict:
    table = {
        "overlap": overlap,
        "offroad": offroad,
        "log_divergence": log_divergence,
        "kinematic_infeasibility": kinematic_infeasibility,
        "sdc_progress": sdc_progress,
        **_route_table(),
    }
    unknown = set(names) - set(table)
    if unknown:
        raise ValueError(f"unknown metrics {sorted(unknown)}; known: {sorted(table)}")
    return {name: table[name](state) for name in names}
