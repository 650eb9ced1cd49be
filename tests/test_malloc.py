"""pidt.malloc: the workers' environment asks glibc for transparent huge pages."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pidt import malloc

# In a fresh interpreter (glibc reads its tunables at start): allocate, touch and
# free a 64 MB block (past glibc's largest mmap threshold) from a second thread,
# as XLA's CPU client allocates a program's temporaries; count the page faults.
PROBE = r"""
import ctypes, json, resource, threading
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
SIZE = 64 * 2**20

def cycle():
    block = libc.malloc(SIZE)
    ctypes.memset(block, 1, SIZE)  # every page written
    libc.free(block)

r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    t = threading.Thread(target=cycle); t.start(); t.join()
print(json.dumps({"faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0}))
"""

THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")
thp = pytest.mark.skipif(not malloc._glibc() or not THP.exists() or "[never]" in THP.read_text(),
                         reason="glibc with transparent huge pages only")


def faults(tunables: str | None) -> int:
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    if tunables:
        env["GLIBC_TUNABLES"] = tunables
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["faults"]


@thp
def test_worker_tunables_cut_the_page_faults(monkeypatch):
    monkeypatch.delenv(malloc.ENV, raising=False)
    pages = 5 * 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    assert faults(None) > 0.9 * pages  # glibc's default: each block mapped and faulted in afresh
    assert faults(malloc.tunables(None)) < 0.05 * pages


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
