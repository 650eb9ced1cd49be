"""What the field metrics add to the closed-loop evaluation.

    python benchmarks/eval_field_metrics.py [--num 64] [--policy dt|log_expert]

On --num synthetic validation scenarios (with route paths, as the default
pipeline's), runs the evaluate stage's unit of work — one policy against IDM
and against log-playback agents, batches of --batch-size in one jit(vmap)
call each — with the field metrics (pidt.fieldmetrics, the default) and
without (no `field_fn`: the paper's metrics only).  For each: the first
pass (compilation included) and the best of --repeats later passes.  The DT
policy is the default tiny network at its initial weights (the cost of a
closed-loop step does not depend on the weight values).  Then the evaluate
stage's added time is estimated from its run and compile counts (--runs,
--compiles: the default pipeline's 11 policy-seed runs x 2 agent kinds, ~8
distinct rollout compilations) plus the field metrics' own compilation, which
happens once per stage (they are jitted apart from the rollout).  The machine's load average is printed with every
figure.  Last line: JSON.
"""

import argparse
import json
import os
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--policy", default="dt", choices=["dt", "log_expert"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--runs", type=int, default=22, help="evaluation runs of the stage (policy-seeds x agent kinds)")
    ap.add_argument("--compiles", type=int, default=8, help="distinct compilations in the stage")
    args = ap.parse_args()

    from pidt import closed_loop
    from pidt import evaluate as E
    from pidt.config import FieldMetrics, Params
    from pidt.fieldmetrics.evaluation import field_fn
    from pidt.womd import parse_example, synth

    parsed = [parse_example(synth.generate(0, synth.VALIDATION_OFFSET + i)) for i in range(args.num)]
    if args.policy == "dt":
        from pidt.models.build import build_model

        params = Params()
        builder, weights = closed_loop.dt_policy(build_model(params), params)
    else:
        builder, weights = E.log_expert, None

    out = {"num_scenarios": args.num, "batch_size": args.batch_size, "policy": args.policy,
           "load_start": os.getloadavg()[0]}
    for others in ("idm", "playback"):
        for name, field in (("without", None), ("with", field_fn(FieldMetrics(), 11))):
            run = lambda: E.evaluate_scenarios(builder, weights, parsed, others=others, batch_size=args.batch_size,
                                               field_fn=field)
            t = time.perf_counter()
            run()
            first = time.perf_counter() - t
            best = min(_timed(run) for _ in range(args.repeats))
            out[f"{others}_{name}_first_s"] = round(first, 2)
            out[f"{others}_{name}_s"] = round(best, 2)
            print(f"{others:8s} {name:7s} field metrics: first pass {first:6.1f} s, then {best:6.2f} s "
                  f"({args.num} scenarios; load {os.getloadavg()[0]:.1f})", flush=True)
    run_added = sum(out[f"{o}_with_s"] - out[f"{o}_without_s"] for o in ("idm", "playback")) / 2
    # First-pass overheads (compilation).  The field metrics have their own
    # jit over the finished rollouts, compiled once for every policy and agent
    # kind: the IDM "with" pass (run first) pays it, the playback one only
    # pays for compiling a rollout that also returns its final state.
    overhead = lambda o, name: out[f"{o}_{name}_first_s"] - out[f"{o}_{name}_s"]
    rollout_compile_added = overhead("playback", "with") - overhead("playback", "without")
    field_compile = overhead("idm", "with") - overhead("idm", "without") - rollout_compile_added
    base = sum(out[f"{o}_without_s"] for o in ("idm", "playback")) / 2
    stage_added = args.runs * run_added + field_compile + args.compiles * rollout_compile_added
    out.update(run_added_s=round(run_added, 2), run_added_pct=round(100 * run_added / base, 1),
               field_compile_s=round(field_compile, 2), rollout_compile_added_s=round(rollout_compile_added, 2),
               stage_added_s=round(stage_added, 1), load_end=os.getloadavg()[0])
    print(f"per run of {args.num} scenarios: +{run_added:.2f} s ({out['run_added_pct']}%); field-metric "
          f"compilation (once) {field_compile:.1f} s; per rollout compilation +{rollout_compile_added:.1f} s; "
          f"evaluate stage ({args.runs} runs, {args.compiles} compilations): +{stage_added:.0f} s")
    print(json.dumps(out))


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
