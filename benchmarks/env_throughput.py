"""RL environment throughput: env steps per second of pidt.env.DrivingEnv.

    python benchmarks/env_throughput.py                                   # data/scenarios/train (after dvc repro extract)
    python benchmarks/env_throughput.py --files '../shared/data/womd/*.tfrecord'   # real WOMD

One env step = one scenario advanced one step by the SDC's action, with the
new state's observation (pidt.obs, every field consumed so none is
optimised away) and the paper's reward (pidt.rewards).  Per call: gather a
batch of --batch-sizes scenarios from the reset pool, then one lax.scan over
the episode's 80 steps (others: log playback unless --others idm) with
uniformly random bicycle actions; jit compiled once per batch size, excluded
from the timing; best of --repeats calls.  Run it on an idle machine (the
load average is printed).  Last line: JSON {"env_steps_per_s": {"16": x, "64": y}}.
"""

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="data/scenarios/train", help="array_record scenario dir (extract stage)")
    ap.add_argument("--files", default=None, help="tf.Example WOMD glob instead of --scenarios")
    ap.add_argument("--batch-sizes", default="16,64")
    ap.add_argument("--others", default="playback", choices=["playback", "idm"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--max-scenarios", type=int, default=128)
    ap.add_argument("--params", default="params.yaml", help="obs / reward / sim settings (default: params.yaml)")
    args = ap.parse_args()

    from pidt.config import Params, load_params
    from pidt.env import make_env, make_space
    from pidt.womd import stack_scenarios

    if args.files:
        from pidt.womd import read_scenarios
        parsed = list(read_scenarios(args.files, 20000))
    else:
        from pidt.scenario_store import read_scenario_dir
        parsed = list(read_scenario_dir(args.scenarios))
    parsed = parsed[:args.max_scenarios]
    scen = stack_scenarios([p.scenario for p in parsed])
    # The pipeline's observation, reward and dynamics settings (params.yaml), else the defaults.
    params = load_params(args.params) if Path(args.params).exists() else Params()
    space = make_space("bicycle", params.sim.dynamics)
    env = make_env(params, space, args.others, scen.roadgraph_points)
    pool = env.init_pool(scen)
    n = len(parsed)

    def episode(pool, index, key):
        state, obs = env.reset_from_pool(pool, index)
        b = index.shape[0]

        def body(carry, k):
            state, acc = carry
            action = jax.random.uniform(k, (b, 2), minval=-1.0, maxval=1.0) * space.bound
            state, obs, reward, done, info = env.step(state, action)
            used = sum(jnp.sum(leaf.astype(jnp.float32)) for leaf in jax.tree.leaves(obs))
            return (state, acc + jnp.sum(reward) + 1e-9 * used), None

        (state, acc), _ = jax.lax.scan(body, (state, jnp.zeros(())), jax.random.split(key, env.num_steps))
        return acc

    run = jax.jit(episode)
    rates = {}
    for b in (int(s) for s in args.batch_sizes.split(",")):
        rng = np.random.default_rng(0)
        idx = lambda: jnp.asarray(rng.integers(0, n, b))
        t = time.perf_counter()
        run(pool, idx(), jax.random.key(0)).block_until_ready()
        compile_s = time.perf_counter() - t
        times = []
        for r in range(args.repeats):
            i = idx()
            t = time.perf_counter()
            run(pool, i, jax.random.key(r + 1)).block_until_ready()
            times.append(time.perf_counter() - t)
        rates[str(b)] = round(b * env.num_steps / min(times), 1)
        print(f"batch {b}: {rates[str(b)]:.0f} env steps/s (best of {args.repeats}: {min(times) * 1e3:.0f} ms "
              f"per {env.num_steps}-step episode batch; first call incl. compile {compile_s:.1f} s)")
    print(f"{n} scenarios from {args.files or args.scenarios}, others {args.others}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(json.dumps({"env_steps_per_s": rates}))


if __name__ == "__main__":
    main()
