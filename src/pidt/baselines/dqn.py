"""DQN and DQfD over the discrete bicycle actions (pidt.env.spaces).

DQN (Mnih et al.): Q(s, .) from the scene encoder, epsilon-greedy
rollouts, replay (flashbax), double-Q one-step targets (rlax.double_q_learning)
against a target network copied every `target_every` updates, Huber loss;
with n_step > 1 also the n-step double-Q return's TD loss, and with
one_step_weight 0 that one alone (Rainbow's multi-step target), which needs
the bootstrap passes of step n only: three forward passes an update, not five.

DQfD (Hester et al.): the same learner plus expert transitions kept in
their own replay for good (data/expert, actions mapped to the nearest bin):
a pre-training phase on expert batches only, then every batch mixes
`demo_ratio` expert windows with online ones; the loss adds an n-step
double-Q return (rlax.n_step_bootstrapped_returns) and, on expert samples
only, the large-margin classification loss

    J_E(Q) = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E),   l = margin if a != a_E else 0,

and L2 regularisation (AdamW weight decay).  Rewards enter the losses
multiplied by baselines.reward_scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import distrax
import jax
import jax.numpy as jnp
import optax
import rlax
from flax import nnx

from pidt.baselines.replay import n_step_target, transition_buffer, unpack_obs
from pidt.env.spaces import ActionSpace


@dataclass(frozen=True)
class QAct:
    """Epsilon-greedy action of a Q-network (the collect `act`)."""

    graphdef: Any
    space: ActionSpace

    def __call__(self, params, obs, key, epsilon):
        q = nnx.merge(self.graphdef, params)(obs)
        index = distrax.EpsilonGreedy(q, epsilon).sample(seed=key).astype(jnp.int32)
        return self.space.to_action(index), index, jnp.zeros(q.shape[0])


# ---------------------------------------------------------------------------
# Losses


def one_step_td(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector):
    """Double-Q one-step TD errors [B] (rlax.double_q_learning, batched)."""
    return jax.vmap(rlax.double_q_learning)(q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector)


def double_q_bootstrap(q_t_value, q_t_selector):
    """Q_target(s, argmax_a Q_online(s, a)) [B]."""
    return jnp.take_along_axis(q_t_value, jnp.argmax(q_t_selector, -1)[:, None], -1)[:, 0]


def taken(q, a):
    """Q(s, a) [B] of the actions taken (a gather per call: sharing one between the
    loss terms reorders their gradients' sum and changes DQfD's bits)."""
    return jnp.take_along_axis(q, a[:, None], -1)[:, 0]


def large_margin(q, a_expert, margin: float):
    """DQfD's supervised loss [B]: max_a [Q(s,a) + margin * (a != a_E)] - Q(s, a_E)."""
    a_onehot = jax.nn.one_hot(a_expert, q.shape[-1])
    q_e = jnp.sum(q * a_onehot, -1)
    return jnp.max(q + margin * (1.0 - a_onehot), -1) - q_e


@dataclass(frozen=True)
class QConfig:
    """The learner's settings (from baselines.dqn / baselines.dqfd)."""

    batch_size: int
    discount: float
    reward_scale: float
    target_every: int
    huber_delta: float = 1.0
    n_step: int = 1  # > 1: DQfD's n-step term
    n_step_weight: float = 0.0
    one_step_weight: float = 1.0  # 0 (with the n-step term): no one-step term, no step-1 bootstrap
    margin: float = 0.8
    margin_weight: float = 0.0  # > 0: DQfD's large-margin term on expert samples
    demo_ratio: float = 0.0  # share of each batch from the expert replay

    @property
    def window(self) -> int:
        return max(2, self.n_step + 1)

    @property
    def num_demo(self) -> int:
        return int(round(self.demo_ratio * self.batch_size)) if self.demo_ratio > 0 else 0


def q_loss(params, target_params, graphdef, windows, is_demo, online_weight, cfg: QConfig):
    """Loss and metrics of a batch of replay windows [M, window] (obs packed).

    is_demo [M]: expert samples (large-margin term); online_weight [M]: 0 masks
    samples (online ones while the online replay is still empty)."""
    net = lambda p: nnx.merge(graphdef, p)
    obs = windows["obs"]
    n = cfg.n_step
    at = lambda k: unpack_obs(jax.tree.map(lambda a: a[:, k], obs))
    one_step = cfg.one_step_weight > 0
    boot_k = (1,) if n == 1 else ((1, n) if one_step else (n,))
    boot_obs = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[at(k) for k in boot_k])
    q_sel = jax.lax.stop_gradient(net(params)(boot_obs))
    q_val = jax.lax.stop_gradient(net(target_params)(boot_obs))
    m = is_demo.shape[0]
    q0 = net(params)(at(0))
    a0 = windows["action"][:, 0]
    r = windows["reward"] * cfg.reward_scale
    done = windows["done"].astype(jnp.float32)
    w = online_weight
    wsum = jnp.maximum(w.sum(), 1.0)

    loss, metrics = 0.0, {"q": jnp.sum(w * taken(q0, a0)) / wsum}
    if one_step:
        td1 = one_step_td(q0, a0, r[:, 0], cfg.discount * (1.0 - done[:, 0]), q_val[:m], q_sel[:m])
        l1 = jnp.sum(w * rlax.huber_loss(td1, cfg.huber_delta)) / wsum
        loss = l1 if cfg.one_step_weight == 1.0 else cfg.one_step_weight * l1
        metrics["td_loss"] = l1
    if n > 1 and cfg.n_step_weight > 0:
        g = n_step_target(r[:, :n], done[:, :n], double_q_bootstrap(q_val[-m:], q_sel[-m:]), cfg.discount)
        tdn = jax.lax.stop_gradient(g) - taken(q0, a0)
        ln = jnp.sum(w * rlax.huber_loss(tdn, cfg.huber_delta)) / wsum
        loss = loss + cfg.n_step_weight * ln
        metrics["n_step_loss"] = ln
    if cfg.margin_weight > 0:
        wd = w * is_demo
        le = jnp.sum(wd * large_margin(q0, a0, cfg.margin)) / jnp.maximum(wd.sum(), 1.0)
        loss = loss + cfg.margin_weight * le
        metrics["margin_loss"] = le
    metrics["loss"] = loss
    return loss, metrics


