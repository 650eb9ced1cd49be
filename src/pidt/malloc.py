"""The worker processes' malloc: jemalloc that keeps freed pages, else glibc's huge pages.

XLA:CPU allocates a program's temporaries as one block per execution
(`compiled.memory_analysis().temp_size_in_bytes`: 106 MB for the stage-one
train step) and frees it at the end.  glibc serves a block that large from
a fresh mmap (a thread's arena cannot hold it), so every execution faults
in and zeroes ~26,000 new 4 KiB pages: 37 ms of system time in a 140 ms
training step on one core (benchmarks/malloc_faults.py).

- jemalloc (the default where libjemalloc.so.2 is installed, Debian's
  `libjemalloc2`), preloaded with freed pages kept (`JEMALLOC_CONF`): the
  next execution reuses the same pages, no fault and no zeroing.  The step
  140 -> 99 ms.  A worker's footprint then stays at its peak; it lives for
  one stage.
- glibc's `glibc.malloc.hugetlb=1` (where jemalloc is missing): malloc asks
  for transparent huge pages, ~800 faults per step, the step 140 -> 114 ms.

Neither changes a number (the allocator hands out memory, not results):
docs/model.md's m rows compare the outputs.

Both are read when a process starts (LD_PRELOAD by the dynamic loader,
GLIBC_TUNABLES by glibc), so this cannot change the running process:
`worker_environment()` puts them into the environment that the stage's
worker processes (pidt.parallel) start with.  PIDT_MALLOC picks: auto (the
default: jemalloc if found, else hugetlb), jemalloc, hugetlb, or system
(the platform's malloc as it is).  What the caller set stands: a
MALLOC_CONF, a `glibc.malloc.hugetlb` tunable, a jemalloc in LD_PRELOAD.
Tried first and dropped: one glibc arena with mmap off (mallopt), which
removes the faults as well but serialises every thread's malloc on one lock
(`dvc repro` 35:50 against 34:54).
"""

from __future__ import annotations

import ctypes.util
import glob
import logging
import os
import sys
from pathlib import Path

from pidt.errors import PidtError

ENV = "PIDT_MALLOC"
MODES = ("auto", "jemalloc", "hugetlb", "system")
TUNABLE = "glibc.malloc.hugetlb"
JEMALLOC = "libjemalloc.so.2"
log = logging.getLogger(__name__)
# oversize_threshold:0 -- jemalloc gives blocks >= 8 MiB an arena of their own
# that returns its pages at once (the same fault per execution as glibc);
# dirty_decay_ms:-1 -- freed pages are kept for reuse, never returned;
# background_thread:false -- no purging thread beside XLA's.
JEMALLOC_CONF = "oversize_threshold:0,dirty_decay_ms:-1,muzzy_decay_ms:-1,background_thread:false"


def _glibc() -> bool:
    try:
        return sys.platform.startswith("linux") and os.confstr("CS_GNU_LIBC_VERSION") is not None
    except (ValueError, OSError):
        return False


def mode() -> str:
    value = os.environ.get(ENV, "").strip().lower() or "auto"
    if value not in MODES:
        raise PidtError(f"{ENV}={value!r}: expected one of {', '.join(MODES)}")
    return value


def jemalloc_path() -> str | None:
    """Where libjemalloc.so.2 is (the usual library folders, then ldconfig's cache), or None."""
    if not sys.platform.startswith("linux"):
        return None
    for pattern in (f"/usr/lib/*-linux-gnu/{JEMALLOC}", f"/usr/lib64/{JEMALLOC}", f"/usr/lib/{JEMALLOC}",
                    f"/usr/local/lib/{JEMALLOC}"):
        found = sorted(glob.glob(pattern))
        if found:
            return found[0]
    name = ctypes.util.find_library("jemalloc")  # a bare soname: the loader searches for it
    return name if name == JEMALLOC else None


def tunables(current: str | None) -> str | None:
    """GLIBC_TUNABLES with hugetlb=1 added (None: leave it as it is, e.g. the
    caller set hugetlb already, or PIDT_MALLOC=system, or not glibc)."""
    if mode() == "system" or not _glibc():
        return None
    parts = [p for p in (current or "").split(":") if p]
    if any(p.split("=")[0] == TUNABLE for p in parts):
        return None
    return ":".join(parts + [f"{TUNABLE}=1"])


def worker_env(environ) -> dict[str, str]:
    """The variables to set for worker processes started from `environ`."""
    chosen = mode()
    if chosen == "system":
        return {}
    preload = environ.get("LD_PRELOAD", "")
    if "jemalloc" in preload:
        return {}  # the caller chose jemalloc (and its settings) already
    if chosen in ("auto", "jemalloc"):
        lib = jemalloc_path()
        if lib is not None:
            out = {"LD_PRELOAD": f"{lib}:{preload}" if preload else lib}
            if "MALLOC_CONF" not in environ:
                out["MALLOC_CONF"] = JEMALLOC_CONF
            return out
        if chosen == "jemalloc":
            raise PidtError(f"{ENV}=jemalloc: {JEMALLOC} not found (Debian/Ubuntu: apt install libjemalloc2)")
    value = tunables(environ.get("GLIBC_TUNABLES"))
    return {} if value is None else {"GLIBC_TUNABLES": value}


THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"


def describe(environ, env: dict[str, str]) -> tuple[bool, str]:
    """(as good as it gets, one line): the malloc that workers started from
    `environ` with `env` added get.  Not as good: auto fell back to glibc
    (no libjemalloc.so.2), which costs ~11 % on a training step with huge
    pages (100.4 against 89.3 ms, 2-core EPYC, benchmarks/malloc_faults.py)
    and ~2x without them."""
    preload = env.get("LD_PRELOAD", environ.get("LD_PRELOAD", ""))
    if "jemalloc" in preload:
        return True, f"jemalloc ({preload.split(':')[0]})"
    tun = env.get("GLIBC_TUNABLES", environ.get("GLIBC_TUNABLES", ""))
    if f"{TUNABLE}=1" in tun:
        line = "glibc with transparent huge pages"
        try:
            if "[never]" in Path(THP_ENABLED).read_text():
                line += f" (but they are off here: {THP_ENABLED})"
        except OSError:
            pass
    else:
        line = "the system malloc as it is"
    if mode() == "auto":
        return False, (line + f": {JEMALLOC} not found, XLA's temporaries are mapped afresh at every execution; "
                       "`apt install libjemalloc2` makes a training step ~11 % faster (pidt.malloc)")
    return True, line + f" ({ENV}={mode()})"


_described = False


def worker_environment() -> None:
    """Set the malloc of the processes this one starts from now on (and say
    once per process which one it is: a warning where auto found no jemalloc)."""
    global _described
    env = worker_env(os.environ)
    if not _described:
        good, line = describe(os.environ, env)
        log.log(logging.INFO if good else logging.WARNING, "workers' malloc: %s", line)
        _described = True
    os.environ.update(env)
