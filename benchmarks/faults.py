"""Fault injection over the whole DVC pipeline at toy size (docs/reliability.md).

Builds a temporary git + DVC repository from this checkout (dvc.yaml, stages/,
src/, params.yaml merged with the toy sizes of tests/test_dvc_pipeline.py),
runs `dvc repro` once uninterrupted (the reference), then, for every stage,
on a fresh copy of the reference repository each time:

  kill     SIGKILL the whole `dvc repro -s <stage>` process group at a point
           (early, mid-write, during a checkpoint save, ...), check that no
           partial output is left where DVC or the next stage would take it
           for a finished one, rerun `dvc repro -s <stage>`, and check the
           stage's outputs equal the reference's (file hashes; orbax
           checkpoints by their array values and JSON items, since orbax
           stamps commit times into its metadata) and no temporaries remain;
  corrupt  damage one of the stage's inputs (a flipped byte in a tfrecord or
           an array_record shard, a truncated file, NaN positions marked
           valid, NaN observations, a truncated orbax checkpoint), run the
           stage with data.on_error raise and skip, and check for the
           one-line error (stage, file, record or field; exit status 1; no
           traceback) or the counted skip, with the stage's previous outputs
           untouched;
  write    make the stage's writes fail with EFBIG (RLIMIT_FSIZE, as
           `ulimit -f` does; set from the start, or on the running process
           once its first checkpoint is committed) and check for the one-line
           error naming the path, the previous outputs intact and, for the
           resumable stages, a rerun that ends equal to the reference.

Every `dvc repro` here is `-f -s --no-run-cache <stage>`: otherwise DVC may
restore the reference outputs from its cache or run cache instead of running
the stage, which would test DVC, not the stage.

    python benchmarks/faults.py                   # all stages (~25 min on 2 busy cores)
    python benchmarks/faults.py --stages extract,rollout
    python benchmarks/faults.py --write-doc       # also rewrite the table in docs/reliability.md

Last line: JSON summary ({"cases", "passed", "failed", "seconds", ...}).
Exit status 1 if any case failed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import glob
import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from test_dvc_pipeline import TOY, _merge  # noqa: E402  (the toy sizes CI uses)

# The toy pipeline, plus what the faults need: two extract workers (the
# process-pool path), and checkpoints at step 2 of 4 so that a run can be
# killed between two checkpoints and during a save.
HARNESS_PARAMS = _merge(json.loads(json.dumps(TOY)), {
    "extract": {"workers": 2},
    "train": {"steps": 4, "checkpoint_every": 2, "keep_checkpoints": 2},
})
STAGES = ("synthesize", "extract", "rollout", "train_dt", "adapt", "evaluate")
DOC = ROOT / "docs" / "reliability.md"
DOC_BEGIN, DOC_END = "<!-- faults.py table: begin -->", "<!-- faults.py table: end -->"
TEMP_RE = re.compile(r"^\..+\.(tmp|tmpdir|old)-(\d+-)?[0-9a-f]+$|orbax-checkpoint-tmp")


class Failure(Exception):
    """A case's check failed; the message says which."""


# ---------------------------------------------------------------------------
# Digests: what "equal outputs" means


def _checkpoint_digest(step_dir: Path) -> str:
    """Array values and JSON items of one orbax checkpoint step (its
    _CHECKPOINT_METADATA holds commit times, and OCDBT file names are random)."""
    import jax
    import orbax.checkpoint as ocp

    try:
        tree = ocp.StandardCheckpointer().restore(step_dir.absolute() / "state")
    except Exception:  # a damaged one (a corruption case): its files' bytes then
        h = hashlib.sha256()
        for p in sorted(step_dir.rglob("*")):
            if p.is_file() and p.name != "_CHECKPOINT_METADATA":
                h.update(p.read_bytes())
        return "unreadable:" + h.hexdigest()[:16]
    h = hashlib.sha256()

    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update((step_dir / "meta" / "metadata").read_bytes())
    return "values:" + h.hexdigest()[:16]


def digests(repo: Path, roots: list[str]) -> dict[str, str]:
    """{relative path: digest} of every file under `roots` (checkpoint steps
    as one entry each)."""
    out: dict[str, str] = {}
    for root in roots:
        base = repo / root
        if base.is_file():
            out[root] = hashlib.sha256(base.read_bytes()).hexdigest()[:16]
            continue
        for dirpath, dirnames, filenames in os.walk(base):
            d = Path(dirpath)
            if d.parent.name == "checkpoints" and d.name.isdigit():
                out[str(d.relative_to(repo))] = _checkpoint_digest(d)
                dirnames[:] = []
                continue
            for name in filenames:
                p = d / name
                out[str(p.relative_to(repo))] = hashlib.sha256(p.read_bytes()).hexdigest()[:16]
    return out


def diff(got: dict, want: dict) -> list[str]:
    lines = [f"missing {k}" for k in sorted(set(want) - set(got))]
    lines += [f"extra {k}" for k in sorted(set(got) - set(want))]
    lines += [f"differs {k}" for k in sorted(set(got) & set(want)) if got[k] != want[k]]
    return lines


