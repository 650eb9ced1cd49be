"""Decision Transformer over (return-to-go g, state s, action a) tokens.

Per control step t the sequence holds g_t, s_t, a_t (the `bc` variant drops
g_t: tokens s_t, a_t); each token gets a learned embedding of the step's
timestep (0..max_timestep-1).  A causal transformer of pre-LN blocks reads
the sequence; the action head on the s_t output predicts a_t = (acceleration,
curvature), squashed by tanh to the bicycle model's bounds.

Attention is causal and banded by steps: a token of step j sees tokens of
steps j-context+1 .. j (and none of a later position).  Over a training
window of `context` steps the band covers the whole window, so it is the
plain causal mask.  The band is what makes the rolling KV cache of
:meth:`DecisionTransformer.step` exact: its cached keys never change, so
stepping through an episode gives the same actions as one forward pass over
the whole episode with the banded mask (tested).  It also means that, past
the first `context` steps, deeper layers see beyond the 10-step window
through the cached keys (as in sliding-window LMs), unlike the training
windows, which start fresh.

The blocks' weights are stacked on a leading layer axis and run with
lax.scan, so compile time does not grow with depth.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from pidt.models.encoder import SceneEncoder
from pidt.models.quant import check_precision, matmul, pack_matrix
from pidt.obs_types import ACTION_DIM, ObsConfig, Observation

NEG_INF = -1e30  # finite, so a query whose keys are all masked gets no NaN


@dataclasses.dataclass(frozen=True)
class DTConfig:
    width: int = 64
    blocks: int = 2
    heads: int = 4
    mlp_ratio: int = 4
    dropout: float = 0.1
    point_width: int = 32
    context: int = 10
    max_timestep: int = 80
    return_scale: float = 80.0
    bc: bool = False  # behaviour-cloning baseline: no return token
    # Training only: share of action tokens hidden from attention, against the
    # copycat effect (the model copying a_{t-1}; benchmarks/policy_consistency.py).
    action_token_dropout: float = 0.0
    max_accel: float = 6.0
    max_steering: float = 0.3
    # Typical magnitude of (accel m/s^2, curvature 1/m): actions enter the
    # model, and the action loss is taken, as asinh(a / action_scale), linear
    # below the scale and logarithmic above.  Dividing by the bounds instead
    # (6, 0.3) leaves lane-keeping curvatures (~0.003 1/m) at 1% of the range,
    # invisible to the loss (docs/model.md).
    action_scale: tuple = (6.0, 0.3)
    # Observation positions enter the encoder as x / scale ("linear") or
    # asinh(x / scale) ("asinh"); see pidt.models.encoder.encode_position.
    position_encoding: str = "linear"
    position_scale: float = 50.0

    @property
    def tokens_per_step(self) -> int:
        return 2 if self.bc else 3

    @property
    def state_index(self) -> int:
        """Position of s_t among a step's tokens."""
        return 0 if self.bc else 1

    @property
    def action_bounds(self):
        return jnp.array([self.max_accel, self.max_steering], jnp.float32)

    def normalize_action(self, a):
        """The bounded action [..., 2] in the model's units: asinh(a / action_scale)."""
        a = jnp.clip(a, -self.action_bounds, self.action_bounds)
        return jnp.arcsinh(a / jnp.asarray(self.action_scale, jnp.float32))


PRESETS = {
    "tiny": dict(width=64, blocks=2, heads=4, point_width=16),
    "small": dict(width=384, blocks=10, heads=16, point_width=64),
    "large": dict(width=512, blocks=15, heads=16, point_width=64),
}


def preset(name: str, **overrides) -> DTConfig:
    return DTConfig(**{**PRESETS[name], **overrides})


def config_from_params(model, dynamics) -> DTConfig:
    """DTConfig from the `model` and `sim.dynamics` sections of params.yaml."""
    s = model.shape
    return DTConfig(width=s.width, blocks=s.blocks, heads=s.heads, mlp_ratio=s.mlp_ratio,
                    dropout=s.dropout, point_width=s.point_width, context=model.context,
                    max_timestep=model.max_timestep, return_scale=model.return_scale,
                    bc=model.variant == "bc", action_token_dropout=model.action_token_dropout,
                    action_scale=tuple(model.action_scale), position_encoding=model.position_encoding,
                    position_scale=model.position_scale, max_accel=dynamics.max_accel,
                    max_steering=dynamics.max_steering)


