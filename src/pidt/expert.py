"""Expert rollouts (the first half of the paper's Algorithm 1).

The SDC follows its log through the inverse of the dynamics model, in closed
loop (each step inverts from the *simulated* state, so drift is not
corrected), the other objects replay their log or follow IDM.  One jit(vmap)
call turns a batch of scenarios into training episodes:

  obs        Observation [B, S, ...]  at each control step t = t0 .. t0+S-1
  action     [B, S, 2]  the bicycle action (accel, curvature) taken at t
  reward     [B, S]     r_t, scored on the state the action reached (t+1)
  rtg        [B, S]     g_t = sum of r_k for k >= t (hindsight relabeling)
  future_xy  [B, S, F, 2] the episode's own SDC positions at t+1..t+F in the frame
             at t (where the rollout went, not the log: pidt.obs.future_positions)

plus the SDC's simulated path and its per-state metrics for checking.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from pidt import obs as O
from pidt import rewards as R
from pidt.config import YieldLabels
from pidt.fieldmetrics.collision import at_fault_onsets
from pidt.fieldmetrics.ttc import ttc_over_time
from pidt.obs_types import ObsConfig
from pidt.sim import agents
from pidt.sim.dynamics import DT, BicycleModel, DeltaGlobal, kinematics_at
from pidt.sim.rollout import object_metrics_over_time, rollout
from pidt.sim.state import EDGE_CHUNK, count_road_edges, reset

EPISODE_METRICS = ("overlap", "offroad", "log_divergence", "kinematic_infeasibility")


NO_YIELD = YieldLabels().as_tuple()  # label_yield off (ttc_s, accel, moving_speed, before_fault_s, fault_zone)


def _yield_key(label_yield) -> tuple[float, ...]:
    """label_yield as floats; every inactive setting as NO_YIELD (one compiled program)."""
    ttc_s, accel, moving_speed, before_fault_s, fault_zone = (float(v) for v in label_yield)
    if ttc_s <= 0 and before_fault_s <= 0:
        return NO_YIELD
    return (ttc_s, accel, moving_speed, before_fault_s, fault_zone)


def others_actor(name: str):
    if name == "playback":
        return agents.log_playback_actor()
    if name == "idm":
        return agents.idm_actor()
    raise ValueError(f"rollout.others: unknown agent {name!r}; allowed: playback, idm")


def make_dynamics(name: str, dyn_params):
    if name == "bicycle":
        return BicycleModel(dt=dyn_params.dt, max_accel=dyn_params.max_accel, max_steering=dyn_params.max_steering)
    if name == "delta":
        return DeltaGlobal(dt=dyn_params.dt)
    raise ValueError(f"rollout.dynamics: unknown model {name!r}; allowed: bicycle, delta")


def edge_table_size(roadgraph) -> int:
    """Static road-edge table size for a batch: rounded up so that few shapes
    (and so few compilations) occur over a dataset."""
    n = max(1, count_road_edges(roadgraph))
    block = EDGE_CHUNK * 32
    return -(-n // block) * block


@dataclasses.dataclass(frozen=True)
class Noise:
    """DART-style perturbation of the tracking expert's data collection: the
    executed action tracks the log shifted sideways by eps_lat (m) and driven
    eps_speed (m/s) faster, with eps an AR(1) process per episode,
    eps_{t+1} = rho eps_t + sqrt(1 - rho^2) sigma n_t, so the states wander
    off the log as a drifting learner would, while every label stays the
    expert's action back toward the unshifted log at the state reached."""

    lateral: float = 0.0  # sigma, m
    speed: float = 0.0  # sigma, m/s
    correlation: float = 0.0  # rho per 0.1 s step
    # m/s; > 0: a faster-than-log speed offset is scaled by min(1, log speed
    # at t+1 / speed_fade), so it fades out where the log slows to a stop: a
    # sped-up copy settles dv * time_constant ahead of a standing log, where
    # every label is "stay" (the expert cannot reverse). Measured no gain
    # (docs/model.md, row f1); 0 = off, the default.
    speed_fade: float = 0.0

    @property
    def sigma(self):
        return jnp.array([self.lateral, self.speed], jnp.float32)


def _ar1_step(key, eps, rho: float, scale, sigma):
    """One step of eps_{t+1} = rho eps_t + sqrt(1 - rho^2) scale sigma n_t
    (stationary std scale x sigma; the products in the rollout stage's order,
    so its noisy copies keep their bits)."""
    key, sub = jax.random.split(key)
    return key, rho * eps + np.sqrt(1.0 - rho**2) * scale * sigma * jax.random.normal(sub, eps.shape)


