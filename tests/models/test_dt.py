import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pidt.models import PolicyNet, parameter_counts, preset
from pidt.models.dt import DecisionTransformer, DTConfig
from pidt.models.phnn import PhnnConfig
from pidt.models.synthetic import random_window
from pidt.obs_types import ObsConfig

OBS = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
CFG = DTConfig(width=16, blocks=2, heads=2, point_width=8, context=4, dropout=0.0)


def _model(cfg=CFG):
    return DecisionTransformer(cfg, OBS, rngs=nnx.Rngs(0))


def _window(steps=4, seed=0):
    w = random_window(OBS, 2, steps, 3, seed)
    return jax.tree.map(jnp.asarray, w.replace(mask=np.ones_like(w.mask)))


@nnx.jit
def _forward(model, w, key=None):
    return model(w.obs, w.rtg, w.action, w.timestep, w.mask, key=key)


def _pred(model, w):
    # jit: eager dispatch of every small op is far slower than one compile.
    return _forward(model, w)


def _change_step(w, j, what):
    """A copy of window w with step j's `what` (obs | action | rtg) replaced."""
    if what == "obs":
        bump = lambda a: a.at[:, j].set(a[:, j] * 2 + 1) if a.dtype != bool else a
        return w.replace(obs=jax.tree.map(bump, w.obs))
    if what == "action":
        return w.replace(action=w.action.at[:, j].set(-w.action[:, j] - 1))
    return w.replace(rtg=w.rtg.at[:, j].set(w.rtg[:, j] + 50))


@pytest.mark.parametrize("what", ["obs", "action", "rtg"])
def test_causal_mask_later_tokens_do_not_change_earlier_predictions(what):
    model, w = _model(), _window()
    base = _pred(model, w)
    out = _pred(model, _change_step(w, 2, what))
    np.testing.assert_array_equal(out[:, :2], base[:, :2])
    changed = jnp.abs(out[:, 3] - base[:, 3]).max()
    assert float(changed) > 1e-6  # ... but do reach later steps
    # a_t is predicted from s_t, before the a_t token: its own action is unseen.
    if what == "action":
        np.testing.assert_array_equal(out[:, 2], base[:, 2])
    else:
        assert float(jnp.abs(out[:, 2] - base[:, 2]).max()) > 1e-6


def test_padded_steps_are_ignored():
    model, w = _model(), _window()
    w = w.replace(mask=w.mask.at[:, :2].set(False))
    base = _pred(model, w)
    junk = _change_step(_change_step(_change_step(w, 0, "obs"), 1, "action"), 1, "rtg")
    np.testing.assert_allclose(_pred(model, junk)[:, 2:], base[:, 2:], atol=1e-6)


def test_bc_variant_has_no_return_token_and_ignores_the_return():
    bc = _model(dataclasses.replace(CFG, bc=True))
    w = _window()
    np.testing.assert_array_equal(_pred(bc, w), _pred(bc, _change_step(w, 0, "rtg")))
    assert not hasattr(bc, "embed_return")


def test_actions_stay_inside_the_bicycle_bounds():
    model = _model()
    w = _window()
    big = model.action_head.kernel[...] * 1000.0
    model.action_head.kernel[...] = big
    pred = _pred(model, w)
    bounds = np.float32([6.0, 0.3])
    assert np.all(np.abs(np.asarray(pred)) <= bounds)
    assert float(jnp.abs(pred[..., 0]).max()) > 5.0  # saturates instead of clipping silently


def test_dropout_needs_a_key_and_is_deterministic_in_it():
    model = _model(dataclasses.replace(CFG, dropout=0.5))
    w = _window()
    call = lambda key: _forward(model, w, key)
    np.testing.assert_array_equal(call(jax.random.key(1)), call(jax.random.key(1)))
    assert float(jnp.abs(call(jax.random.key(1)) - call(jax.random.key(2))).max()) > 1e-6
    np.testing.assert_array_equal(call(None), _pred(model, w))


