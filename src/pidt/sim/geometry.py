"""Planar box geometry: corners and the separating-axis overlap test.

Boxes are (x, y, yaw, length, width).  Corner order follows Waymax
(front-right, front-left, rear-left, rear-right: counter-clockwise).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def box_corners(x, y, yaw, length, width):
    """[...] box fields -> [..., 4, 2] corners."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    hl, hw = length / 2, width / 2
    fr = jnp.stack([hl * c + hw * s, hl * s - hw * c], axis=-1)
    fl = jnp.stack([hl * c - hw * s, hl * s + hw * c], axis=-1)
    offsets = jnp.stack([fr, fl, -fr, -fl], axis=-2)
    return offsets + jnp.stack([x, y], axis=-1)[..., None, :]


def _project(points, yaw):
    """Rotate points [..., 2] by -yaw: coordinates along the box's axes."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    u = c * points[..., 0] + s * points[..., 1]
    v = -s * points[..., 0] + c * points[..., 1]
    return jnp.stack([u, v], axis=-1)


def _intervals_overlap(min_a, max_a, min_b, max_b):
    # Strict: boxes that only touch do not overlap.
    return (jnp.minimum(max_a, max_b) - jnp.maximum(min_a, min_b)) > 0


def pairwise_projections(corners, yaw):
    """Every box's corner intervals along every box's axes.

    corners [O, 4, 2], yaw [O] -> (lo, hi) each [O_frame, O_box, 2]:
    the extent of box j along the two axes of box i.
    """
    # u[c, i, j], v[c, i, j]: corner c of box j rotated into box i's frame (the
    # arithmetic of _project). The corner axis leads, so the min / max over it
    # are elementwise over [O, O] planes: 1.7x faster than reducing a trailing
    # axis of 4 (the IDM lookahead's largest cost), and the same numbers.
    c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]
    px, py = corners[..., 0].T[:, None, :], corners[..., 1].T[:, None, :]  # [4, 1, O_box]
    u = c * px + s * py
    v = -s * px + c * py
    return jnp.stack([u.min(axis=0), v.min(axis=0)], axis=-1), jnp.stack([u.max(axis=0), v.max(axis=0)], axis=-1)


def pairwise_overlap(corners, yaw):
    """[O, 4, 2], [O] -> [O, O] bool: box i and box j overlap (diagonal True)."""
    lo, hi = pairwise_projections(corners, yaw)
    own_lo = jnp.diagonal(lo, axis1=0, axis2=1).T  # [O, 2]: box i in its own frame
    own_hi = jnp.diagonal(hi, axis1=0, axis2=1).T
    in_frame = _intervals_overlap(own_lo[:, None], own_hi[:, None], lo, hi).all(axis=-1)
    return in_frame & in_frame.T


def lookahead_prepare(corners, yaw):
    """What `lookahead_overlap_at` needs for every distance: the pairwise
    projections and each box's heading in every frame, computed once."""
    lo, hi = pairwise_projections(corners, yaw)  # [frame, box, 2]
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], axis=-1)  # [O, 2]
    # shift[f, i] = box i's unit heading in frame f.
    shift = _project(heading[None, :, :], yaw[:, None])  # [O_frame, O_box, 2]
    own = lambda a: jnp.diagonal(a, axis1=0, axis2=1).T  # [O, 2]: box i in its own frame
    return {"lo": lo, "hi": hi, "shift": shift, "own_lo": own(lo), "own_hi": own(hi), "own_shift": own(shift)}


def lookahead_overlap_at(prep, d):
    """[O_moved, O_other] bool: box i translated by d along its heading
    overlaps the unmoved box j (one distance of `lookahead_overlap`).

    Uses the fact that a translation shifts a projected interval by the
    projection of the translation, so the corners are rotated once for all
    distances (`lookahead_prepare`)."""
    lo, hi, shift = prep["lo"], prep["hi"], prep["shift"]
    own_lo, own_hi, own_shift = prep["own_lo"], prep["own_hi"], prep["own_shift"]
    # Frame of the moved box i: its own interval shifts, box j's does not.
    moved_lo = own_lo[:, None] + d * own_shift[:, None]
    moved_hi = own_hi[:, None] + d * own_shift[:, None]
    in_moved = _intervals_overlap(moved_lo, moved_hi, lo, hi).all(-1)  # [i, j]
    # Frame of the other box j: box i's interval shifts by its heading in j's frame.
    # lo[j, i] is box i in frame j; transpose to index [i, j].
    i_in_j_lo = jnp.swapaxes(lo, 0, 1) + d * jnp.swapaxes(shift, 0, 1)
    i_in_j_hi = jnp.swapaxes(hi, 0, 1) + d * jnp.swapaxes(shift, 0, 1)
    in_other = _intervals_overlap(i_in_j_lo, i_in_j_hi, own_lo[None], own_hi[None]).all(-1)
    return in_moved & in_other


