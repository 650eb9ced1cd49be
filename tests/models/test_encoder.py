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
