"""Typed, frozen view of ``params.yaml``.

Every section of the parameter file is a frozen dataclass. One generic loader
walks the dataclass fields using their type hints, so a later feature adds its
knobs by adding a dataclass (and a field on :class:`Params`) — no loader code.

The loader is strict on purpose: DVC experiments are driven by editing
``params.yaml`` (``dvc exp run -S key=value``), and a misspelt key that is
silently ignored would make an ablation quietly run the baseline. So an
unknown key, a wrong type or an out-of-range value raises :class:`ConfigError`
naming the dotted key and what is allowed. A key that is absent takes the
dataclass default.

Supported field types: ``int``, ``float`` (ints accepted, bools not), ``bool``,
``str``, ``Literal[...]``, ``tuple[T, ...]`` / fixed tuples, ``Optional[T]``
and nested section dataclasses. Constraints go in the field metadata through
:func:`param`: inclusive ``min``/``max``, exclusive ``gt``/``lt``, and
``nonempty`` for strings and tuples. A field made with :func:`internal` is set
by the code (e.g. the training seed of one run), never read from the file: a
key of that name in ``params.yaml`` is an error saying where the value comes from.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union, get_args, get_origin, get_type_hints

import yaml

from pidt.errors import PidtError

# A WOMD scenario holds 91 steps at 10 Hz: 10 past, 1 current, 80 future.
WOMD_NUM_STEPS = 91
# tf.Example WOMD records have fixed-size tensors of these lengths.
WOMD_MAX_OBJECTS = 128
WOMD_MAX_RG_POINTS = 20000


class ConfigError(PidtError, ValueError):
    """``params.yaml`` does not match the schema; the message names the key."""


def param(
    default: Any = dataclasses.MISSING,
    *,
    min: float | None = None,
    max: float | None = None,
    gt: float | None = None,
    lt: float | None = None,
    nonempty: bool = False,
    default_factory: Any = dataclasses.MISSING,
) -> Any:
    """A dataclass field carrying the range constraints the loader enforces."""
    bounds = {"min": min, "max": max, "gt": gt, "lt": lt}
    # `is not None`, not truthiness: a bound of 0 is a real bound.
    meta: dict[str, Any] = {k: v for k, v in bounds.items() if v is not None}
    if nonempty:
        meta["nonempty"] = True
    return field(default=default, default_factory=default_factory, metadata=meta)


def internal(default: Any, reason: str) -> Any:
    """A field the code sets (``dataclasses.replace``), not a params.yaml key."""
    return field(default=default, metadata={"internal": reason})


class Section:
    """Base of every parameter section: attribute access plus a few helpers."""

    def section(self, name: str) -> Any:
        """Return a nested section by (dotted) name, e.g. ``"sim.dynamics"``."""
        node: Any = self
        walked = []
        for part in name.split("."):
            known = [f.name for f in dataclasses.fields(node)] if isinstance(node, Section) else []
            if part not in known:
                raise ConfigError(
                    _unknown_key_message(".".join(walked + [part]), part, known, ".".join(walked))
                )
            node = getattr(node, part)
            walked.append(part)
        return node

    def as_dict(self) -> dict[str, Any]:
        """Plain nested dict, e.g. for logging the run's parameters."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    def _validate(self, prefix: str) -> None:
        """Cross-field checks; override in sections that need them."""


# --------------------------------------------------------------------------
# Sections. Defaults follow the paper; where the paper is silent the choice is
# documented next to the field.
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class WomdFiles(Section):
    # Glob patterns, relative to the repository root (DVC runs stages there).
    # The defaults point at the small synthetic set the pipeline generates, so
    # `dvc repro` works without a WOMD download; point them at real
    # `training_tfexample` / `validation_tfexample` shards for real runs.
    train: str = param("data/synth/train/*.tfrecord", nonempty=True)
    validation: str = param("data/synth/validation/*.tfrecord", nonempty=True)


@dataclass(frozen=True)
class Data(Section):
    womd: WomdFiles = field(default_factory=WomdFiles)
    # Roadgraph points kept per scenario; the records hold 20000, so this can
    # only cut down, never pad up. (Every scenario keeps all 128 object rows:
    # the simulator, observation and metrics index the SDC among them.)
    max_num_rg_points: int = param(WOMD_MAX_RG_POINTS, min=1, max=WOMD_MAX_RG_POINTS)
    # What a corrupt or malformed record does: stop the run, or be skipped
    # (and counted) so one bad shard does not kill a long job.
    on_error: Literal["raise", "skip"] = "raise"


@dataclass(frozen=True)
class Dynamics(Section):
    # Bicycle model as in Waymax's InvertibleBicycleModel.
    dt: float = param(0.1, gt=0.0, max=1.0)  # seconds per step; WOMD logs are 10 Hz
    max_accel: float = param(6.0, gt=0.0)  # m/s^2, bound on |acceleration|
    max_steering: float = param(0.3, gt=0.0)  # 1/m, bound on |curvature|


@dataclass(frozen=True)
class Sim(Section):
    # Steps of log replayed before control starts: 10 past + 1 current, so
    # the policy sees the 10-step history the paper's observation uses.
    init_steps: int = param(11, min=1, max=WOMD_NUM_STEPS - 1)
    # "Navigate from A to B within 80 steps" (paper, Sec. VI).
    rollout_steps: int = param(80, min=1, max=80)
    dynamics: Dynamics = field(default_factory=Dynamics)

    def _validate(self, prefix: str) -> None:
        if self.init_steps + self.rollout_steps > WOMD_NUM_STEPS:
            raise ConfigError(
                f"{_join(prefix, 'rollout_steps')}: init_steps + rollout_steps = "
                f"{self.init_steps + self.rollout_steps}, but a scenario has only "
                f"{WOMD_NUM_STEPS} steps; allowed: init_steps + rollout_steps <= {WOMD_NUM_STEPS}"
            )


@dataclass(frozen=True)
class Reward(Section):
    # Per-step reward, paper eqs. (3)-(5): +imitation while the ego stays within
    # imitation_threshold_m of its logged position, plus the off-road and
    # overlap penalties. Overlap is five times off-road by the paper's design.
    imitation: float = param(1.0, min=0.0)
    imitation_threshold_m: float = param(0.2, gt=0.0)
    offroad: float = param(-2.0, max=0.0)
    overlap: float = param(-10.0, max=0.0)
    # The paper's return-to-go is an undiscounted sum; kept as a knob. It
    # labels g_t = sum_k discount^(k-t) r_k (expert episodes, stage two's
    # relabeling) and the closed loop inverts it, g_{t+1} = (g_t - r_t) / discount,
    # so 0 is excluded (the return-to-go would say nothing about the future).
    discount: float = param(1.0, gt=0.0, max=1.0)


