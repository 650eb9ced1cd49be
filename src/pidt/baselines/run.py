"""The baselines stage's work: one resumable run per (row, seed), then the
seed-overlaid learning curves.

A run lives in models/baselines/<row>/seed-N/:

  run.json      its fingerprint (pidt.runs): the run's params (the sections
                dvc.yaml lists for the stage, with only the row's own family
                section of `baselines`, so that editing one family retrains
                only its rows), the stage's code, the training scenarios and
                expert data; anything else changed starts the run over
  checkpoints/  the whole training state (network, optimiser, replay) every
                baselines.checkpoint_every iterations, deleted once the run ends
  policy/       the evaluated network's weights (orbax), written last
  summary.json  env steps, updates, wall time, the last metrics

and logs dvclive curves in metrics/baselines/<row>/seed-N/ (x = env steps
for the RL rows, gradient steps for the supervised ones): train/* for the
training rollouts and losses, greedy/* for the greedy closed-loop checks
on fixed training scenarios.  After a row's seeds, metrics/baselines/curves/
<row>-<metric>.tsv holds one column per seed for the overlaid plots.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from pidt import runs
from pidt.errors import PidtError
from pidt.baselines.rows import ROWS, Row, selected
from pidt.io import atomic_write, write_json

log = logging.getLogger(__name__)

MODELS = Path("models/baselines")
LIVE = Path("metrics/baselines")
SCENARIOS = Path("data/scenarios/train")
# The shared keys that shape every row's run; parallel_runs among them: a run's numbers
# depend on how many threads XLA has (pidt.parallel), so another value trains anew.
SHARED_KEYS = ("hidden", "num_envs", "reward_scale", "greedy_every", "greedy_envs", "checkpoint_every", "bins",
               "parallel_runs")
FAMILY_SECTION = {"bc": "bc", "dqn": "dqn", "dqfd": "dqfd", "ppo": "ppo", "sac": "sac"}
# Curves written per row (the learning evidence): (dvclive metric, file name).
CURVES = (("train/return", "return"), ("train/failure", "failure"), ("greedy/return", "greedy_return"),
          ("greedy/failure", "greedy_failure"), ("greedy/offroad", "greedy_offroad"), ("train/loss", "loss"))


class NonFiniteBaselineLoss(PidtError, FloatingPointError):
    """A baseline's loss became NaN or inf (the message names row, seed and iteration)."""


def row_fingerprint(params, row: Row, seed: int, data: dict, root: Path = Path(".")) -> dict:
    fp = runs.run_fingerprint("baselines", params, seed, root, row=row.name, **data)
    b = fp["params"].get("baselines")
    if isinstance(b, dict):
        fp["params"]["baselines"] = {**{k: b[k] for k in SHARED_KEYS}, row.family: b[FAMILY_SECTION[row.family]]}
    return fp


def _finite(metrics: dict, row: str, seed: int, i: int) -> None:
    bad = [k for k, v in metrics.items() if "loss" in k and not math.isfinite(v)]
    if bad:
        raise NonFiniteBaselineLoss(f"baselines: row {row} seed {seed}: non-finite {', '.join(bad)} at iteration "
                                    f"{i}; the last checkpoint is kept")


def _checkpointer(directory: Path):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(Path(directory).absolute(),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=1, create=True))


