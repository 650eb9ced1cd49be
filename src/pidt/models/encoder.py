"""Scene encoder: one Observation step -> one state token of the model width.

Branches (paper Sec. IV-A), each ending in a d-wide feature:
  roadgraph  MTR-style polyline encoder: per-point MLP, masked max-pool per
             polyline, the pooled feature concatenated back to every point,
             a second point MLP, masked max-pool, a polyline MLP; then a masked
             max-pool over polylines.
  sdc        MLP over the flattened, masked 10-step history.
  obstacles  MLP per obstacle over its flattened masked history, masked
             max-pool over obstacles.
  lights     MLP per light, masked max-pool over lights.
  goal       MLP over the relative goal.
  route      MLP over the flattened, masked route points (only when the
             observation has them: ObsConfig.route_points > 0).
The features are concatenated and fused by an MLP and a LayerNorm.

Inputs are normalised here, so that callers pass raw SI observations
(pidt.obs_types): positions / POSITION_SCALE (50 m), yaw as (cos, sin),
speed / SPEED_SCALE (10 m/s), box length and width / SIZE_SCALE (5 m); each
history step carries its mask as an extra 0/1 feature so that "absent" and
"at the origin" differ.  Masked entries are zeroed before any layer, so
padding content never leaks into the token.  The encoder works on any
leading batch shape.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from flax import nnx

from pidt.obs_types import LIGHT_FEATURES, ROADGRAPH_FEATURES, ObsConfig, Observation

POSITION_SCALE = 50.0  # m
SPEED_SCALE = 10.0  # m/s
SIZE_SCALE = 5.0  # m
OBJECT_INPUT = 8  # x, y, cos yaw, sin yaw, speed, length, width, mask


class MLP(nnx.Module):
    """Linear -> ReLU -> Linear."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(d_in, d_hidden, rngs=rngs)
        self.fc2 = nnx.Linear(d_hidden, d_out, rngs=rngs)

    def __call__(self, x):
        # On one 2-D matrix: XLA:CPU runs a dot and its gradient over 4-5
        # leading axes (batch, step, polyline, point) ~2x slower than over one.
        flat = x.reshape(-1, x.shape[-1])
        y = self.fc2(nnx.relu(self.fc1(flat)))
        return y.reshape(x.shape[:-1] + y.shape[-1:])


def _argmax_select(x, idx, axis: int):
    """Where `x`'s position along `axis` equals `idx` (keepdims argmax)."""
    at = jax.lax.broadcasted_iota(jnp.int32, (1,) * axis + (x.shape[axis],) + (1,) * (x.ndim - axis - 1), axis)
    return at == idx


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def _max_over(x, axis: int):
    return jnp.max(x, axis=axis)


def _max_over_fwd(x, axis):
    return jnp.max(x, axis=axis), (x, jnp.argmax(x, axis=axis, keepdims=True))


def _max_over_bwd(axis, res, g):
    # The whole gradient to the (first) maximum: one select, where
    # reduce_max's own rule compares, counts and divides over the full
    # tensor (the roadgraph pools are the encoder's largest tensors).
    x, idx = res
    return (jnp.where(_argmax_select(x, idx, axis), jnp.expand_dims(g, axis), 0.0),)


_max_over.defvjp(_max_over_fwd, _max_over_bwd)


def masked_max(x, mask, axis: int = -2):
    """Max over `axis` of x [..., N, D] where mask [..., N]; 0 where nothing is valid.
    Its gradient goes to the first maximum only (jnp.max splits it over ties)."""
    m = jnp.expand_dims(mask, -1)
    ax = axis % x.ndim
    pooled = _max_over(jnp.where(m, x, -jnp.inf), ax)
    return jnp.where(jnp.any(m, axis=ax), pooled, 0.0)


def encode_position(v, encoding: str = "linear", scale: float = POSITION_SCALE):
    """Positions (m) as model inputs: v / scale ("linear"), or asinh(v / scale)
    ("asinh": linear within the scale, logarithmic beyond it, so a 0.5 m
    lateral offset and a goal 150 m away are both well resolved)."""
    return jnp.arcsinh(v / scale) if encoding == "asinh" else v / scale


def object_features(x, mask, encoding: str = "linear", scale: float = POSITION_SCALE):
    """[..., 6] raw (x, y, yaw, speed, length, width) + mask -> [..., 8] normalised."""
    pos = lambda v: encode_position(v, encoding, scale)  # noqa: E731
    feats = jnp.stack([
        pos(x[..., 0]), pos(x[..., 1]),
        jnp.cos(x[..., 2]), jnp.sin(x[..., 2]),
        x[..., 3] / SPEED_SCALE, x[..., 4] / SIZE_SCALE, x[..., 5] / SIZE_SCALE,
        jnp.ones_like(x[..., 0]),
    ], axis=-1)
    return jnp.where(mask[..., None], feats, 0.0)


