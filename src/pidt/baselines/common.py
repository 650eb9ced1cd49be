"""What every baseline family shares: rollouts in the env, expert data, stats.

`make_collect(env, act)` compiles one function that plays `num_envs`
scenarios for a whole episode (lax.scan over the 80 steps, the policy
inside) and returns the transitions [num_envs, steps, ...] with compact
observations (pidt.baselines.replay).  `act(params, obs, key, explore)`
picks the step's action; `explore` is a traced scalar (epsilon for DQN, 1/0
for stochastic / deterministic Gaussian policies), so training rollouts and
the greedy checks of the learning curves share one compiled function.
Compiled functions are cached per (env, network graph, act) in the process,
so the three seeds of a row, and rows with the same policy class, compile
once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pidt.baselines.replay import PackedObs, pack_obs
from pidt.env import DrivingEnv, StepInfo
from pidt.obs_types import Observation


@struct.dataclass
class Transitions:
    obs: PackedObs  # [B, T, ...] observation before the action
    action: jnp.ndarray  # [B, T] int32 (discrete) or [B, T, A] float32 (the stored form, see each family)
    reward: jnp.ndarray  # [B, T] float32
    done: jnp.ndarray  # [B, T] bool: the episode's last step
    logp: jnp.ndarray  # [B, T] float32 log-probability of the action (0 where not applicable)
    info: StepInfo  # [B, T]


_COLLECT: dict = {}


def make_collect(env: DrivingEnv, act: Callable, key_extra: Any = None) -> Callable:
    """jit(collect(params, pool, index [B], key, explore) -> Transitions [B, T]).

    act(params, obs [B], key, explore) -> (env action [B, A], stored action, logp [B])."""
    cache_key = (env, act, key_extra)
    if cache_key in _COLLECT:
        return _COLLECT[cache_key]

    def collect(params, pool, index, key, explore):
        state, obs = env.reset_from_pool(pool, index)

        def body(carry, k):
            state, obs = carry
            env_action, stored, logp = act(params, obs, k, explore)
            state, nxt, reward, done, info = env.step(state, env_action)
            return (state, nxt), Transitions(pack_obs(obs), stored, reward, done, logp, info)

        _, tr = jax.lax.scan(body, (state, obs), jax.random.split(key, env.num_steps))
        return jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), tr)

    fn = jax.jit(collect)
    _COLLECT[cache_key] = fn
    return fn


def episode_stats(tr: Transitions) -> dict:
    """Means over the batch's episodes: return (undiscounted sum of rewards),
    off-road / collision / failure (any step, as pidt.evaluate counts them, %),
    mean log divergence (m)."""
    off = tr.info.offroad.any(axis=1)
    col = tr.info.overlap.any(axis=1)
    f = lambda a: jnp.mean(a.astype(jnp.float32))
    return {"return": jnp.mean(tr.reward.sum(axis=1)), "offroad": 100 * f(off), "collision": 100 * f(col),
            "failure": 100 * f(off | col), "log_divergence": jnp.mean(tr.info.log_divergence)}


def sample_index(key, num_scenarios: int, num_envs: int):
    """Scenario indices [num_envs] of one rollout batch (distinct while the pool allows)."""
    return jax.random.choice(key, num_scenarios, (num_envs,), replace=num_envs > num_scenarios)


# ---------------------------------------------------------------------------
# Scenario pools and expert data


def load_scenarios(directory: Path, limit: int | None = None):
    """(ids, batched Scenario) of every scenario in an extract-stage directory."""
    from pidt.scenario_store import read_scenario_dir
    from pidt.womd.reader import stack_scenarios

    parsed = list(read_scenario_dir(directory))
    if limit is not None:
        parsed = parsed[:limit]
    if not parsed:
        raise SystemExit(f"baselines: {directory}: no scenarios")
    return [p.scenario_id for p in parsed], stack_scenarios([p.scenario for p in parsed])


@struct.dataclass
class ExpertData:
    """Every expert episode, packed, [E, S, ...] (S = 80 steps)."""

    obs: PackedObs
    action: jnp.ndarray  # [E, S, 2] bicycle action (accel, curvature) the expert took
    action_valid: jnp.ndarray  # [E, S] bool
    reward: jnp.ndarray  # [E, S]
    delta: jnp.ndarray  # [E, S, 3] the realised motion as a DeltaLocal action (dx, dy, dyaw)
    delta_valid: jnp.ndarray  # [E, S] bool
    future_xy: jnp.ndarray  # [E, S, F, 2] the episode's own future SDC positions (frame at t)
    future_mask: jnp.ndarray  # [E, S, F] bool

    @property
    def num_episodes(self) -> int:
        return self.reward.shape[0]

    @property
    def steps(self) -> int:
        return self.reward.shape[1]


def realised_delta(sdc_xy, sdc_yaw, sdc_valid):
    """DeltaLocal labels [S, 3] of an episode's SDC path (S+1 states)."""
    from pidt.sim.dynamics import DeltaLocal, Kinematics

    def kin(sl):
        z = jnp.zeros_like(sdc_yaw[sl])
        return Kinematics(sdc_xy[sl, 0], sdc_xy[sl, 1], sdc_yaw[sl], z, z, sdc_valid[sl])

    return DeltaLocal().inverse(kin(slice(0, -1)), kin(slice(1, None)))


def load_expert(expert_dir: Path) -> ExpertData:
    """Reads data/expert (stage rollout) into one packed, device-resident batch.

    Only the noise-free expert episodes (manifest "noise_copy" 0): the
    rollout stage's DART-style noisy copies (rollout.noise) execute perturbed
    actions, so their transitions, realised motion and future positions are
    not the expert's; the paper's baselines learn from the expert's own
    demonstrations."""
    import json

    from pidt import episodes

    expert_dir = Path(expert_dir)
    paths = sorted(expert_dir.glob("*.array_record"))
    if not paths:
        raise SystemExit(f"baselines: {expert_dir}: no episode shards (run stages/rollout.py first)")
    manifest = expert_dir / "manifest.json"
    copies = json.loads(manifest.read_text()).get("noise_copy") if manifest.exists() else None
    fields = Observation.__dataclass_fields__
    pack = jax.jit(pack_obs)
    delta = jax.jit(realised_delta)
    parts = []
    for i, (ep, _) in enumerate(episodes.iter_episodes(paths)):
        if copies is not None and i < len(copies) and copies[i] != 0:
            continue
        obs = pack(Observation(**{f: ep[f"obs.{f}"] for f in fields}))
        d, dv = delta(ep["sdc_xy"], ep["sdc_yaw"], ep["sdc_valid"])
        parts.append(ExpertData(obs=jax.tree.map(np.asarray, obs), action=ep["action"],
                                action_valid=ep["action_valid"], reward=ep["reward"], delta=np.asarray(d),
                                delta_valid=np.asarray(dv), future_xy=ep["future_xy"],
                                future_mask=ep["future_mask"]))
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *parts)


def sample_expert_steps(key, data: ExpertData, batch: int, valid):
    """(episode, step) indices [batch] drawn uniformly among entries where valid [E, S]."""
    flat = valid.reshape(-1)
    p = flat.astype(jnp.float32) / jnp.maximum(flat.sum(), 1)
    i = jax.random.choice(key, flat.shape[0], (batch,), p=p)
    return i // data.steps, i % data.steps


def take_steps(tree, ep, t):
    return jax.tree.map(lambda a: a[ep, t], tree)