@pytest.mark.parametrize("bc", [False, True])
def test_kv_cache_steps_equal_the_full_recompute(bc):
    # 7 steps > context 4: the rolling window drops old tokens.
    model = _model(dataclasses.replace(CFG, bc=bc))
    w = _window(steps=7, seed=3)
    full = _pred(model, w)  # banded causal mask over the whole episode
    step = jax.jit(lambda c, o, g, t, a: model.step(c, o, g, t, a))
    cache = model.init_cache(2)
    prev = jnp.zeros((2, 2))
    for t in range(7):
        obs_t = jax.tree.map(lambda a: a[:, t], w.obs)
        act, cache = step(cache, obs_t, w.rtg[:, t], w.timestep[:, t], prev)
        np.testing.assert_allclose(act, full[:, t], atol=1e-5, rtol=1e-5)
        prev = w.action[:, t]
    # Within the first `context` steps the full recompute is the training window itself.
    np.testing.assert_allclose(full[:, :4], _pred(model, jax.tree.map(lambda a: a[:, :4], w)), atol=1e-5)


def test_preset_parameter_counts_match_docs():
    # docs/model.md prints these; shapes only, nothing allocated.
    counts = {}
    for name in ("tiny", "small", "large"):
        net = nnx.eval_shape(lambda: PolicyNet(preset(name), PhnnConfig(), rngs=nnx.Rngs(0)))
        counts[name] = parameter_counts(net)["total"]
    assert counts == {"tiny": 169_923, "small": 19_521_091, "large": 50_367_683}


def test_action_token_dropout_only_in_training():
    """Hiding action tokens changes training-mode outputs, never evaluation."""
    import dataclasses

    import jax
    import numpy as np
    from flax import nnx

    from pidt.models.dt import DecisionTransformer, preset
    from pidt.models.synthetic import random_window
    from pidt.obs_types import ObsConfig

    obs = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
    base = preset("tiny", width=16, blocks=1, heads=2, point_width=8, dropout=0.0)
    w = random_window(obs, 2, 4, 2, seed=0)
    outs = {}
    for rate in (0.0, 0.9):
        net = DecisionTransformer(dataclasses.replace(base, action_token_dropout=rate), obs, rngs=nnx.Rngs(0))
        args = (w.obs, w.rtg, w.action, w.timestep, w.mask)
        outs[rate] = (np.asarray(net(*args)), np.asarray(net(*args, key=jax.random.key(1))))
    np.testing.assert_allclose(outs[0.0][0], outs[0.9][0], atol=1e-6)  # evaluation: unchanged
    np.testing.assert_allclose(outs[0.0][0], outs[0.0][1], atol=1e-6)  # rate 0: key changes nothing
    assert np.abs(outs[0.9][1] - outs[0.0][1]).max() > 1e-4  # training: action tokens hidden


def test_episode_sequence_equals_sliding_windows_for_one_block():
    """Training on whole episodes (train.sequence: episode): with one block,
    the banded full-episode pass predicts at step j exactly what the window
    of `context` steps ending at j predicts at its last step, and it encodes
    each observation once instead of `context` times.  Deeper models see
    further back through earlier tokens (the receptive field grows by
    context - 1 steps per block), exactly as the cached closed-loop step
    does (test_kv_cache_steps_equal_the_full_recompute)."""
    steps, c = 7, CFG.context
    w = _window(steps=steps, seed=5)
    for blocks, equal in ((1, True), (2, False)):
        model = _model(dataclasses.replace(CFG, blocks=blocks))
        full = np.asarray(_pred(model, w))
        last = []
        for j in range(steps):
            lo = max(0, j - c + 1)
            win = jax.tree.map(lambda a: a[:, lo:j + 1], w)
            last.append(np.asarray(_pred(model, win))[:, -1])
        last = np.stack(last, 1)
        np.testing.assert_allclose(full[:, :c], last[:, :c], atol=1e-5)  # the first context steps always
        if equal:
            np.testing.assert_allclose(full, last, atol=1e-5)
        else:
            assert np.abs(full[:, c:] - last[:, c:]).max() > 1e-5
