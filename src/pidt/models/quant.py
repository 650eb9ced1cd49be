"""Reduced-precision inference weights for the batch-1 controller.

A control step at batch 1 multiplies a few rows by every weight matrix of
the network once, so its time is the time to read the weights
(benchmarks/policy_latency.py; docs/model.md).  Fewer bytes per weight is
what makes it fast: bfloat16 halves them, int8 quarters them.

  PackedMatrix   a [K, N] matrix stored transposed ([N, K], so a dot streams
                 contiguous rows) in bfloat16, or in int8 with one scale per
                 output column (symmetric, absmax / 127); optionally cut
                 into independent row blocks.
  matmul         x @ w for a float32 array or a PackedMatrix; int8 quantizes
                 x per row on the fly (absmax / 127) and accumulates in int32.
  PackedLinear   an nnx.Linear's replacement holding a PackedMatrix.
  pack_linears   a copy of a module with its large nnx.Linear layers packed.

Biases, norms and small layers stay float32.  Training never sees any of
this: it packs trained float32 weights for deployment.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx, struct

PRECISIONS = ("float32", "bfloat16", "int8")


@struct.dataclass
class PackedMatrix:
    """A [K, N] matrix as row blocks [N_i, K] of its transpose; int8 blocks
    carry per-row scales [N_i], bfloat16 blocks none."""

    parts: tuple
    scales: tuple | None = None

    @property
    def shape(self):
        return (self.parts[0].shape[1], sum(p.shape[0] for p in self.parts))


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


def pack_matrix(w, precision: str, parts: int = 1) -> PackedMatrix:
    """[K, N] float32 -> PackedMatrix in `precision` ("bfloat16" | "int8")."""
    wt = jnp.asarray(w, jnp.float32).T
    if check_precision(precision) == "bfloat16":
        return PackedMatrix(tuple(jnp.split(wt.astype(jnp.bfloat16), parts, axis=0)))
    if precision != "int8":
        raise ValueError("pack_matrix packs bfloat16 or int8; float32 is the unpacked array")
    scale = jnp.maximum(jnp.max(jnp.abs(wt), axis=1), 1e-12) / 127.0
    q = jnp.clip(jnp.round(wt / scale[:, None]), -127, 127).astype(jnp.int8)
    return PackedMatrix(tuple(jnp.split(q, parts, axis=0)), tuple(jnp.split(scale, parts)))


def unpack_matrix(w: PackedMatrix):
    """The [K, N] float32 matrix a PackedMatrix stands for (for error checks)."""
    scales = w.scales if w.scales is not None else (None,) * len(w.parts)
    rows = [p.astype(jnp.float32) * (1.0 if s is None else s[:, None]) for p, s in zip(w.parts, scales)]
    return jnp.concatenate(rows, axis=0).T


def matmul(x, w):
    """x [..., K] times w: a [K, N] array or a PackedMatrix -> float32 [..., N]."""
    if not isinstance(w, PackedMatrix):
        return x @ w
    lead = x.shape[:-1]
    x = x.reshape(-1, x.shape[-1])
    rows = x.shape[0]
    if rows == 1:
        # XLA:CPU lowers a one-row int8/bf16 dot by converting the whole
        # weight to a wider type on every call (~3x slower than two rows,
        # measured for 1920x1536 int8); a duplicated row keeps the fast kernel.
        x = jnp.concatenate([x, x], axis=0)
    dims = (((1,), (1,)), ((), ()))
    if w.scales is None:
        outs = [jax.lax.dot_general(x.astype(p.dtype), p, dims, preferred_element_type=jnp.float32)
                for p in w.parts]
    else:
        sx = jnp.maximum(jnp.max(jnp.abs(x), axis=1, keepdims=True), 1e-12) / 127.0
        # Without the barrier XLA fuses x's producer and the row max into the
        # rounding loop and recomputes them per element (measured 0.25 ms for
        # the 1536-wide GELU output, against microseconds).
        x, sx = jax.lax.optimization_barrier((x, sx))
        xq = jnp.clip(jnp.round(x / sx), -127, 127).astype(jnp.int8)
        outs = [jax.lax.dot_general(xq, p, dims, preferred_element_type=jnp.int32)
                .astype(jnp.float32) * (sx * s) for p, s in zip(w.parts, w.scales)]
    y = outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=-1)
    return y[:rows].reshape(lead + (y.shape[-1],))


class PackedLinear(nnx.Module):
    """y = matmul(x, kernel) + bias, with a PackedMatrix kernel."""

    def __init__(self, linear: nnx.Linear, precision: str, parts: int = 1):
        self.kernel = nnx.Variable(pack_matrix(linear.kernel[...], precision, parts))
        self.bias = nnx.Variable(linear.bias[...]) if linear.bias is not None else None

    def __call__(self, x):
        y = matmul(x, self.kernel.get_value())
        return y if self.bias is None else y + self.bias[...]


def pack_linears(module: nnx.Module, precision: str, min_size: int = 16384, parts: int = 1):
    """A copy of `module` whose nnx.Linear layers with at least `min_size`
    weights are PackedLinear in `precision` (float32: an unchanged copy).
    Small layers gain nothing from packing and keep full precision."""
    module = nnx.clone(module)
    if check_precision(precision) == "float32":
        return module
    for _, parent in list(nnx.iter_modules(module)):
        for name, child in list(vars(parent).items()):
            if isinstance(child, nnx.Linear) and child.kernel[...].size >= min_size:
                setattr(parent, name, PackedLinear(child, precision, parts))
    return module