def _noisy(actor_output, noise: Noise, key, scale):
    """Actor running actor_output(state, noise [O, 2]) with AR(1) noise on the SDC row."""
    rho = noise.correlation

    def init(state):
        return key, jnp.zeros((2,), jnp.float32)

    def step(state, carry):
        k, eps = carry
        k, eps = _ar1_step(k, eps, rho, scale, noise.sigma)
        per_object = jnp.where(agents.sdc_mask(state)[:, None], eps[None], 0.0)
        return actor_output(state, per_object), (k, eps)

    return agents.Actor(init, step)


def _perturbed_policy(actor: agents.Actor, dynamics, key, sigma, rho: float, scale) -> agents.Actor:
    """A policy actor (pidt.policy.policy_actor) whose SDC action gets an AR(1)
    Gaussian offset, eps_{t+1} = rho eps_t + sqrt(1 - rho^2) sigma n_t, before
    the bicycle's bounds; the policy's carry keeps the executed action as its
    previous action, as the episode records it."""
    bound = jnp.array([dynamics.max_accel, dynamics.max_steering], jnp.float32)

    def init(state):
        return actor.init(state), key, jnp.zeros((2,), jnp.float32)

    def step(state, carry):
        inner, k, eps = carry
        out, inner = actor.step(state, inner)
        k, eps = _ar1_step(k, eps, rho, scale, sigma)
        applied = jnp.clip(inner.prev_action + eps, -bound, bound)
        per_object = jnp.where(out.controlled[:, None], applied[None], 0.0)
        out = agents.dynamics_output(state, dynamics, per_object, out.action_valid, out.controlled)
        return out, (inner.replace(prev_action=applied), k, eps)

    return agents.Actor(init, step)