def save_policy(directory: Path, params) -> None:
    import orbax.checkpoint as ocp

    directory = Path(directory).absolute()
    tmp = directory.with_name(directory.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(tmp, params)
    shutil.rmtree(directory, ignore_errors=True)
    tmp.rename(directory)


def load_policy(directory: Path, like):
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as ckpt:
        return ckpt.restore(Path(directory).absolute(), jax.tree.map(np.asarray, like))


def run_row(params, row: Row, seed: int, ctx, run_dir: Path, live_dir: Path, data: dict) -> dict:
    """Trains (or resumes, or skips when finished) one (row, seed); returns its summary."""
    import orbax.checkpoint as ocp
    from dvclive import Live

    from pidt.baselines.trainers import make_trainer

    p = runs.with_seed(params, seed)
    run_dir, live_dir = Path(run_dir), Path(live_dir)
    resumed = runs.prepare_run_dir(run_dir, row_fingerprint(p, row, seed, data))
    summary_path = run_dir / "summary.json"
    if resumed and summary_path.exists() and (run_dir / "policy").exists():
        return json.loads(summary_path.read_text())
    b = p.baselines
    t0 = time.perf_counter()
    trainer = make_trainer(row, p, ctx, seed)
    state = trainer.init()
    mngr = _checkpointer(run_dir / "checkpoints")
    start = 0
    if mngr.latest_step() is not None:
        start = int(mngr.latest_step())
        state = mngr.restore(start, args=ocp.args.StandardRestore(state))
        log.info("%s: resuming at iteration %d", run_dir, start)
    n = trainer.iterations
    x = (lambda i: trainer.env_steps(i)) if row.rl else (lambda i: trainer.steps(i))
    if start > 0:  # the curves of iterations past the checkpoint are logged again
        runs.trim_live_history(live_dir, x(start - 1))
    last: dict = {}
    with Live(dir=str(live_dir), save_dvc_exp=False, dvcyaml=None, resume=resumed and start > 0) as live:
        for i in range(start, n):
            state, m = trainer.iteration(state, i)
            m = {k: float(v) for k, v in jax.device_get(m).items()}
            _finite(m, row.name, seed, i)
            done = i + 1
            live.step = x(i)
            for k, v in m.items():
                live.log_metric(f"train/{k}", v)
            if row.rl and (done % b.greedy_every == 0 or done == n):
                g = {k: float(v) for k, v in jax.device_get(trainer.greedy(state, i)).items()}
                for k, v in g.items():
                    live.log_metric(f"greedy/{k}", v)
                m.update({f"greedy/{k}": v for k, v in g.items()})
            live.next_step()
            last = m
            if done % b.checkpoint_every == 0 and done < n:
                mngr.save(done, args=ocp.args.StandardSave(state))
                mngr.wait_until_finished()
    mngr.close()
    save_policy(run_dir / "policy", trainer.policy_params(state))
    summary = {"row": row.name, "seed": seed, "iterations": n,
               "env_steps": trainer.env_steps(n - 1) if row.rl else 0,
               "gradient_steps": _updates(row, p, n) if row.rl else trainer.steps(n - 1),
               "wall_s": round(time.perf_counter() - t0, 1), "resumed_from": start or None, "last": last}
    if row.rl:
        summary["return_quarters"] = return_quarters(live_dir)
    write_json(summary_path, summary)
    shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)  # the replay is large; the policy is kept
    return summary