def lookahead_overlap(corners, yaw, distances):
    """Boxes moved forward along their own heading against the unmoved boxes
    (the per-distance table: IDM takes each pair's first hit from
    `lookahead_first_hit`, which tests/sim/test_geometry.py checks against this).

    corners [O, 4, 2], yaw [O], distances [K] -> [K, O_moved, O_other] bool:
    box i translated by distances[k] along yaw[i] overlaps box j.  One
    distance at a time (lax.map): the [O, O] intermediates of one distance
    stay in cache, 3x faster than broadcasting over all K at once.
    """
    prep = lookahead_prepare(corners, yaw)
    return jax.lax.map(lambda d: lookahead_overlap_at(prep, d), distances)


def lookahead_first_hit(prep, spacing: float, num_distances: int):
    """[O_moved, O_other] float: the first k in 0..num_distances-1 at which box
    i translated by k * spacing along its heading overlaps the unmoved box j,
    num_distances where it overlaps at none (`lookahead_overlap` at distances
    k * spacing, in one pass over the pairs instead of one per distance).

    Each separating-axis condition is linear in the distance d (a translation
    shifts a projected interval by d times the heading's projection), so
    each gives d a strict lower or upper bound, or holds for every d or none;
    the pair overlaps exactly on the open interval between the largest lower
    and the smallest upper bound, and the first grid point inside it is the
    first hit.  A grid point that lies on a bound to within rounding may be
    decided otherwise than by the per-distance test (touching boxes)."""
    lo, hi, shift = prep["lo"], prep["hi"], prep["shift"]
    own_lo, own_hi, own_shift = prep["own_lo"], prep["own_hi"], prep["own_shift"]
    tr = lambda a: jnp.swapaxes(a, 0, 1)  # [frame j, box i] -> [i, j]
    # (c + d * rate > e) for every condition, each [i, j, axis]: in the moved box's
    # frame its own interval shifts; in the other box's frame box i's interval does.
    conds = (
        (own_hi[:, None], own_shift[:, None], lo),            # moved max > other's min
        (-own_lo[:, None], -own_shift[:, None], -hi),         # other's max > moved min
        (tr(hi), tr(shift), own_lo[None]),                    # moved (in j) max > j's min
        (-tr(lo), -tr(shift), -own_hi[None]),                 # j's max > moved (in j) min
    )
    lower = jnp.full(lo.shape[:2], -jnp.inf)
    upper = jnp.full(lo.shape[:2], jnp.inf)
    never = jnp.zeros(lo.shape[:2], bool)
    for c, rate, e in conds:
        for a in range(2):  # axis by axis: elementwise over [i, j], no reduction over a trailing 2
            ca, ra, ea = (jnp.broadcast_to(v[..., a], lo.shape[:2]) for v in (c, rate, e))
            gap = ea - ca  # the condition is d * rate > gap
            bound = gap / jnp.where(ra == 0, 1.0, ra)
            lower = jnp.maximum(lower, jnp.where(ra > 0, bound, -jnp.inf))
            upper = jnp.minimum(upper, jnp.where(ra < 0, bound, jnp.inf))
            never = never | ((ra == 0) & (gap >= 0))
    first = jnp.clip(jnp.floor(lower / spacing) + 1.0, 0.0, float(num_distances))  # first grid point above
    hit = (first < num_distances) & (first * spacing < upper) & ~never
    return jnp.where(hit, first, float(num_distances))


def one_vs_all_overlap(corners, yaw, i):
    """[O, 4, 2], [O], row i -> [O] bool: box i overlaps box j (entry i True).

    The same separating-axis test as `pairwise_overlap`, for one row only
    (O box pairs instead of O^2).
    """
    mine = corners[i]
    # Every box in i's frame, and box i in every box's frame.
    in_i = _project(corners, yaw[i])  # [O, 4, 2]
    i_in = _project(mine[None], yaw[:, None])  # [O, 4, 2]
    own = _project(corners, yaw[:, None])  # [O, 4, 2]: each box in its own frame
    mine_own = in_i[i]
    a = _intervals_overlap(mine_own.min(-2)[None], mine_own.max(-2)[None], in_i.min(-2), in_i.max(-2)).all(-1)
    b = _intervals_overlap(own.min(-2), own.max(-2), i_in.min(-2), i_in.max(-2)).all(-1)
    return a & b


def probes_vs_all_overlap(corners, yaw, i, probes):
    """Boxes with box i's heading (probes [Z, 4, 2], e.g. parts of box i)
    against every box: [Z, O] bool, the separating-axis test of
    `one_vs_all_overlap` with the projections of the O boxes shared by all
    probes."""
    in_i = _project(corners, yaw[i])  # [O, 4, 2]: every box in i's (= the probes') frame
    own = _project(corners, yaw[:, None])  # [O, 4, 2]: each box in its own frame
    probe_own = _project(probes, yaw[i])  # [Z, 4, 2]
    probe_in = _project(probes[:, None], yaw[None, :, None])  # [Z, O, 4, 2]: probes in every frame
    a = _intervals_overlap(probe_own.min(-2)[:, None], probe_own.max(-2)[:, None],
                           in_i.min(-2)[None], in_i.max(-2)[None]).all(-1)
    b = _intervals_overlap(own.min(-2)[None], own.max(-2)[None], probe_in.min(-2), probe_in.max(-2)).all(-1)
    return a & b
