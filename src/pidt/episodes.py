"""Episode shards: one record per rollout episode (kind "expert_episode").

An episode is the dict that pidt.expert returns for one scenario (arrays
with a leading step axis S = 80, observations under "obs.<field>"), stored
with pidt.records; meta holds the scenario id and where the data came from
("expert" or "policy").  Shards: data/expert/shard-*.array_record.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from pidt import records
from pidt.obs_types import Observation

EPISODE_KIND = "episode"
EPISODE_VERSION = 2  # 2: + "target" (the expert's label; "action" is what was executed)
# (m/s^2, 1/m): a "target" this close to the "action" is that action, not a correction
# (the rollout.noise copies' labels; pidt.train and pidt.adapt tell the two apart by it)
LABEL_TOLERANCE = (1e-3, 1e-4)
OBS_FIELDS = tuple(Observation.__dataclass_fields__)


def flatten_episode(ep: Mapping) -> dict[str, np.ndarray]:
    out = {}
    for k, v in ep.items():
        if k == "obs":
            out.update({f"obs.{f}": np.asarray(getattr(v, f)) for f in OBS_FIELDS})
        else:
            out[k] = np.asarray(v)
    return out


def encode_episode(ep: Mapping, scenario_id: str, origin: str = "expert") -> bytes:
    return records.encode(EPISODE_KIND, EPISODE_VERSION, flatten_episode(ep),
                          {"scenario_id": scenario_id, "origin": origin})


def decode_episode(data: bytes, where: str = "record") -> tuple[dict[str, np.ndarray], dict]:
    """Returns (flat arrays, meta); observation fields under "obs.<field>"."""
    return records.decode(data, EPISODE_KIND, EPISODE_VERSION, where)


def split_batch(batch: Mapping, n: int) -> Iterator[dict]:
    """A batched episode dict [B, ...] (obs an Observation) -> n single episodes."""
    for i in range(n):
        yield {k: (type(v)(**{f: np.asarray(getattr(v, f))[i] for f in OBS_FIELDS}) if k == "obs"
                   else np.asarray(v)[i]) for k, v in batch.items()}


class ShardWriter:
    """Writes records to shard-00000.array_record, shard-00001... of `per_shard` each."""

    def __init__(self, directory: Path, per_shard: int):
        self.directory, self.per_shard = Path(directory), per_shard
        self.directory.mkdir(parents=True, exist_ok=True)
        self._writer, self._count, self._shard = None, 0, 0
        self.paths: list[Path] = []

    def write(self, payload: bytes) -> None:
        if self._writer is None:
            path = self.directory / f"shard-{self._shard:05d}.array_record"
            self._writer = records.ShardFile(path)
            self.paths.append(path)
        self._writer.write(payload)
        self._count += 1
        if self._count == self.per_shard:
            self._close_shard()

    def _close_shard(self):
        if self._writer is not None:
            self._writer.close()
            self._writer, self._count, self._shard = None, 0, self._shard + 1

    def close(self) -> None:
        self._close_shard()


def iter_episodes(paths: Iterable[Path]) -> Iterator[tuple[dict, dict]]:
    for path in paths:
        for where, payload in records.iter_shard(path):
            yield decode_episode(payload, where)