def dropout(x, rate: float, key, uniform=None):
    """Inverted dropout; identity when key is None (evaluation).

    `uniform` (same shape as x) replaces drawing from `key`: one draw shared
    by several dropout sites keeps the number of inlined PRNG computations,
    and so the compile time, low."""
    if key is None or rate == 0.0:
        return x
    u = jax.random.uniform(key, x.shape) if uniform is None else uniform
    return jnp.where(u >= rate, x / (1.0 - rate), 0.0)


def _uniform_split(key, rate: float, *shapes):
    """One uniform draw cut into arrays of `shapes` (None when no dropout)."""
    if key is None or rate == 0.0:
        return (None,) * len(shapes)
    sizes = [int(np.prod(s)) for s in shapes]
    flat = jax.random.uniform(key, (sum(sizes),))
    cuts = np.cumsum(sizes)[:-1]
    return tuple(part.reshape(s) for part, s in zip(jnp.split(flat, cuts), shapes))


def layer_norm(x, scale, bias, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) * jax.lax.rsqrt(var + eps) * scale + bias


class Blocks(nnx.Module):
    """`n` pre-LN transformer blocks with weights stacked on axis 0."""

    def __init__(self, n: int, d: int, heads: int, mlp_ratio: int, *, rngs: nnx.Rngs):
        self.heads = heads
        init = jax.nn.initializers.normal(0.02)
        # GPT-2: residual projections scaled down with depth.
        init_out = jax.nn.initializers.normal(0.02 / (2 * n) ** 0.5)
        m = mlp_ratio * d
        key = rngs.params
        self.ln1_scale = nnx.Param(jnp.ones((n, d)))
        self.ln1_bias = nnx.Param(jnp.zeros((n, d)))
        self.qkv = nnx.Param(init(key(), (n, d, 3 * d)))
        self.qkv_bias = nnx.Param(jnp.zeros((n, 3 * d)))
        self.proj = nnx.Param(init_out(key(), (n, d, d)))
        self.proj_bias = nnx.Param(jnp.zeros((n, d)))
        self.ln2_scale = nnx.Param(jnp.ones((n, d)))
        self.ln2_bias = nnx.Param(jnp.zeros((n, d)))
        self.fc = nnx.Param(init(key(), (n, d, m)))
        self.fc_bias = nnx.Param(jnp.zeros((n, m)))
        self.fc_out = nnx.Param(init_out(key(), (n, m, d)))
        self.fc_out_bias = nnx.Param(jnp.zeros((n, d)))

    NAMES = ("ln1_scale", "ln1_bias", "qkv", "qkv_bias", "proj", "proj_bias",
             "ln2_scale", "ln2_bias", "fc", "fc_bias", "fc_out", "fc_out_bias")

    MATRICES = ("qkv", "proj", "fc", "fc_out")

    def layer_weights(self, precision: str = "float32", parts: int = 1) -> tuple:
        """The weights as one dict per layer (separate arrays), for inference:
        computed once outside jit and passed to __call__ as `layers`.

        float32: the matrices as stored, each layer in its own buffer
        (slicing the stacked weights inside the scan copies them every call:
        measured 11.9 ms stacked vs ~4 ms split for the `small` blocks, batch
        1 CPU).

        bfloat16 / int8: each matrix becomes a PackedMatrix (pidt.models.quant):
        transposed, so the dot streams contiguous rows, optionally cut into
        `parts` separate dots.  A batch-1 step does little but read weights,
        so fewer bytes are what makes it fast; biases and norms stay float32
        (docs/model.md: latency and the action error against float32)."""
        packed = check_precision(precision) != "float32"
        out = []
        for i in range(self.qkv.shape[0]):
            w = {k: getattr(self, k)[...][i] for k in self.NAMES}
            if packed:
                w.update({k: pack_matrix(w[k], precision, parts) for k in self.MATRICES})
            out.append(w)
        return tuple(out)

    def __call__(self, x, past_k, past_v, allowed, rate: float = 0.0, key=None, layers=None):
        """x [B, T, d]; past_k/v [n, B, H, S, hd]; allowed [B, T, S+T] bool.
        layers: optional `layer_weights()` (inference, no dropout).

        Returns the output [B, T, d] and the new tokens' keys and values
        [n, B, H, T, hd] (for the cache)."""
        names = self.NAMES
        weights = {k: getattr(self, k)[...] for k in names} if layers is None else None
        n = weights["qkv"].shape[0] if layers is None else len(layers)
        keys = jax.random.split(key, n) if key is not None else None
        heads = self.heads

        def block(x, layer):
            w, pk, pv, k_layer = layer
            b, t, d = x.shape
            hd = d // heads
            s_all = pk.shape[2] + t
            u_att, u_proj, u_mlp = _uniform_split(k_layer, rate, (b, heads, t, s_all), x.shape, x.shape)
            h = layer_norm(x, w["ln1_scale"], w["ln1_bias"])
            qkv = matmul(h, w["qkv"]) + w["qkv_bias"]
            q, k, v = (a.reshape(b, t, heads, hd).transpose(0, 2, 1, 3)
                       for a in jnp.split(qkv, 3, axis=-1))
            k_all = jnp.concatenate([pk, k], axis=2)
            v_all = jnp.concatenate([pv, v], axis=2)
            att = jnp.einsum("bhqc,bhkc->bhqk", q, k_all) / jnp.sqrt(hd).astype(x.dtype)
            att = jnp.where(allowed[:, None], att, NEG_INF)
            att = dropout(jax.nn.softmax(att, axis=-1), rate, k_layer, u_att)
            y = jnp.einsum("bhqk,bhkc->bhqc", att, v_all).transpose(0, 2, 1, 3).reshape(b, t, d)
            x = x + dropout(matmul(y, w["proj"]) + w["proj_bias"], rate, k_layer, u_proj)
            h = layer_norm(x, w["ln2_scale"], w["ln2_bias"])
            h = matmul(jax.nn.gelu(matmul(h, w["fc"]) + w["fc_bias"]), w["fc_out"]) + w["fc_out_bias"]
            return x + dropout(h, rate, k_layer, u_mlp), (k, v)

        if layers is not None:
            ks, vs = [], []
            for i, w in enumerate(layers):
                x, (k_i, v_i) = block(x, (w, past_k[i], past_v[i], None))
                ks.append(k_i), vs.append(v_i)
            return x, jnp.stack(ks), jnp.stack(vs)
        x, (new_k, new_v) = jax.lax.scan(block, x, (weights, past_k, past_v, keys))
        return x, new_k, new_v


