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
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pidt.config import ConfigError, Params, load_params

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
    the offending key instead of a traceback.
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
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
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
    run(params, args)
    return 0
