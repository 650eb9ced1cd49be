"""The whole DVC pipeline in a temporary git repository, at toy size: two
experiments with different params, then `dvc metrics diff` between them."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

TOY = {
    "synth": {"num_train": 8, "num_validation": 2, "scenarios_per_file": 4},
    "extract": {"train_fraction": 1.0, "workers": 1},
    "obs": {"history": 3, "num_objects": 3, "num_polylines": 4, "points_per_polyline": 5,
            "roadgraph_candidates": 200},
    "rollout": {"batch_size": 4},
    "model": {"tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8}, "phnn": {"hidden": 8}},
    "train": {"steps": 2, "batch_size": 4, "warmup_steps": 1, "checkpoint_every": 100, "log_every": 1},
    "adapt": {"num_scenarios": 8, "buffer_transitions": 320, "iterations": 2,
              "hes": {"capacity": 16, "every": 4}},
    "evaluate": {"seeds": [0], "batch_size": 2, "worst_n": 1},
}


def _merge(base, over):
    for k, v in over.items():
        if isinstance(v, dict):
            _merge(base.setdefault(k, {}), v)
        else:
            base[k] = v
    return base


def _sh(cmd, cwd, env):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, shell=True)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_two_experiments_and_metrics_diff(tmp_path, repo_root):
    repo = tmp_path / "repo"
    repo.mkdir()
    for item in ("dvc.yaml", "stages", "src"):
        src = repo_root / item
        (shutil.copytree if src.is_dir() else shutil.copy)(src, repo / item)
    params = yaml.safe_load((repo_root / "params.yaml").read_text())
    (repo / "params.yaml").write_text(yaml.safe_dump(_merge(params, TOY)))
    (repo / ".gitignore").write_text("/data/\n/models/\n/reports/\n__pycache__/\n")
    env = dict(os.environ, DVC_NO_ANALYTICS="1", PYTHONPATH=str(repo / "src"),
               GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    _sh("git init -q && dvc init -q && dvc config core.analytics false && git add -A && git commit -qm init",
        repo, env)
    _sh("dvc repro -q", repo, env)
    first = json.loads((repo / "metrics" / "eval_idm.json").read_text())
    assert set(first) == {"log_expert", "constant_velocity", "bc", "dt", "pidt"}
    _sh("git add -A && git commit -qm baseline", repo, env)
    # Second experiment: a different return-to-go target for the learned policies.
    _sh("dvc exp run -q -S policy.target_return=5 -S adapt.explore_target_return=5", repo, env)
    diff = json.loads(_sh("dvc metrics diff --json", repo, env))
    changed = {k for path in diff.values() for k in path}
    assert any(k.startswith("pidt.") for k in changed), diff
    assert not any(k.startswith("log_expert.") for k in changed), diff  # unaffected policies stay
    assert (repo / "reports" / "benchmark.md").exists()
