"""Transparent huge pages for the worker processes' malloc (glibc.malloc.hugetlb=1).

XLA:CPU allocates a program's temporaries as one block per execution
(`compiled.memory_analysis().temp_size_in_bytes`: 106 MB for the stage-one
train step) and frees it at the end.  glibc serves a block that large from
a fresh mmap, so every execution faults in and zeroes ~26,000 new 4 KiB
pages: 34 ms of system time in a 130 ms training step on one core.  With
glibc's tunable `glibc.malloc.hugetlb=1` malloc asks the kernel for
transparent huge pages (madvise): 2 MiB pages, ~800 faults per step, the
step 130 -> 106 ms (benchmarks/malloc_faults.py), the same numbers.

glibc reads its tunables once, when a process starts, so this cannot change
the running process: `worker_environment()` puts the tunable into the
environment that the stage's worker processes (pidt.parallel) start with.
PIDT_MALLOC=system leaves glibc's defaults.  Tried first and dropped: one
malloc arena with mmap off (mallopt), which removes the faults as well but
serialises every thread's malloc on one lock; `dvc repro` took 35:50 against
34:54 (docs/model.md).
"""

from __future__ import annotations

import os
import sys

ENV = "PIDT_MALLOC"
TUNABLE = "glibc.malloc.hugetlb"


def _glibc() -> bool:
    try:
        return sys.platform.startswith("linux") and os.confstr("CS_GNU_LIBC_VERSION") is not None
    except (ValueError, OSError):
        return False


def tunables(current: str | None) -> str | None:
    """GLIBC_TUNABLES with hugetlb=1 added (None: leave it as it is, e.g. the
    caller set hugetlb already, or PIDT_MALLOC=system, or not glibc)."""
    if os.environ.get(ENV, "").strip().lower() == "system" or not _glibc():
        return None
    parts = [p for p in (current or "").split(":") if p]
    if any(p.split("=")[0] == TUNABLE for p in parts):
        return None
    return ":".join(parts + [f"{TUNABLE}=1"])


def worker_environment() -> None:
    """Set GLIBC_TUNABLES for the processes this one starts from now on."""
    value = tunables(os.environ.get("GLIBC_TUNABLES"))
    if value is not None:
        os.environ["GLIBC_TUNABLES"] = value