def episode_fn(*, dynamics, others: str, reward_cfg, obs_cfg: ObsConfig, num_candidates: int,
               init_steps: int, num_steps: int, future_steps: int, max_edge_points: int,
               actor_builder=None, expert: str = "log_inverse",
               tracking: agents.TrackingParams = agents.TrackingParams(), noise: Noise = Noise(),
               policy_labels: str = "policy", label_reference: str = "time", place_window: int = 30,
               explore_noise: tuple[float, float, float] = (0.0, 0.0, 0.0),
               label_yield: tuple[float, ...] = NO_YIELD):
    """A function (Scenario, policy_params, noise_key, noise_scale) -> episode
    dict for ONE scenario (vmap it).

    actor_builder(policy_params) -> Actor drives the SDC (exploration
    rollouts of the online loop); None = the expert through `dynamics`:
    "log_inverse" (the paper's inverse kinematics toward the log's next
    state) or "tracking" (agents.tracking_action: back toward the log).
    With noise_scale > 0 the tracking expert tracks a path perturbed by
    `noise` x noise_scale (keyed by noise_key, class Noise); the episode's
    "target" is always the unperturbed expert's action at each visited
    state, "action" what was executed (for noise-free experts the two are
    equal).  For policy episodes a noise_key switches on explore_noise
    (sigma accel, sigma curvature, AR(1) rho; adapt.explore_noise) x
    noise_scale on the policy's executed action (_perturbed_policy).  For policy
    episodes, policy_labels "policy" makes the target the policy's own action
    (the paper: the DT learns which actions earned which return); "expert"
    labels each visited state with the expert's action instead (DAgger).
    label_reference (tracking expert's labels): "time" tracks back toward the
    log's state at the same time; "place" toward the logged state nearest the
    visited position, within place_window steps (agents.place_reference).
    label_yield (ttc_s, accel, moving_speed, before_fault_s, fault_zone;
    config.YieldLabels): with ttc_s > 0 an expert label at a state whose
    constant-velocity time to collision with an object ahead is below ttc_s,
    and with before_fault_s > 0 one at most before_fault_s before a collision
    of this episode that the SDC is at fault for (fieldmetrics.collision),
    has its acceleration bounded by accel (policy episodes, and the expert's
    noisy copies: noise_scale > 0).
    """
    label_model = BicycleModel(max_accel=np.inf, max_steering=np.inf)
    bicycle = isinstance(dynamics, BicycleModel)
    if expert not in ("log_inverse", "tracking"):
        raise ValueError(f"rollout.expert: unknown expert {expert!r}; allowed: log_inverse, tracking")

    def expert_output(state, eps):
        if expert == "tracking":
            if eps is not None and noise.speed_fade > 0:
                nxt = kinematics_at(state.log_trajectory, jnp.minimum(state.timestep + 1, state.num_steps - 1))
                fade = jnp.clip(nxt.speed / noise.speed_fade, 0.0, 1.0)
                eps = eps.at[:, 1].set(jnp.where(eps[:, 1] > 0, eps[:, 1] * fade, eps[:, 1]))
            return agents.tracking_output(state, dynamics, tracking, offset=eps)
        return agents.expert_output(state, dynamics)

    def expert_labels(final, t_ctrl, sdc, yields=True):
        """The noise-free expert action at each visited state (from the finished rollout);
        with label_yield, bounded where the SDC is on a collision course (`yields`)."""
        now = jax.vmap(lambda t: kinematics_at(final.sim_trajectory, t))(t_ctrl)
        ref = jax.vmap(lambda t: kinematics_at(final.log_trajectory, t))(t_ctrl)
        nxt = jax.vmap(lambda t: kinematics_at(final.log_trajectory, t + 1))(t_ctrl)
        if expert == "tracking":
            if label_reference == "place":
                ref, nxt = agents.place_reference(final.log_trajectory, now, t_ctrl, place_window)
            action, valid = agents.tracking_action(now, ref, nxt, dynamics, tracking)
        else:
            action, valid = dynamics.inverse(now, nxt)
        action = action[:, sdc]
        ttc_s, accel, moving_speed, before_fault_s, fault_zone = label_yield
        if ttc_s > 0 or before_fault_s > 0:
            flagged = jnp.zeros(t_ctrl.shape, bool)
            if ttc_s > 0:
                flagged |= ttc_over_time(final.sim_trajectory, sdc, t_ctrl, moving_speed) < ttc_s
            if before_fault_s > 0:
                flagged |= before_fault(final.sim_trajectory, sdc, t_ctrl, before_fault_s, moving_speed, fault_zone)
            bounded = jnp.minimum(action[:, 0], accel)
            action = action.at[:, 0].set(jnp.where(yields & flagged, bounded, action[:, 0]))
        return action, valid[:, sdc]

    def run(scenario, policy_params=None, noise_key=None, noise_scale=0.0):
        state = reset(scenario, max_edge_points, init_steps)
        if actor_builder is not None:
            sdc_actor = actor_builder(policy_params)
            if noise_key is not None:
                if not bicycle:
                    raise ValueError("adapt.explore_noise: needs the bicycle dynamics (rollout.dynamics)")
                # the dynamics the policy itself applies its action through (DTPolicy.dynamics)
                sdc_actor = _perturbed_policy(sdc_actor, getattr(actor_builder, "dynamics", dynamics),
                                              jax.random.wrap_key_data(noise_key),
                                              jnp.asarray(explore_noise[:2], jnp.float32), explore_noise[2],
                                              noise_scale)
        elif noise_key is not None and bicycle and expert == "tracking":
            sdc_actor = _noisy(expert_output, noise, jax.random.wrap_key_data(noise_key), noise_scale)
        else:
            sdc_actor = agents.stateless(lambda s: expert_output(s, None))
        actor = agents.combine(sdc_actor, others_actor(others))
        # Only the SDC is scored, so metrics are rebuilt for its row alone
        # after the scan instead of for all 128 objects at every step.
        out = rollout(state, actor, num_steps, (), init_steps)
        final, sdc = out.final_state, state.sdc_index
        t_ctrl = out.timesteps[:-1]
        metrics = object_metrics_over_time(final, sdc, out.timesteps, EPISODE_METRICS, init_steps)
        rewards = R.reward_from_metrics(jax.tree_util.tree_map(lambda a: a[1:, None], metrics), reward_cfg, 0)
        if actor_builder is not None or bicycle:
            action, action_valid = out.action[:, sdc, :2], out.action_valid[:, sdc]
            if actor_builder is None or policy_labels == "expert":
                # The expert's clean copy keeps the log's labels: only drifted states yield.
                yields = True if actor_builder is not None else noise_key is not None and noise_scale > 0
                target, target_valid = expert_labels(final, t_ctrl, sdc, yields)
                action_valid = action_valid & target_valid
            else:
                target = action
        else:  # label the realized transitions with the (unclipped) bicycle inverse
            now = jax.vmap(lambda t: kinematics_at(final.sim_trajectory, t))(t_ctrl)
            nxt = jax.vmap(lambda t: kinematics_at(final.sim_trajectory, t + 1))(t_ctrl)
            action, action_valid = label_model.inverse(now, nxt)
            action, action_valid = action[:, sdc], action_valid[:, sdc]
            target = action
        ctx = O.prepare(state, obs_cfg, num_candidates)
        future_xy, future_mask = O.future_positions(final, t_ctrl, future_steps)
        sim = final.sim_trajectory
        ts = out.timesteps
        return {
            "obs": O.observe_rollout(final, ctx, t_ctrl, obs_cfg),
            "action": action.astype(jnp.float32),
            "target": target.astype(jnp.float32),
            "action_valid": action_valid,
            "reward": rewards,
            "rtg": R.returns_to_go(rewards, None, reward_cfg.discount),
            "timestep": (t_ctrl - t_ctrl[0]).astype(jnp.int32),
            "future_xy": future_xy.astype(jnp.float32),
            "future_mask": future_mask,
            "sdc_xy": jnp.stack([sim.x[sdc, ts], sim.y[sdc, ts]], -1),
            "sdc_yaw": sim.yaw[sdc, ts],
            "sdc_valid": sim.valid[sdc, ts],
            **{f"metric.{k}": v.value for k, v in metrics.items()},
            **{f"metric.{k}.valid": v.valid for k, v in metrics.items()},
        }

    return run


