import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pidt.models.encoder import MLP
from pidt.models.quant import PackedLinear, matmul, pack_linears, pack_matrix, unpack_matrix

RNG = np.random.default_rng(0)
W = RNG.normal(0, 0.05, (48, 24)).astype(np.float32)
X = RNG.normal(0, 1.0, (5, 48)).astype(np.float32)


def test_int8_matmul_is_the_quantized_product():
    """Per-column weight scales and per-row activation scales, int32 accumulation:
    recomputed here in float64 from the definition."""
    packed = pack_matrix(W, "int8")
    sw = np.abs(W).max(axis=0) / 127.0
    qw = np.clip(np.round(W / sw), -127, 127)
    np.testing.assert_array_equal(np.asarray(packed.parts[0]).T, qw)
    sx = np.abs(X).max(axis=1, keepdims=True) / 127.0
    qx = np.clip(np.round(X / sx), -127, 127)
    expected = (qx @ qw) * sx * sw
    np.testing.assert_allclose(matmul(jnp.asarray(X), packed), expected, rtol=1e-5, atol=1e-6)
    # ... and close to the float32 product: a few quantization steps of both sides
    err = np.abs(np.asarray(matmul(jnp.asarray(X), packed)) - X @ W).max()
    assert 0 < err < 0.02 * np.abs(X @ W).max()


def test_bfloat16_matmul_and_unpack():
    packed = pack_matrix(W, "bfloat16")
    assert packed.parts[0].dtype == jnp.bfloat16 and packed.shape == W.shape
    np.testing.assert_allclose(unpack_matrix(packed), W, rtol=2 ** -8)
    np.testing.assert_allclose(matmul(jnp.asarray(X), packed), X @ W, rtol=0.02, atol=0.01)
    np.testing.assert_allclose(unpack_matrix(pack_matrix(W, "int8")), W,
                               atol=np.abs(W).max() / 254 + 1e-7)


@pytest.mark.parametrize("precision", ["bfloat16", "int8"])
def test_rows_parts_and_batch_shape_do_not_change_the_product(precision):
    """The one-row path (a duplicated row), row blocks and leading axes are layout
    only: each row's product is the same."""
    one, two = pack_matrix(W, precision), pack_matrix(W, precision, parts=2)
    full = np.asarray(matmul(jnp.asarray(X), one))
    np.testing.assert_allclose(matmul(jnp.asarray(X[:1]), one), full[:1], rtol=1e-6)
    np.testing.assert_allclose(matmul(jnp.asarray(X), two), full, rtol=1e-6)
    np.testing.assert_allclose(matmul(jnp.asarray(X.reshape(5, 1, 48)), one), full.reshape(5, 1, 24),
                               rtol=1e-6)
    assert np.asarray(jax.jit(matmul)(jnp.asarray(X), one)).shape == (5, 24)


def test_pack_matrix_rejects_an_unknown_precision():
    with pytest.raises(ValueError, match="float16"):
        pack_matrix(W, "float16")


def test_pack_linears_packs_large_layers_of_a_copy():
    mlp = MLP(4, 64, 8, rngs=nnx.Rngs(0))  # fc1 4x64 (256 weights), fc2 64x8 (512)
    packed = pack_linears(mlp, "int8", min_size=300)
    assert isinstance(packed.fc2, PackedLinear) and isinstance(packed.fc1, nnx.Linear)
    assert isinstance(mlp.fc2, nnx.Linear)  # the original is untouched
    x = jnp.asarray(RNG.normal(0, 1, (3, 4)), jnp.float32)
    np.testing.assert_allclose(packed(x), mlp(x), rtol=0.03, atol=0.03 * float(jnp.abs(mlp(x)).max()))
    same = pack_linears(mlp, "float32")
    assert same is not mlp and isinstance(same.fc2, nnx.Linear)
    np.testing.assert_array_equal(same(x), mlp(x))
