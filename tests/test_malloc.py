"""pidt.malloc: the workers' environment gives them a malloc that does not fault in XLA's temporaries afresh."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pidt import malloc
from pidt.errors import PidtError

# In a fresh interpreter (glibc reads its tunables at start): allocate, touch and
# free a 64 MB block (past glibc's largest mmap threshold) five times from a second
# thread, as XLA's CPU client allocates a program's temporaries; count the page faults.
PROBE = r"""
import ctypes, json, resource, threading
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
SIZE = 64 * 2**20

def cycles():
    for _ in range(5):
        block = libc.malloc(SIZE)
        ctypes.memset(block, 1, SIZE)  # every page written
        libc.free(block)

r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
t = threading.Thread(target=cycles); t.start(); t.join()
print(json.dumps({"faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0}))
"""

THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")
thp = pytest.mark.skipif(not malloc._glibc() or not THP.exists() or "[never]" in THP.read_text(),
                         reason="glibc with transparent huge pages only")


CLEAN = ("GLIBC_TUNABLES", "LD_PRELOAD", "MALLOC_CONF")


def faults(tunables: str | None = None, extra: dict | None = None) -> int:
    env = {k: v for k, v in os.environ.items() if k not in CLEAN}
    if tunables:
        env["GLIBC_TUNABLES"] = tunables
    env.update(extra or {})
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["faults"]


@thp
def test_worker_tunables_cut_the_page_faults(monkeypatch):
    monkeypatch.delenv(malloc.ENV, raising=False)
    pages = 5 * 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    assert faults(None) > 0.9 * pages  # glibc's default: each block mapped and faulted in afresh
    assert faults(malloc.tunables(None)) < 0.05 * pages


@pytest.mark.skipif(malloc.jemalloc_path() is None, reason="libjemalloc.so.2 not installed")
def test_worker_jemalloc_keeps_the_freed_pages(monkeypatch):
    monkeypatch.delenv(malloc.ENV, raising=False)
    env = malloc.worker_env({})
    assert set(env) == {"LD_PRELOAD", "MALLOC_CONF"}
    pages = 5 * 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    # the first block is faulted in once; the four after it reuse its pages
    assert faults(extra=env) < 0.3 * pages
    # jemalloc's own default returns a block that large at once: faults as glibc's
    assert faults(extra={"LD_PRELOAD": env["LD_PRELOAD"]}) > 0.9 * pages


def test_worker_env_modes_and_the_callers_choices(monkeypatch):
    monkeypatch.setenv(malloc.ENV, "system")
    assert malloc.worker_env({}) == {}
    monkeypatch.setenv(malloc.ENV, "bogus")
    with pytest.raises(PidtError, match="PIDT_MALLOC='bogus': expected one of auto, jemalloc, hugetlb, system"):
        malloc.worker_env({})
    monkeypatch.setattr(malloc, "jemalloc_path", lambda: "/opt/lib/libjemalloc.so.2")
    monkeypatch.setenv(malloc.ENV, "auto")
    assert malloc.worker_env({"LD_PRELOAD": "/x/libother.so"}) == {
        "LD_PRELOAD": "/opt/lib/libjemalloc.so.2:/x/libother.so", "MALLOC_CONF": malloc.JEMALLOC_CONF}
    assert malloc.worker_env({"MALLOC_CONF": "narenas:1"}) == {"LD_PRELOAD": "/opt/lib/libjemalloc.so.2"}
    assert malloc.worker_env({"LD_PRELOAD": "/y/libjemalloc.so.2"}) == {}  # the caller's jemalloc stands
    monkeypatch.setenv(malloc.ENV, "hugetlb")
    expected = {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"} if malloc._glibc() else {}
    assert malloc.worker_env({}) == expected
    monkeypatch.setattr(malloc, "jemalloc_path", lambda: None)
    monkeypatch.setenv(malloc.ENV, "auto")
    assert malloc.worker_env({}) == expected  # no jemalloc: glibc's huge pages
    monkeypatch.setenv(malloc.ENV, "jemalloc")
    with pytest.raises(PidtError, match="PIDT_MALLOC=jemalloc: libjemalloc.so.2 not found"):
        malloc.worker_env({})


def test_tunables_keep_the_callers(monkeypatch):
    monkeypatch.delenv(malloc.ENV, raising=False)
    if not malloc._glibc():
        assert malloc.tunables(None) is None
        return
    assert malloc.tunables(None) == "glibc.malloc.hugetlb=1"
    assert malloc.tunables("glibc.malloc.arena_max=2") == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert malloc.tunables("glibc.malloc.hugetlb=0") is None  # the caller's choice stands
    monkeypatch.setenv(malloc.ENV, "system")
    assert malloc.tunables(None) is None


def test_the_workers_malloc_is_named_once_and_a_missing_jemalloc_is_a_warning(monkeypatch, caplog):
    monkeypatch.setenv(malloc.ENV, "auto")
    monkeypatch.setattr(malloc, "jemalloc_path", lambda: "/opt/lib/libjemalloc.so.2")
    assert malloc.describe({}, malloc.worker_env({})) == (True, "jemalloc (/opt/lib/libjemalloc.so.2)")
    monkeypatch.setattr(malloc, "jemalloc_path", lambda: None)
    good, line = malloc.describe({}, malloc.worker_env({}))
    assert not good and "libjemalloc.so.2 not found" in line and "apt install libjemalloc2" in line
    monkeypatch.setenv(malloc.ENV, "system")
    assert malloc.describe({}, malloc.worker_env({})) == (True, "the system malloc as it is (PIDT_MALLOC=system)")

    monkeypatch.setenv(malloc.ENV, "auto")
    for key in CLEAN:  # set first, so that the teardown removes what worker_environment adds
        monkeypatch.setenv(key, "")
        monkeypatch.delenv(key)
    monkeypatch.setattr(malloc, "_described", False)
    with caplog.at_level("INFO", logger="pidt.malloc"):
        malloc.worker_environment()
        malloc.worker_environment()
    lines = [r for r in caplog.records if r.name == "pidt.malloc"]
    assert len(lines) == 1 and lines[0].levelname == "WARNING" and "not found" in lines[0].getMessage()