def before_fault(traj, sdc, t_ctrl, horizon_s: float, moving_speed: float, fault_zone: float):
    """[S] bool for control steps t_ctrl [S] (consecutive): an at-fault
    collision of row sdc starts at one of the states t+1 .. t+H the step
    leads to (H = horizon_s / the 0.1 s step), judged on the finished
    trajectory itself (config.YieldLabels.before_fault_s)."""
    states = jnp.concatenate([t_ctrl, t_ctrl[-1:] + 1])
    onset = at_fault_onsets(traj, sdc, states, moving_speed, fault_zone).any(-1)  # [S]: at state t_ctrl[k] + 1
    h = max(1, int(round(horizon_s / DT)))
    k = jnp.arange(t_ctrl.shape[0])
    window = (k[None, :] >= k[:, None]) & (k[None, :] < k[:, None] + h)  # [step, onset step]
    return (window & onset[None, :]).any(-1)


def noise_key(seed: int, scenario_id: str, copy: int) -> np.ndarray:
    """Key data [2] uint32 of one noisy copy: a function of (seed, scenario id,
    copy) only, so the data do not depend on batching or shard order."""
    word = zlib.crc32(f"{seed}:{scenario_id}:{copy}".encode())
    return np.asarray(jax.random.key_data(jax.random.key(word)), np.uint32)


@functools.lru_cache(maxsize=16)
def _compiled(key, noisy: bool):
    fn = episode_fn(**dict(key))
    if noisy:
        return jax.jit(jax.vmap(fn, in_axes=(0, None, 0, 0)))
    return jax.jit(jax.vmap(fn, in_axes=(0, None)))


def expert_episodes(batch_scenario, params, actor_builder=None, policy_params=None, others=None,
                    noise_keys=None, noise_scale=None, policy_labels: str = "policy",
                    explore_noise: tuple[float, float, float] = (0.0, 0.0, 0.0),
                    label_yield: tuple[float, ...] = NO_YIELD) -> dict:
    """Runs episodes for a batched Scenario [B]; returns numpy arrays [B, ...].

    Expert by default; with `actor_builder` (hashable, e.g. a
    pidt.closed_loop.DTPolicy) the SDC is driven by actor_builder(policy_params).
    noise_keys [B, 2] uint32 key data and noise_scale [B] switch on the
    expert's action noise (rollout.noise) per scenario, or with
    `actor_builder` the policy's (explore_noise: sigma accel, sigma
    curvature, AR(1) rho). label_yield (config.YieldLabels.as_tuple()): labels
    that yield (episode_fn).
    """
    ro, sim = params.rollout, params.sim
    key = (
        ("actor_builder", actor_builder),
        ("dynamics", make_dynamics(ro.dynamics, sim.dynamics)),
        ("others", ro.others if others is None else others),
        ("reward_cfg", params.reward),
        ("obs_cfg", O.obs_config(params.obs)),
        ("num_candidates", params.obs.roadgraph_candidates),
        ("init_steps", sim.init_steps),
        ("num_steps", sim.rollout_steps),
        ("future_steps", ro.future_steps),
        ("max_edge_points", edge_table_size(batch_scenario.roadgraph_points)),
        ("expert", ro.expert),
        ("tracking", agents.TrackingParams(ro.tracking.lookahead_s, ro.tracking.min_lookahead_m,
                                           ro.tracking.time_constant_s)),
        ("noise", Noise(ro.noise.lateral, ro.noise.speed, ro.noise.correlation, ro.noise.speed_fade)),
        ("policy_labels", policy_labels),
        ("label_reference", ro.tracking.label_reference),
        ("place_window", ro.tracking.place_window_steps),
        ("explore_noise", tuple(float(v) for v in explore_noise)),
        ("label_yield", _yield_key(label_yield)),
    )
    if noise_keys is None:
        out = _compiled(key, False)(batch_scenario, policy_params)
    else:
        out = _compiled(key, True)(batch_scenario, policy_params, jnp.asarray(noise_keys, jnp.uint32),
                                   jnp.asarray(noise_scale, jnp.float32))
    return jax.tree_util.tree_map(np.asarray, out)