@dataclass(frozen=True)
class Synth(Section):
    # Procedurally generated WOMD-format scenarios (stage synthesize, written to
    # data/synth/{train,validation}); small by default so the whole pipeline
    # runs in minutes on 2 cores. Scenario i of train uses generator index i,
    # of validation index 1_000_000_000 + i, so the splits never share a scenario.
    # 1000 train scenarios give ~200 expert episodes under the 20% subset;
    # 64 validation scenarios make one scenario 1.6% of a rate.
    num_train: int = param(1000, min=1, max=1_000_000_000)
    num_validation: int = param(64, min=1, max=1_000_000_000)
    # data/synth/dev (generator index 2_000_000_000 + i): scenarios for
    # choosing levers and hyperparameters, so validation only reports
    # (docs/model.md: `-S synth.num_dev=128 -S data.womd.validation=...dev...`).
    num_dev: int = param(0, min=0, max=1_000_000_000)
    scenarios_per_file: int = param(8, min=1)
    seed: int = param(0, min=0)
    # Worker processes over shard files (1 = in-process); the files are the
    # same bytes for any value (a shard is a pure function of seed and indices).
    workers: int = param(2, min=1)


@dataclass(frozen=True)
class Extract(Section):
    # The paper trains on a 20% subset of the WOMD training split; membership
    # is by a hash of the scenario id, so it is stable under re-sharding.
    train_fraction: float = param(0.2, gt=0.0, max=1.0)
    # Worker processes over input files (1 = in-process).
    workers: int = param(2, min=1)
    # Held-out scenarios of the training split (outside the subset) written to
    # data/scenarios/monitor: the closed-loop curves logged during training
    # (train.monitor) run on them, never on validation. 0 = none.
    monitor_scenarios: int = param(16, min=0)
    # More held-out training-split scenarios, from the last files and none of
    # the monitor's, written to data/scenarios/explore: stage two's
    # explorations drive them with adapt.explore_pool held_out (scenes stage
    # one never saw, where the policy errs as it does on new ones). 0 = none.
    explore_scenarios: int = param(0, min=0)


@dataclass(frozen=True)
class Obs(Section):
    # The paper's observation (Sec. VI): 10 steps of history, the 15 nearest
    # obstacles, the 300 closest roadgraph points (= polylines x points).
    history: int = param(10, min=1, max=11)
    num_objects: int = param(15, min=1, max=127)
    num_polylines: int = param(30, min=1)
    points_per_polyline: int = param(10, min=1)
    # Roadgraph points kept per scenario (nearest to the SDC's logged path)
    # before the per-step top-300 search: restricts the per-step work.
    roadgraph_candidates: int = param(2000, min=1)
    # Every k-th point of each polyline is eligible (WOMD samples every 0.5 m,
    # so 300 nearest points of the full roadgraph reach ~10 m; 4 reaches ~40 m).
    # The paper says "300 closest roadgraph elements" and is silent on sampling.
    roadgraph_stride: int = param(1, min=1)
    # Route conditioning: this many points of the logged SDC path ahead of the
    # SDC (from the path point nearest to it, every route_spacing_m along the
    # path), the navigation route a driver follows; geometry only, no timing.
    # The paper is silent on any route input; 0 = none (docs/observation.md).
    route_points: int = param(10, min=0, max=64)
    route_spacing_m: float = param(4.0, gt=0.0)


@dataclass(frozen=True)
class Tracking(Section):
    # Gains of the tracking expert (pidt.sim.agents.tracking_action).
    # Lateral: head for the logged path L = max(min_lookahead_m, v * lookahead_s) ahead.
    lookahead_s: float = param(1.5, gt=0.0)
    min_lookahead_m: float = param(3.0, gt=0.0)
    # Longitudinal: an along-track offset from the log decays with this time constant.
    time_constant_s: float = param(2.0, gt=0.0)
    # What the labels (the noise-free correction at each visited state) track
    # back to: "time" = the log's state at the same step (a copy running early
    # or late is told to make up the log's timing, which the observation does
    # not hold); "place" = the logged state nearest the visited position (within
    # place_window_steps of that step), at the log's speed there
    # (pidt.sim.agents.place_reference; docs/model.md, k rows).
    label_reference: Literal["time", "place"] = "time"
    place_window_steps: int = param(30, min=1)


@dataclass(frozen=True)
class YieldLabels(Section):
    # Yielding labels (not in the paper; off by default): a labelled state
    # from which the SDC, at its own and every other object's current
    # velocity, would hit an object ahead within ttc_s seconds (the exact
    # constant-velocity time to collision of pidt.fieldmetrics.ttc) gets an
    # acceleration label of at most `accel`; its curvature label and every
    # other state's label stay the expert's. The log-tracking expert keeps
    # the log's schedule even where an early SDC meets a crossing car there;
    # these labels say "let it pass". 0 = off.
    ttc_s: float = param(0.0, min=0.0)  # s
    accel: float = param(-4.0, max=0.0)  # m/s^2: the label's acceleration bound while yielding
    moving_speed: float = param(0.5, min=0.0)  # m/s: a slower SDC has no TTC (stands: nothing to yield)
    # Hindsight: a labelled state at most before_fault_s seconds before a
    # collision of the episode itself that the SDC is at fault for
    # (pidt.fieldmetrics.collision.at_fault_onsets: moving, and its front
    # zone, a standing object, or a side contact it closes in on) yields as
    # well. The episode's own future, not a constant-velocity guess: where
    # the other agents really went (their logs, or IDM's reaction). 0 = off.
    before_fault_s: float = param(0.0, min=0.0)  # s
    fault_zone: float = param(0.25, min=0.0, max=1.0)  # share of the SDC's length that is its front (rear)

    @property
    def active(self) -> bool:
        return self.ttc_s > 0 or self.before_fault_s > 0

    def trigger(self) -> tuple[str, float]:
        """(name, value) of the trigger that is on, for error messages (ttc_s first)."""
        return ("ttc_s", self.ttc_s) if self.ttc_s > 0 else ("before_fault_s", self.before_fault_s)

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        """(ttc_s, accel, moving_speed, before_fault_s, fault_zone): pidt.expert's label_yield."""
        return (self.ttc_s, self.accel, self.moving_speed, self.before_fault_s, self.fault_zone)


@dataclass(frozen=True)
class RolloutNoise(Section):
    # DART-style recovery data (rollout.expert tracking): `copies` extra
    # episodes per scenario in which the expert tracks its log shifted
    # sideways and sped up by an AR(1) process (pidt.expert.Noise), while
    # their labels stay the expert's action back toward the log at each
    # visited state. copies 0 = the paper's data.
    copies: int = param(0, min=0)
    lateral: float = param(0.7, min=0.0)  # sigma, m
    speed: float = param(1.0, min=0.0)  # sigma, m/s
    correlation: float = param(0.97, min=0.0, lt=1.0)  # AR(1) coefficient per 0.1 s step
    # m/s: a faster-than-log speed offset is scaled by min(1, log speed /
    # speed_fade) where the log slows to a stop (pidt.expert.Noise); 0 = off.
    speed_fade: float = param(0.0, min=0.0)
    seed: int = param(0, min=0)
    # The noisy copies' labels yield (YieldLabels); the clean copy keeps the log's.
    yield_labels: YieldLabels = field(default_factory=YieldLabels)


