import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pidt.models.encoder import SceneEncoder, masked_max
from pidt.models.synthetic import random_observation
from pidt.obs_types import ObsConfig

CFG = ObsConfig(history=3, num_objects=4, num_polylines=3, points_per_polyline=5, num_lights=2)


class _Jitted:
    """The encoder called through nnx.jit (one compile per input shape)."""

    def __init__(self, enc):
        self.enc = enc
        self.fn = nnx.jit(lambda e, o: e(o))

    def __call__(self, obs):
        return self.fn(self.enc, obs)


def _encoder():
    return _Jitted(SceneEncoder(16, 8, CFG, rngs=nnx.Rngs(0)))


def _obs(seed=0, shape=(2,)):
    return jax.tree.map(jnp.asarray, random_observation(CFG, shape, np.random.default_rng(seed)))


def test_masked_max_ignores_masked_rows_and_is_zero_when_empty():
    x = jnp.array([[1.0, 5.0], [9.0, -1.0], [3.0, 2.0]])
    np.testing.assert_array_equal(masked_max(x, jnp.array([True, False, True])), [3.0, 5.0])
    np.testing.assert_array_equal(masked_max(x, jnp.zeros(3, bool)), [0.0, 0.0])


def _reference_max(x, mask, axis=-2):
    m = jnp.expand_dims(mask, -1)
    return jnp.where(jnp.any(m, axis=axis), jnp.max(jnp.where(m, x, -jnp.inf), axis=axis), 0.0)


def test_masked_max_gradient_reaches_only_the_valid_maximum():
    x = jnp.array([[1.0, 5.0], [9.0, -1.0], [3.0, 2.0]])
    weights = jnp.array([2.0, 3.0])
    grad = jax.grad(lambda v, m: jnp.sum(masked_max(v, m) * weights))
    np.testing.assert_array_equal(grad(x, jnp.array([True, False, True])), [[0, 3], [0, 0], [2, 0]])
    np.testing.assert_array_equal(grad(x, jnp.zeros(3, bool)), np.zeros((3, 2)))


def test_masked_max_equals_jnp_max_in_value_and_gradient():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(4, 3, 7, 5)), jnp.float32)
    mask = jnp.asarray(rng.random((4, 3, 7)) > 0.5).at[0, 1].set(False)  # one empty set
    np.testing.assert_array_equal(masked_max(x, mask), _reference_max(x, mask))
    w = jnp.asarray(rng.normal(size=(4, 3, 5)), jnp.float32)
    ours = jax.grad(lambda v: jnp.sum(masked_max(v, mask) * w))(x)
    ref = jax.grad(lambda v: jnp.sum(_reference_max(v, mask) * w))(x)
    np.testing.assert_array_equal(ours, ref)  # random floats: no ties
    # Over another axis (the encoder pools polylines with axis -2 of [..., P, d]).
    np.testing.assert_array_equal(masked_max(x, mask, axis=1), _reference_max(x, mask, axis=1))


def test_polyline_encoder_equals_its_concatenated_mix_layer():
    """The pooled half of the mix layer is applied per polyline: the same
    function as mix(concat[h, pooled]) applied per point."""
    from pidt.models.encoder import PolylineEncoder, _scale_xy

    enc = PolylineEncoder(8, 16, rngs=nnx.Rngs(1))
    obs = _obs(2, (2, 3))
    pts, mask = obs.roadgraph, obs.roadgraph_mask
    h = enc.pre(_scale_xy(pts, mask))
    pooled = masked_max(h, mask)
    mixed = enc.mix(jnp.concatenate([h, jnp.broadcast_to(pooled[..., None, :], h.shape)], axis=-1))
    np.testing.assert_allclose(enc(pts, mask), enc.out(masked_max(mixed, mask)), rtol=1e-5, atol=1e-5)


def test_masked_content_does_not_change_the_token_but_valid_content_does():
    enc, obs = _encoder(), _obs()
    base = enc(obs)
    assert base.shape == (2, 16)
    noise = lambda a, m: jnp.where(m, a, a + 100.0)  # changes masked entries only
    junk = obs.replace(
        roadgraph=noise(obs.roadgraph, obs.roadgraph_mask[..., None]),
        objects=noise(obs.objects, obs.objects_mask[..., None]),
        sdc=noise(obs.sdc, obs.sdc_mask[..., None]),
        lights=noise(obs.lights, obs.lights_mask[..., None]))
    np.testing.assert_allclose(enc(junk), base, atol=1e-5)
    for field in ("roadgraph", "objects", "sdc", "lights", "goal"):
        moved = obs.replace(**{field: getattr(obs, field) + 1.0})
        assert float(jnp.abs(enc(moved) - base).max()) > 1e-3, field


def test_any_leading_shape_gives_per_element_tokens():
    enc, obs = _encoder(), _obs(1, (2, 3))
    batched = enc(obs)
    one = enc(jax.tree.map(lambda a: a[1, 2], obs))
    np.testing.assert_allclose(batched[1, 2], one, atol=1e-5)


def test_asinh_position_encoding_resolves_lane_offsets_and_far_goals():
    from pidt.models.encoder import encode_position

    v = np.array([0.5, 1.0, 150.0])
    lin, asn = np.asarray(encode_position(v, "linear", 50.0)), np.asarray(encode_position(v, "asinh", 5.0))
    np.testing.assert_allclose(lin, v / 50.0)
    np.testing.assert_allclose(asn, np.arcsinh(v / 5.0))
    assert asn[1] - asn[0] > 9 * (lin[1] - lin[0])  # a 0.5 m lateral step: ten times the resolution
    assert asn[2] < 5.0  # while a goal 150 m away stays O(1)
