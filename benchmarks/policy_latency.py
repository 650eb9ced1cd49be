"""Latency of one closed-loop control step (scene encoder on the new
observation + the DT's cached step + PHNN refinement), batch 1, on this
machine's default JAX device.  Last line: JSON {"config", "p50_ms", "p90_ms"}.

    python benchmarks/policy_latency.py [--config small] [--iters 200]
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
from pidt.models.synthetic import random_observation
from pidt.obs_types import ObsConfig
from pidt.policy import control_step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="small", choices=["tiny", "small", "large"])
    ap.add_argument("--iters", type=int, default=200)
    args = ap.parse_args()
    obs_cfg = ObsConfig()
    net = PolicyNet(preset(args.config, dropout=0.0), PhnnConfig(), obs_cfg, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(net)

    # As a deployed controller would: the per-layer weight buffers are prepared
    # once, outside the control loop (DecisionTransformer docs: layer_weights).
    layers = net.dt.blocks.layer_weights()

    @jax.jit
    def step(params, layers, cache, obs, rtg, t, prev):
        applied, _, cache = control_step(nnx.merge(graphdef, params), cache, obs, rtg, t, prev,
                                         layers=layers)
        return applied, cache

    rng = np.random.default_rng(0)
    obs = [jax.tree.map(jnp.asarray, random_observation(obs_cfg, (1,), rng)) for _ in range(8)]
    cache = net.dt.init_cache(1)
    prev = jnp.zeros((1, 2))
    times = []
    for i in range(args.iters + 20):  # the first 20 warm up (compile, fill the window)
        t0 = time.perf_counter()
        prev, cache = step(params, layers, cache, obs[i % 8], jnp.full((1,), 80.0 - i % 80),
                           jnp.full((1,), i % 80, jnp.int32), prev)
        prev.block_until_ready()
        times.append((time.perf_counter() - t0) * 1e3)
    t = np.asarray(times[20:])
    print(f"device {jax.devices()[0].device_kind}, {args.iters} steps, "
          f"mean {t.mean():.2f} ms, min {t.min():.2f} ms")
    print(json.dumps({"config": args.config, "p50_ms": round(float(np.percentile(t, 50)), 3),
                      "p90_ms": round(float(np.percentile(t, 90)), 3)}))


if __name__ == "__main__":
    main()