@dataclass(frozen=True)
class Rollout(Section):
    # Expert data: the SDC follows its log through the bicycle inverse
    # ("delta" = Waymax's DeltaGlobal, exact but not a driving action).
    dynamics: Literal["bicycle", "delta"] = "bicycle"
    others: Literal["playback", "idm"] = "playback"
    batch_size: int = param(8, min=1)  # scenarios per jit(vmap) call
    # The episode's own SDC positions (t+1..t+F, where the rollout went, not
    # the WOMD log) stored per step for the PHNN's trajectory loss; the PHNN
    # horizon must not exceed it.
    future_steps: int = param(10, min=1, max=80)
    # The expert: "log_inverse" = the paper's inverse kinematics toward the
    # log's next state (drift is never corrected); "tracking" = the log's
    # action plus feedback back onto the logged path (rollout.tracking).
    expert: Literal["log_inverse", "tracking"] = "log_inverse"
    tracking: Tracking = field(default_factory=Tracking)
    noise: RolloutNoise = field(default_factory=RolloutNoise)

    def _validate(self, prefix: str) -> None:
        if self.noise.yield_labels.active and not self.noise.copies:
            name, value = self.noise.yield_labels.trigger()
            raise ConfigError(f"{_join(prefix, 'noise.yield_labels.' + name)}: {value} "
                              "bounds the noisy copies' labels, and noise.copies is 0")
        if self.noise.copies and (self.dynamics != "bicycle" or self.expert != "tracking"):
            raise ConfigError(f"{_join(prefix, 'noise.copies')}: noisy copies need rollout.expert "
                              f"tracking and rollout.dynamics bicycle, not {self.expert!r} / {self.dynamics!r}")


# ---- Model, PHNN, training and policy (pidt.models, pidt.train, pidt.policy)


@dataclass(frozen=True)
class ModelShape(Section):
    """One size of the Decision Transformer (nanoGPT-style knobs)."""

    width: int = param(64, min=8)  # model width d (every token)
    blocks: int = param(2, min=1)
    heads: int = param(4, min=1)
    mlp_ratio: int = param(4, min=1)  # hidden width of the block MLP = mlp_ratio * d
    dropout: float = param(0.1, min=0.0, lt=1.0)
    # Width of the per-point roadgraph MLP: the 300 points dominate the
    # encoder's cost, so they get a narrower MLP than the model width.
    point_width: int = param(32, min=1)

    def _validate(self, prefix: str) -> None:
        if self.width % self.heads:
            raise ConfigError(f"{_join(prefix, 'heads')}: width {self.width} is not divisible "
                              f"by heads {self.heads}; allowed: a divisor of width")


@dataclass(frozen=True)
class TinyModel(ModelShape):
    # CPU default: trains in minutes on 2 cores.  point_width 16: the
    # roadgraph MLP at about a third of 32's cost, equal in closed loop on the
    # dev split (docs/model.md, lever r3).  No dropout: at 180 k parameters
    # and 1500 steps the model under-fits (the stops): 0.1 costs 3.6 pp of
    # failure vs IDM on 64 dev scenarios, 1.8 on 128 (docs/model.md, lever d0).
    width: int = param(64, min=8)
    blocks: int = param(2, min=1)
    heads: int = param(4, min=1)
    dropout: float = param(0.0, min=0.0, lt=1.0)
    point_width: int = param(16, min=1)


@dataclass(frozen=True)
class SmallModel(ModelShape):
    # Paper, PiDT(small): 384 wide, 10 blocks, 16 heads (22.8 M parameters).
    width: int = param(384, min=8)
    blocks: int = param(10, min=1)
    heads: int = param(16, min=1)
    point_width: int = param(64, min=1)


@dataclass(frozen=True)
class LargeModel(ModelShape):
    # Paper, the second "PiDT(small)" (a typo for large): 512, 15, 16 (53.4 M).
    width: int = param(512, min=8)
    blocks: int = param(15, min=1)
    heads: int = param(16, min=1)
    point_width: int = param(64, min=1)


@dataclass(frozen=True)
class Phnn(Section):
    # Port-Hamiltonian refinement (paper eqs. 6-7, docs/model.md). The paper
    # leaves state, integrator and horizon open; these are our choices.
    enabled: bool = True
    horizon: int = param(5, min=1)  # F steps integrated ahead (and supervised)
    dt: float = param(0.1, gt=0.0)  # s per integration step (the log's 10 Hz)
    integrator: Literal["rk4", "leapfrog"] = "rk4"
    hidden: int = param(64, min=1)  # width of the learned energy correction MLP
    # |H - kinetic| <= correction_scale * m * (10 m/s)^2: keeps H near kinetic energy.
    correction_scale: float = param(0.1, min=0.0)
    # Vehicle mass (kg). With Q_nc = m*a and H ~ p^2/2m it cancels out of the
    # motion; it only sets the energy unit.
    mass: float = param(1.0, gt=0.0)


@dataclass(frozen=True)
class Model(Section):
    size: Literal["tiny", "small", "large"] = "tiny"
    # "dt": tokens (g, s, a); "bc": the behaviour-cloning baseline, tokens (s, a).
    variant: Literal["dt", "bc"] = "dt"
    context: int = param(10, min=1)  # steps of (g, s, a) the transformer sees (paper: 10)
    max_timestep: int = param(80, min=1)  # learned timestep embedding for 0..max_timestep-1
    # Return-to-go enters the model as g / return_scale; 80 = the best
    # possible return (+1 imitation reward on each of the 80 steps).
    return_scale: float = param(80.0, gt=0.0)
    # Training only: share of action tokens hidden from attention (0 = the
    # paper's DT). Counters the copycat effect of feeding back a_{t-1}.
    action_token_dropout: float = param(0.0, min=0.0, lt=1.0)
    # Typical (accel m/s^2, curvature 1/m): action tokens and the action loss
    # use asinh(a / action_scale). [6.0, 0.3] (the bounds) is the earlier
    # choice; it leaves lane-keeping curvature ~1% of the range (docs/model.md).
    action_scale: tuple[float, float] = (6.0, 0.3)
    # Observation positions (m) as encoder inputs: x / position_scale
    # ("linear"), or asinh(x / position_scale) ("asinh": fine near the SDC,
    # compressed far away; a 1 m lane offset is 0.02 under linear / 50 m).
    position_encoding: Literal["linear", "asinh"] = "linear"
    position_scale: float = param(50.0, gt=0.0)
    tiny: TinyModel = field(default_factory=TinyModel)
    small: SmallModel = field(default_factory=SmallModel)
    large: LargeModel = field(default_factory=LargeModel)
    phnn: Phnn = field(default_factory=Phnn)

    @property
    def shape(self) -> ModelShape:
        """The preset picked by ``size``."""
        return getattr(self, self.size)


