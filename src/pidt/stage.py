"""Shared entry point for the scripts in ``stages/``.

Every DVC stage is a short script ``stages/<name>.py`` whose body is::

    \"\"\"One-line description shown by --help.\"\"\"
    from pidt.stage import stage_main

    def run(params, args):
        ...

    if __name__ == "__main__":
        raise SystemExit(stage_main(__doc__, run))

so that each stage can also be run alone, with the same ``--params`` option,
the same validation of ``params.yaml`` and the same error reporting.

Errors: a stage that fails prints ONE line, ``<stage>.py: error: <message>``,
and exits non-zero (2 for a bad parameter file, 1 otherwise, 130 on Ctrl-C).
pidt's own errors (pidt.errors.PidtError: a corrupt record or shard, a NaN
where the data says valid, a non-finite loss, a bad checkpoint) carry
messages that name the file and the record or field; an OSError (missing
input, failed write) is printed as ``<path>: <reason>``.  Anything else is a
bug and says so.  ``--debug`` or ``PIDT_DEBUG=1`` re-raises instead, with the
full traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pidt.config import ConfigError, Params, load_params
from pidt.errors import PidtError
from pidt.parallel import compilation_cache_root, use_compilation_cache

RunFn = Callable[[Params, argparse.Namespace], Any]


def stage_main(
    description: str | None,
    run: RunFn,
    *,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """Parse ``--params PATH`` (and ``--help``), load the params, call ``run``.

    ``add_arguments`` may add stage-specific options. Returns the exit code;
    a bad parameter file exits with status 2 and a one-line message naming
    the offending key instead of a traceback, any error of the stage itself
    with status 1 and one line (see the module docstring).
    """
    parser = argparse.ArgumentParser(
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--params",
        type=Path,
        default=Path("params.yaml"),
        metavar="PATH",
        help="parameter file to read (default: params.yaml in the current directory)",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="on an error, show the Python traceback instead of one line (also: PIDT_DEBUG=1)",
    )
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    debug = args.debug or os.environ.get("PIDT_DEBUG", "") not in ("", "0")
    try:
        params = load_params(args.params)
    except (ConfigError, OSError) as exc:
        parser.exit(2, f"{parser.prog}: error: {args.params}: {exc}\n")
    # force: a library imported by the stage script before this call may have
    # installed a root handler at WARNING already (then basicConfig alone would
    # do nothing, and the stage's INFO lines, e.g. why a run starts over, vanish).
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", force=True)
    # JAX logs its platform probing (e.g. "Unable to initialize backend 'tpu'") at INFO.
    for noisy in ("jax._src.xla_bridge", "absl"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    # Before the stage compiles anything (pidt.parallel: why it is safe).
    use_compilation_cache(compilation_cache_root())
    undo = None if debug else _quiet_background_errors(parser.prog)
    try:
        _run_reporting_errors(parser, run, params, args, debug)
    finally:
        # A stage script exits next and keeps the hooks for its shutdown
        # (where late callbacks still report); an embedding caller (argv
        # given, e.g. a test) gets the process as it was.
        if undo is not None and argv is not None:
            undo()
    return 0


def _run_reporting_errors(parser, run, params, args, debug: bool) -> None:
    try:
        run(params, args)
    except KeyboardInterrupt:
        if debug:
            raise
        parser.exit(130, f"{parser.prog}: interrupted\n")
    except SystemExit as exc:
        # A library's `raise SystemExit("message")` is an error message too.
        if debug or not isinstance(exc.code, str):
            raise
        parser.exit(1, f"{parser.prog}: error: {one_line(exc.code)}\n")
    except Exception as exc:
        if debug:
            raise
        parser.exit(1, f"{parser.prog}: error: {describe_error(exc)}\n")


def _quiet_background_errors(prog: str) -> Callable[[], None]:
    """Libraries log their threads' exceptions with a traceback (orbax on a
    failed asynchronous save), or report them from native callbacks as
    unraisable (tensorstore: dozens of "Event loop is closed" after such a
    save).  Makes each one line, printed once; returns a function that undoes
    it.  Tracebacks are for --debug."""
    handlers = list(logging.getLogger().handlers)
    for handler in handlers:
        handler.addFilter(_without_traceback)
    old = sys.excepthook, threading.excepthook, sys.unraisablehook
    sys.excepthook, threading.excepthook, sys.unraisablehook = _background_error_printer(prog)

    def undo() -> None:
        for handler in handlers:
            handler.removeFilter(_without_traceback)
        sys.excepthook, threading.excepthook, sys.unraisablehook = old

    return undo


def _background_error_printer(prog: str):
    seen: set[tuple] = set()

    def report(exc_type, exc, where: str) -> None:
        text = one_line(exc)
        # Once per kind: tensorstore repeats one failure per array, each
        # message differing only in the array's slice and spec.
        key = (where, exc_type.__name__, text[:40])
        if key not in seen:
            seen.add(key)
            text = text if len(text) <= 200 else text[:200] + "..."
            print(f"{prog}: warning: {where}: {exc_type.__name__}: {text}", file=sys.stderr, flush=True)

    def excepthook(exc_type, exc, tb):
        report(exc_type, exc, "in a native callback")

    def thread_excepthook(args):
        if args.exc_type is not SystemExit:
            name = args.thread.name if args.thread is not None else "?"
            report(args.exc_type, args.exc_value, f"in thread {name}")

    def unraisablehook(args):
        report(args.exc_type, args.exc_value, "ignored in a callback")

    return excepthook, thread_excepthook, unraisablehook


def _without_traceback(record: logging.LogRecord) -> bool:
    record.exc_info, record.exc_text, record.stack_info = None, None, None
    return True


def one_line(text: str) -> str:
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def describe_error(exc: BaseException) -> str:
    """The one-line message `stage_main` prints for `exc`."""
    if isinstance(exc, PidtError):
        return one_line(exc)
    if isinstance(exc, OSError):
        # str() of an OSError with a filename is "[Errno 27] File too large: 'x'".
        if exc.filename is not None and exc.strerror:
            return one_line(f"{exc.filename}: {exc.strerror}")
        return one_line(exc)
    return one_line(f"unexpected {type(exc).__name__}: {exc} (a bug in pidt? rerun with --debug "
                    "or PIDT_DEBUG=1 for the traceback)")
