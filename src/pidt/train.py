"""Training: losses, the pure data-parallel train step, checkpointed `fit`.

Loss per real (mask) step of a window, averaged over real steps:

  action   mean over (accel, curvature) of ((pred - clip(target)) / bound)^2
           The bounds (6 m/s^2, 0.3 1/m) put both components on the same
           [-1, 1] scale, so curvature is not drowned by acceleration; the
           target is clipped to the bounds because the tanh head cannot go past
           them (expert inverse-kinematics actions sometimes do).
  phnn     (when the net has a PHNN and train.phnn_weight > 0) the PHNN
           rollout's mean squared position error against the episode's own
           future positions (m^2; pidt.obs.future_positions: where the rollout
           went, not the WOMD log), weighted by phnn_weight; gradients reach the DT
           through the action it feeds the PHNN (joint training, stage two).

Optimiser: global-norm clipping, AdamW (decay on matrices only), linear
warmup then cosine decay over train.steps.

Data parallel: one Mesh over all devices (axis "data"); the batch is sharded
on axis 0, parameters and optimiser state are replicated, and jit inserts the
gradient all-reduce.  `get_batch(step)` returns the process-local rows of
the global batch (all of it in a single process).

Checkpoints (orbax CheckpointManager) in `checkpoint_dir/<step>/` with items
`state` ({"params", "opt_state", "step"}) and `meta` (JSON: step, the model
section).  `fit` resumes from the latest one; because batches are a pure
function of the step and dropout keys are fold_in(seed, step), a resumed run
ends bit-identical to an uninterrupted one.

Input pipeline: `fit` calls get_batch(k) for k = start .. until-1 in order on
one background thread, train.prefetch batches ahead of the step that uses
them, so reading and decoding episodes overlaps the jitted step instead of
adding to it.  get_batch must therefore not depend on what the main thread
does between steps (it is a pure function of k everywhere in pidt).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pidt.episodes import LABEL_TOLERANCE
from pidt.errors import PidtError
from pidt.models.build import PolicyNet, build_model
from pidt.models.phnn import phnn_loss
from pidt.obs_types import ObsConfig, Window


class NonFiniteLossError(PidtError, FloatingPointError):
    """The loss became NaN or inf; the message names the step and the last good checkpoint."""


class CheckpointError(PidtError):
    """A checkpoint cannot be restored (damaged) or saved (failed write); names its folder."""


# ---------------------------------------------------------------------------
# Losses


YAW_RATE_SPEED = 10.0  # m/s: yaw rate v * kappa is compared in units of action_scale[1] * this


def step_action_loss(pred, target, cfg, speed=None, kind: str = "asinh"):
    """Per-step action loss [...]: mean over (accel, curvature) of a squared error.

    kind "bounds": ((pred - clip(target)) / bounds)^2, the earlier loss;
    "asinh": in the model's action units (DTConfig.normalize_action: the
      target clipped to the bounds, then asinh(a / action_scale));
    "yaw_rate": as "asinh", but curvature enters as the yaw rate v * kappa
      it produces at the current speed `speed` [...] (scale action_scale[1] *
      10 m/s): a curvature error at walking pace turns the car little, so it
      should cost little (at low speed the tracking expert's curvature labels
      are large and meaningless)."""
    bounds = cfg.action_bounds
    if kind == "bounds":
        return (((pred - jnp.clip(target, -bounds, bounds)) / bounds) ** 2).mean(-1)
    if kind == "asinh":
        return ((cfg.normalize_action(pred) - cfg.normalize_action(target)) ** 2).mean(-1)
    if kind != "yaw_rate":
        raise ValueError(f"train.action_loss: unknown {kind!r}; allowed: bounds, asinh, yaw_rate")
    scale = jnp.asarray(cfg.action_scale, jnp.float32)
    clip = lambda a: jnp.clip(a, -bounds, bounds)  # noqa: E731
    accel = lambda a: jnp.arcsinh(clip(a)[..., 0] / scale[0])  # noqa: E731
    yaw = lambda a: jnp.arcsinh(speed * clip(a)[..., 1] / (scale[1] * YAW_RATE_SPEED))  # noqa: E731
    return 0.5 * ((accel(pred) - accel(target)) ** 2 + (yaw(pred) - yaw(target)) ** 2)


def action_loss(pred, target, mask, cfg, speed=None, kind: str = "asinh", accel_weight=None):
    """Masked mean of step_action_loss: pred, target [B, C, 2], mask [B, C], speed [B, C].
    accel_weight [B, C] (None: 1) scales each step's acceleration term."""
    err = step_action_loss(pred, target, cfg, speed, kind)
    if accel_weight is not None:
        # The same loss with the acceleration predicted exactly: its curvature term alone.
        bound = cfg.action_bounds[0]
        exact = pred.at[..., 0].set(jnp.clip(target[..., 0], -bound, bound))
        rest = step_action_loss(exact, target, cfg, speed, kind)
        err = rest + accel_weight * (err - rest)
    w = mask.astype(err.dtype)
    return jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)


