"""Shared fixtures and test-wide environment.

The environment is set here, at import time, because conftest.py is imported
before any test module: JAX and TensorFlow-style logging read these variables
once, when they load.
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# Tests are meant to be deterministic and runnable anywhere, so they use the
# CPU unless the caller asks for a platform explicitly (e.g. on a GPU box).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One persistent XLA compilation cache for the whole session, its own
# subprocesses included (the stage scripts under `dvc repro` in
# test_dvc_pipeline compile the same programs once per process otherwise).
# Entries are keyed by the program, so a hit runs the same executable: it
# changes compile time only, never results. Removed at exit. Every program is
# kept, however fast it compiled: jax's default keeps those over 1 s and the
# suite's 0.5 s left ~400 small ones to compile again in each stage process of
# test_dvc_pipeline (~24 s in its first `dvc repro` alone, 2026-12-24).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="pidt-test-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")


def pytest_collection_modifyitems(config, items):
    """Tests marked `long` first, the rest in collection order (a stable sort).
    Under `--dist loadfile --no-loadscope-reorder` (pyproject) the xdist
    processes take files in this order, so the longest files start at once and
    the other process's files fill the time beside them. xdist's own order (most
    tests first) put the one-test pipeline file last, where it ran alone (13.8
    min, the other process idle for 12.2 of them: a run of the suite,
    2026-12-24). tests/test_suite_order.py checks the order under the addopts."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


REPO_ROOT = Path(__file__).resolve().parent.parent
# Real scenarios live outside the repository (their licence forbids copying
# them in): by default in ../shared beside the checkout.
SHARED_DIR = REPO_ROOT.parent / "shared"


def _existing_dir(path: Path, what: str) -> Path:
    if not path.is_dir() or not any(path.iterdir()):
        pytest.skip(f"{what} not found at {path}")
    return path


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def womd_dir() -> Path:
    """Directory of real WOMD tf.Example scenarios ($PIDT_WOMD_DIR overrides)."""
    path = Path(os.environ.get("PIDT_WOMD_DIR", SHARED_DIR / "data" / "womd"))
    return _existing_dir(path, "real WOMD scenarios (set PIDT_WOMD_DIR)")


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """Per-scenario numbers computed by the original Waymax ($PIDT_REFERENCE_DIR overrides)."""
    path = Path(os.environ.get("PIDT_REFERENCE_DIR", SHARED_DIR / "reference"))
    return _existing_dir(path, "Waymax reference outputs (set PIDT_REFERENCE_DIR)")


OFFICIAL_SCENARIO = "a3bb37c25ce56418.tfrecord"  # Waymo's own one-scenario test file


@pytest.fixture(scope="session")
def official_file(womd_dir) -> Path:
    path = womd_dir / OFFICIAL_SCENARIO
    if not path.exists():
        pytest.skip(f"{path} not found")
    return path


@pytest.fixture(scope="session")
def official_scenario(official_file):
    from pidt import womd

    return next(womd.read_scenarios(official_file))
