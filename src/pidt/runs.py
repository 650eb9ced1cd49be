"""Training runs as the stages use them: one checkpoint directory per
(policy, seed), resumable, and started over when anything that shaped it
changed.

DVC keeps the checkpoint directories between runs (`persist: true`) so an
interrupted stage resumes.  But DVC also reruns a stage whenever one of its
deps or params changed, and then finds the previous run's checkpoints in
place: resuming those would report a model that was never retrained.  So
each run directory holds a fingerprint (run.json) of everything that shaped
the run, and a run resumes only when its new fingerprint is equal:

  params  the stage's params *as this run uses them* (`stage_params`): the
          sections dvc.yaml lists for the stage, taken from the run's
          effective Params (e.g. stage two's train section after
          `adapt.stage_two_params` overwrote lr / warmup / steps; the model
          section with this run's variant), plus the run's seed in place of
          `evaluate.seeds`;
  code    a hash of the stage's code deps as dvc.yaml declares them
          (`code_fingerprint`);
  data    the input data's manifest and shards (`data_fingerprint`);
  upstream  for stage two, stage one's params and the content of its final
          weights (`weights_hash`), not its checkpoint folder names.

Anything else starts the run over (the directory is wiped).  A finished run
asked to run again with an equal fingerprint is a no-op.

Why the code hash comes from dvc.yaml, not from the modules a run imports:
dvc.yaml's deps are what DVC hashes to decide that a stage reruns, so with
the same list the two decisions agree — every code edit that makes DVC rerun
a stage also makes its runs start over, and an edit DVC ignores cannot wipe a
run that DVC would not rerun.  One list to keep true, and it is tested:
tests/test_runs.py follows every `pidt` import reachable from each stage
script and requires it to be covered by that stage's deps.  Hashing the
modules found in sys.modules instead would depend on what the process
happened to import before the fingerprint (tests, notebooks), and would
disagree with DVC about stage scripts and modules imported late.

Outside a DVC project (no dvc.yaml in the working directory, e.g. a notebook
calling `run_adapt`), the fingerprint falls back to every source file of the
pidt package and the whole effective Params: conservative, so any edit
starts over.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from pidt.io import write_json

log = logging.getLogger(__name__)

EXPERT_DIR = Path("data/expert")
DVC_YAML = Path("dvc.yaml")
# Deps that are not code: files whose bytes do not shape a run.
_SKIP_PARTS = ("__pycache__",)
_SKIP_SUFFIXES = (".pyc", ".pyo")


def with_seed(params, seed: int, **model_overrides):
    model = params.model
    if "phnn" in model_overrides:
        model_overrides["phnn"] = dataclasses.replace(model.phnn, enabled=model_overrides["phnn"])
    return dataclasses.replace(params, seed=seed, model=dataclasses.replace(model, **model_overrides))


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def data_fingerprint(directory: Path) -> str:
    """The manifest's hash (when the directory has one) plus each shard's
    name, size and modification time (hashing multi-GB shards on every start
    would be slow; a rewrite by the producing stage changes their mtime)."""
    directory = Path(directory)
    manifest = directory / "manifest.json"
    h = hashlib.sha256(file_hash(manifest).encode() if manifest.exists() else b"no manifest")
    for p in sorted(directory.glob("*.array_record")):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def weights_hash(net) -> str:
    """Content hash of a network's (or pure dict's) parameter arrays: each
    leaf's path, dtype, shape and bytes.  Stable across saves and restores,
    unlike checkpoint files (orbax metadata carries timestamps)."""
    from flax import nnx
    import jax

    tree = nnx.to_pure_dict(nnx.state(net)) if isinstance(net, nnx.Module) else net
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------------
# What dvc.yaml says about a stage


def _stage_spec(stage: str, root: Path) -> dict | None:
    """The stage's entry in root/dvc.yaml; None outside a DVC project."""
    import yaml

    path = Path(root) / DVC_YAML
    if not path.exists():
        return None
    stages = (yaml.safe_load(path.read_text()) or {}).get("stages") or {}
    if stage not in stages:
        raise KeyError(f"{path}: no stage {stage!r} (stages: {', '.join(stages)})")
    return stages[stage]