def correction_accel_weight(target, action, weight: float):
    """[B, C] acceleration weights: `weight` on steps whose label is a
    correction (differs from the executed action: the rollout.noise copies),
    1 elsewhere (train.correction_accel_weight)."""
    executed = jnp.all(jnp.abs(target - action) <= jnp.asarray(LABEL_TOLERANCE, target.dtype), -1)
    return jnp.where(executed, 1.0, weight).astype(target.dtype)


def overshoot_accel_weight(pred, target, weight: float):
    """[B, C] acceleration weights: `weight` on steps whose predicted
    acceleration is above its label's (the prediction brakes less or
    accelerates more), 1 elsewhere (train.overshoot_accel_weight). A function
    of the error's sign only, so no gradient flows through it. The label needs
    no clipping here: the prediction lies within the bounds, so where the
    clipped label differs in sign the loss's acceleration error is 0."""
    return jnp.where(pred[..., 0] > target[..., 0], weight, 1.0).astype(target.dtype)


def losses(net: PolicyNet, batch: Window, key, phnn_weight: float, loss_kind: str = "asinh",
           correction_accel: float = 1.0, overshoot_accel: float = 1.0):
    """(total loss, metrics) of one batch; `key` None = no dropout."""
    dt = net.dt
    pred = dt(batch.obs, batch.rtg, batch.action, batch.timestep, batch.mask, key=key)
    speed = batch.obs.sdc[..., -1, 3]  # current SDC speed (the last history step)
    accel_weight = None if correction_accel == 1.0 else correction_accel_weight(batch.target, batch.action,
                                                                                 correction_accel)
    if overshoot_accel != 1.0:
        over = overshoot_accel_weight(pred, batch.target, overshoot_accel)
        accel_weight = over if accel_weight is None else accel_weight * over
    act = action_loss(pred, batch.target, batch.mask, dt.cfg, speed, loss_kind, accel_weight)
    metrics = {"action_loss": act}
    total = act
    if net.phnn is not None and phnn_weight > 0:
        ph = phnn_loss(net.phnn, speed, pred, batch.future_xy, batch.future_mask, batch.mask)
        metrics["phnn_loss"] = ph
        total = total + phnn_weight * ph
    metrics["loss"] = total
    return total, metrics


# ---------------------------------------------------------------------------
# Optimiser and the pure step


def lr_schedule(train) -> optax.Schedule:
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=train.lr, warmup_steps=train.warmup_steps,
        decay_steps=max(train.steps, train.warmup_steps + 1),
        end_value=train.lr * train.end_lr_ratio)


def make_optimizer(train) -> optax.GradientTransformation:
    decay_mask = lambda params: jax.tree.map(lambda p: p.ndim >= 2, params)
    return optax.chain(
        optax.clip_by_global_norm(train.grad_clip),
        optax.adamw(lr_schedule(train), b1=train.b1, b2=train.b2,
                    weight_decay=train.weight_decay, mask=decay_mask))


def init_state(net: PolicyNet, tx: optax.GradientTransformation, ema: bool = False):
    """(graphdef, state) with state = {"params", "opt_state", "step"} of plain
    arrays, plus "ema" (zeros, train.ema_decay > 0) for the weights' average."""
    graphdef, variables = nnx.split(net)
    params = nnx.to_pure_dict(variables)
    state = {"params": params, "opt_state": tx.init(params), "step": jnp.zeros((), jnp.int32)}
    if ema:
        state["ema"] = jax.tree.map(jnp.zeros_like, params)
    return graphdef, state


def evaluated_params(state, ema_decay: float):
    """The weights a run is evaluated with: the last step's, or with an "ema"
    the debiased average ema / (1 - d^step) (the average started from zeros)."""
    if "ema" not in state:
        return state["params"]
    debias = 1.0 - jnp.asarray(ema_decay, jnp.float32) ** jnp.maximum(state["step"], 1).astype(jnp.float32)
    return jax.tree.map(lambda e: e / debias, state["ema"])