@dataclass(frozen=True)
class Train(Section):
    # The paper gives no optimiser settings; AdamW with nanoGPT-like betas,
    # linear warmup then cosine decay to end_lr_ratio * lr.
    # The training loss flattens by ~300 steps on the embedded data, but
    # closed-loop driving keeps improving (docs/model.md: ADE 7-9 m -> ~3 m
    # at 1000 steps with ~200 episodes); 1500 fits where the log stops (dev
    # row t15: as good as 2000, for a third of the extra time).
    steps: int = param(1500, min=1)
    # What one batch element is: "window" = `model.context` consecutive steps
    # (the paper's DT training); "episode" = a whole episode as one sequence
    # under the banded causal mask: the same attention pattern as closed loop,
    # each observation encoded once instead of `context` times.
    sequence: Literal["window", "episode"] = "window"
    # Action loss (pidt.train.step_action_loss): "bounds" = squared error over
    # the bicycle bounds (the earlier choice); "asinh" = in the model's action
    # units asinh(a / model.action_scale); "yaw_rate" = as asinh, with the
    # curvature compared as the yaw rate v * kappa it gives at the current speed.
    action_loss: Literal["bounds", "asinh", "yaw_rate"] = "bounds"
    # Weight of the acceleration term on steps labelled with a correction
    # (the rollout.noise copies): their speed part depends on where the log is
    # at that time, which the observation does not hold (docs/model.md, h and
    # c rows). 1 = every step alike (the loss until now).
    correction_accel_weight: float = param(1.0, min=0.0)
    # Weight of the acceleration term where the prediction accelerates harder
    # (brakes less) than its label: > 1 makes under-braking cost more than
    # over-braking, so the policy leans to the slower of the labels it cannot
    # tell apart (the learners reach crossings ahead of the log's schedule:
    # docs/model.md, u rows). 1 = a symmetric loss (the paper's).
    overshoot_accel_weight: float = param(1.0, min=0.0)
    batch_size: int = param(32, min=1)  # sequences per step (global, over all devices)
    lr: float = param(3e-4, gt=0.0)
    end_lr_ratio: float = param(0.1, min=0.0, max=1.0)
    warmup_steps: int = param(50, min=0)
    weight_decay: float = param(0.1, min=0.0)  # on matrices only, not biases / norms
    b1: float = param(0.9, min=0.0, lt=1.0)
    b2: float = param(0.95, min=0.0, lt=1.0)
    grad_clip: float = param(1.0, gt=0.0)  # global-norm clip
    # Exponential moving average of the weights (Polyak averaging), evaluated in
    # place of the last step's weights: 0 = off (the paper gives none); d > 0
    # keeps ema = d * ema + (1 - d) * params from zeros, debiased by 1 - d^step.
    # Stage one only (stage two starts from stage one's averaged weights).
    ema_decay: float = param(0.0, min=0.0, lt=1.0)
    # Weight of the PHNN position loss (m^2) next to the action loss; 0 = DT only.
    phnn_weight: float = param(0.1, min=0.0)
    checkpoint_every: int = param(200, min=1)
    keep_checkpoints: int = param(2, min=1)
    log_every: int = param(10, min=1)
    # Batches prepared ahead of the step on a background thread (pidt.train
    # fit): reading and decoding episode shards then overlaps the jitted step.
    # Does not change what is trained (batch k is a pure function of k); 0 =
    # load each batch inline, as before.
    prefetch: int = param(2, min=0)
    # Episodes the window loader keeps decoded in memory (LRU; pidt.data
    # EpisodeSource): a window is drawn from a random episode, and decoding
    # one (zstd) costs ~3 ms, so a cache that holds the whole training set
    # reads each shard record once per run. The default's ~850 episodes take
    # ~2.3 GB; does not change what is trained.
    episode_cache: int = param(1024, min=1)
    # Closed-loop check during training: every this many steps (and at the
    # end) the current policy drives the held-out monitor scenarios
    # (extract.monitor_scenarios) against IDM agents; off-road, collision and
    # failure are logged with dvclive against the training step. 0 = off.
    monitor_every: int = param(200, min=0)
    # Runs of the stage (each seed of DT and BC) trained side by side in this
    # many worker processes, each pinned to its own share of the cores
    # (pidt.parallel: two processes of one core train ~19 % more windows/s
    # than one of two cores). 1 = one run after another in the stage's own
    # process. The same value gives the same models.
    parallel_runs: int = param(1, min=1)


@dataclass(frozen=True)
class Policy(Section):
    # Return-to-go the closed-loop policy is conditioned on at the first
    # step (then decreased by each received reward, as in the DT paper):
    # 80 asks for the imitation reward on every step.
    # "expert": the mean g_0 of the noise-free expert episodes (data/expert).
    target_return: Union[float, Literal["expert"]] = 80.0
    # Apply the PHNN-refined action (when the model has a PHNN).
    refine: bool = True


@dataclass(frozen=True)
class Hes(Section):
    # Hybrid experience sampling (paper Sec. IV-C); capacities, refresh
    # interval and mixing ratio are not given in the paper.  The switch is
    # `adapt.hes.enabled` (adapt.hes is this section, so it cannot also be a bool).
    enabled: bool = True
    capacity: int = param(512, min=1)  # windows in each of D_single and D_overall
    every: int = param(16, min=1)  # episodes between priority refreshes
    ratio: float = param(0.25, min=0.0, max=1.0)  # share of each batch from the HES buffers
    # Where a refresh looks for high-loss windows: "traj" = D_traj (the paper:
    # the num_scenarios expert episodes and the explorations); "all" = D_traj's
    # and 4 x capacity windows drawn uniformly from stage one's whole expert data.
    pool: Literal["traj", "all"] = "all"
    # Which steps rank a window: "all" (the paper); "executed" = only steps
    # labelled with the executed action. The corrections of rollout.noise
    # copies depend on the log's timing, which the observation does not hold,
    # so their loss stays high however long the model trains, and with "all"
    # HES fills up with them (docs/model.md, h rows).
    priority_steps: Literal["all", "executed"] = "executed"


@dataclass(frozen=True)
class ExploreNoise(Section):
    # Action noise of the exploration rollouts (the paper: none; Online DT
    # explores with a stochastic policy). An AR(1) Gaussian offset, per
    # episode, on the executed (accel, curvature) action, so that one
    # scenario's explorations differ and the hindsight returns can tell the
    # DT which actions paid; the DT's context holds the executed action.
    # sigma 0 = off (the paper's deterministic explorations).
    accel: float = param(0.0, min=0.0)  # sigma, m/s^2
    curvature: float = param(0.0, min=0.0)  # sigma, 1/m
    correlation: float = param(0.9, min=0.0, lt=1.0)  # AR(1) coefficient per 0.1 s step
    seed: int = param(0, min=0)
    # Explorations per scenario, each with its own noise: the return
    # conditioning gets to compare actions in the same scenes. They enter
    # D_trans too: its fills grow, their number (the training steps) does not.
    copies: int = param(1, min=1)

    def _validate(self, prefix: str) -> None:
        if self.copies > 1 and self.accel == 0.0 and self.curvature == 0.0:
            raise ConfigError(f"{_join(prefix, 'copies')}: {self.copies} copies without noise (accel and "
                              f"curvature 0) would be the same episode {self.copies} times")


