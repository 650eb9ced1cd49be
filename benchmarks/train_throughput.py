"""Training throughput: windows (sequences of `context` steps) per second and
achieved GFLOP/s of the jitted train step (forward + backward + AdamW, PHNN
loss included), for the tiny and small presets at the default ObsConfig.

FLOPs per step come from XLA's cost analysis of the compiled step
(`jit(...).lower(...).compile().cost_analysis()["flops"]`).
Last line: JSON {config: {"seq_per_s", "gflops", "flop_per_step", "batch"}}.

    python benchmarks/train_throughput.py [--configs tiny small] [--steps 5]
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["tiny", "small"])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    out = {}
    for size in args.configs:
        out[size] = measure(size, args.batch, args.steps)
        print(size, out[size], flush=True)
    print(f"device {jax.devices()[0].device_kind} x{len(jax.devices())}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