def make_train_step(graphdef, tx, phnn_weight: float, seed: int, loss_kind: str = "asinh",
                    correction_accel: float = 1.0, ema_decay: float = 0.0,
                    overshoot_accel: float = 1.0) -> Callable:
    """Pure step(state, batch) -> (state, metrics); jit it (see `jit_train_step`).
    With state["ema"] the average follows the new weights (ema_decay)."""
    base_key = jax.random.key(seed)

    def step(state, batch):
        key = jax.random.fold_in(base_key, state["step"])

        def loss_of(params):
            return losses(nnx.merge(graphdef, params), batch, key, phnn_weight, loss_kind, correction_accel,
                          overshoot_accel)

        (_, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state["params"])
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        out = {"params": params, "opt_state": opt_state, "step": state["step"] + 1}
        if "ema" in state:
            out["ema"] = optax.incremental_update(params, state["ema"], 1.0 - ema_decay)  # Polyak averaging
        return out, metrics

    return step


def data_mesh(devices=None) -> Mesh:
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


def jit_train_step(step_fn: Callable, mesh: Mesh) -> Callable:
    replicated = NamedSharding(mesh, PartitionSpec())
    sharded = NamedSharding(mesh, PartitionSpec("data"))
    return jax.jit(step_fn, in_shardings=(replicated, sharded), out_shardings=(replicated, replicated))


def shard_batch(batch: Window, mesh: Mesh) -> Window:
    """Process-local numpy rows -> global jax arrays sharded on axis 0."""
    sharded = NamedSharding(mesh, PartitionSpec("data"))
    return jax.tree.map(lambda a: jax.make_array_from_process_local_data(sharded, np.asarray(a)),
                        batch)


def init_distributed() -> bool:
    """jax.distributed.initialize() when a cluster launcher is detected.

    Must run before anything touches a JAX backend; `fit` calls it, but a
    stage that uses JAX earlier should call it first thing."""
    cluster = bool(os.environ.get("JAX_COORDINATOR_ADDRESS")) or int(
        os.environ.get("SLURM_NTASKS", "1")) > 1
    if cluster and not jax.distributed.is_initialized():
        jax.distributed.initialize()
    return cluster


# ---------------------------------------------------------------------------
# Checkpoints


def checkpoint_manager(checkpoint_dir, keep: int) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        Path(checkpoint_dir).absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))


def _abstract(tree, sharding):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), tree)


def _restore(mngr: ocp.CheckpointManager, step: int, like_state, sharding):
    try:
        out = mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(like_state, sharding)),
            meta=ocp.args.JsonRestore()))
    except Exception as exc:  # orbax/tensorstore raise ValueError, JSONDecodeError, plain Exception...
        raise CheckpointError(
            f"{mngr.directory / str(step)}: cannot restore the checkpoint ({type(exc).__name__}: "
            f"{_first_line(exc)}); delete that folder to resume from an earlier checkpoint, or the run "
            "folder to start over") from exc
    return out["state"], out["meta"]


def _first_line(exc: BaseException, limit: int = 300) -> str:
    """What failed, short: tensorstore appends a multi-kB spec to its messages,
    and a failed write ends in "... File too large [os_error_code='27']"."""
    text = (str(exc).strip().splitlines() or [""])[0]
    code = re.search(r"os_error_code='(\d+)'", text)
    if code:
        files = re.findall(r'"([^"]+)"', text)
        return os.strerror(int(code[1])) + (f" (writing {files[-1]})" if files else "")
    return text if len(text) <= limit else text[:limit] + "..."


def restore_model(checkpoint_dir, params, step: int | None = None,
                  obs_cfg: ObsConfig | None = None) -> PolicyNet:
    """The PolicyNet saved in `checkpoint_dir` (latest step by default)."""
    if not Path(checkpoint_dir).is_dir():  # the manager would create it, empty
        raise FileNotFoundError(f"{checkpoint_dir}: no such checkpoint folder (run the stage that trains it)")
    net = build_model(params, obs_cfg=obs_cfg)
    graphdef, like = init_state(net, make_optimizer(params.train), ema=params.train.ema_decay > 0)
    mngr = checkpoint_manager(checkpoint_dir, params.train.keep_checkpoints)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {checkpoint_dir}")
    state, _ = _restore(mngr, step, like, NamedSharding(data_mesh(), PartitionSpec()))
    mngr.close()
    return nnx.merge(graphdef, evaluated_params(state, params.train.ema_decay))


