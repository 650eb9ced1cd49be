"""Replay buffers of the online loop (paper Alg. 1 and Sec. IV-C).

- TransitionBuffer (D_trans): episodes as rolled out, without returns, until
  it holds `capacity` transitions; then hindsight return relabeling turns
  them into (s, a, g) trajectories for D_traj and it is cleared.
- TrajectoryBuffer (D_traj): relabeled episodes, first in first out, of at
  most `capacity` episodes; windows are sampled uniformly over every
  (episode, end step).
- PriorityBuffer (the two HES buffers): a fixed number of windows with the
  highest priority — "high value in, low value out": offering a window with
  a higher priority than the buffer's lowest evicts that lowest one.
  D_single ranks windows by their largest single-step action loss L_a,
  D_overall by the window's summed action loss L_ma.  Sampling is
  proportional to priority.

Episodes are referred to by an integer uid; all buffers are host-side numpy
and serialise to plain JSON-able dicts for resuming.
"""

from __future__ import annotations

import jax
import numpy as np

from pidt import rewards

# Called once per episode the loop takes in (hundreds per stage-two run): jitted,
# so the scan is traced once per discount, not on every call (~50 ms each eager).
_returns_to_go = jax.jit(rewards.returns_to_go, static_argnames="discount")


class TransitionBuffer:
    def __init__(self, capacity: int):
        self.capacity = capacity
        self.uids: list[int] = []
        self.steps = 0

    def add(self, uid: int, num_steps: int) -> None:
        self.uids.append(uid)
        self.steps += num_steps

    @property
    def full(self) -> bool:
        return self.steps >= self.capacity

    def drain(self) -> list[int]:
        out, self.uids, self.steps = self.uids, [], 0
        return out

    def state(self) -> dict:
        return {"uids": list(self.uids), "steps": self.steps}

    def load(self, s: dict) -> None:
        self.uids, self.steps = list(s["uids"]), int(s["steps"])


def relabel(episode: dict, discount: float, conditioned_on: float | None = None) -> dict:
    """Return relabeling of one episode (flat dict).  By default hindsight:
    g_t = sum_{k>=t} discount^(k-t) r_k (reward.discount; no default, so a
    caller cannot silently drop the run's discount).  With `conditioned_on`
    (the target the episode's driver started from) g_t is instead the
    return-to-go that driver was fed (conditioned_rtg)."""
    out = dict(episode)
    mask = np.asarray(episode["action_valid"])
    reward = np.asarray(episode["reward"])
    if conditioned_on is None:
        out["rtg"] = np.asarray(_returns_to_go(reward[None], mask[None],
                                               discount=float(discount)))[0].astype(np.float32)
    else:
        out["rtg"] = conditioned_rtg(reward, mask, float(conditioned_on), float(discount))
    return out


def conditioned_rtg(reward: np.ndarray, valid: np.ndarray, target: float, discount: float) -> np.ndarray:
    """The return-to-go a closed-loop DT (pidt.policy) is fed at each step of
    its own episode: g_0 = target, g_t = (g_{t-1} - r_{t-1}) / discount, i.e.
    g_t = discount^-t (target - sum_{k<t} discount^k r_k).  reward, valid: [S]
    (r_t scored on the state step t reached); returns [S] float32.

    Why: a DAgger label (the expert's action at a state the policy reached)
    did not earn the policy's hindsight return, and that return (low where
    the policy drifted) is not what the policy reads there at test time (the
    target minus what it has earned, high where it drifted): labelled with
    the fed value, the corrections are learned under the conditioning they
    are needed under."""
    r = np.where(valid, reward, 0.0).astype(np.float64)
    w = float(discount) ** np.arange(r.shape[-1], dtype=np.float64)
    earned = np.concatenate([np.zeros(1), np.cumsum(w * r)[:-1]])
    return ((float(target) - earned) / w).astype(np.float32)


class TrajectoryBuffer:
    def __init__(self, capacity: int):
        self.capacity = capacity
        self.uids: list[int] = []

    def extend(self, uids) -> list[int]:
        """Adds episodes; returns the uids evicted (oldest first)."""
        self.uids.extend(uids)
        evicted = self.uids[:max(0, len(self.uids) - self.capacity)]
        self.uids = self.uids[len(evicted):]
        return evicted

    def sample_windows(self, rng: np.random.Generator, n: int, steps: int) -> np.ndarray:
        """n (uid, end step) pairs, uniform over every window in the buffer: [n, 2]."""
        flat = rng.integers(0, len(self.uids) * steps, n)
        return np.stack([np.asarray(self.uids)[flat // steps], flat % steps], -1)

    def all_windows(self, steps: int) -> np.ndarray:
        u = np.repeat(np.asarray(self.uids, np.int64), steps)
        return np.stack([u, np.tile(np.arange(steps), len(self.uids))], -1)

    def state(self) -> dict:
        return {"uids": list(self.uids)}

    def load(self, s: dict) -> None:
        self.uids = list(s["uids"])


class PriorityBuffer:
    def __init__(self, capacity: int):
        self.capacity = capacity
        self.keys = np.zeros((0, 2), np.int64)  # (uid, end step)
        self.priority = np.zeros((0,), np.float64)

    def __len__(self) -> int:
        return len(self.priority)

    def offer(self, keys: np.ndarray, priority: np.ndarray) -> None:
        """High value in, low value out: keep the `capacity` highest priorities
        among the current and offered windows (an offered window already in
        the buffer replaces its old priority).  Ties: the lower key stays,
        so the result does not depend on the order of the offer."""
        keys = np.asarray(keys, np.int64).reshape(-1, 2)
        priority = np.asarray(priority, np.float64).reshape(-1)
        if len(self.keys):
            offered = {tuple(k) for k in keys.tolist()}
            keep = np.array([tuple(k) not in offered for k in self.keys.tolist()], bool)
            keys = np.concatenate([self.keys[keep], keys])
            priority = np.concatenate([self.priority[keep], priority])
        order = np.lexsort((keys[:, 1], keys[:, 0], -priority))[: self.capacity]
        self.keys, self.priority = keys[order], priority[order]

    def drop_episodes(self, uids) -> None:
        if len(self.keys) and len(uids):
            keep = ~np.isin(self.keys[:, 0], np.asarray(list(uids)))
            self.keys, self.priority = self.keys[keep], self.priority[keep]

    def set_priorities(self, priority: np.ndarray) -> None:
        """New priorities for the current windows (recomputed by the current
        model), re-sorted highest first."""
        priority = np.asarray(priority, np.float64)
        order = np.lexsort((self.keys[:, 1], self.keys[:, 0], -priority))
        self.keys, self.priority = self.keys[order], priority[order]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        p = np.maximum(self.priority, 0.0) + 1e-8
        idx = rng.choice(len(p), size=n, p=p / p.sum())
        return self.keys[idx]

    def state(self) -> dict:
        return {"keys": self.keys.tolist(), "priority": self.priority.tolist()}

    def load(self, s: dict) -> None:
        self.keys = np.asarray(s["keys"], np.int64).reshape(-1, 2)
        self.priority = np.asarray(s["priority"], np.float64)


def window_priorities(step_loss: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L_a: largest single-step loss, L_ma: summed loss) per window, from
    per-step action losses [W, C] over the real steps."""
    l = np.where(mask, step_loss, 0.0)
    return l.max(-1), l.sum(-1)
