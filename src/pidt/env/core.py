"""DrivingEnv: reset / step a batch of scenarios, the SDC driven by an agent.

Semantics are the closed-loop evaluation's (pidt.evaluate): reset replays
sim.init_steps of log, then each step moves the SDC by the agent's action
through the space's dynamics model and every other object by log playback
or IDM (pidt.sim.agents); an episode is sim.rollout_steps steps (80), with
no early termination.  Per step the env returns

  obs      the DT's observation of the new state (pidt.obs.observe)
  reward   the paper's reward for the step (pidt.rewards, the SDC's row,
           scored on the state the action reached)
  done     True on the episode's last step
  info     the SDC's overlap / off-road / log divergence at the new state

Everything is a pure function of immutable pytrees, vmapped over the batch;
`reset` and `step` are meant to be called inside jit (a training loop's
lax.scan over steps).  Per-scenario preparation (the road-edge table, the
observation's roadgraph candidates) is done once by `init_pool` for a whole
scenario set, after which `reset_from_pool` only gathers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from pidt import obs as O
from pidt import rewards as R
from pidt.env.spaces import ActionSpace
from pidt.obs_types import ObsConfig, Observation
from pidt.sim import agents
from pidt.sim import metrics as M
from pidt.sim.state import SimState, reset as sim_reset, step as sim_step


@struct.dataclass
class EnvState:
    sim: SimState  # leaves [B, ...]
    ctx: O.ObsContext  # [B, ...] the observation's per-scenario preselection
    others_mask: jnp.ndarray  # [B, O] bool: objects IDM drives (all False for playback)
    t: jnp.ndarray  # [B] int32 control steps taken


@struct.dataclass
class StepInfo:
    overlap: jnp.ndarray  # [B] bool: the SDC overlaps another object at the new state
    offroad: jnp.ndarray  # [B] bool
    log_divergence: jnp.ndarray  # [B] float32 m (0 where the log is invalid)


@dataclass(frozen=True)
class DrivingEnv:
    space: ActionSpace
    others: str  # "playback" | "idm"
    reward_cfg: Any  # pidt.config.Reward
    obs_cfg: ObsConfig
    num_candidates: int  # obs.roadgraph_candidates
    max_edge_points: int  # static road-edge table size (pidt.expert.edge_table_size)
    init_steps: int = 11
    num_steps: int = 80

    def __post_init__(self):
        if self.others not in ("playback", "idm"):
            raise ValueError(f"others {self.others!r}; allowed: playback, idm")

    # -- per scenario -------------------------------------------------------

    def _reset_one(self, scenario) -> tuple[EnvState, Observation]:
        sim = sim_reset(scenario, self.max_edge_points, self.init_steps)
        ctx = O.prepare(sim, self.obs_cfg, self.num_candidates)
        mask = (agents.idm_controlled_mask(sim) if self.others == "idm"
                else jnp.zeros_like(sim.object_metadata.is_sdc))
        # Nothing after reset reads the full roadgraph (off-road uses the
        # road-edge table, the observation its candidates): keep one point.
        sim = sim.replace(roadgraph_points=jax.tree.map(lambda a: a[:1], sim.roadgraph_points))
        state = EnvState(sim, ctx, mask, jnp.zeros((), jnp.int32))
        return state, O.observe(sim, ctx, self.obs_cfg)

    def _step_one(self, state: EnvState, action):
        sim = state.sim
        sdc = sim.object_metadata.is_sdc
        cur = sim.current
        per_object = jnp.broadcast_to(action, cur.x.shape + action.shape[-1:])
        update = self.space.dynamics.forward(cur, per_object, jnp.ones_like(sdc))
        controlled = sdc
        if self.others == "idm":
            idm = agents.idm_output(sim, state.others_mask)
            pick = lambda mine, theirs: jnp.where(sdc, mine, theirs)
            update = jax.tree.map(pick, update, idm.update)
            controlled = sdc | state.others_mask
        nxt = sim_step(sim, update, controlled)
        # The reward exactly as pidt.rewards.state_reward computes it, from
        # the SDC row's metrics, which also go out as info.
        m = M.object_metrics(nxt, nxt.sdc_index, R.REWARD_METRICS)
        reward = R.reward_from_metrics({k: M.MetricResult(v.value[None], v.valid[None]) for k, v in m.items()},
                                       self.reward_cfg, 0)
        info = StepInfo(overlap=m["overlap"].valid & (m["overlap"].value > 0),
                        offroad=m["offroad"].valid & (m["offroad"].value > 0),
                        log_divergence=jnp.where(m["log_divergence"].valid, m["log_divergence"].value, 0.0))
        new = EnvState(nxt, state.ctx, state.others_mask, state.t + 1)
        done = new.t >= self.num_steps
        return new, O.observe(nxt, state.ctx, self.obs_cfg), reward, done, info

    # -- batched --------------------------------------------------------------

    def reset(self, scenario) -> tuple[EnvState, Observation]:
        """Batched Scenario [B] -> (state, observation [B])."""
        return jax.vmap(self._reset_one)(scenario)

    def step(self, state: EnvState, action):
        """action [B, action_dim] (dynamics units) -> (state, obs, reward [B], done [B], info)."""
        return jax.vmap(self._step_one)(state, action)

    def init_pool(self, scenario) -> tuple[EnvState, Observation]:
        """Reset states of a whole scenario set [N] (jit-compiled), to gather
        batches from with `reset_from_pool`."""
        return jax.jit(self.reset)(scenario)

    @staticmethod
    def reset_from_pool(pool, index):
        """(state, obs) of scenarios `index` [B] of a pool from `init_pool`."""
        return jax.tree.map(lambda a: jnp.take(a, index, axis=0), pool)


def make_env(params, space: ActionSpace, others: str, roadgraph) -> DrivingEnv:
    """The env for `params` (sim, reward, obs sections); `roadgraph` (batched
    RoadgraphPoints of every scenario it will see) sizes the road-edge table."""
    from pidt.expert import edge_table_size

    return DrivingEnv(space=space, others=others, reward_cfg=params.reward, obs_cfg=O.obs_config(params.obs),
                      num_candidates=params.obs.roadgraph_candidates,
                      max_edge_points=edge_table_size(roadgraph), init_steps=params.sim.init_steps,
                      num_steps=params.sim.rollout_steps)
