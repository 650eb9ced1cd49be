import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import train
from pidt.config import Params, from_dict
from pidt.models.synthetic import random_window
from pidt.obs_types import ObsConfig

OBS = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
CONTEXT, HORIZON = 3, 2


def _params(**train_kw):
    return from_dict(Params, {
        "model": {"context": CONTEXT,
                  "tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8},
                  "phnn": {"horizon": HORIZON, "hidden": 8}},
        "train": {"steps": 8, "batch_size": 4, "warmup_steps": 2, "checkpoint_every": 3,
                  "log_every": 1, "keep_checkpoints": 5, **train_kw}})


def _batches(step):
    return random_window(OBS, 4, CONTEXT, HORIZON, seed=step)


def _fit(params, get_batch, ckpt, **kw):
    return train.fit(params, get_batch, ckpt, obs_cfg=OBS, **kw)


def _leaves(net):
    from flax import nnx

    return [np.asarray(a) for a in jax.tree.leaves(nnx.state(net))]


def test_action_loss_is_bound_scaled_masked_and_clips_targets():
    from pidt.models.dt import DTConfig

    cfg = DTConfig()  # bounds (6, 0.3)
    pred = jnp.zeros((1, 2, 2))
    target = jnp.array([[[3.0, 0.0], [100.0, 100.0]]])
    loss = train.action_loss(pred, target, jnp.array([[True, False]]), cfg, kind="bounds")
    np.testing.assert_allclose(loss, 0.5**2 / 2, rtol=1e-6)  # (3/6)^2 over two components
    loss = train.action_loss(pred, target, jnp.array([[False, True]]), cfg, kind="bounds")
    np.testing.assert_allclose(loss, 1.0, rtol=1e-6)  # clipped to the bounds: (6/6)^2, (0.3/0.3)^2


def test_asinh_and_yaw_rate_losses_weigh_small_curvatures():
    """asinh(a / action_scale): a lane-keeping curvature error of 0.005 1/m
    costs as much as a 0.5 m/s^2 acceleration error (scale (1, 0.01)); under
    the bounds loss it costs 1/25 of that. yaw_rate: the same curvature
    error costs nothing at standstill and the asinh cost at 10 m/s."""
    import dataclasses

    from pidt.models.dt import DTConfig

    cfg = dataclasses.replace(DTConfig(), action_scale=(1.0, 0.01))
    zero = jnp.zeros((1, 1, 2))
    curv, acc = jnp.array([[[0.0, 0.005]]]), jnp.array([[[0.5, 0.0]]])
    loss = lambda p, t, kind, v=None: float(train.step_action_loss(p, t, cfg, v, kind)[0, 0])  # noqa: E731
    np.testing.assert_allclose(loss(zero, curv, "asinh"), loss(zero, acc, "asinh"), rtol=1e-6)
    np.testing.assert_allclose(loss(zero, curv, "asinh"), np.arcsinh(0.5) ** 2 / 2, rtol=1e-6)
    np.testing.assert_allclose(loss(zero, curv, "bounds") * 25, loss(zero, acc, "bounds"), rtol=1e-4)
    np.testing.assert_allclose(loss(zero, curv, "yaw_rate", jnp.array([[0.0]])), 0.0, atol=1e-12)
    np.testing.assert_allclose(loss(zero, curv, "yaw_rate", jnp.array([[10.0]])), loss(zero, curv, "asinh"),
                               rtol=1e-6)
    # Targets are clipped to the bounds before the transform.
    np.testing.assert_allclose(loss(zero, jnp.array([[[100.0, 0.0]]]), "asinh"), np.arcsinh(6.0) ** 2 / 2,
                               rtol=1e-6)


def test_loss_falls_on_a_fixed_batch(tmp_path):
    fixed = _batches(0)
    seen = []
    _fit(_params(steps=40, lr=3e-3, checkpoint_every=1000), lambda k: fixed, tmp_path,
         on_metrics=lambda k, m: seen.append(m["loss"]))
    assert len(seen) == 40 and all(np.isfinite(seen))
    assert np.mean(seen[-5:]) < 0.5 * np.mean(seen[:3])


