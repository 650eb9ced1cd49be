"""Context windows over episode shards, on grain.

A window is C consecutive control steps of one episode ending at step k
(k = 0 .. S-1, so every step is the last step of exactly one window);
windows near the episode start are left-padded with masked steps, as the
policy's context is at the start of a closed-loop run.  The index space is
every (episode, k) pair; grain's MapDataset shuffles it per epoch with the
seed, so batch `i` is a pure function of (data, seed, i): training can resume
at any step and see exactly the batches an uninterrupted run would.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Sequence
from pathlib import Path

import grain
import numpy as np

from pidt import episodes, records
from pidt.obs_types import Observation, Window


class EpisodeSource:
    """Random access to the episodes of array_record shards (flat dicts),
    with a small LRU cache: windows of one episode share one decode."""

    def __init__(self, paths: Sequence[str | Path], cache_size: int = 256):
        if not paths:
            raise FileNotFoundError("no episode shards given (run stages/rollout.py first)")
        self._paths = [str(p) for p in paths]
        # Open each shard once here: a damaged one is named (grain's own
        # error does not say which of the paths it was).
        counts = []
        for p in self._paths:
            reader, n = records.open_reader(p)
            counts.append(n)
            reader.close()
        self._starts = np.cumsum([0] + counts)
        self._source = grain.sources.ArrayRecordDataSource(self._paths)
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, i: int) -> dict:
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
        arrays, _ = episodes.decode_episode(self._read(i), self._where(i))
        with self._lock:
            self._cache[i] = arrays
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return arrays

    def clear(self) -> None:
        """Drops the decoded episodes (a loader's close: the next run's cache
        must not grow beside this one's)."""
        with self._lock:
            self._cache.clear()

    def _where(self, i: int) -> str:
        shard = int(np.searchsorted(self._starts, i, side="right")) - 1
        return f"{self._paths[shard]}: record {i - int(self._starts[shard])}"

    def _read(self, i: int) -> bytes:
        try:
            return self._source[i]
        except RuntimeError as exc:  # a checksum mismatch in the record's chunk
            raise records.ShardError(f"{self._where(i)}: {records.error_reason(exc)} ({records.REWRITE_HINT})") from exc

    def __getstate__(self):  # worker processes re-open the shards
        return {"paths": self._paths, "cache_size": self._cache_size}

    def __setstate__(self, state):
        self.__init__(state["paths"], state["cache_size"])


def make_window(ep: dict, end: int, context: int, horizon: int) -> dict:
    """The window of `context` steps ending at step `end` of episode `ep` (flat dict)."""
    start = end - context + 1
    pad = max(0, -start)
    real = np.arange(context) >= pad

    def take(a, fill=0):
        # A view of the steps (the batch stacks it into a copy); masked
        # steps before the episode start are `fill`, in a's own dtype.
        steps = a[max(start, 0):end + 1]
        if not pad:
            return steps
        return np.concatenate([np.full((pad,) + a.shape[1:], fill, a.dtype), steps])

    win = {f"obs.{f}": take(ep[f"obs.{f}"]) for f in episodes.OBS_FIELDS}
    win.update(
        action=take(ep["action"]).astype(np.float32),
        target=take(ep["target"]).astype(np.float32),
        rtg=take(ep["rtg"]).astype(np.float32),
        reward=take(ep["reward"]).astype(np.float32),
        timestep=take(ep["timestep"]).astype(np.int32),
        mask=take(ep["action_valid"]) & real,
        future_xy=take(ep["future_xy"][:, :horizon]).astype(np.float32),
        future_mask=take(ep["future_mask"][:, :horizon]),
    )
    return win


class ShuffleObstacleOrder(grain.transforms.RandomMap):
    """Permutes the obstacle slots of a window with one permutation for all
    its steps, so each obstacle's history stays together (paper, Alg. 1):
    the model cannot rely on the nearest-first slot order."""

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        n = element["obs.objects"].shape[1]
        perm = rng.permutation(n)
        out = dict(element)
        out["obs.objects"] = element["obs.objects"][:, perm]
        out["obs.objects_mask"] = element["obs.objects_mask"][:, perm]
        return out


class _WindowAt(grain.transforms.Map):
    # A top-level class, not a lambda: grain's worker processes are spawned
    # and must be able to pickle every transform.
    def __init__(self, source, steps: int, context: int, horizon: int):
        self.source, self.steps, self.context, self.horizon = source, steps, context, horizon

    def map(self, i):
        i = int(i)
        return make_window(self.source[i // self.steps], i % self.steps, self.context, self.horizon)


class _EpisodeAt(grain.transforms.Map):
    """Element i = all `steps` steps of episode i, as one sequence."""

    def __init__(self, source, steps: int, horizon: int):
        self.source, self.steps, self.horizon = source, steps, horizon

    def map(self, i):
        return make_window(self.source[int(i)], self.steps - 1, self.steps, self.horizon)


def to_window(batch: dict) -> Window:
    obs = Observation(**{f: batch[f"obs.{f}"] for f in episodes.OBS_FIELDS})
    return Window(obs=obs, action=batch["action"], target=batch["target"], rtg=batch["rtg"], reward=batch["reward"],
                  timestep=batch["timestep"], mask=batch["mask"], future_xy=batch["future_xy"],
                  future_mask=batch["future_mask"])


def window_dataset(source, *, batch_size: int, seed: int, context: int = 10, horizon: int = 5,
                   shuffle_obstacles: bool = True, steps_per_episode: int | None = None,
                   sequence: str = "window") -> grain.MapDataset:
    """Infinite MapDataset of Window batches; element i is batch i.

    sequence "window": each element is one context window of `context` steps
    (every (episode, end step) pair once per epoch); "episode": each element
    is a whole episode, one sequence of every step under the model's banded
    causal mask (each step then attends to the `context` steps ending at it,
    as in closed loop), so each observation is encoded once, not `context`
    times."""
    steps = steps_per_episode or int(source[0]["action"].shape[0])
    if sequence == "episode":
        ds = grain.MapDataset.range(len(source)).shuffle(seed=seed).repeat()
        ds = ds.map(_EpisodeAt(source, steps, horizon))
    elif sequence == "window":
        ds = grain.MapDataset.range(len(source) * steps).shuffle(seed=seed).repeat()
        ds = ds.map(_WindowAt(source, steps, context, horizon))
    else:
        raise ValueError(f"train.sequence: unknown {sequence!r}; allowed: window, episode")
    if shuffle_obstacles:
        ds = ds.random_map(ShuffleObstacleOrder(), seed=seed + 1)
    return ds.batch(batch_size, drop_remainder=True).map(to_window)


class WindowLoader:
    """`get_batch(step)` over a window dataset, optionally fed by worker
    processes: sequential steps come from a grain multiprocess prefetch
    started at the requested step; any other step restarts it there."""

    def __init__(self, dataset: grain.MapDataset, workers: int = 0, source: EpisodeSource | None = None):
        self.dataset, self.workers, self.source = dataset, workers, source
        self._it, self._next = None, None

    def get_batch(self, step: int) -> Window:
        if self.workers <= 0:
            return self.dataset[step]
        if self._it is None or step != self._next:
            it_ds = self.dataset.slice(slice(step, None)).to_iter_dataset()
            it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.workers))
            self._it = iter(it_ds)
        self._next = step + 1
        return next(self._it)

    def close(self) -> None:
        """Stops the worker processes (their shared memory is released now,
        not at interpreter exit) and empties `source`'s episode cache."""
        self._it, self._next = None, None
        if self.source is not None:
            self.source.clear()
