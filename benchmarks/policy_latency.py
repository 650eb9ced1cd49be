"""Latency of one closed-loop control step (scene encoder on the new
observation + the DT's cached step + PHNN refinement), batch 1, on this
machine's default JAX device, through the deployed `pidt.policy.Controller`.

Each precision runs the same observations from the same start; its actions
are compared with float32's, step by step (the weights are the same random
initialisation, so the error is the packing's alone).  The last line is the
JSON of the controller's default precision (int8):
{"config", "precision", "p50_ms", "p90_ms", "max_action_error"}.

    python benchmarks/policy_latency.py [--config small] [--iters 200]
        [--precisions float32 bfloat16 int8]
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pidt.models import PolicyNet, preset
from pidt.models.phnn import PhnnConfig
from pidt.models.quant import PRECISIONS
from pidt.models.synthetic import random_observation
from pidt.obs_types import ObsConfig
from pidt.policy import Controller

WARMUP = 20  # compile, then fill the 10-step context


def run(ctrl: Controller, obs, iters: int):
    """Step times (ms) and DT actions [iters + WARMUP, 2] of a fresh episode."""
    cache = ctrl.init_cache(1)
    prev = jnp.zeros((1, 2))
    times, actions = [], []
    for i in range(iters + WARMUP):
        rtg = np.full((1,), 80.0 - i % 80, np.float32)
        t = np.full((1,), i % 80, np.int32)
        t0 = time.perf_counter()
        prev, action, cache = ctrl(cache, obs[i % len(obs)], rtg, t, prev)
        prev.block_until_ready()
        times.append((time.perf_counter() - t0) * 1e3)
        actions.append(np.asarray(action[0]))
    return np.asarray(times[WARMUP:]), np.stack(actions)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="small", choices=["tiny", "small", "large"])
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--precisions", nargs="+", default=["float32", "bfloat16", "int8"],
                    choices=PRECISIONS)
    args = ap.parse_args()
    precisions = sorted(set(args.precisions) | {"float32", "int8"}, key=PRECISIONS.index)
    obs_cfg = ObsConfig()
    net = PolicyNet(preset(args.config, dropout=0.0), PhnnConfig(), obs_cfg, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(0)
    obs = [jax.tree.map(jnp.asarray, random_observation(obs_cfg, (1,), rng)) for _ in range(8)]
    results, reference = {}, None
    for precision in precisions:
        times, actions = run(Controller(net, precision), obs, args.iters)
        if reference is None:
            reference = actions
        error = np.abs(actions - reference).max(axis=0)  # per action component
        results[precision] = {"config": args.config, "precision": precision,
                              "p50_ms": round(float(np.percentile(times, 50)), 3),
                              "p90_ms": round(float(np.percentile(times, 90)), 3),
                              "max_action_error": [round(float(e), 6) for e in error]}
        print(f"{precision:9s} p50 {results[precision]['p50_ms']:.2f} ms, "
              f"p90 {results[precision]['p90_ms']:.2f} ms, min {times.min():.2f} ms, "
              f"max |action - float32| (accel, curvature) {error[0]:.2e}, {error[1]:.2e}")
    print(f"device {jax.devices()[0].device_kind}, {args.iters} steps per precision")
    print(json.dumps(results["int8"]))


if __name__ == "__main__":
    main()