def _killed_at_step_7_then_resumed(params, ckpt):
    """A run killed while loading step 7's batch, then run again in the same folder."""
    def flaky(step):
        if step == 7:
            raise KeyboardInterrupt("simulated kill")
        return _batches(step)

    with pytest.raises(KeyboardInterrupt):
        _fit(params, flaky, ckpt)
    return _fit(params, _batches, ckpt)


def test_interrupted_run_resumes_to_the_same_parameters(tmp_path):
    params = _params()
    whole = _fit(params, _batches, tmp_path / "whole")
    resumed = _killed_at_step_7_then_resumed(params, tmp_path / "cut")
    assert resumed.resumed_from == 6 and resumed.step == 8
    for a, b in zip(_leaves(whole.net), _leaves(resumed.net)):
        np.testing.assert_array_equal(a, b)
    restored = train.restore_model(tmp_path / "cut", params, obs_cfg=OBS)
    for a, b in zip(_leaves(whole.net), _leaves(restored)):
        np.testing.assert_array_equal(a, b)


def test_prefetched_batches_train_the_same_parameters_and_stop_at_until(tmp_path):
    """train.prefetch loads batches ahead on a thread: the same batches in the
    same order (the same parameters as inline loading), each step's batch
    asked for once, none past until_step (stage two counts what it draws)."""
    inline = _fit(_params(prefetch=0), _batches, tmp_path / "inline")
    calls = []

    def recorded(step):
        calls.append(step)
        return _batches(step)

    params = _params(prefetch=3)
    _fit(params, recorded, tmp_path / "ahead", until_step=6)
    assert calls == list(range(6))
    ahead = _fit(params, recorded, tmp_path / "ahead")
    assert ahead.resumed_from == 6 and calls == list(range(8))
    for a, b in zip(_leaves(inline.net), _leaves(ahead.net)):
        np.testing.assert_array_equal(a, b)


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
    params = _params()

    def poisoned(step):
        w = _batches(step)
        if step == 4:
            w = w.replace(rtg=np.full_like(w.rtg, np.nan))
        return w

    with pytest.raises(train.NonFiniteLossError, match=r"at step 4.*last good checkpoint is step 3"):
        _fit(params, poisoned, tmp_path)
    net = train.restore_model(tmp_path, params, obs_cfg=OBS)
    assert all(np.isfinite(a).all() for a in _leaves(net))
    # Fixing the data and rerunning resumes from the good checkpoint.
    assert _fit(params, _batches, tmp_path).resumed_from == 3


DATA_PARALLEL = textwrap.dedent("""
    import json, jax, numpy as np
    from pidt import train
    from pidt.config import Params, from_dict
    from pidt.models import build_model
    from pidt.models.synthetic import random_window
    from pidt.obs_types import ObsConfig
    assert len(jax.devices()) == 2, jax.devices()
    obs = ObsConfig(history=2, num_objects=2, num_polylines=2, points_per_polyline=3, num_lights=2)
    params = from_dict(Params, {"model": {"context": 3, "tiny": {"width": 16, "blocks": 1,
                       "heads": 2, "point_width": 8, "dropout": 0.0}, "phnn": {"horizon": 2, "hidden": 8}},
                       "train": {"batch_size": 4}})
    batch = random_window(obs, 4, 3, 2, seed=0)
    tx = train.make_optimizer(params.train)
    out = {}
    for n in (1, 2):
        mesh = train.data_mesh(jax.devices()[:n])
        graphdef, state = train.init_state(build_model(params, obs_cfg=obs), tx)
        step = train.jit_train_step(train.make_train_step(graphdef, tx, 0.0, 0), mesh)
        state, metrics = step(state, train.shard_batch(batch, mesh))
        state, metrics = step(state, train.shard_batch(batch, mesh))
        out[n] = {"loss": float(metrics["loss"]), "shards": len(
                  train.shard_batch(batch, mesh).action.addressable_shards),
                  "params": [np.asarray(a).ravel()[:8].tolist() for a in jax.tree.leaves(state["params"])]}
    print(json.dumps(out))
""")


