"""Faults and bad input: errors that cross process boundaries, the one-line
reports of stage_main, damaged shards and checkpoints, resumed curves.

The heavy end-to-end check (SIGKILL, corruption and EFBIG on every stage of
the toy pipeline under `dvc repro`) is benchmarks/faults.py; this is its fast
subset (docs/reliability.md).
"""

import json
import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pidt import extract, records
from pidt.errors import PidtError
from pidt.stage import stage_main
from pidt.womd.tfrecord import RecordError, iter_records, write_records


def _all_subclasses(cls):
    out = set()
    for sub in cls.__subclasses__():
        out |= {sub} | _all_subclasses(sub)
    return out


def _one_of_each_error():
    from pidt.baselines.run import NonFiniteBaselineLoss
    from pidt.config import ConfigError
    from pidt.records import RecordLayoutError, ShardError
    from pidt.train import CheckpointError, NonFiniteLossError
    from pidt.womd.reader import ScenarioFormatError

    return [RecordError("a.tfrecord", 3, "payload CRC mismatch (corrupt data)"),
            ScenarioFormatError("a.tfrecord", 2, "state/current/x", "non-finite value nan"),
            RecordLayoutError("s.array_record: record 1: bad magic"),
            ShardError("s.array_record: record 1: chunk data hash mismatch"),
            NonFiniteLossError("non-finite loss nan at step 3"),
            CheckpointError("ckpt/4: cannot restore the checkpoint"),
            ConfigError("reward.overlpa: unknown key"),
            NonFiniteBaselineLoss("baselines dqn_idm seed 0: non-finite loss nan at iteration 7")]


def test_every_pidt_error_survives_pickling():
    errors = _one_of_each_error()
    # A new error class must be added above: each one may be raised in a worker.
    assert {type(e) for e in errors} == _all_subclasses(PidtError)
    for e in errors:
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is type(e) and str(back) == str(e) and back.__dict__ == e.__dict__
    rec = pickle.loads(pickle.dumps(errors[0]))
    assert (rec.path, rec.index, rec.reason) == ("a.tfrecord", 3, "payload CRC mismatch (corrupt data)")