def leftovers(repo: Path) -> list[str]:
    """Hidden temporaries of pidt.io and orbax anywhere in the workspace."""
    found = []
    for dirpath, dirnames, filenames in os.walk(repo):
        if Path(dirpath) == repo:
            dirnames[:] = [d for d in dirnames if d not in (".git", ".dvc")]
        found += [str((Path(dirpath) / n).relative_to(repo)) for n in dirnames + filenames if TEMP_RE.search(n)]
    return sorted(found)


# ---------------------------------------------------------------------------
# Damage


def _tfrecord_spans(path: Path) -> list[tuple[int, int]]:
    """(payload offset, payload length) of each record of a TFRecord file."""
    import struct

    data, spans, pos = path.read_bytes(), [], 0
    while pos < len(data):
        (length,) = struct.unpack("<Q", data[pos:pos + 8])
        spans.append((pos + 12, length))
        pos += 12 + length + 4
    return spans


def flip_tfrecord_byte(path: Path, record: int) -> None:
    offset, length = _tfrecord_spans(path)[record]
    data = bytearray(path.read_bytes())
    data[offset + length // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def truncate_tfrecord(path: Path) -> int:
    """Cuts the last record in half; returns its index."""
    spans = _tfrecord_spans(path)
    offset, length = spans[-1]
    path.write_bytes(path.read_bytes()[:offset + length // 2])
    return len(spans) - 1


def nan_position_record(path: Path, record: int) -> int:
    """Sets the SDC's current x to NaN (still marked valid) in one record, with
    valid framing (so only the content check can catch it); returns the SDC row."""
    from tensorflow_datasets.proto import tf_example_pb2

    from pidt.womd.tfrecord import iter_records, write_records

    payloads = list(iter_records(path))
    ex = tf_example_pb2.Example()
    ex.ParseFromString(payloads[record])
    feats = ex.features.feature
    sdc = list(feats["state/is_sdc"].int64_list.value).index(1)
    assert feats["state/current/valid"].int64_list.value[sdc] == 1
    feats["state/current/x"].float_list.value[sdc] = float("nan")
    payloads[record] = ex.SerializeToString()
    write_records(path, payloads)
    return sdc


def _failing_records(path: Path) -> list[int]:
    from array_record.python.array_record_module import ArrayRecordReader

    reader = ArrayRecordReader(str(path))
    bad = []
    for i in range(reader.num_records()):
        try:
            reader.read([i])
        except RuntimeError:
            bad.append(i)
    reader.close()
    return bad


def flip_array_record_byte(path: Path, record: int) -> None:
    """Flips one byte inside record `record`'s chunk (found by trying: the
    format does not expose chunk offsets), so that only that record fails."""
    data = path.read_bytes()
    for k in range(1, 256):
        offset = len(data) * k // 256
        damaged = bytearray(data)
        damaged[offset] ^= 0xFF
        path.write_bytes(bytes(damaged))
        if _failing_records(path) == [record]:
            return
    path.write_bytes(data)
    raise RuntimeError(f"no byte of {path} spoils exactly record {record}")


def truncate_file(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def nan_episodes(path: Path) -> None:
    """Rewrites an episode shard with NaN SDC observations in every record
    (valid records, valid shard: only training can notice)."""
    from pidt import episodes, records

    eps = [episodes.decode_episode(payload, where) for where, payload in records.iter_shard(path)]
    path.unlink()
    writer = records.ShardFile(path)
    for arrays, meta in eps:
        arrays = dict(arrays)
        arrays["obs.sdc"] = np.full_like(arrays["obs.sdc"], np.nan)
        writer.write(records.encode(episodes.EPISODE_KIND, episodes.EPISODE_VERSION, arrays, meta))
    writer.close()


def truncate_checkpoint(step_dir: Path) -> Path:
    """Truncates the largest array file of an orbax checkpoint step that its
    restore reads (OCDBT keeps some files a restore never opens: cutting
    those changes nothing, which the harness checked), else its _METADATA."""
    files = sorted((p for p in (step_dir / "state").rglob("*") if p.is_file() and "/d/" in str(p)),
                   key=lambda p: -p.stat().st_size)
    for f in files:
        data = f.read_bytes()
        truncate_file(f)
        if _checkpoint_digest(step_dir).startswith("unreadable:"):
            return f
        f.write_bytes(data)
    f = step_dir / "state" / "_METADATA"
    truncate_file(f)
    return f


# ---------------------------------------------------------------------------
# Running


@dataclasses.dataclass
class Run:
    rc: int
    stdout: str
    stderr: str
    seconds: float
    fired: bool = False  # the kill or limit trigger fired

    @property
    def last_line(self) -> str:
        lines = [line for line in self.stderr.replace("\r", "\n").splitlines() if line.strip()]
        return lines[-1] if lines else ""


def _session_procs(sid: int) -> list[tuple[int, str]]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            if os.getsid(int(d)) != sid:
                continue
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ProcessLookupError):
            continue
        out.append((int(d), cmd))
    return out


class Trigger:
    """When to act on a running command: poll(repo, session id) -> bool."""

    def __init__(self, name: str, poll: Callable[[Path, int], bool]):
        self.name, self.poll = name, poll


def after_start(stage: str, seconds: float) -> Trigger:
    seen = {"scanned": 0.0}

    def poll(repo, sid):
        now = time.monotonic()
        if "t" not in seen:
            if now - seen["scanned"] < 0.05:  # scanning /proc costs; 50 ms is precise enough here
                return False
            seen["scanned"] = now
            if any(f"stages/{stage}.py" in cmd for _, cmd in _session_procs(sid)):
                seen["t"] = now
            return False
        return now - seen["t"] >= seconds

    return Trigger(f"{seconds:g} s after the stage starts", poll)


def when_exists(pattern: str, what: str) -> Trigger:
    return Trigger(what, lambda repo, sid: bool(glob.glob(str(repo / pattern), include_hidden=True)))


class Harness:
    def __init__(self, work: Path):
        self.work = work
        self.ref = work / "reference"
        self.env = dict(os.environ, DVC_NO_ANALYTICS="1", JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL="3",
                        JAX_COMPILATION_CACHE_DIR=str(work / "jax-cache"),
                        GIT_AUTHOR_NAME="faults", GIT_AUTHOR_EMAIL="f@f", GIT_COMMITTER_NAME="faults",
                        GIT_COMMITTER_EMAIL="f@f")
        self.env.pop("PIDT_DEBUG", None)
        self.env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + self.env.get("PATH", "")
        self.copies = 0
        self.runs = 0
        self.stage_outs: dict[str, list[str]] = {}
        self.persist: dict[str, bool] = {}
        self.ref_digests: dict[str, dict] = {}

    # -- the reference -----------------------------------------------------

    def build_reference(self, reuse: bool = False) -> float:
        repo = self.ref
        if reuse and (repo / "dvc.lock").exists():
            # Development only: keep the reference outputs, refresh the code under test.
            for item in ("stages", "src"):
                shutil.rmtree(repo / item)
                shutil.copytree(ROOT / item, repo / item, ignore=shutil.ignore_patterns("__pycache__"))
            shutil.copy(ROOT / "dvc.yaml", repo / "dvc.yaml")
            self._load_outs(repo)
            return 0.0
        repo.mkdir(parents=True)
        for item in ("dvc.yaml", "stages", "src"):
            src = ROOT / item
            if src.is_dir():
                shutil.copytree(src, repo / item, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copy(src, repo / item)
        params = yaml.safe_load((ROOT / "params.yaml").read_text())
        (repo / "params.yaml").write_text(yaml.safe_dump(_merge(params, HARNESS_PARAMS)))
        (repo / ".gitignore").write_text("/data/\n/models/\n/reports/\n__pycache__/\n")
        self.sh(repo, "git init -q && dvc init -q && dvc config core.analytics false "
                      "&& git add -A && git commit -qm init")
        t0 = time.monotonic()
        self.sh(repo, "dvc repro -q")
        seconds = time.monotonic() - t0
        self.sh(repo, "git add -A && git commit -qm reference")
        self._load_outs(repo)
        return seconds

    def _load_outs(self, repo: Path) -> None:
        stages = yaml.safe_load((repo / "dvc.yaml").read_text())["stages"]
        for name, st in stages.items():
            outs = []
            for kind in ("outs", "metrics", "plots"):
                for o in st.get(kind, []):
                    path, opts = (o, {}) if isinstance(o, str) else next(iter(o.items()))
                    outs.append(path)
                    self.persist[name] = self.persist.get(name, False) or bool(opts.get("persist"))
            self.stage_outs[name] = outs
            self.ref_digests[name] = digests(repo, outs)
        # The last checkpoint of each run folder: a failed run must not write it.
        last: dict[str, tuple[int, str]] = {}
        for keys in self.ref_digests.values():
            for k in keys:
                m = re.search(r"^(.*/checkpoints)/(\d+)$", k)
                if m and int(m[2]) >= last.get(m[1], (-1, ""))[0]:
                    last[m[1]] = (int(m[2]), k)
        self.final_checkpoints = {k for _, k in last.values()}

    def copy(self) -> Path:
        self.copies += 1
        dst = self.work / f"case-{self.copies:03d}"
        while dst.exists():  # kept from an earlier run (--reuse)
            self.copies += 1
            dst = self.work / f"case-{self.copies:03d}"
        shutil.copytree(self.ref, dst, symlinks=True)
        return dst

    def done_with(self, repo: Path, keep: bool) -> None:
        if not keep:
            shutil.rmtree(repo, ignore_errors=True)

    # -- commands ----------------------------------------------------------

    def sh(self, repo: Path, cmd: str) -> str:
        r = subprocess.run(cmd, cwd=repo, env=self.env_for(repo), shell=True, capture_output=True, text=True)
        if r.returncode != 0:
            raise Failure(f"`{cmd}` failed ({r.returncode}): {(r.stderr or r.stdout).strip()[-600:]}")
        return r.stdout

    def env_for(self, repo: Path) -> dict:
        return dict(self.env, PYTHONPATH=str(repo / "src"))

    def run(self, repo: Path, cmd: str, *, kill: Trigger | None = None, limit_fsize: int | None = None,
            limit_when: Trigger | None = None, timeout: float = 1200) -> Run:
        """Runs `cmd` in its own session; SIGKILLs the session when `kill`
        fires; applies RLIMIT_FSIZE `limit_fsize` from the start, or to the
        session's processes once `limit_when` fires."""
        if limit_fsize is not None and limit_when is None:
            cmd = f"ulimit -f {limit_fsize // 1024} && {cmd}"  # bash: blocks of 1024 bytes
        t0 = time.monotonic()
        # Pipes, not files: RLIMIT_FSIZE applies to the command's writes to
        # regular files, so a file would truncate its own error messages.
        p = subprocess.Popen(cmd, cwd=repo, env=self.env_for(repo), shell=True, executable="/bin/bash",
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        captured = {"out": [], "err": []}
        readers = [threading.Thread(target=lambda s=s, k=k: captured[k].extend(iter(s.readline, b"")),
                                    daemon=True) for k, s in (("out", p.stdout), ("err", p.stderr))]
        for t in readers:
            t.start()
        fired = False
        while p.poll() is None:
            if time.monotonic() - t0 > timeout:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                raise Failure(f"`{cmd}` timed out after {timeout:.0f} s")
            if kill is not None and kill.poll(repo, p.pid):
                os.killpg(p.pid, signal.SIGKILL)
                fired = True
                p.wait()
                break
            if limit_when is not None and not fired and limit_when.poll(repo, p.pid):
                for pid, _ in _session_procs(p.pid):
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit_fsize, limit_fsize))
                fired = True
            time.sleep(0.002)
        with contextlib.suppress(ProcessLookupError):  # stray workers of a killed group
            os.killpg(p.pid, signal.SIGKILL)
        for t in readers:
            t.join(timeout=30)
        text = {k: b"".join(v).decode("utf-8", "replace") for k, v in captured.items()}
        run = Run(p.returncode, text["out"], text["err"], time.monotonic() - t0, fired)
        self.runs += 1
        (repo / f"faults-run-{self.runs:02d}.log").write_text(
            f"$ {cmd}\nexit {run.rc}, {run.seconds:.1f} s, trigger fired: {fired}\n"
            f"--- stdout\n{run.stdout}\n--- stderr\n{run.stderr}")
        return run

    # -- checks ------------------------------------------------------------

    def check_equal(self, repo: Path, stage: str) -> None:
        d = diff(digests(repo, self.stage_outs[stage]), self.ref_digests[stage])
        if d:
            raise Failure(f"outputs differ from the uninterrupted run: {'; '.join(d[:6])}"
                          + (f" (+{len(d) - 6} more)" if len(d) > 6 else ""))

    def check_no_leftovers(self, repo: Path) -> None:
        left = leftovers(repo)
        if left:
            raise Failure(f"temporaries left behind: {', '.join(left[:5])}")

    def check_no_partial(self, repo: Path, stage: str) -> str:
        """After a kill: each non-persistent output is absent or complete
        (equal to the reference), so neither DVC nor the next stage run alone
        can take a partial one for finished."""
        if self.persist.get(stage):
            return "resumable outputs kept"
        got = digests(repo, [o for o in self.stage_outs[stage] if (repo / o).exists()])
        partial = [o for o in self.stage_outs[stage] if (repo / o).exists()
                   and diff({k: v for k, v in got.items() if k.startswith(o)},
                            {k: v for k, v in self.ref_digests[stage].items() if k.startswith(o)})]
        if partial:
            raise Failure(f"partial output visible after the kill: {', '.join(partial)}")
        present = [o for o in self.stage_outs[stage] if (repo / o).exists()]
        return "outputs absent" if not present else "outputs complete"

    @staticmethod
    def check_one_line_error(run: Run, stage: str, must_contain: list[str]) -> str:
        if run.rc != 1:
            raise Failure(f"exit status {run.rc}, expected 1; stderr: {run.stderr.strip()[-400:]}")
        if "Traceback" in run.stderr:
            raise Failure(f"traceback printed: {run.stderr.strip()[-400:]}")
        line = run.last_line
        if not line.startswith(f"{stage}.py: error: "):
            raise Failure(f"last line is not the stage's error: {line[:300]!r}")
        missing = [s for s in must_contain if s not in line]
        if missing:
            raise Failure(f"error does not name {missing}: {line[:400]!r}")
        return line


# ---------------------------------------------------------------------------
# The cases


@dataclasses.dataclass
class Case:
    stage: str
    kind: str  # kill | corrupt | write
    fault: str
    mode: str  # data.on_error, or "-"
    body: Callable[[Harness, Path], str]  # returns the outcome; raises Failure
    outcome: str = ""
    passed: bool | None = None
    seconds: float = 0.0


def set_param(repo: Path, dotted: str, value) -> None:
    params = yaml.safe_load((repo / "params.yaml").read_text())
    node = params
    *head, last = dotted.split(".")
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    (repo / "params.yaml").write_text(yaml.safe_dump(params))


def remove_outs(h: Harness, repo: Path, stage: str) -> None:
    for o in h.stage_outs[stage]:
        p = repo / o
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def kill_case(stage: str, trigger: Callable[[], Trigger], fault: str) -> Case:
    def body(h: Harness, repo: Path) -> str:
        remove_outs(h, repo, stage)
        trig = trigger()
        r = h.run(repo, f"dvc repro -f -s --no-run-cache {stage}", kill=trig)
        if not r.fired:
            raise Failure(f"the stage finished (rc {r.rc}) before the kill point ({trig.name}); "
                          f"{r.stderr.strip()[-300:]}")
        state = h.check_no_partial(repo, stage)
        r2 = h.run(repo, f"dvc repro -f -s --no-run-cache {stage}")
        if r2.rc != 0:
            raise Failure(f"rerun failed ({r2.rc}): {r2.stderr.strip()[-500:]}")
        h.check_equal(repo, stage)
        h.check_no_leftovers(repo)
        resumed = sorted(set(re.findall(r"resumed from step \d+", r2.stdout)))
        return (f"killed after {r.seconds:.1f} s ({state}); rerun {r2.seconds:.0f} s"
                + (f", {', '.join(resumed)}" if resumed else "") + ": outputs equal")
    return Case(stage, "kill", fault, "-", body)


def kill_alone_case(stage: str, trigger: Callable[[], Trigger], fault: str) -> Case:
    """The stage script alone (no DVC to delete its outputs first), killed
    while it rewrites them: the previous outputs must stay whole, and the next
    run must remove the killed run's temporaries."""
    def body(h: Harness, repo: Path) -> str:
        trig = trigger()
        r = h.run(repo, f"python stages/{stage}.py", kill=trig)
        if not r.fired:
            raise Failure(f"the stage finished (rc {r.rc}) before the kill point ({trig.name})")
        h.check_equal(repo, stage)
        left = leftovers(repo)
        r2 = h.run(repo, f"python stages/{stage}.py")
        if r2.rc != 0:
            raise Failure(f"rerun failed ({r2.rc}): {r2.last_line[:300]}")
        h.check_equal(repo, stage)
        h.check_no_leftovers(repo)
        return (f"killed after {r.seconds:.1f} s: previous outputs whole, {len(left)} temporary left; "
                f"rerun removed it, outputs equal")
    return Case(stage, "kill", fault, "-", body)


def corrupt_case(stage: str, fault: str, mode: str, damage: Callable[[Path], tuple[list[str], int | None]],
                 prepare: Callable[[Harness, Path], None] | None = None, heal: str | None = None) -> Case:
    """damage(repo) -> (substrings the error must contain, records skipped in
    skip mode or None if the fault is an error in every mode)."""
    def body(h: Harness, repo: Path) -> str:
        if prepare is not None:
            prepare(h, repo)
        set_param(repo, "data.on_error", mode)
        must, skipped = damage(repo)
        before = digests(repo, h.stage_outs[stage])
        r = h.run(repo, f"python stages/{stage}.py")
        if mode == "skip" and skipped is not None:
            if r.rc != 0:
                raise Failure(f"skip mode failed ({r.rc}): {r.last_line[:300]}")
            counts = [int(n) for n in re.findall(r"(\d+) skipped", r.stdout)]
            if sum(counts) != skipped:
                raise Failure(f"expected {skipped} skipped, the stage says {counts}: {r.stdout.strip()[-300:]}")
            manifest = json.loads((repo / "data" / "scenarios" / "manifest.json").read_text())
            reasons = [s["reason"] for sp in manifest["splits"].values() for s in sp["skipped"]]
            if not all(any(m in reason for reason in reasons) for m in must):
                raise Failure(f"manifest's skipped records do not name {must}: {reasons}")
            h.check_no_leftovers(repo)
            return f"exit 0, {skipped} skipped and listed in the manifest: {reasons[0][:120]}"
        line = h.check_one_line_error(r, stage, must)
        after = digests(repo, h.stage_outs[stage])
        changed = diff(after, before)
        if h.persist.get(stage):
            # A resumable run may restart (its data changed) and keep what it
            # finished before the bad input, but must not look finished.
            final = [k for k in after if k in h.final_checkpoints and k not in before]
            if final:
                raise Failure(f"the failed run wrote its final checkpoint: {final}")
        elif changed:
            raise Failure(f"previous outputs changed: {'; '.join(changed[:5])}")
        h.check_no_leftovers(repo)
        outcome = f"exit 1: `{_short(line)}`"
        if heal:
            r2 = h.run(repo, f"dvc repro --no-run-cache {heal}")
            if r2.rc != 0:
                raise Failure(f"`dvc repro {heal}` did not repair it: {r2.stderr.strip()[-300:]}")
            h.check_equal(repo, heal.split()[-1])
            outcome += f"; `dvc repro {heal}` rewrote it equal"
        return outcome
    return Case(stage, "corrupt", fault, mode, body)


def _short(line: str, n: int = 230) -> str:
    line = re.sub(r"/\S*/case-\d+/", "", line)  # absolute paths of the temporary repo
    return line if len(line) <= n else line[:n] + "..."


def write_case(stage: str, fault: str, limit_after: str | None = None) -> Case:
    """EFBIG on the stage's writes.  Without `limit_after`: the limit is half
    the stage's largest output file, from the start; the previous outputs
    must stay as they were.  With it (a glob under the repo): the run starts
    from scratch and the limit (1 KiB) hits the running process once the glob
    matches (its first committed checkpoint); that checkpoint must survive and
    a rerun must end equal to the reference."""
    def body(h: Harness, repo: Path) -> str:
        if limit_after is None:
            sizes = [(repo / k).stat().st_size for k in h.ref_digests[stage] if (repo / k).is_file()]
            limit = max(4096, max(sizes) // 2)
            before = digests(repo, h.stage_outs[stage])
            r = h.run(repo, f"python stages/{stage}.py", limit_fsize=limit)
            line = h.check_one_line_error(r, stage, ["File too large"])
            if not any(o.split("/")[0] in line for o in h.stage_outs[stage]):
                raise Failure(f"error names no output path: {line[:300]}")
            changed = diff(digests(repo, h.stage_outs[stage]), before)
            if changed:
                raise Failure(f"previous outputs changed: {'; '.join(changed[:5])}")
            h.check_no_leftovers(repo)
            return f"limit {limit // 1024} KiB; exit 1: `{_short(line)}`; previous outputs unchanged"
        remove_outs(h, repo, stage)
        r = h.run(repo, f"python stages/{stage}.py", limit_fsize=1024,
                  limit_when=when_exists(limit_after, "first checkpoint committed"))
        if not r.fired:
            raise Failure(f"the run ended (rc {r.rc}) before its first checkpoint")
        line = h.check_one_line_error(r, stage, ["File too large"])
        if not any(o.split("/")[0] in line for o in h.stage_outs[stage]):
            raise Failure(f"error names no output path: {line[:300]}")
        first = sorted(glob.glob(str(repo / limit_after)))[0]
        step_dir = Path(first).parent
        rel = str(step_dir.relative_to(repo))
        if _checkpoint_digest(step_dir) != h.ref_digests[stage].get(rel):
            raise Failure(f"the committed checkpoint {rel} does not match the reference's")
        r2 = h.run(repo, f"dvc repro -f -s --no-run-cache {stage}")
        if r2.rc != 0:
            raise Failure(f"rerun failed ({r2.rc}): {r2.stderr.strip()[-400:]}")
        h.check_equal(repo, stage)
        h.check_no_leftovers(repo)
        resumed = sorted(set(re.findall(r"resumed from step \d+", r2.stdout)))
        return (f"limit 1 KiB after {rel}; exit 1: `{_short(line)}`; {rel} intact; rerun"
                + (f" {', '.join(resumed)}" if resumed else "") + ": outputs equal")
    return Case(stage, "write", fault, "-", body)


def bad_param_case(stage: str, dotted: str, value) -> Case:
    def body(h: Harness, repo: Path) -> str:
        set_param(repo, dotted, value)
        before = digests(repo, h.stage_outs[stage])
        r = h.run(repo, f"python stages/{stage}.py")
        line = r.last_line
        if r.rc != 2 or "Traceback" in r.stderr or dotted not in line or not line.startswith(f"{stage}.py: error: "):
            raise Failure(f"expected exit 2 and one line naming {dotted}; got {r.rc}: {line[:300]}")
        if diff(digests(repo, h.stage_outs[stage]), before):
            raise Failure("previous outputs changed")
        return f"exit 2: `{_short(line)}`"
    return Case(stage, "corrupt", f"bad parameter {dotted}: {value}", "-", body)


def cases() -> list[Case]:
    synth_train = "data/synth/train/train-00000-of-00002.tfrecord"
    synth_last = "data/synth/train/train-00001-of-00002.tfrecord"
    scen = "data/scenarios/train/shard-00000.array_record"
    val = "data/scenarios/validation/shard-00000.array_record"
    expert = "data/expert/shard-00000.array_record"
    dt_ckpt = "models/stage_one/dt/seed-0/checkpoints"
    two_ckpt = "models/stage_two/seed-0/checkpoints"
    out: list[Case] = []

    # synthesize: no inputs but params.
    out += [kill_case("synthesize", lambda: after_start("synthesize", 1.0), "SIGKILL early (1 s in)"),
            kill_case("synthesize", lambda: when_exists("data/.synth.tmpdir-*/train/*.tfrecord",
                                                       "first tfrecord being written"),
                      "SIGKILL mid-write (first tfrecord open)"),
            kill_alone_case("synthesize", lambda: when_exists("data/.synth.tmpdir-*/train/*.tfrecord",
                                                             "first tfrecord being written"),
                            "SIGKILL of the script alone while it rewrites its outputs"),
            bad_param_case("synthesize", "synth.num_train", -1),
            write_case("synthesize", "EFBIG (ulimit -f) on the tfrecords")]

    # extract: the user's tf.Example files (the raw input: data.on_error applies).
    def flipped(repo):
        flip_tfrecord_byte(repo / synth_train, 1)
        return [synth_train, "record 1", "payload CRC mismatch"], 1

    def truncated(repo):
        i = truncate_tfrecord(repo / synth_last)
        return [synth_last, f"record {i}", "truncated"], 1

    def nan_valid(repo):
        sdc = nan_position_record(repo / synth_train, 2)
        return [synth_train, "record 2", "state/current/x", f"object {sdc}", "marked valid"], 1

    out += [kill_case("extract", lambda: after_start("extract", 0.5), "SIGKILL early (0.5 s in)"),
            kill_case("extract", lambda: when_exists("data/.scenarios.tmpdir-*/train/shard-*.array_record",
                                                     "first shard written"),
                      "SIGKILL mid-write (first shard written)"),
            kill_alone_case("extract", lambda: when_exists("data/.scenarios.tmpdir-*/train/shard-*.array_record",
                                                           "first shard written"),
                            "SIGKILL of the script alone while it rewrites its outputs")]
    for mode in ("raise", "skip"):
        out += [corrupt_case("extract", "flipped byte in a tfrecord (worker pool)", mode, flipped),
                corrupt_case("extract", "truncated tfrecord (worker pool)", mode, truncated),
                corrupt_case("extract", "NaN position marked valid (worker pool)", mode, nan_valid)]
    out.append(write_case("extract", "EFBIG (ulimit -f) on the shards, in a worker"))

    # rollout: scenario shards the extract stage wrote.
    def scen_flip(repo):
        flip_array_record_byte(repo / scen, 1)
        return [scen, "record 1", "Corrupted"], None

    def scen_trunc(repo):
        truncate_file(repo / scen)
        return [scen, "cannot open the shard"], None

    out += [kill_case("rollout", lambda: after_start("rollout", 2.0), "SIGKILL early (2 s in)"),
            kill_case("rollout", lambda: when_exists("data/.expert.tmpdir-*/shard-*.array_record",
                                                     "first episodes written"),
                      "SIGKILL mid-write (first batch of episodes written)"),
            kill_alone_case("rollout", lambda: when_exists("data/.expert.tmpdir-*/shard-*.array_record",
                                                           "first episodes written"),
                            "SIGKILL of the script alone while it rewrites its outputs")]
    for mode in ("raise", "skip"):
        out += [corrupt_case("rollout", "flipped byte in an array_record shard", mode, scen_flip,
                             heal="-s extract" if mode == "raise" else None),
                corrupt_case("rollout", "truncated array_record shard", mode, scen_trunc)]
    out.append(write_case("rollout", "EFBIG (ulimit -f) on the episode shard"))

    # train_dt: expert episodes; its own checkpoints when it resumes.
    def expert_flip(repo):
        flip_array_record_byte(repo / expert, 0)
        return [expert, "record 0", "Corrupted"], None

    def expert_trunc(repo):
        truncate_file(repo / expert)
        return [expert, "cannot open the shard"], None

    def expert_nan(repo):
        nan_episodes(repo / expert)
        return ["non-finite loss", "step 0"], None

    def own_ckpt(repo):
        truncate_checkpoint(repo / dt_ckpt / "4")
        return [f"{dt_ckpt}/4", "cannot restore the checkpoint"], None

    out += [kill_case("train_dt", lambda: after_start("train_dt", 3.0), "SIGKILL early (3 s in)"),
            kill_case("train_dt", lambda: when_exists(f"{dt_ckpt}/*.orbax-checkpoint-tmp*",
                                                      "checkpoint save in progress"),
                      "SIGKILL during a checkpoint save"),
            kill_case("train_dt", lambda: when_exists(f"{dt_ckpt}/2/commit_success.txt",
                                                      "first checkpoint committed"),
                      "SIGKILL between checkpoints (step 2 of 4 saved)"),
            kill_case("train_dt", lambda: when_exists("models/stage_one/bc/seed-0/run.json",
                                                      "second run started"),
                      "SIGKILL in the second run (dt done, bc started)")]
    for mode in ("raise",):
        out += [corrupt_case("train_dt", "flipped byte in an episode shard", mode, expert_flip),
                corrupt_case("train_dt", "truncated episode shard", mode, expert_trunc),
                corrupt_case("train_dt", "NaN observations (non-finite loss)", mode, expert_nan),
                corrupt_case("train_dt", "truncated orbax checkpoint (resume)", mode, own_ckpt)]
    out.append(write_case("train_dt", "EFBIG (ulimit -f) once the first checkpoint is saved",
                          limit_after=f"{dt_ckpt}/2/commit_success.txt"))

    # adapt: stage one's checkpoints, expert episodes, its own loop state.
    def one_ckpt(repo):
        shutil.rmtree(repo / "models" / "stage_two")
        truncate_checkpoint(repo / dt_ckpt / "4")
        return [f"{dt_ckpt}/4", "cannot restore the checkpoint"], None

    def two_ckpt_trunc(repo):
        truncate_checkpoint(repo / two_ckpt / "4")
        return [f"{two_ckpt}/4", "cannot restore the checkpoint"], None

    def adapt_expert_flip(repo):
        shutil.rmtree(repo / "models" / "stage_two")
        flip_array_record_byte(repo / expert, 0)
        return [expert, "record 0", "Corrupted"], None

    out += [kill_case("adapt", lambda: after_start("adapt", 3.0), "SIGKILL early (3 s in)"),
            kill_case("adapt", lambda: when_exists(f"{two_ckpt}/*.orbax-checkpoint-tmp*",
                                                   "checkpoint save in progress"),
                      "SIGKILL during a checkpoint save"),
            kill_case("adapt", lambda: when_exists("models/stage_two/seed-0/state.json", "round 1 saved"),
                      "SIGKILL after the first round (state.json saved)")]
    out += [corrupt_case("adapt", "truncated stage-one checkpoint", "raise", one_ckpt),
            corrupt_case("adapt", "truncated own checkpoint (resume)", "raise", two_ckpt_trunc),
            corrupt_case("adapt", "flipped byte in an episode shard", "raise", adapt_expert_flip)]
    out.append(write_case("adapt", "EFBIG (ulimit -f) once the first checkpoint is saved",
                          limit_after=f"{two_ckpt}/2/commit_success.txt"))

    # evaluate: validation scenarios and both stages' checkpoints.
    def val_flip(repo):
        flip_array_record_byte(repo / val, 1)
        return [val, "record 1", "Corrupted"], None

    def eval_ckpt(repo):
        truncate_checkpoint(repo / two_ckpt / "4")
        return [f"{two_ckpt}/4", "cannot restore the checkpoint"], None

    out += [kill_case("evaluate", lambda: after_start("evaluate", 5.0), "SIGKILL early (5 s in)"),
            kill_case("evaluate", lambda: when_exists(".reports.tmpdir-*/per_scenario.csv",
                                                      "reports being written"),
                      "SIGKILL mid-write (reports half written)"),
            kill_alone_case("evaluate", lambda: when_exists(".reports.tmpdir-*/per_scenario.csv",
                                                            "reports being written"),
                            "SIGKILL of the script alone while it rewrites its outputs")]
    out += [corrupt_case("evaluate", "flipped byte in a validation shard", "raise", val_flip),
            corrupt_case("evaluate", "truncated stage-two checkpoint", "raise", eval_ckpt),
            write_case("evaluate", "EFBIG (ulimit -f) on the reports")]
    return out


# ---------------------------------------------------------------------------
# Report


def table(results: list[Case]) -> str:
    rows = ["| stage | fault | data.on_error | outcome | result | s |", "|---|---|---|---|---|---|"]
    for c in results:
        outcome = c.outcome.replace("|", "\\|")
        rows.append(f"| {c.stage} | {c.fault} | {c.mode} | {outcome} | "
                    f"{'pass' if c.passed else 'FAIL'} | {c.seconds:.0f} |")
    return "\n".join(rows)


def write_doc(results: list[Case], summary: dict) -> None:
    text = DOC.read_text()
    start, end = text.index(DOC_BEGIN) + len(DOC_BEGIN), text.index(DOC_END)
    body = (f"\n\nLast run: {summary['date']}, {summary['seconds'] / 60:.1f} min "
            f"(reference `dvc repro` {summary['reference_seconds']:.0f} s), load average at start "
            f"{summary['load_at_start']}; {summary['passed']} of {summary['cases']} cases passed.\n\n"
            f"{table(results)}\n\n")
    DOC.write_text(text[:start] + body + text[end:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stages", default=",".join(STAGES), help="comma-separated stages (default: all)")
    ap.add_argument("--work", type=Path, help="work folder (default: a fresh temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep each case's repository (for debugging)")
    ap.add_argument("--only", default="", help="run only cases whose fault contains this text")
    ap.add_argument("--reuse", action="store_true",
                    help="development: reuse --work's reference outputs, with this checkout's code")
    ap.add_argument("--write-doc", action="store_true", help=f"rewrite the table in {DOC.relative_to(ROOT)}")
    args = ap.parse_args()
    stages = [s for s in args.stages.split(",") if s]
    unknown = set(stages) - set(STAGES)
    if unknown:
        ap.error(f"unknown stages {sorted(unknown)}; known: {', '.join(STAGES)}")
    work = args.work or Path(tempfile.mkdtemp(prefix="pidt-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    # Restoring a damaged checkpoint here (to find a file that matters)
    # makes tensorstore report dozens of "Event loop is closed" as unraisable.
    sys.unraisablehook = lambda unraisable: None
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    t0 = time.monotonic()
    h = Harness(work)
    print(f"reference: dvc repro in {h.ref} ...", flush=True)
    ref_seconds = h.build_reference(args.reuse)
    print(f"reference: {ref_seconds:.0f} s", flush=True)
    todo = [c for c in cases() if c.stage in stages and args.only in c.fault]
    for c in todo:
        repo = h.copy()
        t = time.monotonic()
        try:
            c.outcome, c.passed = c.body(h, repo), True
        except Failure as exc:
            c.outcome, c.passed = f"FAILED: {_short(str(exc), 600)}", False
        except Exception as exc:  # the harness itself: report, go on
            c.outcome, c.passed = f"FAILED (harness): {type(exc).__name__}: {_short(str(exc), 400)}", False
        c.seconds = time.monotonic() - t
        print(f"[{'pass' if c.passed else 'FAIL'}] {c.stage} | {c.fault} | {c.mode} | {c.seconds:.0f} s | "
              f"{c.outcome}", flush=True)
        h.done_with(repo, args.keep or not c.passed)
    seconds = time.monotonic() - t0
    summary = {"cases": len(todo), "passed": sum(bool(c.passed) for c in todo),
               "failed": sum(not c.passed for c in todo), "seconds": round(seconds, 1),
               "reference_seconds": round(ref_seconds, 1), "load_at_start": load,
               "date": time.strftime("%Y-%m-%d"), "stages": stages, "work": str(work)}
    print("\n" + table(todo) + "\n")
    if args.write_doc:
        write_doc(todo, summary)
    if not args.keep and summary["failed"] == 0 and args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(summary))
    return 0 if summary["failed"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
