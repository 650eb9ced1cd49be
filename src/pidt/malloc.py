"""Keep freed memory in the process: one glibc malloc arena, no mmap, no trim.

XLA:CPU allocates a program's temporaries as one block per execution
(`compiled.memory_analysis().temp_size_in_bytes`: 106 MB for the stage-one
train step) and frees it at the end.  glibc serves a block that large from
a fresh mmap: a worker thread's arena cannot hold it, and past
M_MMAP_THRESHOLD (32 MB at most) even the main one does not.  Every
execution then faults in and zeroes ~26,000 new pages: 34-39 ms of system
time in a 135 ms training step on one core (`getrusage`, benchmarks/
malloc_faults.py).  With one arena (M_ARENA_MAX=1), no mmap (M_MMAP_MAX=0)
and no trimming below 2 GiB of free heap top (M_TRIM_THRESHOLD), the freed block stays in the heap
and the next execution reuses its pages: no faults, the same numbers.

The price: memory the process frees is kept for reuse, not returned to the
system until the process ends (a stage or one of its workers), so the
resident size stays at its high-water mark.

Must run before any thread allocates: glibc fixes the number of arenas at
the first thread's first malloc.  pidt/__init__.py calls `configure()` on
import, before numpy or jax start their threads (when pidt is imported
first, as the stage scripts do).  PIDT_MALLOC=system leaves glibc's
defaults; elsewhere than glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

ENV = "PIDT_MALLOC"
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # glibc's malloc.h
_KEEP = 2**31 - 1  # bytes: the largest trim threshold mallopt's int takes

_configured: bool | None = None


def configure() -> bool:
    """Apply the settings once per process; True when glibc took them."""
    global _configured
    if _configured is not None:
        return _configured
    _configured = False
    if os.environ.get(ENV, "").strip().lower() == "system" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _configured = bool(mallopt(_M_ARENA_MAX, 1) and mallopt(_M_MMAP_MAX, 0) and mallopt(_M_TRIM_THRESHOLD, _KEEP))
    return _configured
