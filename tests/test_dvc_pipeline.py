"""The whole DVC pipeline in a temporary git repository, at toy size: a
baseline, an experiment with another stage-one learning rate (`dvc metrics
diff` between them), then an edit of the model code; the training stages'
persisted runs must start over whenever what shaped them changed."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

# One process per stage (parallel_runs 1): the stages' worker processes (each importing
# jax and compiling its programs for one core) cost CPU the other xdist process needs.
# Run alone (2026-12-25): 1369 s of CPU with workers and the suite's old cache threshold
# of 0.5 s, 1116 s with one process per stage and a threshold of 0 (tests/conftest.py).
# The side-by-side branches have their own tests (test_evaluate's `parallel_runs 2`,
# test_parallel's workers).
TOY = {
    "synth": {"num_train": 8, "num_validation": 2, "scenarios_per_file": 4},
    "extract": {"train_fraction": 1.0, "workers": 1},
    "obs": {"history": 3, "num_objects": 3, "num_polylines": 4, "points_per_polyline": 5,
            "roadgraph_candidates": 200},
    "rollout": {"batch_size": 4},
    "model": {"tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8}, "phnn": {"hidden": 8}},
    "train": {"parallel_runs": 1, "steps": 2, "batch_size": 4, "warmup_steps": 1, "checkpoint_every": 100, "log_every": 1},
    "adapt": {"num_scenarios": 8, "buffer_transitions": 320, "iterations": 2,
              "hes": {"capacity": 16, "every": 4}},
    "evaluate": {"parallel_runs": 1, "seeds": [0], "batch_size": 2, "worst_n": 1},
    # One cheap baseline row: the stage, its run directory and its scoring by evaluate.
    "baselines": {"parallel_runs": 1, "rows": ["bc_delta"], "hidden": 8, "bc": {"steps": 4, "batch_size": 4}},
}


def _merge(base, over):
    for k, v in over.items():
        if isinstance(v, dict):
            _merge(base.setdefault(k, {}), v)
        else:
            base[k] = v
    return base


def _sh(cmd, cwd, env, both=False):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, shell=True)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout + r.stderr if both else r.stdout


@pytest.mark.long  # ~14-20 min: scheduled first, beside the other process's files (tests/conftest.py)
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
    assert set(first) == {"log_expert", "constant_velocity", "bc", "dt", "pidt", "bc_delta"}
    assert (repo / "models" / "baselines" / "bc_delta" / "seed-0" / "policy").is_dir()
    report = (repo / "reports" / "benchmark.md").read_text()
    assert "| BC (Delta) |" in report and "LatentDriver" in report
    # Transfer evaluation of the same models on other tf.Example files (here the
    # validation files themselves), two of the policies: its own report and metrics,
    # the same numbers, and the pipeline's outputs untouched.
    _sh("python stages/evaluate.py --womd 'data/synth/validation/*.tfrecord' --out transfer"
        " --policies pidt,constant_velocity", repo, env)
    transfer = (repo / "metrics" / "transfer" / "eval_idm.json").read_text()
    assert json.loads(transfer) == {k: first[k] for k in ("constant_velocity", "pidt")}
    assert (repo / "reports" / "benchmark.md").read_text() == report
    assert "Scenarios from data/synth/validation/*.tfrecord." in (repo / "transfer" / "benchmark.md").read_text()
    shutil.rmtree(repo / "metrics" / "transfer"), shutil.rmtree(repo / "transfer")
    _sh("git add -A && git commit -qm baseline", repo, env)
    # Experiment: another stage-one learning rate. Stage two's own train section
    # (adapt.lr, ...) is unchanged, so only stage one's weights tell its persisted,
    # finished run that it is stale: it must train again, not resume.
    log = _sh("dvc exp run -S train.lr=0.01", repo, env, both=True)
    assert "Running stage 'train_dt'" in log and "Running stage 'adapt'" in log
    assert "models/stage_two/seed-0: starting over (stage_one changed)" in log, log[-3000:]
    assert "adapt seed 0 round 1: trained steps 2-4" in log, log[-3000:]
    diff = json.loads(_sh("dvc metrics diff --json", repo, env))
    changed = {k for path in diff.values() for k in path}
    assert any(k.startswith("pidt.") for k in changed), diff
    assert not any(k.startswith("log_expert.") for k in changed), diff  # unaffected policies stay
    assert (repo / "reports" / "benchmark.md").exists()
    # A one-line edit of the model code: DVC reruns both training stages (their
    # deps changed) and their runs start over instead of resuming finished ones.
    runs = ("stage_one/dt/seed-0", "stage_one/bc/seed-0", "stage_two/seed-0")
    marker = lambda run: json.loads((repo / "models" / run / "run.json").read_text())
    before = {run: marker(run) for run in runs}
    dt_py = repo / "src" / "pidt" / "models" / "dt.py"
    dt_py.write_text(dt_py.read_text() + "# an edit\n")
    log = _sh("dvc repro adapt", repo, env, both=True)
    for run in runs:
        assert f"models/{run}: starting over (code changed)" in log, (run, log[-3000:])
        after = marker(run)  # a new run directory, its fingerprint differing in the code hash only
        assert after["code"] != before[run]["code"] and dict(after, code=None) == dict(before[run], code=None)
    assert "resumed from step" not in log and "adapt seed 0 round 1: trained steps 2-4" in log, log[-3000:]