# ---------------------------------------------------------------------------
# fit


_STEP_CACHE: dict = {}


def _cached_step(graphdef, tx, params, obs_cfg, mesh):
    """The jitted step, reused by later fits of the same configuration in this
    process (the online loop calls fit repeatedly): no recompilation."""
    key = (params.model, params.sim.dynamics, params.train, params.seed, params.obs, obs_cfg, mesh)
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = jit_train_step(
            make_train_step(graphdef, tx, params.train.phnn_weight, params.seed, params.train.action_loss,
                            params.train.correction_accel_weight, params.train.ema_decay,
                            params.train.overshoot_accel_weight), mesh)
    return _STEP_CACHE[key]


@dataclasses.dataclass
class FitResult:
    net: PolicyNet  # the trained network (parameters replicated on the mesh)
    step: int  # steps done (== until_step)
    metrics: dict[str, float]  # of the last step run ({} if nothing ran)
    resumed_from: int | None  # checkpoint step the run started from


_PREFETCH_POOL: ThreadPoolExecutor | None = None


def _prefetch_pool() -> ThreadPoolExecutor:
    # One thread for the whole process, not one per run: glibc gives each new
    # thread its own malloc arena, and the decoded episodes a finished run
    # freed in the old thread's arena would not be reused by the next run's
    # (measured over three 250-step runs in one process: peak 3.7, 6.0, 6.7 GB
    # with a thread per run, 3.7 GB throughout with this one).
    global _PREFETCH_POOL
    if _PREFETCH_POOL is None:
        _PREFETCH_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pidt-prefetch")
    return _PREFETCH_POOL


class _Prefetcher:
    """get_batch(start), get_batch(start + 1), ... computed `depth` ahead on one
    worker thread (so in order), never past `until`; `take(k)` returns batch k
    or raises what get_batch(k) raised.  depth 0 calls get_batch inline."""

    def __init__(self, get_batch: Callable[[int], Window], start: int, until: int, depth: int):
        self._get, self._until = get_batch, until
        self._pool = _prefetch_pool() if depth else None
        self._pending: collections.deque = collections.deque()
        self._next = start
        for _ in range(depth):
            self._submit()

    def _submit(self):
        if self._next < self._until:
            self._pending.append((self._next, self._pool.submit(self._get, self._next)))
            self._next += 1

    def take(self, k: int) -> Window:
        if self._pool is None:
            return self._get(k)
        step, future = self._pending.popleft()
        assert step == k, (step, k)
        self._submit()
        return future.result()

    def close(self):
        """Cancels what has not started and waits for what has (the pool
        outlives the run; nothing of this run may still be running on it)."""
        for _, future in self._pending:
            future.cancel()
        for _, future in self._pending:
            if not future.cancelled():
                future.exception()  # waits; an error of a batch never used is dropped
        self._pending.clear()