@struct.dataclass
class KVCache:
    """Rolling cache of the last tokens_per_step * context - 1 tokens."""

    k: jnp.ndarray  # [n_blocks, B, heads, S, head_dim]
    v: jnp.ndarray
    step: jnp.ndarray  # [B, S] int32 step index of each cached token
    valid: jnp.ndarray  # [B, S] bool
    count: jnp.ndarray  # [B] int32 steps processed so far (the current step's index)
    prev_timestep: jnp.ndarray  # [B] int32 timestep of the previous step


class DecisionTransformer(nnx.Module):
    def __init__(self, cfg: DTConfig, obs_cfg: ObsConfig = ObsConfig(), *, rngs: nnx.Rngs):
        self.cfg = cfg
        d = cfg.width
        self.encoder = SceneEncoder(d, cfg.point_width, obs_cfg, position_encoding=cfg.position_encoding,
                                    position_scale=cfg.position_scale, rngs=rngs)
        self.embed_action = nnx.Linear(ACTION_DIM, d, rngs=rngs)
        if not cfg.bc:
            self.embed_return = nnx.Linear(1, d, rngs=rngs)
        self.embed_timestep = nnx.Embed(cfg.max_timestep, d, rngs=rngs)
        self.embed_norm = nnx.LayerNorm(d, rngs=rngs)
        self.blocks = Blocks(cfg.blocks, d, cfg.heads, cfg.mlp_ratio, rngs=rngs)
        self.final_norm = nnx.LayerNorm(d, rngs=rngs)
        self.action_head = nnx.Linear(d, ACTION_DIM, rngs=rngs)

    # -- token embedding -------------------------------------------------

    def _embed_step(self, state_token, rtg, prev_or_action, timestep):
        """Token embeddings [..., tokens_per_step, d] of one step each.

        `prev_or_action` is the action token's action (the step's own action)."""
        cfg = self.cfg
        t_emb = self.embed_timestep(jnp.clip(timestep, 0, cfg.max_timestep - 1))
        toks = [state_token, self.embed_action(cfg.normalize_action(prev_or_action))]
        if not cfg.bc:
            toks.insert(0, self.embed_return((rtg / cfg.return_scale)[..., None]))
        toks = jnp.stack(toks, axis=-2) + t_emb[..., None, :]
        return self.embed_norm(toks)

    def _head(self, h):
        return jnp.tanh(self.action_head(self.final_norm(h))) * self.cfg.action_bounds

    def _band(self, q_step, k_step):
        return k_step[..., None, :] > q_step[..., :, None] - self.cfg.context

    # -- training / full forward -----------------------------------------

    def __call__(self, obs: Observation, rtg, action, timestep, mask, *, key=None):
        """Predicted actions [B, T, 2] for windows of T steps.

        obs leaves [B, T, ...], rtg [B, T], action [B, T, 2] (the taken actions,
        fed back as tokens: a_t's prediction only sees a_<t), timestep [B, T],
        mask [B, T] (False = padding; those tokens are never attended to).
        `key` enables dropout."""
        cfg = self.cfg
        b, t = rtg.shape
        n = cfg.tokens_per_step
        keys = jax.random.split(key, 2) if key is not None else (None, None)
        s = self.encoder(obs)  # [B, T, d]
        x = self._embed_step(s, rtg, action, timestep).reshape(b, t * n, cfg.width)
        x = dropout(x, cfg.dropout, keys[0])
        step = jnp.repeat(jnp.arange(t), n)
        valid = jnp.repeat(mask, n, axis=1)
        if key is not None and cfg.action_token_dropout > 0:
            hide = jax.random.bernoulli(jax.random.fold_in(key, 2), cfg.action_token_dropout, (b, t))
            is_action = (jnp.arange(t * n) % n) == n - 1  # a_t is the last token of step t
            valid = valid & ~(is_action[None] & jnp.repeat(hide, n, axis=1))
        causal = jnp.tril(jnp.ones((t * n, t * n), bool))
        allowed = causal & self._band(step, step) & valid[:, None, :]
        hd = cfg.width // cfg.heads
        empty = jnp.zeros((cfg.blocks, b, cfg.heads, 0, hd), x.dtype)
        h, _, _ = self.blocks(x, empty, empty, allowed, cfg.dropout, keys[1])
        h = h.reshape(b, t, n, cfg.width)[:, :, cfg.state_index]
        return self._head(h)

    # -- closed loop: one step with a rolling KV cache ---------------------

    @property
    def cache_size(self) -> int:
        return self.cfg.tokens_per_step * self.cfg.context - 1

    def init_cache(self, batch: int) -> KVCache:
        cfg = self.cfg
        s = self.cache_size
        kv = jnp.zeros((cfg.blocks, batch, cfg.heads, s, cfg.width // cfg.heads), jnp.float32)
        zi = jnp.zeros((batch,), jnp.int32)
        return KVCache(kv, kv, jnp.zeros((batch, s), jnp.int32), jnp.zeros((batch, s), bool), zi, zi)

    def step(self, cache: KVCache, obs: Observation, rtg, timestep, prev_action, layers=None):
        """One control step: obs leaves [B, ...], rtg [B], timestep [B],
        prev_action [B, 2] (the action applied at the previous step; ignored
        at the first).  Returns (action [B, 2], new cache).

        New tokens: a_{t-1} (invalid at t=0), then g_t, s_t; only these go
        through the encoder and the blocks, against the cached keys."""
        cfg = self.cfg
        b = rtg.shape[0]
        t = cache.count
        s_tok = self.encoder(obs)
        cur = self._embed_step(s_tok, rtg, jnp.zeros_like(prev_action), timestep)[:, :-1]
        prev = self._embed_step(s_tok, rtg, prev_action, cache.prev_timestep)[:, -1:]
        x = jnp.concatenate([prev, cur], axis=1)  # [B, n, d]: a_{t-1}, (g_t,) s_t
        n = cfg.tokens_per_step
        new_step = jnp.concatenate([t[:, None] - 1, jnp.repeat(t[:, None], n - 1, axis=1)], axis=1)
        new_valid = jnp.concatenate([t[:, None] > 0, jnp.ones((b, n - 1), bool)], axis=1)
        k_step = jnp.concatenate([cache.step, new_step], axis=1)
        k_valid = jnp.concatenate([cache.valid, new_valid], axis=1)
        causal = jnp.concatenate([jnp.ones((n, self.cache_size), bool),
                                  jnp.tril(jnp.ones((n, n), bool))], axis=1)
        allowed = causal & self._band(new_step, k_step) & k_valid[:, None, :]
        h, k_new, v_new = self.blocks(x, cache.k, cache.v, allowed, layers=layers)
        action = self._head(h[:, -1])
        keep = lambda a, axis: jax.lax.slice_in_dim(a, n, a.shape[axis], axis=axis)
        new_cache = KVCache(
            k=keep(jnp.concatenate([cache.k, k_new], axis=3), 3),
            v=keep(jnp.concatenate([cache.v, v_new], axis=3), 3),
            step=keep(k_step, 1), valid=keep(k_valid, 1), count=t + 1,
            prev_timestep=timestep.astype(jnp.int32))
        return action, new_cache


def count_params(module: nnx.Module) -> int:
    return sum(x.size for x in jax.tree.leaves(nnx.state(module, nnx.Param)))
