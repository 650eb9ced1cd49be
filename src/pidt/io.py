"""Atomic file and directory writes for stage outputs.

A stage killed half-way (Ctrl-C, out of memory, a crash) must never leave a
truncated output behind that DVC or the next stage would take for a finished
one. Outputs are therefore written to a hidden temporary sibling in the same
directory (so the final rename stays on one filesystem) and moved into place
with ``os.replace`` only once writing succeeded.

A write that fails (disk full, ``ulimit -f``, ...) raises an OSError that
names the output path: Python's own ``f.write`` errors name no file, and a
user who only reads "File too large" does not know where to look.

A stage killed outright (SIGKILL, power cut) cannot clean up, so its hidden
temporaries stay behind; they carry the writer's process id, and the next
write of the same path removes those whose process is gone.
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


_TEMP_TAGS = ("tmp", "tmpdir", "old")


def _temp_sibling(path: Path, tag: str) -> Path:
    # Hidden and random, so parallel writers and globbing readers (e.g.
    # `*.tfrecord`) never see it; the pid tells a dead writer's leftover.
    return path.with_name(f".{path.name}.{tag}-{os.getpid()}-{secrets.token_hex(4)}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def remove_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Removes the temporaries of `path` left by writers that no longer run
    (a killed stage); returns what was removed."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    prefix = f".{path.name}."
    for entry in path.parent.iterdir():
        name = entry.name
        if not name.startswith(prefix):
            continue
        tag, _, rest = name[len(prefix):].partition("-")
        pid = rest.split("-", 1)[0]
        if tag not in _TEMP_TAGS or not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
        removed.append(entry)
    return removed


def naming_path(exc: OSError, path: str | os.PathLike) -> OSError:
    """`exc` if it names a file already, else the same error naming `path`."""
    if exc.filename is not None or exc.errno is None:
        return exc
    named = OSError(exc.errno, exc.strerror, os.fspath(path))  # the errno picks the subclass
    named.__cause__ = exc
    return named


@contextlib.contextmanager
def errors_name(path: str | os.PathLike) -> Iterator[None]:
    """Within the block, an OSError that names no file is re-raised naming `path`."""
    try:
        yield
    except OSError as exc:
        named = naming_path(exc, path)
        if named is exc:
            raise
        raise named from exc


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
    remove_stale_temps(path)
    tmp = _temp_sibling(path, "tmp")
    # os.open with 0o666 lets the umask decide permissions, as a plain open()
    # would; tempfile would create the file 0600.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        binary = "b" in mode
        with errors_name(path), os.fdopen(fd, "wb" if binary else "w",
                                          encoding=None if binary else encoding) as f:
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
    remove_stale_temps(path)
    tmp = _temp_sibling(path, "tmpdir")
    os.mkdir(tmp, 0o777)  # umask applies, as for a normal mkdir
    try:
        # A write inside that fails without naming its file is reported
        # under `path`, the output the user knows (not the hidden temporary).
        with errors_name(path):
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
