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
    loader = expert_loader(p, seed)
    try:
        with Live(dir=str(live_dir), save_dvc_exp=False, dvcyaml=None, resume=resumed) as live:
            result = fit(p, loader.get_batch, Path(run_dir) / "checkpoints", live=live, progress=True)
    finally:
        loader.close()
    return result