def _scale_xy(x, mask, encoding: str = "linear", scale: float = POSITION_SCALE):
    """Encodes the leading (x, y) features (encode_position) and zeroes masked rows."""
    x = jnp.concatenate([encode_position(x[..., :2], encoding, scale), x[..., 2:]], axis=-1)
    return jnp.where(mask[..., None], x, 0.0)


class PolylineEncoder(nnx.Module):
    """[..., P, K, F] points -> [..., P, d] polyline features (MTR's PointNet)."""

    def __init__(self, d_point: int, d_out: int, *, rngs: nnx.Rngs):
        self.pre = MLP(ROADGRAPH_FEATURES, d_point, d_point, rngs=rngs)
        self.mix = MLP(2 * d_point, d_point, d_point, rngs=rngs)
        self.out = MLP(d_point, d_out, d_out, rngs=rngs)

    def __call__(self, points, mask, encoding: str = "linear", scale: float = POSITION_SCALE):
        h = self.pre(_scale_xy(points, mask, encoding, scale))
        pooled = masked_max(h, mask)  # [..., P, dp]
        fc1 = self.mix.fc1
        if isinstance(fc1, nnx.Linear):
            # mix(concat[h, pooled]): the pooled half of the first layer is
            # applied once per polyline, not once per point (same function).
            d, k = h.shape[-1], fc1.kernel[...]
            per_point = (h.reshape(-1, d) @ k[:d]).reshape(h.shape[:-1] + (k.shape[-1],))
            a = per_point + (pooled @ k[d:] + fc1.bias[...])[..., None, :]
            flat = nnx.relu(a).reshape(-1, a.shape[-1])
            h = self.mix.fc2(flat).reshape(a.shape[:-1] + (-1,))
        else:  # a packed (quantised) layer: apply it as it is
            h = self.mix(jnp.concatenate([h, jnp.broadcast_to(pooled[..., None, :], h.shape)], axis=-1))
        return self.out(masked_max(h, mask))


class SceneEncoder(nnx.Module):
    def __init__(self, width: int, point_width: int, obs_cfg: ObsConfig = ObsConfig(), *,
                 position_encoding: str = "linear", position_scale: float = POSITION_SCALE,
                 rngs: nnx.Rngs):
        h = obs_cfg.history
        self.position_encoding, self.position_scale = position_encoding, position_scale
        self.roadgraph = PolylineEncoder(point_width, width, rngs=rngs)
        self.sdc = MLP(h * OBJECT_INPUT, width, width, rngs=rngs)
        self.objects = MLP(h * OBJECT_INPUT, width, width, rngs=rngs)
        self.lights = MLP(LIGHT_FEATURES + 1, width, width, rngs=rngs)
        self.goal = MLP(2, width, width, rngs=rngs)
        r = obs_cfg.route_points
        self.route = MLP(3 * r, width, width, rngs=rngs) if r else None
        self.fuse = MLP((5 + bool(r)) * width, width, width, rngs=rngs)
        self.norm = nnx.LayerNorm(width, rngs=rngs)

    def __call__(self, obs: Observation):
        lead = obs.goal.shape[:-1]
        enc = (self.position_encoding, self.position_scale)
        rg = self.roadgraph(obs.roadgraph, obs.roadgraph_mask, *enc)  # [..., P, d]
        rg = masked_max(rg, jnp.any(obs.roadgraph_mask, axis=-1))

        sdc = object_features(obs.sdc, obs.sdc_mask, *enc).reshape(lead + (-1,))
        sdc = self.sdc(sdc)

        objs = object_features(obs.objects, obs.objects_mask, *enc)
        objs = self.objects(objs.reshape(objs.shape[:-2] + (-1,)))  # [..., N, d]
        objs = masked_max(objs, jnp.any(obs.objects_mask, axis=-1))

        lights = jnp.concatenate([obs.lights, jnp.ones_like(obs.lights[..., :1])], axis=-1)
        lights = masked_max(self.lights(_scale_xy(lights, obs.lights_mask, *enc)), obs.lights_mask)

        goal = self.goal(encode_position(obs.goal, *enc))
        parts = [rg, sdc, objs, lights, goal]
        if self.route is not None:
            route = jnp.concatenate([obs.route, jnp.ones_like(obs.route[..., :1])], axis=-1)
            parts.append(self.route(_scale_xy(route, obs.route_mask, *enc).reshape(lead + (-1,))))
        fused = jnp.concatenate(parts, axis=-1)
        return self.norm(self.fuse(fused))
