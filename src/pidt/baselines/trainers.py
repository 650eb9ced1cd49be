"""One trainer per family, all with the same shape for the run loop (pidt.baselines.run):

    trainer.init() -> state                       a pytree of arrays (checkpointed)
    trainer.iteration(state, i) -> state, metrics one rollout batch + its updates (BC: a block of steps)
    trainer.greedy(state, i) -> metrics | None    greedy closed loop on fixed training scenarios
    trainer.policy_params(state) -> params        the EncoderHead weights the evaluation runs
    trainer.env_steps(i)                          env steps after iteration i (the curves' x)

Everything of iteration i is a pure function of (state, fold_in(seed, i)),
so a run resumed from a checkpoint ends where an uninterrupted one does.
Compiled functions are cached per learner / env (hashable frozen
dataclasses), so seeds and rows that share a network compile once.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

from pidt.baselines import bc as BC
from pidt.baselines.common import episode_stats, load_expert, load_scenarios, make_collect, sample_index
from pidt.baselines.dqn import QAct, QConfig, QLearner
from pidt.baselines.gaussian import GaussianAct
from pidt.baselines.nets import ActorCritic, EncoderHead, SoftActorCritic, TwinQ, ValueHead
from pidt.baselines.policy import BaselinePolicy
from pidt.baselines.ppo import PPOLearner
from pidt.baselines.replay import pack_obs
from pidt.baselines.rows import Row
from pidt.baselines.sac import SACLearner
from pidt.env import DrivingEnv, make_env, make_space
from pidt.obs import obs_config
from pidt.obs_types import zeros_observation
from pidt.sim import agents

BC_BLOCK = 25  # supervised steps per logged iteration


class Context:
    """What the rows of one stage run share: the training scenarios' reset
    pools (one per kind of other agents), the expert data, compiled envs."""

    def __init__(self, params, scenario_dir: Path, expert_dir: Path):
        self.params = params
        self.scenario_dir, self.expert_dir = Path(scenario_dir), Path(expert_dir)
        self._scenarios = None
        self._pools: dict = {}
        self._expert = None

    @property
    def scenarios(self):
        if self._scenarios is None:
            self._scenarios = load_scenarios(self.scenario_dir)[1]
        return self._scenarios

    @property
    def num_scenarios(self) -> int:
        return self.scenarios.log_trajectory.x.shape[0]

    def space(self, name: str):
        return make_space(name, self.params.sim.dynamics, self.params.baselines.bins)

    def env(self, space_name: str, others: str) -> DrivingEnv:
        return make_env(self.params, self.space(space_name), others, self.scenarios.roadgraph_points)

    def pool(self, env: DrivingEnv):
        """The reset states of every training scenario for `env`: computed once
        (they depend on neither the action space nor, but for the IDM mask,
        the other agents)."""
        key = (env.others, env.max_edge_points)
        if key not in self._pools:
            base_key = ("playback", env.max_edge_points)
            if base_key not in self._pools:
                self._pools[base_key] = dataclasses.replace(env, others="playback").init_pool(self.scenarios)
            state, obs = self._pools[base_key]
            if env.others == "idm":
                state = state.replace(others_mask=jax.jit(jax.vmap(agents.idm_controlled_mask))(state.sim))
            self._pools[key] = (state, obs)
        return self._pools[key]

    @property
    def expert(self):
        if self._expert is None:
            self._expert = load_expert(self.expert_dir)
        return self._expert


_JIT: dict = {}


def _jit(owner, name: str, fn, **kw):
    key = (owner, name)
    if key not in _JIT:
        _JIT[key] = jax.jit(fn, **kw)
    return _JIT[key]


def encoder_head(params, out_dim: int, seed: int) -> EncoderHead:
    s = params.model.shape
    return EncoderHead(s.width, s.point_width, params.baselines.hidden, out_dim, obs_config(params.obs),
                       position_encoding=params.model.position_encoding,
                       position_scale=params.model.position_scale, rngs=nnx.Rngs(seed))


def policy_out_dim(row: Row, params) -> int:
    space = make_space(row.space, params.sim.dynamics, params.baselines.bins)
    if row.family in ("dqn", "dqfd"):
        return space.num_actions
    if row.family in ("ppo", "sac"):
        return 2 * space.action_dim
    return BC.out_dim(row.name, space, params.baselines.bc.horizon)


def policy_builder(row: Row, params, seed: int = 0):
    """(BaselinePolicy, like-params) of the row's evaluated network."""
    net = encoder_head(params, policy_out_dim(row, params), seed)
    graphdef, state = nnx.split(net)
    space = make_space(row.space, params.sim.dynamics, params.baselines.bins)
    return (BaselinePolicy(graphdef, row.kind, space, obs_config(params.obs), params.obs.roadgraph_candidates),
            nnx.to_pure_dict(state))


def _example_step(obs_cfg, action):
    return {"obs": pack_obs(zeros_observation(obs_cfg)), "action": action,
            "reward": jnp.zeros((), jnp.float32), "done": jnp.zeros((), bool)}


