"""Closed-loop simulator throughput on real scenarios.

SDC driven by the expert actor through the bicycle model, every other object
by IDM, all metrics (overlap, offroad, log divergence, kinematic
infeasibility) every step, 80 steps, jit(vmap) over a batch of scenarios.

    python benchmarks/sim_throughput.py [--files GLOB] [--batches 1 8 32] [--repeats 3]

Object-steps = 128 object slots x simulated scenario-steps (as in
shared/docs/waymax-speed.json).  Last line: JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax

from pidt import sim, womd

DEFAULT_FILES = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "womd",
                             "*.tfrecord")


def make_rollout(num_edges, metric_names, others):
    def one(scenario):
        state = sim.reset(scenario, num_edges)
        other = sim.idm_actor() if others == "idm" else sim.log_playback_actor()
        out = sim.rollout(state, sim.combine(sim.expert_actor(), other), 80, metric_names)
        return out.metrics, out.final_state.sim_trajectory.x

    return jax.jit(jax.vmap(one))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", default=DEFAULT_FILES)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--metrics", default="all", choices=["all", "none"])
    parser.add_argument("--others", default="idm", choices=["idm", "playback"])
    args = parser.parse_args(argv)

    parsed = list(womd.read_scenarios(args.files, max_num_rg_points=20000))
    scenarios = [p.scenario for p in parsed]
    num_edges = max(sim.count_road_edges(s.roadgraph_points) for s in scenarios)
    num_edges = -(-num_edges // 512) * 512
    names = ("overlap", "offroad", "log_divergence", "kinematic_infeasibility") \
        if args.metrics == "all" else ()
    fn = make_rollout(num_edges, names, args.others)
    num_objects = scenarios[0].log_trajectory.x.shape[0]
    results = {"object_steps_per_s": {}, "scenario_steps_per_s": {}, "compile_s": {},
               "seconds_per_batch": {}}
    for batch in args.batches:
        chosen = [scenarios[i % len(scenarios)] for i in range(batch)]
        stacked = jax.device_put(womd.stack_scenarios(chosen))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(stacked))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(stacked))
            times.append(time.perf_counter() - t0)
        per_batch = statistics.median(times)
        scen_steps = batch * 80 / per_batch
        print(f"batch {batch:3d}: compile+first {compile_s:7.2f} s, {per_batch:7.3f} s/batch, "
              f"{scen_steps:8.1f} scenario-steps/s, {scen_steps * num_objects:10.0f} object-steps/s")
        key = str(batch)
        results["compile_s"][key] = round(compile_s, 3)
        results["seconds_per_batch"][key] = round(per_batch, 4)
        results["scenario_steps_per_s"][key] = round(scen_steps, 1)
        results["object_steps_per_s"][key] = round(scen_steps * num_objects, 1)
    results.update(files=len(scenarios), road_edge_slots=num_edges, metrics=args.metrics,
                   others=args.others, devices=str(jax.devices()))
    print(json.dumps(results))


if __name__ == "__main__":
    main()