def test_data_parallel_step_matches_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", DATA_PARALLEL], env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["2"]["shards"] == 2 and out["1"]["shards"] == 1
    np.testing.assert_allclose(out["2"]["loss"], out["1"]["loss"], rtol=1e-5)
    for a, b in zip(out["1"]["params"], out["2"]["params"]):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_monitor_runs_every_monitor_every_steps_and_at_the_end(tmp_path):
    """fit logs the monitor's closed-loop numbers under monitor/<name>, with the
    training step on the x axis, every train.monitor_every steps and at the end."""
    from dvclive import Live
    from flax import nnx

    def head_norm(net):  # a real function of the current weights
        return {"head_norm": float(jnp.linalg.norm(nnx.state(net.dt.action_head)["kernel"][...]))}

    with Live(dir=str(tmp_path / "live"), save_dvc_exp=False, dvcyaml=None) as live:
        _fit(_params(steps=5, monitor_every=2, lr=1e-2), _batches, tmp_path / "ckpt", live=live,
             monitor=head_norm)
    rows = (tmp_path / "live" / "plots" / "metrics" / "monitor" / "head_norm.tsv").read_text().split("\n")
    steps = [int(r.split("\t")[0]) for r in rows[1:] if r]
    norms = [float(r.split("\t")[1]) for r in rows[1:] if r]
    assert rows[0].startswith("step") and steps == [2, 4, 5]
    assert len(set(norms)) == 3  # the weights it saw were the current ones


def test_correction_accel_weight_scales_the_acceleration_term_of_corrected_steps():
    """train.correction_accel_weight: on a step whose label is a correction
    (label != executed action) the acceleration error counts `weight` times,
    the curvature error as before; executed steps and weight 1 keep the loss."""
    import jax.numpy as jnp

    from pidt.config import Params, from_dict
    from pidt.models.build import build_model
    from pidt.train import action_loss, correction_accel_weight

    cfg = build_model(from_dict(Params, {})).dt.cfg
    action = jnp.zeros((1, 2, 2))
    target = jnp.array([[[0.0, 0.0], [2.0, 0.02]]])  # step 0 executed, step 1 a correction
    pred = jnp.array([[[1.0, 0.01], [0.5, 0.0]]])
    mask = jnp.ones((1, 2), bool)
    full = float(action_loss(pred, target, mask, cfg))
    w1 = correction_accel_weight(target, action, 1.0)
    assert float(action_loss(pred, target, mask, cfg, accel_weight=w1)) == pytest.approx(full, rel=1e-6)
    w0 = correction_accel_weight(target, action, 0.0)
    np.testing.assert_array_equal(np.asarray(w0), [[1.0, 0.0]])
    n = lambda a: np.asarray(cfg.normalize_action(jnp.asarray(a)))  # noqa: E731
    e = (n(pred) - n(target)) ** 2  # [1, 2, 2] per component
    expected = ((e[0, 0, 0] + e[0, 0, 1]) / 2 + e[0, 1, 1] / 2) / 2  # step 1 keeps its curvature only
    assert float(action_loss(pred, target, mask, cfg, accel_weight=w0)) == pytest.approx(expected, rel=1e-5)