@dataclass
class RLTrainer:
    """Shared by the env-driven families: rollouts, greedy checks, env steps."""

    row: Row
    params: object
    ctx: Context
    seed: int

    def __post_init__(self):
        b = self.params.baselines
        self.env = self.ctx.env(self.row.space, self.row.others)
        self.space = self.env.space
        self.pool = self.ctx.pool(self.env)
        self.num_envs = b.num_envs
        self.key = jax.random.key(self.seed)
        self.greedy_index = jnp.arange(min(b.greedy_envs, self.ctx.num_scenarios))
        self.setup()

    def env_steps(self, i: int) -> int:
        return (i + 1) * self.num_envs * self.env.num_steps

    def keys(self, i: int, n: int = 3):
        return jax.random.split(jax.random.fold_in(self.key, i), n)

    def rollout(self, params, i: int, explore):
        k_idx, k_col, _ = self.keys(i)
        idx = sample_index(k_idx, self.ctx.num_scenarios, self.num_envs)
        return self.collect(params, self.pool, idx, k_col, jnp.asarray(explore, jnp.float32))

    def greedy(self, state, i: int) -> dict:
        idx = self.greedy_index
        tr = self.collect(self.policy_params(state), self.pool, idx, jax.random.fold_in(jax.random.fold_in(self.key, 2**31 - 1), i),
                     jnp.zeros((), jnp.float32))
        return episode_stats(tr)


class QTrainer(RLTrainer):
    """DQN (row family dqn) and DQfD (dqfd)."""

    def setup(self):
        p, b = self.params, self.params.baselines
        self.cfg_section = b.dqfd if self.row.family == "dqfd" else b.dqn
        c = self.cfg_section
        self.iterations = c.iterations_idm if self.row.others == "idm" else c.iterations
        dqfd = self.row.family == "dqfd"
        cfg = QConfig(batch_size=c.batch_size, discount=c.discount, reward_scale=b.reward_scale,
                      target_every=c.target_every,
                      n_step=c.n_step, n_step_weight=c.n_step_weight, one_step_weight=c.one_step_weight,
                      margin=c.margin if dqfd else 0.8, margin_weight=c.margin_weight if dqfd else 0.0,
                      demo_ratio=c.demo_ratio if dqfd else 0.0)
        net = encoder_head(p, self.space.num_actions, self.seed)
        self.graphdef, params0 = nnx.split(net)
        self.params0 = nnx.to_pure_dict(params0)
        self.learner = QLearner(self.graphdef, cfg, self.num_envs, self.env.num_steps, c.replay_capacity, c.lr,
                                c.weight_decay if dqfd else 0.0)
        self.act = QAct(self.graphdef, self.space)
        self.collect = make_collect(self.env, self.act)
        self._add = _jit(self.learner, "add", self.learner.add, donate_argnums=0)
        self._learn = _jit(self.learner, "learn", self.learner.learn, donate_argnums=0,
                           static_argnames=("demo_only",))
        self.demo = self._demo_state() if dqfd else None

    def _demo_state(self):
        data = self.ctx.expert
        e, s = data.num_episodes, data.steps
        item = {"obs": data.obs, "action": self.space.to_index(data.action), "reward": data.reward,
                "done": jnp.broadcast_to(jnp.arange(s) == s - 1, (e, s))}
        flat = jax.tree.map(lambda a: a.reshape((1, e * s) + a.shape[2:]), item)
        buf = self.learner.demo_buffer(e * s)
        return buf.add(buf.init(jax.tree.map(lambda a: a[0, 0], flat)), flat)

    def init(self):
        ex = _example_step(self.env.obs_cfg, jnp.zeros((), jnp.int32))
        return self.learner.init(self.params0, ex)

    def epsilon(self, i: int) -> float:
        c = self.cfg_section
        total = self.iterations * self.num_envs * self.env.num_steps
        frac = min(1.0, (i * self.num_envs * self.env.num_steps) / max(c.epsilon_fraction * total, 1.0))
        return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

    def iteration(self, state, i: int):
        c = self.cfg_section
        pre = {}
        if i == 0 and self.row.family == "dqfd" and c.pretrain_updates:
            state, pre = self._learn(state, self.keys(i, 4)[3], c.pretrain_updates, self.demo, demo_only=True)
            pre = {f"pretrain/{k}": v for k, v in pre.items()}
        eps = self.epsilon(i)
        tr = self.rollout(state["params"], i, eps)
        state = self._add(state, tr)
        state, m = self._learn(state, self.keys(i)[2], c.updates_per_iteration, self.demo)
        return state, {**episode_stats(tr), **m, **pre, "epsilon": eps}

    def policy_params(self, state):
        return state["params"]