def fit(params, get_batch: Callable[[int], Window], checkpoint_dir, *,
        until_step: int | None = None, obs_cfg: ObsConfig | None = None,
        init_from=None, live=None, progress: bool = False,
        on_metrics: Callable[[int, dict[str, float]], None] | None = None,
        monitor: Callable[[PolicyNet], dict[str, float]] | None = None) -> FitResult:
    """Trains `build_model(params)` on get_batch(0 .. until_step-1).

    params: pidt.config.Params (model, train, sim.dynamics, obs, seed).
    until_step: stop after this many steps in total (default train.steps); the
      LR schedule always spans train.steps, so the online loop can call fit
      repeatedly with growing until_step on the same checkpoint_dir.
    init_from: a checkpoint dir whose latest parameters initialise a fresh run
      (stage two from stage one), or a PolicyNet whose weights do; ignored
      when checkpoint_dir has a checkpoint.
    live: a dvclive.Live (metrics logged as train/<name> every log_every).
    on_metrics(step, metrics): called every log_every steps with floats.
    monitor(net) -> metrics: closed-loop check of the current network
      (pidt.monitor), run every train.monitor_every steps and at the end;
      logged to `live` as monitor/<name> at the training step.
    Raises NonFiniteLossError on a NaN/inf loss; the step's state is not saved.
    """
    init_distributed()
    tcfg = params.train
    until = tcfg.steps if until_step is None else until_step
    mesh = data_mesh()
    if tcfg.batch_size % mesh.size:
        raise ValueError(f"train.batch_size {tcfg.batch_size} is not divisible by the "
                         f"{mesh.size} devices")
    replicated = NamedSharding(mesh, PartitionSpec())
    tx = make_optimizer(tcfg)
    net = build_model(params, obs_cfg=obs_cfg)
    graphdef, state = init_state(net, tx, ema=tcfg.ema_decay > 0)
    # As JSON stores it (tuples become lists), so a restored meta compares equal.
    meta = {"model": json.loads(json.dumps(params.model.as_dict()))}

    mngr = checkpoint_manager(checkpoint_dir, tcfg.keep_checkpoints)
    resumed_from = mngr.latest_step()
    if resumed_from is not None:
        state, saved_meta = _restore(mngr, resumed_from, state, replicated)
        if saved_meta.get("model") != meta["model"]:
            raise ValueError(f"{checkpoint_dir}: checkpoint step {resumed_from} was trained with "
                             f"another model section; use a fresh checkpoint_dir")
    elif isinstance(init_from, PolicyNet):
        # Initial weights given as a network of this architecture (stage two:
        # stage one's DT plus a fresh PHNN); optimiser state starts fresh.
        state = dict(state, params=nnx.to_pure_dict(nnx.split(init_from)[1]))
    elif init_from is not None:
        src = checkpoint_manager(init_from, tcfg.keep_checkpoints)
        if src.latest_step() is None:
            raise FileNotFoundError(f"init_from: no checkpoint in {init_from}")
        loaded, _ = _restore(src, src.latest_step(), state, replicated)
        src.close()
        state = dict(state, params=evaluated_params(loaded, tcfg.ema_decay))
    state = jax.device_put(state, replicated)
    start = int(state["step"])

    step_fn = _cached_step(graphdef, tx, params, obs_cfg, mesh)
    local_rows = tcfg.batch_size // jax.process_count()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=until, initial=start, desc="train", unit="step")
    last: dict[str, float] = {}

    def save(step):
        try:
            mngr.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave({**meta, "step": step})))
        except Exception as exc:  # a failed write (disk full, ulimit -f) while saving
            raise CheckpointError(f"{checkpoint_dir}: saving step {step} failed: {_first_line(exc)}") from exc

    def wait_for_saves():
        try:
            mngr.wait_until_finished()
        except Exception as exc:  # the asynchronous part of a save failed
            raise CheckpointError(f"{checkpoint_dir}: saving a checkpoint failed: {_first_line(exc)}") from exc

    batches = _Prefetcher(get_batch, start, until, tcfg.prefetch)
    try:
        for k in range(start, until):
            batch = batches.take(k)
            rows = jax.tree.leaves(batch)[0].shape[0]
            if rows != local_rows:
                raise ValueError(f"get_batch({k}) returned {rows} rows; expected "
                                 f"train.batch_size / processes = {local_rows}")
            new_state, metrics = step_fn(state, shard_batch(batch, mesh))
            last = {name: float(v) for name, v in jax.device_get(metrics).items()}
            if not math.isfinite(last["loss"]):
                wait_for_saves()
                good = mngr.latest_step()
                raise NonFiniteLossError(
                    f"non-finite loss {last['loss']} at step {k} (batch get_batch({k})); "
                    f"training stopped, " + (f"the last good checkpoint is step {good} in {checkpoint_dir}"
                                             if good is not None else f"no checkpoint yet in {checkpoint_dir}"))
            state = new_state
            done = k + 1
            if done % tcfg.log_every == 0 or done == until:
                last["lr"] = float(lr_schedule(tcfg)(k))
                if on_metrics is not None:
                    on_metrics(done, last)
                if live is not None:
                    live.step = done
                    for name, v in last.items():
                        live.log_metric(f"train/{name}", v)
                    live.next_step()
            if monitor is not None and live is not None and tcfg.monitor_every and (
                    done % tcfg.monitor_every == 0 or done == until):
                live.step = done
                for name, v in monitor(nnx.merge(graphdef, evaluated_params(state, tcfg.ema_decay))).items():
                    live.log_metric(f"monitor/{name}", v)
                live.next_step()
            if done % tcfg.checkpoint_every == 0 or done == until:
                save(done)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{last['loss']:.4f}")
        wait_for_saves()
    finally:
        batches.close()
        if bar is not None:
            bar.close()
        mngr.close()
    return FitResult(nnx.merge(graphdef, evaluated_params(state, tcfg.ema_decay)), max(until, start), last,
                     resumed_from)