def test_overshoot_accel_weight_makes_under_braking_cost_more_than_over_braking():
    """train.overshoot_accel_weight: a predicted acceleration above its label
    (brakes less) counts `weight` times, one below it once; the curvature
    terms are untouched, and the loss still compares with the clipped label."""
    import jax.numpy as jnp

    from pidt.config import Params, from_dict
    from pidt.models.build import build_model
    from pidt.train import action_loss, overshoot_accel_weight

    cfg = build_model(from_dict(Params, {})).dt.cfg
    bound = float(cfg.action_bounds[0])
    # step 0 brakes less than its label, step 1 more, step 2's label is past the bound
    target = jnp.array([[[-2.0, 0.0], [1.0, 0.02], [-3.0 * bound, 0.0]]])
    pred = jnp.array([[[-1.0, 0.01], [0.0, 0.0], [-bound + 0.5, 0.0]]])
    mask = jnp.ones((1, 3), bool)
    w = overshoot_accel_weight(pred, target, 3.0)
    np.testing.assert_array_equal(np.asarray(w), [[3.0, 1.0, 3.0]])
    np.testing.assert_array_equal(np.asarray(overshoot_accel_weight(pred, target, 1.0)), [[1.0, 1.0, 1.0]])
    n = lambda a: np.asarray(cfg.normalize_action(jnp.asarray(a)))  # noqa: E731
    e = (n(pred) - n(target)) ** 2  # [1, 3, 2] per component
    expected = ((3 * e[0, 0, 0] + e[0, 0, 1]) / 2 + (e[0, 1, 0] + e[0, 1, 1]) / 2
                + (3 * e[0, 2, 0] + e[0, 2, 1]) / 2) / 3
    assert float(action_loss(pred, target, mask, cfg, accel_weight=w)) == pytest.approx(expected, rel=1e-5)
    # Swapping the sign of every acceleration error moves the weight to the other steps.
    mirrored = 2 * target - pred
    np.testing.assert_array_equal(np.asarray(overshoot_accel_weight(mirrored, target, 3.0)), [[1.0, 3.0, 1.0]])


def test_overshoot_accel_weight_reaches_the_fit_and_stage_two_has_its_own(tmp_path):
    from pidt.adapt import stage_two_params

    plain = _leaves(_fit(_params(), _batches, tmp_path / "plain", until_step=2).net)
    leaning = _leaves(_fit(_params(overshoot_accel_weight=3.0), _batches, tmp_path / "over", until_step=2).net)
    assert any(not np.array_equal(a, b) for a, b in zip(plain, leaning))
    p = from_dict(Params, {"train": {"overshoot_accel_weight": 3.0}, "adapt": {"overshoot_accel_weight": 2.0}})
    assert stage_two_params(p, 0).train.overshoot_accel_weight == 2.0


def test_ema_weights_are_the_debiased_average_of_every_steps_weights_and_survive_a_resume(tmp_path):
    d = 0.5
    # The plain run's weights after each step (one fit per step, each resuming the last).
    plain, per_step = _params(), []
    for k in range(1, 9):
        per_step.append(_leaves(_fit(plain, _batches, tmp_path / "plain", until_step=k).net))
    expected = [np.zeros_like(a) for a in per_step[0]]
    for leaves in per_step:
        expected = [d * e + (1 - d) * p for e, p in zip(expected, leaves)]
    expected = [e / (1 - d ** 8) for e in expected]

    params = _params(ema_decay=d)
    whole = _fit(params, _batches, tmp_path / "whole")
    for got, want in zip(_leaves(whole.net), expected):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert any(not np.allclose(g, l) for g, l in zip(_leaves(whole.net), per_step[-1]))  # not the last step's

    resumed = _killed_at_step_7_then_resumed(params, tmp_path / "cut")
    assert resumed.resumed_from == 6
    restored = train.restore_model(tmp_path / "cut", params, obs_cfg=OBS)
    for a, b, c in zip(_leaves(whole.net), _leaves(resumed.net), _leaves(restored)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_no_ema_state_without_ema_decay():
    from pidt.models import build_model

    net = build_model(_params(), obs_cfg=OBS)
    tx = train.make_optimizer(_params().train)
    assert "ema" not in train.init_state(net, tx)[1]
    _, state = train.init_state(net, tx, ema=True)
    assert set(state) == {"params", "opt_state", "step", "ema"}
    assert all(float(jnp.abs(a).max()) == 0.0 for a in jax.tree.leaves(state["ema"]))
