"""Page faults and time of the stage-one train step under each of the workers'
mallocs (pidt.malloc): PIDT_MALLOC=auto (jemalloc keeping freed pages where
installed, else glibc's huge pages), hugetlb, and system (glibc's defaults).

Each setting runs in its own process (the allocator is chosen when a process
starts), pinned to one core as train_dt's workers are, on a random
batch of the params' observation shape (pidt.models.synthetic): minor page
faults, system time and wall time per step over --steps steps after a warm-up,
and the step's temporary buffer (XLA's memory analysis).

    python benchmarks/malloc_faults.py [--params params.yaml] [--steps 30] [--core 0]

Last line: JSON {"auto": {...}, "hugetlb": {...}, "system": {...}}, each
{"faults_per_step", "sys_ms_per_step", "ms_per_step", "temp_mb", "malloc"}.
"""

import argparse
import json
import os
import subprocess
import sys


def measure(params_path: str, steps: int) -> dict:
    import resource
    import time

    import jax

    from pidt import train
    from pidt.config import load_params
    from pidt.models import build_model
    from pidt.models.synthetic import random_window
    from pidt.obs import obs_config

    p = load_params(params_path)
    cfg = obs_config(p.obs)
    tx = train.make_optimizer(p.train)
    mesh = train.data_mesh()
    graphdef, state = train.init_state(build_model(p, obs_cfg=cfg), tx)
    step = train.jit_train_step(train.make_train_step(graphdef, tx, p.train.phnn_weight, 0), mesh)
    batch = train.shard_batch(random_window(cfg, p.train.batch_size, p.model.context, p.model.phnn.horizon, 0), mesh)
    temp = step.lower(state, batch).compile().memory_analysis().temp_size_in_bytes
    for _ in range(3):
        jax.block_until_ready(step(state, batch))
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        jax.block_until_ready(step(state, batch))
    r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    return {"faults_per_step": round((r1.ru_minflt - r0.ru_minflt) / steps),
            "sys_ms_per_step": round((r1.ru_stime - r0.ru_stime) / steps * 1e3, 1),
            "ms_per_step": round((t1 - t0) / steps * 1e3, 1), "temp_mb": round(temp / 1e6, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--core", type=int, default=0, help="the core each measuring process is pinned to")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.params, args.steps)))
        return
    out = {}
    from pidt import malloc

    base = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "LD_PRELOAD", "MALLOC_CONF")}
    for name in ("auto", "hugetlb", "system"):
        os.environ[malloc.ENV] = name
        env = dict(base, **malloc.worker_env(base))
        cmd = ["taskset", "-c", str(args.core), sys.executable, __file__, "--child",
               "--params", args.params, "--steps", str(args.steps)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        out[name] = json.loads(res.stdout.strip().splitlines()[-1])
        out[name]["malloc"] = "jemalloc" if "LD_PRELOAD" in env else "glibc hugetlb" if "GLIBC_TUNABLES" in env else "system"
        print(f"{name}: {out[name]}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