def run_expert_dataset(scenario_dir, out_dir, params, per_shard: int = 64) -> dict:
    """Expert episodes for every scenario in `scenario_dir` -> shards in `out_dir`.

    Streams the scenarios in batches of rollout.batch_size (the last batch is
    padded by repeating its last scenario; the copies are dropped).
    Returns the manifest.
    """
    from pathlib import Path

    from tqdm import tqdm

    from pidt import episodes
    from pidt.scenario_store import read_scenario_dir, shard_paths
    from pidt.womd.reader import stack_scenarios

    shard_paths(scenario_dir)  # a clear error if extract has not run
    writer = episodes.ShardWriter(Path(out_dir), per_shard)
    ids, copies, g0 = [], [], []
    ret_stats = {"reward_sum": 0.0, "steps": 0, "offroad": 0.0, "overlap": 0.0}
    size = params.rollout.batch_size
    noise = params.rollout.noise
    noisy = noise.copies > 0
    bar = tqdm(desc="expert rollouts", unit="episode", disable=None)

    def flush(batch):
        n = len(batch)
        padded = batch + [batch[-1]] * (size - n)
        kw = {}
        if noisy:
            kw = dict(noise_keys=np.stack([noise_key(noise.seed, p.scenario_id, c) for p, c in padded]),
                      noise_scale=np.array([float(c > 0) for _, c in padded], np.float32))
        out = expert_episodes(stack_scenarios([p.scenario for p, _ in padded]), params,
                              label_yield=noise.yield_labels.as_tuple(), **kw)
        for (parsed, c), ep in zip(batch, episodes.split_batch(out, n)):
            writer.write(episodes.encode_episode(ep, parsed.scenario_id, "expert" if c == 0 else "expert_noisy"))
            ids.append(parsed.scenario_id)
            copies.append(c)
            g0.append(float(ep["rtg"][0]))
            ret_stats["reward_sum"] += float(ep["reward"].sum())
            ret_stats["steps"] += int(ep["reward"].shape[0])
            ret_stats["offroad"] += float(ep["metric.offroad"][1:].sum())
            ret_stats["overlap"] += float(ep["metric.overlap"][1:].sum())
        bar.update(n)

    batch = []
    try:
        for parsed in read_scenario_dir(scenario_dir):
            for c in range(noise.copies + 1):
                batch.append((parsed, c))
                if len(batch) == size:
                    flush(batch)
                    batch = []
        if batch:
            flush(batch)
    finally:
        writer.close()
        bar.close()
    steps = max(ret_stats["steps"], 1)
    return {
        "num_episodes": len(ids),
        "scenario_ids": ids,
        "noise_copy": copies,  # 0: the noise-free expert episode, k > 0: the k-th noisy copy
        "shards": [p.name for p in writer.paths],
        "return_to_go_0": {"mean": float(np.mean(g0)) if g0 else 0.0, "min": min(g0, default=0.0),
                           "max": max(g0, default=0.0), "per_episode": g0},
        "sdc_offroad_step_rate": ret_stats["offroad"] / steps,
        "sdc_overlap_step_rate": ret_stats["overlap"] / steps,
        "mean_reward_per_step": ret_stats["reward_sum"] / steps,
        "rollout": params.rollout.as_dict(),
        "record_layout": {"kind": episodes.EPISODE_KIND, "version": episodes.EPISODE_VERSION},
    }