def _out_paths(entries) -> list[str]:
    out = []
    for e in entries or []:
        out.extend([e] if isinstance(e, str) else list(e))
    return out


def code_deps(stage: str, root: Path = Path(".")) -> list[str] | None:
    """The stage's deps in dvc.yaml that no stage produces (its code: stage
    script and library sources), relative to root; None outside a DVC project."""
    spec = _stage_spec(stage, root)
    if spec is None:
        return None
    import yaml

    stages = yaml.safe_load((Path(root) / DVC_YAML).read_text())["stages"]
    produced = {p.rstrip("/") for s in stages.values()
                for key in ("outs", "metrics", "plots") for p in _out_paths(s.get(key))}
    return [d for d in spec.get("deps") or [] if d.rstrip("/") not in produced]


def _source_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: listed as a code dep in dvc.yaml but missing")
    return sorted(p for p in path.rglob("*") if p.is_file() and p.suffix not in _SKIP_SUFFIXES
                  and not any(part in _SKIP_PARTS for part in p.parts))


def code_fingerprint(stage: str, root: Path = Path(".")) -> str:
    """sha256 over the relative path and bytes of every file of the stage's
    code deps (`code_deps`); outside a DVC project, over the pidt package."""
    root = Path(root)
    deps = code_deps(stage, root)
    h = hashlib.sha256()
    if deps is None:
        import pidt

        base = Path(pidt.__file__).parent
        files = [(f"pidt/{p.relative_to(base)}", p) for p in _source_files(base)]
    else:
        files = [(str(p.relative_to(root)), p) for d in deps for p in _source_files(root / d)]
    for name, p in files:
        h.update(name.encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:16]


def stage_params(stage: str, params, seed: int, root: Path = Path(".")) -> dict:
    """The params dvc.yaml lists for `stage`, read from `params` (the run's
    effective Params), with the run's seed in place of evaluate.seeds."""
    spec = _stage_spec(stage, root)
    names = [f.name for f in dataclasses.fields(params)] if spec is None else spec.get("params") or []
    out = {"seed": seed}
    for name in names:
        if not isinstance(name, str):
            raise ValueError(f"dvc.yaml stage {stage}: params entry {name!r}: only keys of params.yaml "
                             f"are supported")
        if name in ("evaluate.seeds", "seed"):
            continue  # one run per seed: the run's own seed is recorded
        value = params.section(name)
        out[name] = value.as_dict() if hasattr(value, "as_dict") else value
    return json.loads(json.dumps(out))  # tuples -> lists, as run.json stores them


def run_fingerprint(stage: str, params, seed: int, root: Path = Path("."), **inputs) -> dict:
    """What shaped one run of `stage`: its effective params, its code, and
    `inputs` (data fingerprints, the upstream model, ...)."""
    return {"stage": stage, "params": stage_params(stage, params, seed, root),
            "code": code_fingerprint(stage, root), **inputs}


def prepare_run_dir(run_dir: Path, fingerprint: dict) -> bool:
    """Makes `run_dir` ready; returns True if it holds a resumable run (same
    fingerprint).  A different fingerprint, or a directory without one (a
    start that did not get as far as writing it), is wiped."""
    run_dir = Path(run_dir)
    marker = run_dir / "run.json"
    new = json.loads(json.dumps(fingerprint))
    if marker.exists():
        old = json.loads(marker.read_text())
        if old == new:
            log.info("%s: resuming (its inputs are unchanged)", run_dir)
            return True
        changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        log.info("%s: starting over (%s changed)", run_dir, ", ".join(changed))
        shutil.rmtree(run_dir)
    elif run_dir.exists():
        log.info("%s: starting over (no run.json: an incomplete start)", run_dir)
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    write_json(marker, fingerprint)
    return False