def _flip_payload_byte(path, record):
    spans, pos, data = [], 0, bytearray(path.read_bytes())
    while pos < len(data):
        length = int.from_bytes(data[pos:pos + 8], "little")
        spans.append((pos + 12, length))
        pos += 12 + length + 4
    offset, length = spans[record]
    data[offset + length // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture
def two_files_one_corrupt(tmp_path, womd_dir):
    """good.tfrecord (2 records) and bad.tfrecord whose record 1 has a flipped byte."""
    payloads = [next(iter_records(f)) for f in sorted(womd_dir.glob("*.tfrecord"))[:4]]
    inputs = tmp_path / "in"
    inputs.mkdir()
    write_records(inputs / "a_good.tfrecord", payloads[:2])
    write_records(inputs / "b_bad.tfrecord", payloads[2:])
    _flip_payload_byte(inputs / "b_bad.tfrecord", 1)
    return inputs


def test_bad_record_through_the_worker_pool_names_file_and_record(tmp_path, two_files_one_corrupt):
    # Before RecordError pickled, this died with BrokenProcessPool.
    with pytest.raises(RecordError, match=r"b_bad\.tfrecord: record 1: payload CRC mismatch"):
        extract.extract_split(str(two_files_one_corrupt / "*.tfrecord"), tmp_path / "out", 1.0, workers=2)
    m = extract.extract_split(str(two_files_one_corrupt / "*.tfrecord"), tmp_path / "out2", 1.0, workers=2,
                              on_error="skip")
    assert m["num_scenarios"] == 3 and m["num_skipped"] == 1 and m["skipped"][0]["index"] == 1


def _run_stage(repo_root, cwd, script, *args):
    env = dict(os.environ)
    env.pop("PIDT_DEBUG", None)
    return subprocess.run([sys.executable, str(repo_root / "stages" / script), *args], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=300)


def _last_line(stderr):
    return [line for line in stderr.splitlines() if line.strip()][-1]


def test_extract_stage_reports_the_corrupt_record_in_one_line(tmp_path, repo_root, two_files_one_corrupt):
    (tmp_path / "params.yaml").write_text(textwrap.dedent(f"""\
        data:
          womd:
            train: '{two_files_one_corrupt}/*.tfrecord'
            validation: '{two_files_one_corrupt}/a_good.tfrecord'
        extract:
          workers: 2
          train_fraction: 1.0
        """))
    r = _run_stage(repo_root, tmp_path, "extract.py")
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert _last_line(r.stderr) == (f"extract.py: error: {two_files_one_corrupt}/b_bad.tfrecord: record 1: "
                                    "payload CRC mismatch (corrupt data)")
    assert not (tmp_path / "data" / "scenarios").exists()


def test_stage_before_its_input_exists_is_one_line(tmp_path, repo_root):
    (tmp_path / "params.yaml").write_text("synth: {seed: 0}\n")
    r = _run_stage(repo_root, tmp_path, "rollout.py")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert _last_line(r.stderr) == ("rollout.py: error: data/scenarios/train: no *.array_record shards "
                                    "(run stages/extract.py first)")
    debug = _run_stage(repo_root, tmp_path, "rollout.py", "--debug")
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "FileNotFoundError" in debug.stderr
    assert not (tmp_path / "data" / "expert").exists() and not list((tmp_path / "data").glob(".*"))


@pytest.mark.parametrize("exc, line", [
    (RecordError("x.tfrecord", 4, "truncated payload"), "x.tfrecord: record 4: truncated payload"),
    (OSError(27, "File too large", "data/expert"), "data/expert: File too large"),
    (FileNotFoundError("data/x: no shards"), "data/x: no shards"),
    (records.ShardError("s: record 1:\nsecond line"), "s: record 1:; second line"),
    (ZeroDivisionError("division by zero"), "unexpected ZeroDivisionError: division by zero"),
])
def test_stage_main_prints_one_line_with_status_1(tmp_path, capsys, monkeypatch, exc, line):
    monkeypatch.delenv("PIDT_DEBUG", raising=False)
    (tmp_path / "p.yaml").write_text("synth: {seed: 0}\n")

    def run(params, args):
        raise exc

    with pytest.raises(SystemExit) as stop:
        stage_main("t", run, argv=["--params", str(tmp_path / "p.yaml")])
    assert stop.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ": error: " in err[0] and err[0].split(": error: ", 1)[1].startswith(line)


def test_debug_flag_or_env_shows_the_traceback(tmp_path, monkeypatch):
    (tmp_path / "p.yaml").write_text("synth: {seed: 0}\n")

    def run(params, args):
        raise RecordError("x.tfrecord", 1, "bad")

    with pytest.raises(RecordError):
        stage_main("t", run, argv=["--params", str(tmp_path / "p.yaml"), "--debug"])
    monkeypatch.setenv("PIDT_DEBUG", "1")
    with pytest.raises(RecordError):
        stage_main("t", run, argv=["--params", str(tmp_path / "p.yaml")])


def test_stage_main_leaves_process_hooks_as_found_when_embedded(tmp_path, monkeypatch):
    import threading

    monkeypatch.delenv("PIDT_DEBUG", raising=False)
    (tmp_path / "p.yaml").write_text("synth: {seed: 0}\n")
    before = (sys.excepthook, threading.excepthook, sys.unraisablehook)
    stage_main("t", lambda p, a: None, argv=["--params", str(tmp_path / "p.yaml")])
    assert (sys.excepthook, threading.excepthook, sys.unraisablehook) == before


# --- damaged shards --------------------------------------------------------


@pytest.fixture
def shard(tmp_path):
    """3 records of 100 kB random bytes (incompressible: each its own span of the file)."""
    path = tmp_path / "s.array_record"
    w = records.ShardFile(path)
    rng = np.random.default_rng(0)
    for _ in range(3):
        w.write(rng.bytes(100_000))
    w.close()
    return path


def test_flipped_byte_names_shard_and_record(shard):
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside record 1
    shard.write_bytes(bytes(data))
    it = records.iter_shard(shard)
    assert next(it)[0] == f"{shard}: record 0"
    with pytest.raises(records.ShardError, match=rf"{shard}: record 1: .*hash mismatch"):
        next(it)

    from pidt.data.loader import EpisodeSource

    src = EpisodeSource([shard])
    with pytest.raises(records.ShardError, match=rf"{shard}: record 1: .*hash mismatch"):
        src[1]


def test_truncated_shard_is_named_not_read_as_empty(shard):
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    # The reader opens a truncated shard without an error and counts 0 records.
    with pytest.raises(records.ShardError, match=rf"{shard}: cannot open the shard"):
        list(records.iter_shard(shard))
    from pidt.data.loader import EpisodeSource

    with pytest.raises(records.ShardError, match=rf"{shard}: cannot open the shard"):
        EpisodeSource([shard])


# --- failed writes (EFBIG, as under `ulimit -f`) ----------------------------

_EFBIG_SCRIPT = """
import json, os, resource, sys
from pathlib import Path
from pidt import records
from pidt.io import atomic_dir, atomic_write
out = Path(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (10_000, 10_000))
got = {}
try:
    with atomic_write(out / "file.bin", "wb") as f:
        f.write(b"x" * 50_000)
except OSError as e:
    got["atomic_write"] = [e.errno, e.filename]
try:
    with atomic_dir(out / "dir") as d:
        (d / "big.bin").write_bytes(b"x" * 50_000)
except OSError as e:
    got["atomic_dir"] = [e.errno, e.filename]
try:
    w = records.ShardFile(out / "s.array_record")
    for _ in range(5):
        w.write(os.urandom(30_000))
    w.close()
except records.ShardError as e:
    got["shard"] = str(e)
print(json.dumps(got))
"""


def test_failed_writes_name_the_path_and_keep_the_old_output(tmp_path):
    import errno

    (tmp_path / "file.bin").write_bytes(b"old")
    (tmp_path / "dir").mkdir()
    (tmp_path / "dir" / "old.txt").write_text("old")
    r = subprocess.run([sys.executable, "-c", _EFBIG_SCRIPT, str(tmp_path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["atomic_write"] == [errno.EFBIG, str(tmp_path / "file.bin")]
    assert got["atomic_dir"] == [errno.EFBIG, str(tmp_path / "dir")]
    assert got["shard"].startswith(f"{tmp_path / 's.array_record'}: cannot write: ") and "File too large" in got["shard"]
    assert (tmp_path / "file.bin").read_bytes() == b"old"
    assert [p.name for p in (tmp_path / "dir").iterdir()] == ["old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_temporaries_of_a_killed_writer_are_removed(tmp_path):
    from pidt.io import atomic_dir

    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f".out.tmpdir-{dead.pid}-0a1b2c3d"
    stale.mkdir()
    (stale / "half.bin").write_bytes(b"partial")
    live = tmp_path / f".out.tmpdir-{os.getpid()}-0a1b2c3d"  # a writer that still runs
    live.mkdir()
    other = tmp_path / f".other.tmpdir-{dead.pid}-0a1b2c3d"  # another output's
    other.mkdir()
    with atomic_dir(tmp_path / "out") as d:
        (d / "new.bin").write_bytes(b"new")
    assert not stale.exists() and live.exists() and other.exists()
    assert (tmp_path / "out" / "new.bin").read_bytes() == b"new"


# --- checkpoints -----------------------------------------------------------


def test_truncated_checkpoint_is_a_checkpoint_error_naming_it(tmp_path):
    import jax.numpy as jnp
    import orbax.checkpoint as ocp
    from jax.sharding import NamedSharding, PartitionSpec

    from pidt import train

    state = {"w": jnp.arange(20000, dtype=jnp.float32).reshape(100, 200), "step": jnp.zeros((), jnp.int32)}
    mngr = train.checkpoint_manager(tmp_path / "ckpt", 2)
    mngr.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave({})))
    mngr.wait_until_finished()
    metadata = tmp_path / "ckpt" / "3" / "state" / "_METADATA"
    metadata.write_bytes(metadata.read_bytes()[:40])
    sharding = NamedSharding(train.data_mesh(), PartitionSpec())
    with pytest.raises(train.CheckpointError, match=r"ckpt/3: cannot restore the checkpoint"):
        train._restore(mngr, 3, state, sharding)
    mngr.close()


def test_restore_from_a_missing_folder_creates_nothing(tmp_path):
    from pidt import train

    with pytest.raises(FileNotFoundError, match="no such checkpoint folder"):
        train.restore_model(tmp_path / "nope" / "checkpoints", None)
    assert not (tmp_path / "nope").exists()


# --- curves of a resumed run -------------------------------------------------


def test_trim_live_history_drops_rows_after_the_resume_point(tmp_path):
    from pidt.runs import trim_live_history

    tsv = tmp_path / "plots" / "metrics" / "train" / "loss.tsv"
    tsv.parent.mkdir(parents=True)
    tsv.write_text("step\tloss\n1\t0.5\n2\t0.4\n3\t0.3\n4\t0.2")  # the last row cut by a kill
    (tmp_path / "metrics.json").write_text('{"step": 3, "train": {"lo')  # cut short too
    trim_live_history(tmp_path, 2)
    assert tsv.read_text() == "step\tloss\n1\t0.5\n2\t0.4\n"
    assert not (tmp_path / "metrics.json").exists()
    trim_live_history(tmp_path, 2)  # idempotent
    assert tsv.read_text() == "step\tloss\n1\t0.5\n2\t0.4\n"


def test_resumable_stages_keep_their_curves(repo_root):
    # DVC deletes a non-persistent output before it reruns a stage: the
    # curves of an interrupted, resumed run would then start at the resume.
    import yaml

    stages = yaml.safe_load((repo_root / "dvc.yaml").read_text())["stages"]
    for name in ("train_dt", "adapt"):
        outs = [next(iter(o.items())) for o in stages[name]["outs"] + stages[name]["plots"]]
        assert all(opts.get("persist") for _, opts in outs), (name, outs)
