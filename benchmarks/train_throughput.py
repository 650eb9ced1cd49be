"""Training throughput: windows (sequences of `context` steps) per second and
achieved GFLOP/s of the jitted train step (forward + backward + AdamW, PHNN
loss included), for the tiny and small presets at the default ObsConfig.

FLOPs per step come from XLA's cost analysis of the compiled step
(`jit(...).lower(...).compile().cost_analysis()["flops"]`).
Last line: JSON {config: {"seq_per_s", "gflops", "flop_per_step", "batch"}},
plus "loader": {"s_per_batch", "batches"} when --expert names episode shards
(stages/rollout.py's data/expert): the training input pipeline alone, batches
built from the shards as stage one builds them (params.yaml's train section:
batch size, episode cache), after a first pass that fills the cache.

    python benchmarks/train_throughput.py [--configs tiny small] [--steps 5] [--expert data/expert]
"""

import argparse
import json
import time

import jax

from pidt import train
from pidt.config import Params, from_dict
from pidt.models import build_model
from pidt.models.synthetic import random_window
from pidt.obs_types import ObsConfig


def measure(size: str, batch: int, steps: int) -> dict:
    params = from_dict(Params, {"model": {"size": size}, "train": {"batch_size": batch}})
    obs_cfg = ObsConfig()
    tx = train.make_optimizer(params.train)
    mesh = train.data_mesh()
    graphdef, state = train.init_state(build_model(params, obs_cfg=obs_cfg), tx)
    step = train.jit_train_step(
        train.make_train_step(graphdef, tx, params.train.phnn_weight, 0), mesh)
    ctx, horizon = params.model.context, params.model.phnn.horizon
    batches = [train.shard_batch(random_window(obs_cfg, batch, ctx, horizon, s), mesh) for s in range(2)]
    compiled = step.lower(state, batches[0]).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost["flops"])
    state, m = compiled(state, batches[0])  # warm-up
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for k in range(steps):
        state, m = compiled(state, batches[k % 2])
    jax.block_until_ready((state, m))
    dt = (time.perf_counter() - t0) / steps
    return {"seq_per_s": round(batch / dt, 2), "gflops": round(flops / dt / 1e9, 2),
            "flop_per_step": flops, "batch": batch, "s_per_step": round(dt, 3)}


def measure_loader(expert_dir: str, batches: int) -> dict:
    from pathlib import Path

    from pidt import runs
    from pidt.config import load_params

    params = runs.stage_one_params(load_params("params.yaml"), "dt", 0)
    loader = runs.expert_loader(params, 0, expert_dir=Path(expert_dir))
    try:
        for k in range(batches):  # fills the episode cache (train.episode_cache)
            loader.get_batch(k)
        t0 = time.perf_counter()
        for k in range(batches, 2 * batches):
            loader.get_batch(k)
        dt = (time.perf_counter() - t0) / batches
    finally:
        loader.close()
    return {"s_per_batch": round(dt, 4), "batches": batches, "batch": params.train.batch_size}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["tiny", "small"])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--expert", default=None, help="episode shards (data/expert): time the loader too")
    ap.add_argument("--loader-batches", type=int, default=100)
    args = ap.parse_args()
    out = {}
    for size in args.configs:
        out[size] = measure(size, args.batch, args.steps)
        print(size, out[size], flush=True)
    if args.expert:
        out["loader"] = measure_loader(args.expert, args.loader_batches)
        print("loader", out["loader"], flush=True)
    print(f"device {jax.devices()[0].device_kind} x{len(jax.devices())}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