def trim_live_history(live_dir: Path, last_step: int) -> None:
    """Drops the dvclive rows logged after `last_step`, before a resumed run
    logs again from there: a run killed between a log and its next
    checkpoint would otherwise repeat those steps in its curves.  Also drops
    rows and a metrics.json cut short by the kill (dvclive appends and writes
    them in place; metrics.json is rewritten at the next log)."""
    from pidt.io import atomic_write

    live_dir = Path(live_dir)
    for tsv in sorted((live_dir / "plots" / "metrics").rglob("*.tsv")):
        with open(tsv, encoding="utf-8", newline="") as f:
            lines = f.read().splitlines(keepends=True)  # the line ends as dvclive wrote them
        if not lines:
            continue
        header = lines[0].rstrip("\r\n").split("\t")
        col = header.index("step") if "step" in header else None
        keep = lines[:1]
        for line in lines[1:]:
            row = line.rstrip("\r\n").split("\t")
            if (col is not None and line.endswith("\n") and len(row) == len(header)
                    and row[col].lstrip("-").isdigit() and int(row[col]) <= last_step):
                keep.append(line)
        if keep != lines:
            with atomic_write(tsv, encoding="utf-8") as f:
                f.write("".join(keep))
    summary = live_dir / "metrics.json"
    if summary.exists():
        try:
            json.loads(summary.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError):
            summary.unlink()


def latest_checkpoint_step(checkpoint_dir: Path) -> int:
    """The step of the latest finished checkpoint in `checkpoint_dir` (0 if none)."""
    from pidt.train import checkpoint_manager

    if not Path(checkpoint_dir).is_dir():
        return 0
    mngr = checkpoint_manager(checkpoint_dir, 1)
    step = mngr.latest_step()
    mngr.close()
    return step or 0


def expert_loader(params, seed: int, batch_size: int | None = None, workers: int = 0,
                  expert_dir: Path = EXPERT_DIR):
    from pidt.data import EpisodeSource, WindowLoader, window_dataset

    paths = sorted(Path(expert_dir).glob("*.array_record"))
    if not paths:
        raise SystemExit(f"{expert_dir}: no episode shards (run stages/rollout.py first)")
    source = EpisodeSource(paths, cache_size=params.train.episode_cache)
    ds = window_dataset(source, batch_size=batch_size or params.train.batch_size, seed=seed,
                        context=params.model.context, horizon=params.model.phnn.horizon,
                        sequence=params.train.sequence)
    return WindowLoader(ds, workers=workers, source=source)


def stage_one_params(params, variant: str, seed: int):
    """The effective Params of stage one's `variant` ("dt" or "bc") for one seed."""
    return with_seed(params, seed, variant=variant, phnn=False)


def train_stage_one(params, variant: str, seed: int, run_dir: Path, live_dir: Path,
                    expert_dir: Path = EXPERT_DIR):
    """Stage one (expert data only) of `variant` ("dt" or "bc") for one seed."""
    from dvclive import Live

    from pidt.monitor import maybe_monitor
    from pidt.train import fit

    p = stage_one_params(params, variant, seed)
    fingerprint = run_fingerprint("train_dt", p, seed, data=data_fingerprint(expert_dir))
    resumed = prepare_run_dir(run_dir, fingerprint)
    if resumed:
        trim_live_history(live_dir, latest_checkpoint_step(Path(run_dir) / "checkpoints"))
    loader = expert_loader(p, seed, expert_dir=expert_dir)
    try:
        with Live(dir=str(live_dir), save_dvc_exp=False, dvcyaml=None, resume=resumed) as live:
            result = fit(p, loader.get_batch, Path(run_dir) / "checkpoints", live=live, progress=True,
                         monitor=maybe_monitor(p))
    finally:
        loader.close()
    return result


def stage_one_summary(params, variant: str, seed: int, run_dir: Path, live_dir: Path) -> dict:
    """train_stage_one's outcome as plain numbers: what a worker process
    (pidt.parallel) sends back instead of the trained network."""
    result = train_stage_one(params, variant, seed, Path(run_dir), Path(live_dir))
    return {"step": result.step, "loss": float(result.metrics.get("loss", float("nan"))),
            "resumed_from": result.resumed_from}
