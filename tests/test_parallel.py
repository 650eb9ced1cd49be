"""pidt.parallel: a stage's runs side by side in pinned worker processes."""

import os
import time
from pathlib import Path

import pytest

from pidt.parallel import compilation_cache_root, core_groups, run_parallel
from pidt.womd.reader import ScenarioFormatError

# A PidtError whose __init__ takes more than the message: it must still come back from a worker.
BAD = ("data/x.tfrecord", 3, "state/current/x", "non-finite value nan")


def where(tag):
    return tag, os.getpid(), sorted(os.sched_getaffinity(0))


def where_together(tag, folder, count=2):
    """where(tag), once `count` worker processes have each started a job (a rendezvous in
    folder), so that one fast worker cannot take every job before the others have started."""
    Path(folder, str(os.getpid())).touch()
    deadline = time.monotonic() + 120
    while len(os.listdir(folder)) < count and time.monotonic() < deadline:
        time.sleep(0.02)
    return where(tag)


def fail_on(tag):
    if tag == "bad":
        raise ScenarioFormatError(*BAD)
    return tag


def compiled_sum(tag):
    """A jitted program run in a worker: its output bits and the cache folder jax used."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    def f(x):
        return jax.lax.fori_loop(0, 20, lambda i, c: jnp.tanh(c @ c.T + i), x).sum()

    out = np.asarray(jax.jit(f)(jnp.linspace(-1.0, 1.0, 64 * 64).reshape(64, 64)))
    return tag, out.tobytes(), jax.config.jax_compilation_cache_dir


def test_core_groups_deal_cores_round_robin_one_group_per_core_at_most():
    assert core_groups(2, [0, 1, 2]) == [[0, 2], [1]]
    assert core_groups(4, [0, 1]) == [[0], [1]]
    assert core_groups(1, [0, 1]) == [[0, 1]]
    assert core_groups(3, [0, 1], shared=True) == [[0, 1], [0, 1], [0, 1]]


def test_one_process_runs_the_jobs_here_in_order():
    seen = []
    out = run_parallel(where, [("a",), ("b",)], 1, on_result=lambda job, r: seen.append(job[0]))
    assert [r[0] for r in out] == ["a", "b"] == seen
    assert {r[1] for r in out} == {os.getpid()}


def malloc_env(tag):
    return tag, os.getpid(), sorted(os.sched_getaffinity(0)), {
        k: os.environ.get(k) for k in ("LD_PRELOAD", "GLIBC_TUNABLES")}


def test_in_worker_runs_one_process_in_one_worker_on_every_core(monkeypatch):
    from pidt import malloc

    monkeypatch.delenv(malloc.ENV, raising=False)
    for k in ("LD_PRELOAD", "GLIBC_TUNABLES", "MALLOC_CONF"):
        monkeypatch.delenv(k, raising=False)
    want = malloc.worker_env({})
    out = run_parallel(malloc_env, [("a",), ("b",)], 1, in_worker=True)
    assert [r[0] for r in out] == ["a", "b"]
    assert len({r[1] for r in out}) == 1 and out[0][1] != os.getpid()  # one worker, not this process
    assert out[0][2] == sorted(os.sched_getaffinity(0))  # all of this process's cores: the same numbers
    assert {k: v for k, v in out[0][3].items() if v is not None} == {
        k: v for k, v in want.items() if k != "MALLOC_CONF"}  # it started with the workers' malloc
    assert run_parallel(malloc_env, [], 1, in_worker=True) == []


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_two_processes_pin_each_worker_to_its_own_core_and_keep_job_order(tmp_path):
    seen = []
    jobs = [(tag, str(tmp_path)) for tag in "abc"]
    out = run_parallel(where_together, jobs, 2, on_result=lambda job, r: seen.append(job[0]))
    assert [r[0] for r in out] == ["a", "b", "c"] == seen
    pids = {r[1] for r in out}
    assert os.getpid() not in pids and len(pids) == 2
    by_pid = {r[1]: tuple(r[2]) for r in out}
    groups = list(by_pid.values())
    assert set(groups[0]).isdisjoint(groups[1])
    assert sorted(c for g in groups for c in g) == sorted(os.sched_getaffinity(0))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_a_workers_error_comes_back_as_itself():
    with pytest.raises(ScenarioFormatError) as err:
        run_parallel(fail_on, [("ok",), ("bad",)], 2)
    assert str(err.value) == str(ScenarioFormatError(*BAD)) and "data/x.tfrecord" in str(err.value)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_shared_cores_run_more_workers_than_cores_each_with_one_processs_cores_and_bits(tmp_path, monkeypatch):
    """adapt.shared_cores: as many workers as asked, even more than cores, all at
    once, each on every core, so a run computes what one process on them does."""
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "cache"))
    cores = sorted(os.sched_getaffinity(0))
    n = len(cores) + 1
    meet = tmp_path / "meet"
    meet.mkdir()
    out = run_parallel(where_together, [(str(i), str(meet), n) for i in range(n)], n, shared_cores=True)
    assert [r[0] for r in out] == [str(i) for i in range(n)]
    assert len({r[1] for r in out}) == n and os.getpid() not in {r[1] for r in out}
    assert all(r[2] == cores for r in out)
    (one,) = run_parallel(compiled_sum, [("one",)], 1, in_worker=True)
    shared = run_parallel(compiled_sum, [("a",), ("b",)], 2, shared_cores=True)
    assert {r[1] for r in shared} == {one[1]}
    assert {r[2] for r in shared} == {one[2]} == {str(tmp_path / "cache" / f"{len(cores)}-cores")}


def test_the_number_of_workers_is_part_of_each_runs_fingerprint(repo_root):
    """A run's numbers depend on its thread count: a finished run trained with
    another parallel_runs must start over, not be reused."""
    from pidt import runs
    from pidt.baselines.rows import ROWS
    from pidt.baselines.run import row_fingerprint
    from pidt.config import Params, from_dict

    one = from_dict(Params, {})
    two = from_dict(Params, {"train": {"parallel_runs": 2}, "baselines": {"parallel_runs": 2}})
    assert runs.run_fingerprint("train_dt", one, 0, repo_root) != runs.run_fingerprint("train_dt", two, 0, repo_root)
    fp = lambda p: row_fingerprint(p, ROWS["bc_delta"], 0, {}, repo_root)
    assert fp(one) != fp(two)


def test_the_compilation_cache_root_follows_the_environment(monkeypatch):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv("PIDT_COMPILATION_CACHE", raising=False)
    assert compilation_cache_root() == ".cache/jax"
    for off in ("", "off", "0"):
        monkeypatch.setenv("PIDT_COMPILATION_CACHE", off)
        assert compilation_cache_root() is None
    monkeypatch.setenv("PIDT_COMPILATION_CACHE", "/x/pidt")
    assert compilation_cache_root() == "/x/pidt"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/y/jax")  # jax's own variable wins
    assert compilation_cache_root() == "/y/jax"


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two usable cores")
def test_workers_share_one_compilation_cache_per_core_count(tmp_path, monkeypatch):
    """A pinned worker keeps its programs under <root>/1-cores; a second pool
    loads them from there and computes the same bits."""
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # read by the spawned workers
    first = run_parallel(compiled_sum, [("a",), ("b",)], 2)
    assert {r[2] for r in first} == {str(tmp_path / "1-cores")}
    stored = sorted(p.name for p in (tmp_path / "1-cores").iterdir())
    assert any(name.startswith("jit_f-") for name in stored)
    again = run_parallel(compiled_sum, [("c",), ("d",)], 2)
    assert {r[1] for r in first + again} == {first[0][1]}
    assert sorted(p.name for p in (tmp_path / "1-cores").iterdir()) == stored  # loaded, nothing new compiled


def test_the_stages_worker_functions_cross_to_a_spawned_process():
    """A spawned worker gets its function by name (pickle): train_dt's, baselines' and
    evaluate's must stay module-level. The pipeline test runs them in one process
    (parallel_runs 1), so this is what checks the name; test_evaluate runs evaluate's."""
    import pickle

    from pidt import pipeline_eval, runs
    from pidt.baselines import run as baselines_run

    for fn in (runs.stage_one_summary, baselines_run._row_job, pipeline_eval.policy_runs):
        assert pickle.loads(pickle.dumps(fn)) is fn
