import jax.numpy as jnp
import numpy as np

from pidt.sim import geometry


def _boxes(rows):
    x, y, yaw, l, w = (jnp.asarray(c, jnp.float32) for c in zip(*rows))
    return geometry.box_corners(x, y, yaw, l, w), yaw


def test_corner_order_is_counter_clockwise_from_front_right():
    corners, _ = _boxes([(0, 0, 0, 4, 2)])
    np.testing.assert_allclose(corners[0], [[2, -1], [2, 1], [-2, 1], [-2, -1]])


def test_pairwise_overlap_cases():
    corners, yaw = _boxes([
        (0, 0, 0, 4, 2),
        (3.9, 0, 0, 4, 2),  # overlaps the first
        (8.0, 0, 0, 4, 2),  # 0.1 m behind the second: separated
        (0, 5, np.pi / 4, 4, 2),  # far above
        (0, 2, 0, 4, 2),  # touches the first along y = 1: not an overlap (strict)
    ])
    m = np.asarray(geometry.pairwise_overlap(corners, yaw))
    assert m[0, 1] and m[1, 0]
    assert not m[0, 2]
    assert not m[1, 2]
    assert not m[0, 3]
    assert not m[0, 4]
    assert np.all(np.diag(m))
    assert np.array_equal(m, m.T)


def test_rotated_boxes_use_both_frames():
    # A diamond whose tip reaches into the square's corner region but not its
    # interior: the square's axes alone would call it an overlap.
    corners, yaw = _boxes([(0, 0, 0, 2, 2), (1.9, 1.9, np.pi / 4, 2, 2)])
    assert not np.asarray(geometry.pairwise_overlap(corners, yaw))[0, 1]


def test_lookahead_matches_translated_boxes():
    rng = np.random.default_rng(0)
    n = 12
    x, y = rng.uniform(-10, 10, n), rng.uniform(-10, 10, n)
    yaw, l, w = rng.uniform(-np.pi, np.pi, n), rng.uniform(1, 5, n), rng.uniform(1, 2.5, n)
    corners, yaw_j = _boxes(list(zip(x, y, yaw, l, w)))
    distances = jnp.arange(11, dtype=jnp.float32)
    fast = np.asarray(geometry.lookahead_overlap(corners, yaw_j, distances))
    for k, d in enumerate(np.asarray(distances)):
        for i in range(n):
            moved = list(zip(x, y, yaw, l, w))
            moved[i] = (x[i] + d * np.cos(yaw[i]), y[i] + d * np.sin(yaw[i]), yaw[i], l[i], w[i])
            c, yy = _boxes(moved)
            explicit = np.asarray(geometry.pairwise_overlap(c, yy))[i]
            others = np.arange(n) != i  # the moved box against its own unmoved self differs
            np.testing.assert_array_equal(fast[k, i][others], explicit[others],
                                          err_msg=f"k={k} i={i}")
    assert fast.any() and not fast[1:].all()


def test_first_hit_is_the_first_overlapping_translated_copy():
    """lookahead_first_hit (one pass, bounds on the distance) against the
    per-distance table of lookahead_overlap: the same first index per pair,
    on random boxes of which many hit at some distance and many at none."""
    rng = np.random.default_rng(1)
    n = 40
    x, y = rng.uniform(-15, 15, n), rng.uniform(-15, 15, n)
    yaw, l, w = rng.uniform(-np.pi, np.pi, n), rng.uniform(1, 5, n), rng.uniform(1, 2.5, n)
    yaw[:5] = 0.0  # axis-aligned pairs: headings with a zero component in the other's frame
    corners, yaw_j = _boxes(list(zip(x, y, yaw, l, w)))
    table = np.asarray(geometry.lookahead_overlap(corners, yaw_j, jnp.arange(11, dtype=jnp.float32) * 0.5))
    expected = np.where(table.any(0), table.argmax(0), 11)
    got = np.asarray(geometry.lookahead_first_hit(geometry.lookahead_prepare(corners, yaw_j), 0.5, 11))
    np.testing.assert_array_equal(got, expected)
    assert (expected == 0).any() and ((expected > 0) & (expected < 11)).sum() > 20 and (expected == 11).any()


def test_wrap_angle():
    a = jnp.array([np.pi, -np.pi, 3 * np.pi, 0.5])
    np.testing.assert_allclose(geometry.wrap_angle(a), [-np.pi, -np.pi, -np.pi, 0.5], atol=1e-6)
