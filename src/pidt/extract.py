"""The extract step: WOMD tf.Example files -> scenario shards + manifest.

Each input file becomes (at most) one array_record shard, named by the file's
position in the sorted input list, holding the kept scenarios in file order.
Which training scenarios are kept is decided by a hash of the scenario id
(pidt.scenario_store.in_subset), so the subset does not change when the input
files are reordered, renamed or re-sharded.  Files are processed in parallel
worker processes; the output directory appears atomically.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from pidt import records
from pidt.scenario_store import SCENARIO_KIND, SCENARIO_VERSION, encode_scenario, in_subset, write_shard
from pidt.womd.reader import ScenarioFormatError, expand_paths, parse_example
from pidt.womd.tfrecord import RecordError, scan_records


@dataclass
class FileResult:
    source: str
    size_bytes: int
    records: int = 0
    shard: str | None = None
    scenario_ids: list[str] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)


def extract_file(source: str, shard_path: str, fraction: float, max_num_rg_points: int | None,
                 on_error: str, start: float = 0.0, exclude=frozenset()) -> FileResult:
    """Parses one TFRecord file and writes its kept scenarios (in the subset,
    not in `exclude`) to `shard_path`."""
    result = FileResult(source, os.path.getsize(source))
    payloads = []
    keep = lambda sid: in_subset(sid, fraction, start) and sid not in exclude  # noqa: E731
    for index, payload, error in scan_records(source):
        result.records += 1
        try:
            if error is not None:
                raise error
            parsed = parse_example(payload, source, index, max_num_rg_points, keep=keep)
        except (RecordError, ScenarioFormatError) as exc:
            if on_error == "raise":
                raise
            result.skipped.append({"source": source, "index": index, "reason": str(exc)})
            continue
        if parsed is not None:
            payloads.append(encode_scenario(parsed))
            result.scenario_ids.append(parsed.scenario_id)
    if payloads:
        write_shard(shard_path, payloads)
        result.shard = os.path.basename(shard_path)
    return result


def _start_method() -> str:
    # fork starts workers in milliseconds (spawn re-imports jax: ~1.5 s each),
    # but is only safe while no XLA backend (and its threads) exists yet —
    # true in the extract stage, which runs no JAX computation.
    from jax._src import xla_bridge

    if "fork" in multiprocessing.get_all_start_methods() and not xla_bridge.backends_are_initialized():
        return "fork"
    return "spawn"


def _run_one(job):  # top level: picklable for spawned workers
    return extract_file(*job)


def extract_split(patterns, out_dir: Path, fraction: float, *, workers: int = 1,
                  max_num_rg_points: int | None = None, on_error: str = "raise",
                  desc: str = "extract", start: float = 0.0) -> dict:
    """Extracts the files matching `patterns` into `out_dir`; returns the
    split's manifest.  Kept: the scenarios whose id hash lies in
    [start, start + fraction) (pidt.scenario_store.in_subset)."""
    sources = expand_paths(patterns)
    out_dir.mkdir(parents=True, exist_ok=True)
    width = max(5, len(str(len(sources))))
    jobs = [(src, str(out_dir / f"shard-{i:0{width}d}.array_record"), fraction, max_num_rg_points, on_error,
             start) for i, src in enumerate(sources)]
    bar = tqdm(total=len(jobs), desc=desc, unit="file", disable=None)
    results: list[FileResult] = []
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                results.append(_run_one(job))
                bar.update()
        else:
            ctx = multiprocessing.get_context(_start_method())
            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                try:
                    # map keeps input order, so the manifest is deterministic.
                    for res in pool.map(_run_one, jobs, chunksize=max(1, len(jobs) // (8 * workers))):
                        results.append(res)
                        bar.update()
                except BaseException:
                    # A worker's error (a bad record in raise mode) ends the
                    # split now, not after every remaining file is parsed.
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    finally:
        bar.close()
    ids = [sid for r in results for sid in r.scenario_ids]
    return {
        "num_files": len(sources),
        "num_records_read": sum(r.records for r in results),
        "num_scenarios": len(ids),
        "num_skipped": sum(len(r.skipped) for r in results),
        "fraction": fraction,
        "start": start,
        "scenario_ids": ids,
        "sources": [{"path": r.source, "size_bytes": r.size_bytes, "records": r.records,
                     "kept": len(r.scenario_ids), "shard": r.shard} for r in results],
        "skipped": [s for r in results for s in r.skipped],
    }


def extract_monitor(patterns, out_dir: Path, train_fraction: float, count: int, *,
                    max_num_rg_points: int | None = None, on_error: str = "raise",
                    from_end: bool = False, exclude=frozenset()) -> dict:
    """At least `count` scenarios of the training files that are NOT in the
    training subset (hash range [train_fraction, 1)), from the first files in
    sorted order (`from_end`: the last ones, so a second held-out set shares
    no file with the first), leaving out the ids in `exclude`: held-out
    scenarios for monitoring training in closed loop, or for stage two's
    explorations (extract.explore_scenarios), found without reading the whole
    split. With train_fraction 1 nothing is held out, and the monitor drives
    training scenarios instead (still a closed-loop signal, and still not
    validation)."""
    sources = expand_paths(patterns)
    out_dir.mkdir(parents=True, exist_ok=True)
    start, fraction = (train_fraction, 1.0 - train_fraction) if train_fraction < 1.0 else (0.0, 1.0)
    width = max(5, len(str(len(sources))))
    order = range(len(sources) - 1, -1, -1) if from_end else range(len(sources))
    results: list[FileResult] = []
    for i in order:
        if sum(len(r.scenario_ids) for r in results) >= count:
            break
        results.append(extract_file(sources[i], str(out_dir / f"shard-{i:0{width}d}.array_record"), fraction,
                                    max_num_rg_points, on_error, start=start, exclude=exclude))
    ids = [sid for r in results for sid in r.scenario_ids]
    return {"num_files": len(results), "num_scenarios": len(ids), "scenario_ids": ids,
            "num_records_read": sum(r.records for r in results),
            "num_skipped": sum(len(r.skipped) for r in results),
            "skipped": [s for r in results for s in r.skipped]}


def extract_explore(patterns, out_dir: Path, train_fraction: float, count: int, monitor_ids, *,
                    max_num_rg_points: int | None = None, on_error: str = "raise") -> dict:
    """Stage two's held-out exploration scenarios (extract.explore_scenarios,
    adapt.explore_pool held_out): at least `count` training-split scenarios
    outside the subset, from the last files and none of the monitor's
    (`monitor_ids`), so the explorations and the training curves share no
    scene. With train_fraction 1 nothing is held out: training scenarios, as
    the monitor's then are (the same ones allowed)."""
    exclude = frozenset(monitor_ids) if train_fraction < 1.0 else frozenset()
    return extract_monitor(patterns, out_dir, train_fraction, count, max_num_rg_points=max_num_rg_points,
                           on_error=on_error, from_end=True, exclude=exclude)


def record_layout() -> dict:
    return {"kind": SCENARIO_KIND, "version": SCENARIO_VERSION, "array_record_options": records.ARRAY_RECORD_OPTIONS,
            "doc": "pidt.records / pidt.scenario_store"}
