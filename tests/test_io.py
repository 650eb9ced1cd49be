"""Atomic writes: a failed write never leaves a partial or missing output."""

import json
import os
import stat

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidt.io import atomic_dir, atomic_write, write_json


class Boom(Exception):
    pass


def siblings(path):
    return sorted(p.name for p in path.parent.iterdir())


def test_write_creates_file_and_parents(tmp_path):
    target = tmp_path / "a" / "b" / "out.txt"
    with atomic_write(target) as f:
        f.write("hello")
        assert not target.exists()  # invisible until the block succeeds
    assert target.read_text() == "hello"
    assert siblings(target) == ["out.txt"]


def test_exception_keeps_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(Boom):
        with atomic_write(target) as f:
            f.write("partial new content")
            raise Boom
    assert target.read_text() == "old"
    assert siblings(target) == ["out.txt"]


def test_exception_without_old_file_leaves_nothing(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(Boom):
        with atomic_write(target, "wb") as f:
            f.write(b"\x00" * 100)
            raise Boom
    assert list(tmp_path.iterdir()) == []


def test_keyboard_interrupt_is_cleaned_up_too(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(target) as f:
            f.write("x")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_permissions_follow_umask(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_write(tmp_path / "f") as f:
            f.write("x")
        with atomic_dir(tmp_path / "d") as d:
            (d / "inside").write_text("y")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "f").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755


def test_bad_mode_rejected(tmp_path):
    with pytest.raises(ValueError):
        with atomic_write(tmp_path / "f", "a"):
            pass


@settings(max_examples=25, deadline=None)
@given(st.binary(max_size=4096))
def test_binary_roundtrip(tmp_path_factory, data):
    target = tmp_path_factory.mktemp("rt") / "blob"
    with atomic_write(target, "wb") as f:
        f.write(data)
    assert target.read_bytes() == data


def test_dir_replaces_whole_directory(tmp_path):
    target = tmp_path / "shards"
    target.mkdir()
    (target / "stale.tfrecord").write_text("from an earlier run")
    with atomic_dir(target) as d:
        (d / "new.tfrecord").write_text("new")
        assert not (target / "new.tfrecord").exists()
    assert sorted(p.name for p in target.iterdir()) == ["new.tfrecord"]
    assert siblings(target) == ["shards"]


def test_dir_exception_keeps_old_directory(tmp_path):
    target = tmp_path / "shards"
    target.mkdir()
    (target / "old.tfrecord").write_text("old")
    with pytest.raises(Boom):
        with atomic_dir(target) as d:
            (d / "half.tfrecord").write_text("half")
            raise Boom
    assert sorted(p.name for p in target.iterdir()) == ["old.tfrecord"]
    assert siblings(target) == ["shards"]


def test_dir_exception_without_old_leaves_nothing(tmp_path):
    with pytest.raises(Boom):
        with atomic_dir(tmp_path / "new") as d:
            (d / "x").write_text("x")
            raise Boom
    assert list(tmp_path.iterdir()) == []


def test_write_json(tmp_path):
    target = tmp_path / "metrics" / "eval.json"
    write_json(target, {"b": 1, "a": [1.5]})
    assert json.loads(target.read_text()) == {"a": [1.5], "b": 1}
    assert target.read_text().endswith("\n")