@dataclass(frozen=True)
class Adapt(Section):
    # Stage two, the paper's Algorithm 1. The switches make each row of the
    # paper's Table I one `dvc exp run -S adapt.hes=false ...`.
    oirl: bool = True  # exploration rollouts of the policy in the second half
    phnn: bool = True  # joint DT + PHNN training, PHNN-refined actions
    # Scenarios rolled out (cycled over the training set); from half of them on
    # the policy explores too. 96 x 50 iterations measured better on dev (docs/model.md
    # g rows) but put the default's `dvc repro` over its 30 minutes (30:12).
    num_scenarios: int = param(48, min=2)
    buffer_transitions: int = param(1280, min=1)  # A, capacity of D_trans
    traj_capacity: int = param(256, min=1)  # episodes kept in D_traj
    iterations: int = param(100, min=1)  # training steps per D_trans fill (paper: 1000)
    lr: float = param(1e-4, gt=0.0)
    warmup_steps: int = param(20, min=0)
    # > 0: stage two's weights are a debiased moving average over its own
    # steps (as train.ema_decay for stage one), carried across the fills in
    # the checkpoints; the explorations, the HES refreshes and the saved
    # model use the average. 0 = the last step's weights (the paper).
    ema_decay: float = param(0.0, min=0.0, lt=1.0)
    # Stage two's train.overshoot_accel_weight (its own, as adapt.lr): > 1
    # makes under-braking against the explorations' labels cost more.
    overshoot_accel_weight: float = param(1.0, min=0.0)
    # Return-to-go that exploration rollouts are conditioned on.
    explore_target_return: Union[float, Literal["expert"]] = 80.0
    # What exploration episodes are labelled with: "policy" = the policy's
    # own actions (the paper: the DT learns which actions earned which
    # return); "expert" = the expert's action at each visited state (DAgger;
    # with rollout.expert tracking, a correction back to the log).
    explore_labels: Literal["policy", "expert"] = "policy"
    # The return-to-go the explorations' episodes are labelled with:
    # "hindsight" = what the exploration earned from each step on (the paper's
    # relabeling); "conditioned" = what the driving policy was fed there
    # (explore_target_return minus what it had earned: the value a test-time
    # drive reads at the same state; for DAgger labels, which the exploration
    # did not earn). buffers.conditioned_rtg.
    explore_rtg: Literal["hindsight", "conditioned"] = "hindsight"
    # The other agents of exploration rollouts: "playback" (the paper trains
    # against the log) or "idm" (reactive agents, where the overlap penalty
    # can reach the relabeled returns).
    explore_others: Literal["playback", "idm"] = "playback"
    # Share of each training batch drawn uniformly from stage one's whole
    # expert data (data/expert), beside D_traj and the HES buffers: stage two
    # keeps the offline data it started from in its replay, as Online DT
    # does. 0 = the paper (batches from D_traj, which holds the
    # num_scenarios episodes only, and HES): measured to undo stage one
    # (docs/model.md, o rows).
    offline_ratio: float = param(0.5, min=0.0, max=1.0)
    # Share of each training batch drawn uniformly from the explorations'
    # episodes in D_traj (once there are any), out of D_traj's uniform share:
    # D_traj's expert episodes repeat stage one's data, which the offline
    # share already gives, so under a uniform draw the DAgger windows are a
    # few of a batch's 32. 0 = the paper (D_traj uniform).
    explore_ratio: float = param(0.0, min=0.0, max=1.0)
    explore_noise: ExploreNoise = field(default_factory=ExploreNoise)
    # The explorations' DAgger labels yield (YieldLabels; needs explore_labels expert).
    explore_yield: YieldLabels = field(default_factory=YieldLabels)
    # Scenarios driven per exploration slot: with k > 1 each exploring round
    # also drives (k - 1) x rollout.batch_size further training scenarios and
    # keeps, per copy, the round's count of episodes with the lowest returns
    # (the policy's worst drives, where DAgger labels correct the most). The
    # fills keep their size; the rollouts cost k times. 1 = the paper.
    explore_candidates: int = param(1, min=1)
    # Where the explorations drive: "train" = the training scenarios, whose
    # expert episodes stage one fitted (the paper: one training set); "held_out"
    # = data/scenarios/explore (extract.explore_scenarios), training-split
    # scenarios outside the subset, cycled in a permutation keyed by the seed.
    # The expert episodes that enter D_trans stay the training scenarios'.
    # held_out measured -0.44 pp failure vs IDM, -0.24 vs playback on 2048 dev
    # scenarios, no added steps (docs/model.md, ho rows): params.yaml's default.
    explore_pool: Literal["train", "held_out"] = "train"
    hes: Hes = field(default_factory=Hes)
    # Seeds run side by side in this many worker processes, each pinned to
    # its own cores (pidt.parallel, as train.parallel_runs); 1 = one after another.
    # Pinned, 2 ends sooner at 96 scenarios (4:40 against 5:06), later at 48.
    parallel_runs: int = param(1, min=1)
    # With parallel_runs > 1: every worker on all the cores (more workers than
    # cores allowed), so each seed has a one-process run's thread count and
    # numbers (those of parallel_runs 1), and one seed's waits are filled
    # with another's work. Three such workers: 203 s against 251 s one after
    # another with the compiled programs cached, but 284 s against 263 s on
    # a clean clone, where each worker compiles every program itself
    # (docs/model.md, "Stage two's seeds on shared cores"). false: pinned.
    shared_cores: bool = True

    def _validate(self, prefix: str) -> None:
        if self.explore_yield.active and self.explore_labels != "expert":
            name, value = self.explore_yield.trigger()
            raise ConfigError(f"{_join(prefix, 'explore_yield.' + name)}: {value} needs "
                              f"explore_labels expert (yielding bounds the expert's labels), not "
                              f"{self.explore_labels!r}")
        if self.hes.enabled and self.offline_ratio + self.hes.ratio > 1.0:
            raise ConfigError(f"{_join(prefix, 'offline_ratio')}: {self.offline_ratio} + hes.ratio "
                              f"{self.hes.ratio} > 1; the two shares of a batch must leave room for D_traj")
        if self.explore_ratio and self.offline_ratio + self.explore_ratio + (
                self.hes.ratio if self.hes.enabled else 0.0) > 1.0:
            raise ConfigError(f"{_join(prefix, 'explore_ratio')}: {self.explore_ratio} + offline_ratio "
                              f"{self.offline_ratio} + hes.ratio {self.hes.ratio if self.hes.enabled else 0.0} "
                              f"> 1; the shares of a batch must not exceed it")


@dataclass(frozen=True)
class Intention(Section):
    # The SDC's intention class from its logged trajectory between the current
    # step and its last valid one, with the thresholds of WOMD's trajectory
    # types (docs/metrics.md): stationary if both end speeds are below
    # stationary_speed and it moved less than stationary_displacement_m;
    # straight if the heading changed by less than straight_heading_deg
    # (lane changes included); a turn ending more than uturn_behind_m behind
    # its start (along the start heading) is a U-turn; otherwise left or right.
    stationary_speed: float = param(2.0, min=0.0)  # m/s
    stationary_displacement_m: float = param(5.0, min=0.0)
    straight_heading_deg: float = param(30.0, gt=0.0, lt=180.0)
    uturn_behind_m: float = param(5.0, min=0.0)


