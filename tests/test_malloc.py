"""pidt.malloc: a freed large block is reused, not faulted in again (glibc only)."""

import json
import os
import subprocess
import sys

import pytest

# In a fresh interpreter: glibc takes the settings only before threads start.
# Allocate, touch and free a 64 MB block (past glibc's largest mmap threshold)
# from a second thread, as XLA's worker threads do.
PROBE = r"""
import ctypes, json, resource, threading
import pidt, pidt.malloc

libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
SIZE = 64 * 2**20

def cycle():  # as XLA's CPU client allocates a program's temporaries (no numpy: it asks for huge pages)
    block = libc.malloc(SIZE)
    ctypes.memset(block, 1, SIZE)  # every page written
    libc.free(block)

def faults():
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        t = threading.Thread(target=cycle); t.start(); t.join()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0

faults()  # the first cycle faults the heap in either way
print(json.dumps({"configured": pidt.malloc._configured, "faults": faults()}))
"""

glibc = pytest.mark.skipif(not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None,
                           reason="glibc's mallopt only")


def probe(value: str) -> dict:
    env = dict(os.environ, PIDT_MALLOC=value)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc
def test_freed_block_is_reused_without_page_faults():
    kept = probe("")
    system = probe("system")
    assert kept["configured"] is True and system["configured"] is False
    pages = 5 * 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    # glibc's default maps each 64 MB block afresh: every page faults again.
    assert system["faults"] > 0.9 * pages, system
    assert kept["faults"] < 0.05 * pages, kept


def test_configure_runs_once():
    import pidt.malloc

    first = pidt.malloc._configured
    assert pidt.malloc.configure() is first  # a second call changes nothing