def return_quarters(live_dir: Path) -> list[float] | None:
    """Mean training return of the first and the last quarter of a run's
    iterations (its dvclive curve): the learning evidence the report quotes."""
    f = Path(live_dir) / "plots" / "metrics" / "train" / "return.tsv"
    if not f.exists():
        return None
    values = [float(r["return"]) for r in csv.DictReader(io.StringIO(f.read_text()), delimiter="\t")]
    q = max(1, len(values) // 4)
    return [round(float(np.mean(values[:q])), 2), round(float(np.mean(values[-q:])), 2)]


def _updates(row: Row, p, n: int) -> int:
    b = p.baselines
    if row.family == "dqn":
        return n * b.dqn.updates_per_iteration
    if row.family == "dqfd":
        return b.dqfd.pretrain_updates + n * b.dqfd.updates_per_iteration
    if row.family == "sac":
        return n * b.sac.updates_per_iteration
    if row.family == "ppo":
        per_epoch = (b.num_envs * p.sim.rollout_steps) // b.ppo.minibatch_size
        return n * b.ppo.epochs * per_epoch
    return 0


def write_curves(row: Row, seeds, live_root: Path, out_dir: Path) -> None:
    """metrics/baselines/curves/<row>-<name>.tsv: x, then one column per seed."""
    x = "env_steps" if row.rl else "step"
    for metric, name in CURVES:
        cols = {}
        for seed in seeds:
            f = Path(live_root) / row.name / f"seed-{seed}" / "plots" / "metrics" / f"{metric}.tsv"
            if f.exists():
                rows = list(csv.DictReader(io.StringIO(f.read_text()), delimiter="\t"))
                cols[seed] = {int(r["step"]): r[metric.split("/")[-1]] for r in rows}
        if not cols:
            continue
        steps = sorted(set().union(*[c.keys() for c in cols.values()]))
        buf = io.StringIO()
        w = csv.writer(buf, delimiter="\t", lineterminator="\n")
        w.writerow([x] + [f"seed_{s}" for s in cols])
        for st in steps:
            w.writerow([st] + [cols[s].get(st, "") for s in cols])
        out_dir.mkdir(parents=True, exist_ok=True)
        with atomic_write(out_dir / f"{row.name}-{name}.tsv", "w") as fh:
            fh.write(buf.getvalue())


def run_baselines(params, models: Path = MODELS, live_root: Path = LIVE, scenario_dir: Path = SCENARIOS,
                  expert_dir: Path = runs.EXPERT_DIR) -> list[dict]:
    """Every (row, seed) of baselines.rows x evaluate.seeds (side by side in
    baselines.parallel_runs worker processes), then the curves."""
    from pidt import parallel

    rows = selected(params)
    for d in (models, live_root):  # the stage's outputs exist even with no rows selected
        Path(d).mkdir(parents=True, exist_ok=True)
    data = {"data": runs.data_fingerprint(scenario_dir), "expert": runs.data_fingerprint(expert_dir)}
    jobs = [(params, row.name, seed, Path(models) / row.name / f"seed-{seed}",
             Path(live_root) / row.name / f"seed-{seed}", scenario_dir, expert_dir, data)
            # seed-major: a row's first seed compiles its programs while the other worker runs
            # another row's, and its later seeds load them from the compilation cache (row-major,
            # seeds 0 and 1 of a row compiled the same programs side by side: the stage 9:55 -> 9:23)
            for seed in params.evaluate.seeds for row in rows]

    def report(job, s):
        log.info("baselines %s seed %d: %s", job[1], job[2], {k: s[k] for k in ("env_steps", "gradient_steps", "wall_s")})

    out = parallel.run_parallel(_row_job, jobs, params.baselines.parallel_runs, on_result=report)
    for row in rows:
        write_curves(row, params.evaluate.seeds, live_root, Path(live_root) / "curves")
    return out


_CONTEXT: dict = {}  # this process's one Context (its pools and compiled envs), kept between its jobs


def _row_job(params, row_name: str, seed: int, run_dir: Path, live_dir: Path, scenario_dir: Path,
             expert_dir: Path, data: dict) -> dict:
    """run_row by the row's name, with this process's shared Context (a
    module-level function: pidt.parallel pickles it by name)."""
    from pidt.baselines.trainers import Context

    key = (params, str(scenario_dir), str(expert_dir))
    if _CONTEXT.get("key") != key:
        _CONTEXT.update(key=key, ctx=Context(params, scenario_dir, expert_dir))
    ctx = _CONTEXT["ctx"]
    return run_row(params, ROWS[row_name], seed, ctx, run_dir, live_dir, data)


def evaluation_policies(params, models: Path = MODELS, names=None) -> list:
    """(name, label, [(seed, builder, weights)]) of every selected row and the
    uniform-random references of the RL rows' action spaces (or of those in
    `names`, loading only them), as pidt.pipeline_eval.policies lists them."""
    from pidt.baselines.policy import RandomPolicy
    from pidt.baselines.rows import RANDOM_REFERENCES
    from pidt.baselines.trainers import policy_builder
    from pidt.env import make_space

    out = []
    rows = selected(params)
    for row in rows:
        if names is not None and row.name not in names:
            continue
        seeds = []
        for seed in params.evaluate.seeds:
            builder, like = policy_builder(row, runs.with_seed(params, seed), seed)
            path = Path(models) / row.name / f"seed-{seed}" / "policy"
            if not path.exists():
                raise SystemExit(f"evaluate: {path}: missing (run stages/baselines.py first)")
            seeds.append((seed, builder, load_policy(path, like)))
        out.append((row.name, row.label, seeds))
    for name, (space, label) in _random_references(rows).items():
        if names is None or name in names:
            sp = make_space(space, params.sim.dynamics, params.baselines.bins)
            out.append((name, label, [(seed, RandomPolicy(sp), np.asarray(seed, np.int32))
                                      for seed in params.evaluate.seeds]))
    return out


def evaluation_names(params) -> list[str]:
    """The names evaluation_policies lists, in its order, without loading any policy."""
    rows = selected(params)
    return [row.name for row in rows] + list(_random_references(rows))


def _random_references(rows) -> dict:
    """The uniform-random references (name -> (space, label)) of the RL rows' action spaces."""
    from pidt.baselines.rows import RANDOM_REFERENCES

    spaces = {r.space for r in rows if r.rl}
    return {name: ref for name, ref in RANDOM_REFERENCES.items() if ref[0] in spaces}


__all__ = ["ROWS", "run_baselines", "evaluation_policies", "evaluation_names", "run_row", "write_curves"]