@dataclass(frozen=True)
class Comfort(Section):
    # nuPlan's comfort bounds on the SDC's motion; derivatives are least-
    # squares slopes over `window` steps (nuPlan filters with Savitzky-Golay),
    # so a single 10 Hz action change is not read as an impulse; jerk, the
    # noisiest, over `jerk_window` steps (nuPlan's jerk filter: 15 samples;
    # with 5, half of the real WOMD logged SDCs exceed the jerk bound).
    min_lon_accel: float = param(-4.05, max=0.0)  # m/s^2
    max_lon_accel: float = param(2.40, min=0.0)  # m/s^2
    max_lat_accel: float = param(4.89, min=0.0)  # m/s^2
    max_lon_jerk: float = param(4.13, min=0.0)  # m/s^3
    max_yaw_rate: float = param(0.95, min=0.0)  # rad/s
    max_yaw_accel: float = param(1.93, min=0.0)  # rad/s^2
    window: int = param(5, min=3)  # steps (odd)
    jerk_window: int = param(15, min=3)  # steps (odd)

    def _validate(self, prefix: str) -> None:
        for name in ("window", "jerk_window"):
            if getattr(self, name) % 2 == 0:
                raise ConfigError(f"{_join(prefix, name)}: {getattr(self, name)} is even; "
                                  "allowed: an odd number >= 3")


@dataclass(frozen=True)
class ScoreWeights(Section):
    # Weights of the soft terms of the aggregate score (nuPlan's: progress 5,
    # time to collision 5, comfort 2; its speed-limit term has no data here).
    progress: float = param(5.0, min=0.0)
    ttc: float = param(5.0, min=0.0)
    comfort: float = param(2.0, min=0.0)

    def _validate(self, prefix: str) -> None:
        if self.progress + self.ttc + self.comfort <= 0:
            raise ConfigError(f"{_join(prefix, 'progress')}: the score weights sum to 0; allowed: a positive sum")


@dataclass(frozen=True)
class FieldMetrics(Section):
    # The metrics other Waymax-based benchmarks report (pidt.fieldmetrics,
    # docs/metrics.md); the paper reports none of them.
    # Arrival rate AR_x (LatentDriver): route progress above x at some step
    # with no off-road and no collision in the episode; also their mean.
    arrival_thresholds: tuple[float, ...] = param((0.75, 0.8, 0.85, 0.9, 0.95), nonempty=True)
    # Below this speed an object counts as stationary (at-fault rule), and
    # the SDC as standing (it is then never at fault and has no TTC).
    moving_speed: float = param(0.5, min=0.0)  # m/s
    # The SDC's front (rear) zone: this share of its length at the end it
    # moves toward (away from); a contact there is its fault (not its fault).
    fault_zone: float = param(0.25, gt=0.0, max=0.5)
    # Time to collision under constant velocities, with objects ahead of the
    # SDC; a step counts as unsafe below the bound (nuPlan: 0.95 s); the
    # per-scenario minimum is capped at the horizon.
    ttc_bound_s: float = param(0.95, gt=0.0)
    ttc_horizon_s: float = param(3.0, gt=0.0)
    # Red-light running: the SDC's front crosses the stop point of a light
    # whose state is stop (or arrow stop) within this distance across the
    # lane, and the lane it then follows (nearest over the next steps) is
    # that light's.
    red_light_lateral_m: float = param(2.0, gt=0.0)
    red_light_follow_steps: int = param(20, min=1)
    # Driving-direction compliance (nuPlan): the SDC's motion along the
    # direction of its lane summed over direction_window_steps; the most it
    # goes against it scores 1 below direction_ok_m, 0.5 below
    # direction_bad_m, else 0.  Its lane at a step: the lane point within
    # direction_lane_radius_m (half a lane) best aligned with its motion
    # (tf.Example has no lane connectivity; at intersections lanes of every
    # direction overlap, and the nearest one misjudged 8 of 53 real logs).
    direction_window_steps: int = param(10, min=1)
    direction_lane_radius_m: float = param(1.75, gt=0.0)
    direction_ok_m: float = param(2.0, min=0.0)
    direction_bad_m: float = param(6.0, min=0.0)
    # "Making progress" (nuPlan): route progress of at least this ratio.
    min_progress: float = param(0.2, min=0.0)
    intention: Intention = field(default_factory=Intention)
    comfort: Comfort = field(default_factory=Comfort)
    score: ScoreWeights = field(default_factory=ScoreWeights)

    def _validate(self, prefix: str) -> None:
        if not all(0.0 < x <= 2.0 for x in self.arrival_thresholds):
            raise ConfigError(f"{_join(prefix, 'arrival_thresholds')}: {list(self.arrival_thresholds)}; "
                              "allowed: progress ratios in (0, 2]")
        if len({round(100 * x) for x in self.arrival_thresholds}) != len(self.arrival_thresholds):
            raise ConfigError(f"{_join(prefix, 'arrival_thresholds')}: two thresholds round to the same "
                              "percentage (they name the metrics arrival_<percent>)")
        if self.direction_bad_m < self.direction_ok_m:
            raise ConfigError(f"{_join(prefix, 'direction_bad_m')}: {self.direction_bad_m} < direction_ok_m "
                              f"{self.direction_ok_m}; allowed: direction_bad_m >= direction_ok_m")


@dataclass(frozen=True)
class Evaluate(Section):
    # Training seeds: every learned policy is trained once per seed and
    # reported as mean +- std (paper: 3 seeds).
    seeds: tuple[int, ...] = param((0, 1, 2), nonempty=True)
    batch_size: int = param(8, min=1)  # scenarios per jit(vmap) call
    worst_n: int = param(3, min=0)  # worst scenarios rendered to reports/worst
    # Weights the learned policies run with (pidt.models.quant): float32 as
    # trained, or the packed bfloat16 / int8 copies the batch-1 controller
    # deploys (pidt.policy.Controller), to see their closed-loop effect.
    precision: Literal["float32", "bfloat16", "int8"] = "float32"
    # Policies evaluated side by side in this many worker processes (one job
    # per policy: its seeds, both agent kinds), each pinned to its own cores
    # (pidt.parallel, as train.parallel_runs); 1 = one after another.
    parallel_runs: int = param(1, min=1)
    # The metrics other benchmarks report, beside the paper's (reports/benchmark.md).
    field_metrics: FieldMetrics = field(default_factory=FieldMetrics)


# ---- Baselines: the other rows of the paper's Tables II-III (pidt.baselines)

BASELINE_ROWS = ("wayformer", "bc_delta", "bc_delta_discrete", "dqn_idm", "dqn_playback", "ppo", "dqfd",
                 "sac", "bc_sac")
BaselineRow = Literal["wayformer", "bc_delta", "bc_delta_discrete", "dqn_idm", "dqn_playback", "ppo", "dqfd",
                      "sac", "bc_sac"]