# ---------------------------------------------------------------------------
# The learner: replay, updates, target network


def make_optimizer(lr: float, weight_decay: float = 0.0):
    return optax.chain(optax.clip_by_global_norm(10.0),
                       optax.adamw(lr, weight_decay=weight_decay) if weight_decay else optax.adam(lr))


def buffer_item(tr) -> dict:
    """What the replay keeps of Transitions [B, T] (or one step of them)."""
    return {"obs": tr.obs, "action": tr.action, "reward": tr.reward, "done": tr.done}


@dataclass(frozen=True)
class QLearner:
    graphdef: Any
    cfg: QConfig
    num_envs: int
    steps_per_episode: int
    capacity: int
    lr: float
    weight_decay: float = 0.0

    def buffer(self):
        m = self.cfg.batch_size - self.cfg.num_demo
        return transition_buffer(self.num_envs, self.steps_per_episode, self.capacity, m, self.cfg.window)

    def demo_buffer(self, num_transitions: int | None = None):
        """The expert replay: one row of every expert transition, episode after
        episode (sampling reads the length from the state, so any size samples)."""
        import flashbax as fbx

        num_transitions = max(num_transitions or 0, self.cfg.window)

        return fbx.make_trajectory_buffer(add_batch_size=1, sample_batch_size=max(self.cfg.num_demo, 1),
                                          sample_sequence_length=self.cfg.window, period=1,
                                          min_length_time_axis=self.cfg.window,
                                          max_length_time_axis=num_transitions)

    def init(self, params, example_step: dict) -> dict:
        tx = make_optimizer(self.lr, self.weight_decay)
        # The target starts as a copy (its own buffers: the learner donates its state).
        return {"params": params, "target": jax.tree.map(jnp.copy, params), "opt_state": tx.init(params),
                "buffer": self.buffer().init(example_step), "updates": jnp.zeros((), jnp.int32)}

    def add(self, state: dict, tr) -> dict:
        return dict(state, buffer=self.buffer().add(state["buffer"], buffer_item(tr)))

    def learn(self, state: dict, key, num_updates, demo_state=None, demo_only=False):
        """`num_updates` (traced) gradient steps; returns (state, mean metrics)."""
        cfg, tx, buf = self.cfg, make_optimizer(self.lr, self.weight_decay), self.buffer()
        n_demo = cfg.num_demo
        n_online = cfg.batch_size - n_demo

        def one(i, carry):
            st, sums = carry
            k_on, k_demo = jax.random.split(jax.random.fold_in(key, i))
            online = buf.sample(st["buffer"], k_on).experience
            online_w = jnp.full((n_online,), 0.0 if demo_only else 1.0)
            online_w = online_w * buf.can_sample(st["buffer"])
            parts, is_demo, w = [online], [jnp.zeros(n_online)], [online_w]
            if n_demo:
                demo = self.demo_buffer().sample(demo_state, k_demo).experience
                parts.append(jax.tree.map(lambda a: a[:n_demo], demo))
                is_demo.append(jnp.ones(n_demo))
                w.append(jnp.ones(n_demo))
            batch = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
            (_, metrics), grads = jax.value_and_grad(q_loss, has_aux=True)(
                st["params"], st["target"], self.graphdef, batch, jnp.concatenate(is_demo), jnp.concatenate(w), cfg)
            updates, opt_state = tx.update(grads, st["opt_state"], st["params"])
            params = optax.apply_updates(st["params"], updates)
            count = st["updates"] + 1
            target = optax.periodic_update(params, st["target"], count, cfg.target_every)
            st = dict(st, params=params, target=target, opt_state=opt_state, updates=count)
            return st, jax.tree.map(jnp.add, sums, metrics)

        _, zero = jax.eval_shape(lambda: q_loss(state["params"], state["target"], self.graphdef,
                                                self._example_batch(state),
                                                jnp.zeros(1), jnp.zeros(1), cfg))
        sums0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zero)
        state, sums = jax.lax.fori_loop(0, num_updates, one, (state, sums0))
        return state, jax.tree.map(lambda s: s / jnp.maximum(num_updates, 1), sums)

    def _example_batch(self, state):
        return jax.tree.map(lambda a: a[:1, :self.cfg.window], state["buffer"].experience)
