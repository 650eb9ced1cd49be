"""Where stage two's seconds go: one seed of `pidt.adapt.run_adapt` under cProfile.

Run in a repository after `dvc repro` (it reads models/stage_one/dt/seed-N, data/expert
and data/scenarios/train, as the adapt stage does) on an otherwise idle machine:

    python benchmarks/adapt_time.py [--seed 0] [--cache DIR] [-S adapt.iterations=175 ...]

The run goes to a fresh folder (--out, default .adapt_time/), so nothing of the pipeline's
is touched or resumed. --cache keeps compiled programs there (pidt.parallel's
use_compilation_cache, as the stages do): a first call compiles like a clean clone's
first seed, a second call with the same folder loads them like the pipeline's later
seeds. -S key=value overrides params.yaml as in dev_lever.py. cProfile adds some
overhead to Python-heavy parts (the window assembly), little to the XLA programs.

Last line: JSON {"seed", "sets", "wall_s", "parts": {name: seconds}} with the parts
  train_steps_wait   fit waiting for the training steps' results (the steps' compute)
  train_batch_put    fit copying each batch to the device (shard_batch)
  fit_other          the rest of fit: checkpoint restore and saves, the step's load or compile
  hes_forward        the HES refreshes waiting for the windows' action losses (their compute)
  hes_windows        the HES refreshes assembling windows from the episodes
  hes_other          the rest of the refreshes (sampling the pool, offering to the buffers)
  explore            the policy's exploration episodes (closed loop against adapt.explore_others)
  monitor            the closed-loop monitor at stage two's end (train.monitor_every)
  restore_stage_one  reading stage one's DT (with the process's first model build)
  rest               everything else (reading the scenarios, fingerprints, the loop's state)
  compile_backend    XLA's backend compilation anywhere in the run (inside the parts above)
The parts before compile_backend add up to wall_s.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import shutil
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dev_lever import apply_sets  # noqa: E402  (benchmarks/ is not a package)

# (file suffix, function) -> the part it measures; with a caller, only the time spent
# in the function when called from that caller (file suffix, function)
PARTS = {
    "train_steps_wait": (("jax/_src/api.py", "device_get"), ("pidt/train.py", "fit")),
    "train_batch_put": (("pidt/train.py", "shard_batch"), ("pidt/train.py", "fit")),
    "hes_forward": (("~", "<built-in method numpy.asarray>"), ("pidt/adapt.py", "refresh_priorities")),
    "hes_windows": (("pidt/adapt.py", "windows"), ("pidt/adapt.py", "refresh_priorities")),
    "explore": (("pidt/adapt.py", "explore"), None),
    "monitor": (("pidt/monitor.py", "__call__"), None),
    "restore_stage_one": (("pidt/train.py", "restore_model"), ("pidt/adapt.py", "run_adapt")),
    "compile_backend": (("jax/_src/compiler.py", "backend_compile_and_load"), None),
}


def _match(key, target) -> bool:
    file, _, func = key
    return func == target[1] and file.endswith(target[0])


def cumulative(stats: pstats.Stats, target, caller=None) -> float:
    """Seconds spent in `target` (including what it calls), only from `caller` if given."""
    total = 0.0
    for key, (_, _, _, ct, callers) in stats.stats.items():
        if not _match(key, target):
            continue
        if caller is None:
            total += ct
        else:
            total += sum(v[3] for k, v in callers.items() if _match(k, caller))
    return total


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, help="compilation cache folder (kept between calls)")
    ap.add_argument("--out", type=Path, default=Path(".adapt_time"))
    ap.add_argument("-S", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)

    from pidt.config import Params, from_dict
    from pidt.parallel import use_compilation_cache

    params = from_dict(Params, apply_sets(yaml.safe_load(Path("params.yaml").read_text()), args.sets))
    stage_one = Path("models/stage_one/dt") / f"seed-{args.seed}"
    if not (stage_one / "checkpoints").exists():
        raise SystemExit(f"adapt_time: no stage-one DT in {stage_one}; run `dvc repro train_dt` first")
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    use_compilation_cache(str(args.cache) if args.cache else None)
    from pidt import adapt

    profile = cProfile.Profile()
    t0 = time.perf_counter()
    profile.enable()
    adapt.run_adapt(params, args.seed, stage_one, args.out / "run", args.out / "live")
    profile.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(profile)
    parts = {name: cumulative(stats, *spec) for name, spec in PARTS.items()}
    fit = cumulative(stats, ("pidt/train.py", "fit"), ("pidt/adapt.py", "run_adapt"))
    refresh = cumulative(stats, ("pidt/adapt.py", "refresh_priorities"), ("pidt/adapt.py", "run_adapt"))
    parts["fit_other"] = fit - parts["train_steps_wait"] - parts["train_batch_put"]
    parts["hes_other"] = refresh - parts["hes_forward"] - parts["hes_windows"]
    parts["rest"] = wall - fit - refresh - parts["explore"] - parts["monitor"] - parts["restore_stage_one"]
    order = ["train_steps_wait", "train_batch_put", "fit_other", "hes_forward", "hes_windows", "hes_other",
             "explore", "monitor", "restore_stage_one", "rest", "compile_backend"]
    for name in order:
        print(f"{name:18s} {parts[name]:7.1f} s  {100 * parts[name] / wall:5.1f} %")
    print(json.dumps({"seed": args.seed, "sets": args.sets, "wall_s": round(wall, 1),
                      "parts": {name: round(parts[name], 1) for name in order}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