@dataclass(frozen=True)
class Bins(Section):
    # Discrete action spaces (the paper gives no bins): bin centres per
    # dimension, ascending; denser near zero, where expert actions lie.
    # bicycle_discrete is the product accel x curvature (63 actions).
    accel: tuple[float, ...] = param((-6.0, -2.0, -0.5, 0.0, 0.5, 2.0, 6.0), nonempty=True)  # m/s^2
    curvature: tuple[float, ...] = param((-0.2, -0.08, -0.03, -0.01, 0.0, 0.01, 0.03, 0.08, 0.2),
                                         nonempty=True)  # 1/m
    # delta_discrete: one categorical per dimension, (dx, dy) in the SDC frame.
    dx: tuple[float, ...] = param(tuple(round(0.1 * i, 1) for i in range(31)), nonempty=True)  # m per step
    dy: tuple[float, ...] = param((-0.02, -0.005, 0.0, 0.005, 0.02), nonempty=True)  # m per step
    dyaw: tuple[float, ...] = param((-0.1, -0.04, -0.015, -0.005, 0.0, 0.005, 0.015, 0.04, 0.1),
                                    nonempty=True)  # rad per step


@dataclass(frozen=True)
class BaselineBC(Section):
    # BC Delta, BC Delta (discrete), Wayformer-style: supervised on single expert steps.
    steps: int = param(300, min=1)
    batch_size: int = param(64, min=1)
    lr: float = param(1e-3, gt=0.0)
    horizon: int = param(10, min=2, max=80)  # Wayformer-style: future positions predicted (<= rollout.future_steps)


@dataclass(frozen=True)
class BaselineDQN(Section):
    # DQN: iterations of (num_envs episodes played epsilon-greedy, then
    # updates_per_iteration gradient steps on replay batches).
    iterations: int = param(32, min=1)
    iterations_idm: int = param(32, min=1)  # the row trained against IDM (its env steps cost ~10x)
    updates_per_iteration: int = param(96, min=1)
    batch_size: int = param(64, min=2)
    lr: float = param(5e-4, gt=0.0)
    discount: float = param(0.95, gt=0.0, max=1.0)
    target_every: int = param(40, min=1)  # updates between copies to the target network
    epsilon_start: float = param(1.0, min=0.0, max=1.0)
    epsilon_end: float = param(0.05, min=0.0, max=1.0)
    epsilon_fraction: float = param(0.5, gt=0.0, max=1.0)  # share of the env steps epsilon decays over
    replay_capacity: int = param(20480, min=1)  # transitions (the most recent; FIFO)
    # n > 1 adds the n-step double-Q return's TD loss (weight n_step_weight) to the one-step
    # one (Hessel et al.'s multi-step target; the paper gives no DQN setup); 1 = plain DQN.
    n_step: int = param(5, min=1)
    n_step_weight: float = param(1.0, min=0.0)
    # Weight of the one-step TD loss; 0 with n > 1 = the n-step target alone (Rainbow's),
    # which skips the bootstrap forward passes on step 1 (two of an update's five).
    one_step_weight: float = param(1.0, min=0.0)

    def _validate(self, prefix: str) -> None:
        if self.one_step_weight == 0 and (self.n_step == 1 or self.n_step_weight == 0):
            raise ConfigError(f"{_join(prefix, 'one_step_weight')}: 0 leaves no TD loss unless n_step > 1 "
                              f"and n_step_weight > 0 (n_step {self.n_step}, n_step_weight {self.n_step_weight})")


@dataclass(frozen=True)
class BaselineDQfD(BaselineDQN):
    # DQfD: DQN plus expert transitions in their own replay (kept for good).
    # Its budget stays the smaller one: the expert replay learns in fewer updates.
    iterations: int = param(16, min=1)
    iterations_idm: int = param(8, min=1)
    updates_per_iteration: int = param(24, min=1)
    pretrain_updates: int = param(150, min=0)  # on expert batches only, before the first rollout
    demo_ratio: float = param(0.25, gt=0.0, lt=1.0)  # share of each batch from the expert replay
    n_step: int = param(5, min=2)
    n_step_weight: float = param(1.0, min=0.0)
    margin: float = param(0.8, gt=0.0)  # large-margin loss l(a_E, a) for a != a_E
    margin_weight: float = param(1.0, min=0.0)
    weight_decay: float = param(1e-5, min=0.0)  # the paper's L2 term


@dataclass(frozen=True)
class BaselinePPO(Section):
    iterations: int = param(12, min=1)  # on-policy batches of num_envs episodes
    epochs: int = param(2, min=1)
    minibatch_size: int = param(128, min=2)
    lr: float = param(3e-4, gt=0.0)
    discount: float = param(0.95, gt=0.0, max=1.0)
    gae_lambda: float = param(0.9, min=0.0, max=1.0)
    clip: float = param(0.2, gt=0.0)
    value_weight: float = param(0.5, min=0.0)
    entropy_weight: float = param(0.001, min=0.0)


@dataclass(frozen=True)
class BaselineSAC(Section):
    iterations: int = param(16, min=1)
    updates_per_iteration: int = param(16, min=1)
    batch_size: int = param(64, min=2)
    lr: float = param(3e-4, gt=0.0)
    alpha_lr: float = param(3e-4, gt=0.0)
    discount: float = param(0.95, gt=0.0, max=1.0)
    tau: float = param(0.01, gt=0.0, max=1.0)  # Polyak step of the target critic
    init_temperature: float = param(0.1, gt=0.0)
    target_entropy: Optional[float] = None  # None: -action_dim (SAC's default)
    replay_capacity: int = param(20480, min=1)
    # BC-SAC only: weight of -log pi(a_E | s_E) and expert samples per update.
    bc_weight: float = param(1.0, min=0.0)
    bc_batch_size: int = param(32, min=1)


@dataclass(frozen=True)
class Baselines(Section):
    # Which rows the baselines stage trains (and evaluate scores), each once
    # per seed in evaluate.seeds (docs/baselines.md).
    rows: tuple[BaselineRow, ...] = param(BASELINE_ROWS)
    hidden: int = param(256, min=1)  # the head MLP's width on the scene encoder's token
    num_envs: int = param(16, min=1)  # scenarios played together in training rollouts
    # Rewards enter the RL losses multiplied by this (returns up to ~80 and
    # penalties of -10 per step would make value targets of hundreds).
    reward_scale: float = param(0.1, gt=0.0)
    greedy_every: int = param(4, min=1)  # iterations between greedy closed-loop checks (learning curves)
    greedy_envs: int = param(16, min=1)  # training scenarios of those checks (fixed, not validation)
    checkpoint_every: int = param(8, min=1)  # iterations (BC rows: steps / 100) between checkpoints
    # (row, seed) runs side by side in this many worker processes, each pinned
    # to its own cores (pidt.parallel, as train.parallel_runs); 1 = one after another.
    parallel_runs: int = param(1, min=1)
    bins: Bins = field(default_factory=Bins)
    bc: BaselineBC = field(default_factory=BaselineBC)
    dqn: BaselineDQN = field(default_factory=BaselineDQN)
    dqfd: BaselineDQfD = field(default_factory=BaselineDQfD)
    ppo: BaselinePPO = field(default_factory=BaselinePPO)
    sac: BaselineSAC = field(default_factory=BaselineSAC)

    def _validate(self, prefix: str) -> None:
        if len(set(self.rows)) != len(self.rows):
            raise ConfigError(f"{_join(prefix, 'rows')}: {list(self.rows)} lists a row twice; allowed: each "
                              f"of {', '.join(BASELINE_ROWS)} at most once")


