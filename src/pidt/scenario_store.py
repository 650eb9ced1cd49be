"""Scenario shards: parsed WOMD scenarios in array_record files.

The extract stage writes `data/scenarios/{train,validation}/shard-*.array_record`
with one record per scenario (layout: pidt.records, kind "scenario", version
SCENARIO_VERSION; arrays are the fields of pidt.datatypes.Scenario under their
dotted names, e.g. "log_trajectory.x", exactly as pidt.womd's reader returns
them, "sdc_paths.*" only for scenarios with route paths; meta holds
scenario_id, source file and record index).

Versions: 1 (no route paths), 2 (+ the optional sdc_paths.* arrays).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from pathlib import Path

from pidt import datatypes as dt
from pidt import records
from pidt.womd.reader import ParsedScenario

SCENARIO_KIND = "scenario"
SCENARIO_VERSION = 2


def in_subset(scenario_id: str, fraction: float, start: float = 0.0) -> bool:
    """Deterministic subset membership by a hash of the id alone, so the subset
    does not depend on file order, sharding or which machine runs it: the
    ids whose hash, as a share of 2^64, lies in [start, start + fraction).
    Disjoint ranges give disjoint subsets (the monitor split is the range
    after the training subset's)."""
    if start <= 0.0 and fraction >= 1.0:
        return True
    h = int.from_bytes(hashlib.sha256(scenario_id.encode("utf-8")).digest()[:8], "little")
    return start * 2.0**64 <= h < (start + fraction) * 2.0**64


def encode_scenario(parsed: ParsedScenario) -> bytes:
    return records.encode(SCENARIO_KIND, SCENARIO_VERSION, records.flatten_pytree(parsed.scenario),
                          {"scenario_id": parsed.scenario_id, "source": parsed.source, "index": parsed.index})


def decode_scenario(data: bytes, where: str = "record") -> ParsedScenario:
    arrays, meta = records.decode(data, SCENARIO_KIND, SCENARIO_VERSION, where)
    scenario = records.unflatten_pytree(dt.Scenario, arrays, where=where)
    return ParsedScenario(meta["scenario_id"], meta["source"], meta["index"], scenario)


def write_shard(path: str | Path, payloads: Sequence[bytes]) -> None:
    writer = records.ShardFile(path)
    for p in payloads:
        writer.write(p)
    writer.close()


def shard_paths(directory: str | Path) -> list[Path]:
    paths = sorted(Path(directory).glob("*.array_record"))
    if not paths:
        raise FileNotFoundError(f"{directory}: no *.array_record shards (run stages/extract.py first)")
    return paths


def read_shard(path: str | Path) -> Iterator[ParsedScenario]:
    for where, payload in records.iter_shard(path):
        yield decode_scenario(payload, where)


def read_scenario_dir(directory: str | Path) -> Iterator[ParsedScenario]:
    for path in shard_paths(directory):
        yield from read_shard(path)