class PPOTrainer(RLTrainer):
    def setup(self):
        p, b, c = self.params, self.params.baselines, self.params.baselines.ppo
        self.iterations = c.iterations
        policy = encoder_head(p, 2 * self.space.action_dim, self.seed)
        ac = ActorCritic(policy, ValueHead(p.model.shape.width, b.hidden, rngs=nnx.Rngs(self.seed + 10_000)))
        graphdef, params0 = nnx.split(ac)
        self.params0 = nnx.to_pure_dict(params0)
        self.learner = PPOLearner(graphdef, c.lr, c.discount, c.gae_lambda, c.clip, c.value_weight,
                                  c.entropy_weight, c.epochs, c.minibatch_size, b.reward_scale)
        self.act = GaussianAct(nnx.split(policy)[0], self.space)
        self.collect = make_collect(self.env, self.act)
        self._learn = _jit(self.learner, "learn", self.learner.learn, donate_argnums=0)

    def init(self):
        return self.learner.init(self.params0)

    def iteration(self, state, i: int):
        tr = self.rollout(state["params"]["policy"], i, 1.0)
        state, m = self._learn(state, tr, self.keys(i)[2])
        return state, {**episode_stats(tr), **m}

    def policy_params(self, state):
        return state["params"]["policy"]


class SACTrainer(RLTrainer):
    """SAC (row sac) and BC-SAC (bc_sac: the BC term on expert transitions)."""

    def setup(self):
        p, b, c = self.params, self.params.baselines, self.params.baselines.sac
        self.iterations = c.iterations
        a = self.space.action_dim
        policy = encoder_head(p, 2 * a, self.seed)
        net = SoftActorCritic(policy, TwinQ(p.model.shape.width, b.hidden, a, rngs=nnx.Rngs(self.seed + 10_000)))
        graphdef, params0 = nnx.split(net)
        self.params0 = nnx.to_pure_dict(params0)
        with_bc = self.row.name == "bc_sac"
        self.learner = SACLearner(
            graphdef, self.num_envs, self.env.num_steps, c.replay_capacity, c.batch_size, c.lr, c.alpha_lr,
            c.discount, c.tau, c.init_temperature,
            float(-a if c.target_entropy is None else c.target_entropy), b.reward_scale,
            bc_weight=c.bc_weight if with_bc else 0.0, bc_batch_size=c.bc_batch_size if with_bc else 0,
            bound=(p.sim.dynamics.max_accel, p.sim.dynamics.max_steering))
        self.act = GaussianAct(nnx.split(policy)[0], self.space)
        self.collect = make_collect(self.env, self.act)
        self._add = _jit(self.learner, "add", self.learner.add, donate_argnums=0)
        self._learn = _jit(self.learner, "learn", self.learner.learn, donate_argnums=0)
        self.expert = None
        if with_bc:
            data = self.ctx.expert
            self.expert = (data, data.action_valid)

    def init(self):
        ex = _example_step(self.env.obs_cfg, jnp.zeros((self.space.action_dim,), jnp.float32))
        return self.learner.init(self.params0, ex)

    def iteration(self, state, i: int):
        tr = self.rollout(state["params"]["policy"], i, 1.0)
        state = self._add(state, tr)
        state, m = self._learn(state, self.keys(i)[2], self.params.baselines.sac.updates_per_iteration, self.expert)
        return state, {**episode_stats(tr), **m}

    def policy_params(self, state):
        return state["params"]["policy"]


@dataclass
class BCTrainer:
    """BC Delta, BC Delta (discrete), Wayformer-style: blocks of BC_BLOCK steps."""

    row: Row
    params: object
    ctx: Context
    seed: int

    def __post_init__(self):
        p, c = self.params, self.params.baselines.bc
        self.space = self.ctx.space(self.row.space)
        net = encoder_head(p, BC.out_dim(self.row.name, self.space, c.horizon), self.seed)
        graphdef, params0 = nnx.split(net)
        self.params0 = nnx.to_pure_dict(params0)
        self.learner = BC.BCLearner(graphdef, self.row.name, self.space, c.horizon, c.batch_size, c.lr, c.steps)
        self.iterations = math.ceil(c.steps / BC_BLOCK)
        self.key = jax.random.key(self.seed)
        self.data = self.ctx.expert
        self.valid = BC.valid_steps(self.row.name, self.data, c.horizon)
        self._learn = _jit(self.learner, "learn", self.learner.learn, donate_argnums=0)

    def env_steps(self, i: int) -> int:
        return 0

    def steps(self, i: int) -> int:
        return min((i + 1) * BC_BLOCK, self.params.baselines.bc.steps)

    def init(self):
        return self.learner.init(self.params0)

    def iteration(self, state, i: int):
        n = self.steps(i) - i * BC_BLOCK
        return self._learn(state, self.data, self.valid, jax.random.fold_in(self.key, i), n)

    def greedy(self, state, i: int):
        return None

    def policy_params(self, state):
        return state["params"]


def make_trainer(row: Row, params, ctx: Context, seed: int):
    cls = {"bc": BCTrainer, "dqn": QTrainer, "dqfd": QTrainer, "ppo": PPOTrainer, "sac": SACTrainer}[row.family]
    return cls(row, params, ctx, seed)
