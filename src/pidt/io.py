"""Atomic file and directory writes for stage outputs.

A stage killed half-way (Ctrl-C, out of memory, a crash) must never leave a
truncated output behind that DVC or the next stage would take for a finished
one. Outputs are therefore written to a hidden temporary sibling in the same
directory (so the final rename stays on one filesystem) and moved into place
with ``os.replace`` only once writing succeeded.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def _temp_sibling(path: Path, tag: str) -> Path:
    # Hidden and random, so parallel writers and globbing readers (e.g.
    # `*.tfrecord`) never see it.
    return path.with_name(f".{path.name}.{tag}-{secrets.token_hex(4)}")


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike, mode: str = "w", encoding: str | None = "utf-8"
) -> Iterator[IO[Any]]:
    """Open ``path`` for writing so that it appears complete or not at all.

    ``mode`` is ``"w"`` (text) or ``"wb"`` (binary). If the block raises, the
    temporary file is removed and an existing ``path`` is left untouched.
    """
    if mode not in ("w", "wt", "wb"):
        raise ValueError(f"atomic_write supports modes 'w' and 'wb', not {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, "tmp")
    # os.open with 0o666 lets the umask decide permissions, as a plain open()
    # would; tempfile would create the file 0600.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        binary = "b" in mode
        with os.fdopen(fd, "wb" if binary else "w", encoding=None if binary else encoding) as f:
            yield f
            f.flush()
            # Data on disk before the rename, or a power cut could leave an
            # empty file under the final name.
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary directory that becomes ``path`` on success.

    An existing ``path`` is replaced as a whole (nothing stale survives from a
    previous run). If the block raises, the temporary directory is deleted and
    the old ``path`` stays as it was. Replacing a non-empty directory takes two
    renames (old out of the way, new in), so there is a moment where ``path``
    is absent — but never a moment where it is half-written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, "tmpdir")
    os.mkdir(tmp, 0o777)  # umask applies, as for a normal mkdir
    try:
        yield tmp
        if path.exists():
            old = _temp_sibling(path, "old")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write ``obj`` as pretty, key-sorted JSON (e.g. DVC metrics)."""
    with atomic_write(path) as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")
