"""A stage's independent runs side by side, in worker processes pinned to their own cores.

XLA:CPU runs one program over every core it sees but keeps them only partly
busy: the tiny model's matmuls are small, the closed-loop simulator steps one
short timestep after another, and compilation is single-threaded.  On the
2-core machine two processes pinned to one core each train ~19 % more windows
per second than one process on both (benchmarks/train_throughput.py under
`taskset`: 207 + 208 against 349), and compile two programs at once.

Each run (one seed of one training stage) is a pure function of its params and
seed that writes only its own folder and resumes from its own checkpoint, so
the runs need nothing from each other.  A run's numbers can depend on how many
threads XLA gives a reduction, so the number of processes is a parameter of
the stage that runs them (its runs start over when it changes, pidt.runs),
and the same value gives the same outputs.

Compiled programs are kept on disk between processes (`use_compilation_cache`):
the runs of a stage compile the same programs (the seeds of one network, the
evaluation of each policy against the same agents), and a worker or a later
stage that meets a program compiled before loads it instead of compiling it
again.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

CACHE_ENV = "PIDT_COMPILATION_CACHE"
DEFAULT_CACHE = ".cache/jax"  # relative to the working directory: the repository root under dvc


def compilation_cache_root() -> str | None:
    """The folder of the persistent compilation cache, or None (off).

    $JAX_COMPILATION_CACHE_DIR where set (jax's own variable; the tests set it),
    else $PIDT_COMPILATION_CACHE, default `.cache/jax`; "" or "off" turns it off."""
    root = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.environ.get(CACHE_ENV, DEFAULT_CACHE)
    return None if root.strip().lower() in ("", "off", "0") else root


def use_compilation_cache(root: str | None) -> str | None:
    """Keep this process's compiled XLA programs under root/<n>-cores and load
    them from there (before its first compilation).

    A hit loads the executable a compilation of the same program (jax's key:
    the program, compile options, jax and XLA versions, devices) stored, so it
    changes compile time, never numbers.  The folder is split by the number of
    cores the process may use, because what XLA:CPU does with a program can
    depend on its thread count: a run pinned to one core never loads a program
    compiled on two."""
    if root is None:
        return None
    import jax  # here, not at import: a worker pins itself before jax starts

    folder = str(Path(root) / f"{len(os.sched_getaffinity(0))}-cores")
    jax.config.update("jax_compilation_cache_dir", folder)
    return folder


def core_groups(processes: int, cores: Sequence[int] | None = None, shared: bool = False) -> list[list[int]]:
    """The cores of each worker: the usable cores dealt round-robin, at most one
    group per core; shared: `processes` workers, each on every usable core."""
    cores = sorted(os.sched_getaffinity(0)) if cores is None else list(cores)
    if shared:
        return [cores] * max(1, processes)
    n = max(1, min(processes, len(cores)))
    return [cores[i::n] for i in range(n)]


def _pin(slots, cache_root) -> None:
    """Worker initializer: take one core group, before jax starts its CPU client (its
    thread pool has as many threads as the process may use cores), use the stage's
    compilation cache, and log as the stage does (a spawned worker starts without
    the stage's logging setup)."""
    os.sched_setaffinity(0, slots.get())
    use_compilation_cache(cache_root)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", force=True)
    for noisy in ("jax._src.xla_bridge", "absl"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def run_parallel(fn: Callable[..., Any], jobs: Sequence[tuple], processes: int,
                 on_result: Callable[[tuple, Any], None] | None = None, *, in_worker: bool = False,
                 shared_cores: bool = False) -> list:
    """[fn(*job) for job in jobs], in that order; with processes > 1 (and more
    than one job and core) in that many spawned workers, each pinned to its
    own cores.  fn must be a module-level function (pickled by name) and its
    results and errors picklable (pidt.errors.PidtError is).  on_result(job,
    result) is called in job order as results arrive (a stage prints there).
    A worker's error is raised here, after the other running jobs finish
    (their checkpoints are kept; a rerun resumes them).

    in_worker: where the jobs would run here, run them in one spawned worker
    on all of this process's cores instead (the same thread count, so the
    same numbers): a worker starts with the workers' malloc (pidt.malloc),
    which this process cannot switch to.

    shared_cores: `processes` workers (more than cores allowed), each on all of
    this process's cores, so each run has the thread count, hence the numbers,
    of a run on all of them in one process (in_worker's), while the operating
    system fills one run's waits (Python between XLA programs, checkpoint
    writes) with another's work: stage two's three seeds in three such workers
    end in 203 s against 251 s one after another with their programs in the
    compilation cache, the same bits; with an empty cache each worker compiles
    every program itself, and they end later (284 s against 263 s, docs/model.md)."""
    groups = core_groups(processes, shared=shared_cores)
    out = []
    if len(groups) == 1 or len(jobs) <= 1:
        if in_worker and jobs:
            return _run_in_workers(fn, jobs, [sorted(os.sched_getaffinity(0))], on_result)
        for job in jobs:
            out.append(fn(*job))
            if on_result is not None:
                on_result(job, out[-1])
        return out
    return _run_in_workers(fn, jobs, groups[:len(jobs)], on_result)


def _run_in_workers(fn, jobs, groups, on_result) -> list:
    """run_parallel's jobs in one spawned worker per core group."""
    out = []
    from pidt import malloc

    malloc.worker_environment()  # a malloc that keeps XLA's per-step temporaries' pages (pidt.malloc)
    ctx = multiprocessing.get_context("spawn")  # jax's threads do not survive fork
    slots = ctx.Queue()  # handed to each worker as it starts
    for g in groups:
        slots.put(g)
    with cf.ProcessPoolExecutor(len(groups), mp_context=ctx, initializer=_pin,
                                initargs=(slots, compilation_cache_root())) as pool:
        futures = [pool.submit(fn, *job) for job in jobs]
        try:
            for job, fut in zip(jobs, futures):
                out.append(fut.result())
                if on_result is not None:
                    on_result(job, out[-1])
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    return out
