"""Training runs as the stages use them: one checkpoint directory per
(policy, seed), resumable, and wiped when its inputs changed.

DVC keeps the checkpoint directories between runs (`persist: true`) so an
interrupted stage resumes; a fingerprint file (run.json: the params that
shape the run and the data manifest's hash) tells a resumable run from a
stale one whose params or data changed, which starts over.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

from pidt.io import write_json

EXPERT_DIR = Path("data/expert")


def with_seed(params, seed: int, **model_overrides):
    model = params.model
    if "phnn" in model_overrides:
        model_overrides["phnn"] = dataclasses.replace(model.phnn, enabled=model_overrides["phnn"])
    return dataclasses.replace(params, seed=seed, model=dataclasses.replace(model, **model_overrides))


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def data_fingerprint(directory: Path) -> str:
    """The manifest's hash plus each shard's name, size and modification time
    (hashing multi-GB shards on every start would be slow; a rewrite by the
    rollout stage changes their mtime)."""
    directory = Path(directory)
    h = hashlib.sha256(file_hash(directory / "manifest.json").encode())
    for p in sorted(directory.glob("*.array_record")):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def prepare_run_dir(run_dir: Path, fingerprint: dict) -> bool:
    """Makes `run_dir` ready; returns True if it holds a resumable run."""
    run_dir = Path(run_dir)
    marker = run_dir / "run.json"
    if marker.exists():
        if json.loads(marker.read_text()) == json.loads(json.dumps(fingerprint)):
            return True
        shutil.rmtree(run_dir)
    elif run_dir.exists():
        shutil.rmtree(run_dir)  # no fingerprint: an incomplete start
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
    ds = window_dataset(EpisodeSource(paths), batch_size=batch_size or params.train.batch_size, seed=seed,
                        context=params.model.context, horizon=params.model.phnn.horizon)
    return WindowLoader(ds, workers=workers)


def train_stage_one(params, variant: str, seed: int, run_dir: Path, live_dir: Path):
    """Stage one (expert data only) of `variant` ("dt" or "bc") for one seed."""
    from dvclive import Live

    from pidt.train import fit

    p = with_seed(params, seed, variant=variant, phnn=False)
    fingerprint = {"model": p.model.as_dict(), "train": p.train.as_dict(), "obs": p.obs.as_dict(),
                   "seed": seed, "data": data_fingerprint(EXPERT_DIR)}
    resumed = prepare_run_dir(run_dir, fingerprint)
    if resumed:
        trim_live_history(live_dir, latest_checkpoint_step(Path(run_dir) / "checkpoints"))
    loader = expert_loader(p, seed)
    try:
        with Live(dir=str(live_dir), save_dvc_exp=False, dvcyaml=None, resume=resumed) as live:
            result = fit(p, loader.get_batch, Path(run_dir) / "checkpoints", live=live, progress=True)
    finally:
        loader.close()
    return result