@dataclass(frozen=True)
class Params(Section):
    """The whole of ``params.yaml``."""

    # The training seed of one run, not a params.yaml key: the training seeds
    # are evaluate.seeds, and pidt.runs.with_seed sets this per run (it seeds
    # the network's initialisation and the dropout keys).
    seed: int = internal(0, "the training seeds are evaluate.seeds (one run per seed)")
    data: Data = field(default_factory=Data)
    sim: Sim = field(default_factory=Sim)
    reward: Reward = field(default_factory=Reward)
    synth: Synth = field(default_factory=Synth)
    extract: Extract = field(default_factory=Extract)
    obs: Obs = field(default_factory=Obs)
    rollout: Rollout = field(default_factory=Rollout)
    model: Model = field(default_factory=Model)
    train: Train = field(default_factory=Train)
    policy: Policy = field(default_factory=Policy)
    adapt: Adapt = field(default_factory=Adapt)
    evaluate: Evaluate = field(default_factory=Evaluate)
    baselines: Baselines = field(default_factory=Baselines)

    def _validate(self, prefix: str) -> None:
        if self.model.max_timestep < self.sim.rollout_steps:
            raise ConfigError(
                f"{_join(prefix, 'model.max_timestep')}: {self.model.max_timestep} is less than "
                f"sim.rollout_steps {self.sim.rollout_steps} (the timestep embedding covers "
                f"0..max_timestep-1); allowed: max_timestep >= sim.rollout_steps")
        if self.adapt.oirl and self.adapt.explore_pool == "held_out" and not self.extract.explore_scenarios:
            raise ConfigError(f"{_join(prefix, 'adapt.explore_pool')}: held_out explores "
                              f"data/scenarios/explore, which extract.explore_scenarios 0 leaves empty; "
                              f"set it (e.g. 96) or explore_pool train")


# --------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate a parameter file (relative paths from the cwd)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    return from_dict(Params, {} if raw is None else raw)


def from_dict(cls: type, raw: Any, prefix: str = "") -> Any:
    """Build section ``cls`` from plain data; ``prefix`` is its dotted key."""
    if raw is None:
        # `section:` with every key commented out reads as null: all defaults.
        raw = {}
    if not isinstance(raw, Mapping):
        raise ConfigError(
            f"{prefix or '<top level>'}: expected a mapping of keys "
            f"({', '.join(_field_names(cls))}), got {_describe(raw)}"
        )
    known = _field_names(cls)
    internal_keys = {f.name: f.metadata["internal"] for f in dataclasses.fields(cls) if "internal" in f.metadata}
    for key in raw:
        if key in internal_keys:
            raise ConfigError(f"{_join(prefix, str(key))}: not a params.yaml key ({internal_keys[key]}); "
                              f"remove it")
        if key not in known:
            raise ConfigError(_unknown_key_message(_join(prefix, str(key)), str(key), known, prefix))
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if not f.init or "internal" in f.metadata:
            continue
        key = _join(prefix, f.name)
        if f.name in raw:
            kwargs[f.name] = _convert(hints[f.name], raw[f.name], key, f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key}: required key is missing")
    obj = cls(**kwargs)
    obj._validate(prefix)
    return obj


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    # Resolved once per class: annotations are strings under
    # `from __future__ import annotations`.
    return get_type_hints(cls)


def _field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init and "internal" not in f.metadata]


def _convert(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, key)
    if origin is Union or origin is types.UnionType:
        return _convert_union(tp, value, key, meta)
    if origin is Literal:
        choices = get_args(tp)
        # Compare types too: in Python True == 1, but YAML `true` is not `1`.
        if not any(type(value) is type(c) and value == c for c in choices):
            allowed = ", ".join(repr(c) for c in choices)
            raise ConfigError(f"{key}: {_describe(value)} is not allowed; allowed: one of {allowed}")
        return value
    if origin is tuple:
        return _convert_tuple(tp, value, key, meta)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected bool (true/false), got {_describe(value)}")
        return value
    if tp is int:
        # bool is a subclass of int; `true` for a count is almost surely a mistake.
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected int, got {_describe(value)}")
        _check_range(value, key, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected float, got {_describe(value)}")
        value = float(value)
        _check_range(value, key, meta)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected str, got {_describe(value)}")
        if meta.get("nonempty") and not value:
            raise ConfigError(f"{key}: must not be empty")
        return value
    # A schema bug, not a user error: fail loudly for the developer.
    raise TypeError(f"{key}: config field type {tp!r} is not supported by the loader")


def _convert_union(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    args = get_args(tp)
    if value is None and type(None) in args:
        return None
    options = [a for a in args if a is not type(None)]
    errors = []
    for option in options:
        try:
            return _convert(option, value, key, meta)
        except ConfigError as exc:
            errors.append(str(exc))
    if len(errors) == 1:
        raise ConfigError(errors[0] + (" or null" if type(None) in args else ""))
    raise ConfigError(f"{key}: {_describe(value)} matches none of the allowed types: " + "; ".join(errors))


def _convert_tuple(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> tuple:
    # YAML has lists, not tuples; tuples keep the frozen config immutable.
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{key}: expected a list, got {_describe(value)}")
    args = get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        item_types = [args[0]] * len(value)
    else:
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected a list of {len(args)} items, got {len(value)}")
        item_types = list(args)
    if meta.get("nonempty") and not value:
        raise ConfigError(f"{key}: must not be empty")
    return tuple(_convert(t, v, f"{key}[{i}]", {}) for i, (t, v) in enumerate(zip(item_types, value)))


def _check_range(value: float, key: str, meta: Mapping[str, Any]) -> None:
    if isinstance(value, float) and math.isnan(value):
        # NaN compares False with everything and would slip past any bound.
        raise ConfigError(f"{key}: NaN is not allowed")
    lo, hi = meta.get("min"), meta.get("max")
    gt, lt = meta.get("gt"), meta.get("lt")
    ok = (
        (lo is None or value >= lo)
        and (hi is None or value <= hi)
        and (gt is None or value > gt)
        and (lt is None or value < lt)
    )
    if not ok:
        raise ConfigError(f"{key}: {value!r} is out of range; allowed: {_range_text(meta)}")


def _range_text(meta: Mapping[str, Any]) -> str:
    parts = []
    if meta.get("gt") is not None:
        parts.append(f"{meta['gt']} < ")
    elif meta.get("min") is not None:
        parts.append(f"{meta['min']} <= ")
    parts.append("value")
    if meta.get("lt") is not None:
        parts.append(f" < {meta['lt']}")
    elif meta.get("max") is not None:
        parts.append(f" <= {meta['max']}")
    return "".join(parts)


def _unknown_key_message(dotted: str, key: str, known: list[str], prefix: str = "") -> str:
    where = prefix or "the top level"
    msg = f"{dotted}: unknown key"
    close = difflib.get_close_matches(key, known, n=1)
    msg += f"; did you mean '{close[0]}'?" if close else "."
    return msg + f" Known keys in {where}: {', '.join(known)}"


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _describe(value: Any) -> str:
    if value is None:
        return "null"
    return f"{type(value).__name__} {value!r}"
