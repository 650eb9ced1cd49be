"""The evaluate stage's work: load every policy, run it closed loop against
IDM and playback agents (sim.init_steps of log, then sim.rollout_steps
controlled steps), aggregate over seeds, write metrics and reports."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import io
import json
import logging
import time
from pathlib import Path

import numpy as np

from pidt import evaluate as E
from pidt import report, runs
from pidt.io import atomic_dir, atomic_write
from pidt.scenario_store import read_scenario_dir
from pidt.stats import paired_from_rows

OTHERS = ("idm", "playback")
log = logging.getLogger(__name__)


def policies(params, models: Path, names=None):
    """(name, label, [(seed, builder, weights)]) for every policy of the run
    (or those in `names`, loading only them)."""
    from pidt import adapt, closed_loop
    from pidt.train import restore_model

    want = (lambda name: True) if names is None else (lambda name: name in names)
    out = [row for row in (("log_expert", "Log expert (bicycle inverse)", [(None, E.log_expert, None)]),
                           ("constant_velocity", "Constant velocity", [(None, E.constant_velocity, None)]))
           if want(row[0])]
    for name, label, variant in (("bc", "BC (no return-to-go)", "bc"), ("dt", "DT (stage one)", "dt")):
        if not want(name):
            continue
        seeds = []
        for seed in params.evaluate.seeds:
            p = runs.stage_one_params(params, variant, seed)
            net = restore_model(models / "stage_one" / variant / f"seed-{seed}" / "checkpoints", p)
            seeds.append((seed, *closed_loop.dt_policy(net, p, precision=params.evaluate.precision)))
        out.append((name, label, seeds))
    if want("pidt"):
        seeds = []
        for seed in params.evaluate.seeds:
            p = adapt.stage_two_params(params, seed)
            net = restore_model(models / "stage_two" / f"seed-{seed}" / "checkpoints", p)
            seeds.append((seed, *closed_loop.dt_policy(net, p, precision=params.evaluate.precision)))
        label = report.ablation_name(params.adapt)
        if params.adapt.phnn and not params.policy.refine:
            label += " (PHNN trained, actions not refined: policy.refine false)"
        if params.adapt.offline_ratio:
            label += f" [{params.adapt.offline_ratio:g} of each batch from stage one's data: adapt.offline_ratio]"
        if params.adapt.oirl and (note := exploration_note(params.adapt)):
            label += f" [explorations: {note}]"
        if params.adapt.ema_decay:
            label += f" [a moving average of stage two's weights: adapt.ema_decay {params.adapt.ema_decay:g}]"
        if params.adapt.overshoot_accel_weight != 1.0:
            label += (f" [under-braking {params.adapt.overshoot_accel_weight:g}x the cost of over-braking:"
                      " adapt.overshoot_accel_weight]")
        out.append(("pidt", label, seeds))
    if params.baselines.rows:  # the other rows of Tables II-III and their random references
        from pidt.baselines.run import evaluation_policies

        out.extend(evaluation_policies(params, models / "baselines", names))
    return out


def exploration_note(a) -> str:
    """How stage two's explorations depart from the paper's (one deterministic
    drive per scenario, labelled with the policy's own actions), for the
    PiDT row's label; empty when they do not."""
    parts = []
    if a.explore_candidates > 1:
        parts.append(f"the worst-driven of {a.explore_candidates}x the scenarios (adapt.explore_candidates)")
    if a.explore_noise.accel or a.explore_noise.curvature:
        parts.append(f"{a.explore_noise.copies} noisy per scenario (adapt.explore_noise)")
    if a.explore_labels == "expert":
        parts.append("expert-labelled, DAgger (adapt.explore_labels)")
    if a.explore_others == "idm":
        parts.append("against IDM agents (adapt.explore_others)")
    if a.explore_rtg == "conditioned":
        parts.append("labelled with the return-to-go the policy was fed (adapt.explore_rtg)")
    if a.explore_ratio:
        parts.append(f"{a.explore_ratio:g} of each batch (adapt.explore_ratio)")
    return ", ".join(parts)


REFERENCES = ("log_expert", "constant_velocity")  # one seed each: no trained network


def policy_names(params) -> list[str]:
    """The names `policies` lists, in its order, without loading any model."""
    names = [*REFERENCES, "bc", "dt", "pidt"]
    if params.baselines.rows:
        from pidt.baselines.run import evaluation_names

        names += evaluation_names(params)
    return names


class UnknownPolicy(ValueError):
    """A policy name the run does not have (one line naming it and the run's names)."""


def chosen_names(params, names) -> list[str]:
    """`names` in the order `policy_names` gives; UnknownPolicy if one is not the run's."""
    have = policy_names(params)
    unknown = sorted(set(names) - set(have))
    if unknown or not names:
        raise UnknownPolicy(f"no policy {', '.join(unknown) or 'named'}: this run has {', '.join(have)}")
    return [n for n in have if n in names]


def run_evaluation(params, scenario_dir: Path, models: Path, metrics_dir: Path, reports_dir: Path,
                   pols=None, source: str | None = None, names=None) -> dict:
    """Writes metrics_dir/eval_{idm,playback}.json ({policy: {metric: {"mean", "std"}}} over
    seeds, the paper's metrics and the field metrics, plus {policy: {"by_intention": {class:
    {"num_scenarios": n, metric: {"mean", "std"}}}}}) and reports_dir/{per_scenario.csv,
    benchmark.md, worst/}; returns the metrics.
    pols: the policies as `policies` lists them (default: every policy of the run, from `models`);
    the worst scenarios are those of policy "pidt" vs IDM, first seed; source: where the
    scenarios came from, for the report (default: data.womd.validation); names: only these
    of `policy_names` (default every one; a name the run has not: UnknownPolicy)."""
    from pidt.fieldmetrics.evaluation import aggregate_by_intention

    parsed = list(read_scenario_dir(scenario_dir))
    ids = [p.scenario_id for p in parsed]
    sim = params.sim
    names = None if names is None else chosen_names(params, names)
    if pols is None and params.evaluate.parallel_runs > 1:  # one job per policy, side by side
        from pidt import parallel

        names = policy_names(params) if names is None else names
        # The one-seed references (no network: 17-18 s each, mostly compilation) go
        # last, where they even out the workers' ends; results in the listed order.
        order = sorted(range(len(names)), key=lambda i: names[i] in REFERENCES)
        done = parallel.run_parallel(policy_runs, [(params, models, names[i], scenario_dir) for i in order],
                                     params.evaluate.parallel_runs)
        runs_by_policy = [done[order.index(i)] for i in range(len(names))]
    else:
        pols = policies(params, models, names) if pols is None else pols
        runs_by_policy = [_policy_runs(params, pol, parsed) for pol in pols]
    results = {o: {} for o in OTHERS}
    rows, labels, worst_source, scenario_info = [], {}, None, None
    for name, label, by_kind in runs_by_policy:
        labels[name] = label
        for others in OTHERS:
            per_seed, per_seed_class = [], []
            for seed, res in by_kind[others]:
                if name == "pidt" and others == "idm" and "sdc_xy" in res:
                    worst_source = res
                per_seed.append(E.aggregate(res))
                per_seed_class.append(aggregate_by_intention(res))
                scenario_info = scenario_info or _scenario_info(res)
                keys = E.metric_keys(res)
                for i, sid in enumerate(ids):
                    rows.append({"policy": name, "seed": "" if seed is None else seed, "others": others,
                                 "scenario_id": sid, "intention": scenario_info["intention"][i],
                                 **{k: float(res[k][i]) for k in keys}})
            results[others][name] = E.mean_std(per_seed)
            results[others][name]["by_intention"] = by_intention(per_seed_class)

    # Everything is written before anything is replaced: the metrics go last,
    # inside the reports' atomic block, so a failed write (disk full) leaves
    # the previous metrics and reports as they were, not a mix.
    metrics_dir.mkdir(parents=True, exist_ok=True)
    with atomic_dir(reports_dir) as tmp:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
        (tmp / "per_scenario.csv").write_text(buf.getvalue())
        note = (f"Scenarios from {source}." if source else
                f"Scenarios from {scenario_dir} (data.womd.validation = {params.data.womd.validation}).")
        extra = ""
        if params.baselines.rows and any(r in labels for r in params.baselines.rows):
            from pidt.baselines.summary import cpu_scale_section

            extra = cpu_scale_section(results, params, models / "baselines")
        text = report.render(results, labels, params.adapt, len(parsed), params.evaluate.seeds, note,
                             sim.rollout_steps, extra)
        text += report.render_field_metrics(results, labels, scenario_info["route_paths"], len(parsed))
        text += report.render_by_intention(results, labels, params.adapt)
        diffs = {o: paired_from_rows(rows, report.PAIRED_ROWS, o) for o in OTHERS}
        text += report.render_paired(diffs, results, labels)
        (tmp / "benchmark.md").write_text(text)
        if params.evaluate.worst_n and worst_source is not None:
            save_worst_scenarios(tmp / "worst", parsed, worst_source, params.evaluate.worst_n, sim.init_steps)
        with contextlib.ExitStack() as files:  # both written before either is renamed
            for others in OTHERS:
                f = files.enter_context(atomic_write(metrics_dir / f"eval_{others}.json"))
                json.dump(results[others], f, indent=2, sort_keys=True)
                f.write("\n")
    return results


@functools.lru_cache(maxsize=4)
def _field_fn(cfg, init_steps: int):
    """One jitted field-metrics function per process, shared by every policy
    (a new one would compile again)."""
    from pidt.fieldmetrics.evaluation import field_fn

    return field_fn(cfg, init_steps)


def _policy_runs(params, pol, parsed) -> tuple:
    """(name, label, {others: [(seed, per-scenario results)]}) of one policy
    as `policies` lists it; the paths of the first seed of "pidt" vs IDM are
    kept (the worst scenarios' renders)."""
    name, label, seeds = pol
    sim = params.sim
    field_fn = _field_fn(params.evaluate.field_metrics, sim.init_steps)
    t0 = time.perf_counter()
    by_kind = {}
    for others in OTHERS:
        by_kind[others] = []
        for seed, builder, weights in seeds:
            keep = name == "pidt" and others == "idm" and seed == seeds[0][0]
            by_kind[others].append((seed, E.evaluate_scenarios(
                builder, weights, parsed, others=others, batch_size=params.evaluate.batch_size,
                init_steps=sim.init_steps, num_steps=sim.rollout_steps, keep_paths=keep, field_fn=field_fn)))
    log.info("evaluate %s: %d seed(s) x %s on %d scenarios, %.1f s", name, len(seeds), " and ".join(OTHERS),
             len(parsed), time.perf_counter() - t0)
    return name, label, by_kind


def policy_runs(params, models: Path, name: str, scenario_dir: Path) -> tuple:
    """_policy_runs of the policy `name`, loading only its models and the
    scenarios: one job of a worker process (pidt.parallel)."""
    parsed = list(read_scenario_dir(scenario_dir))
    (pol,) = policies(params, models, names={name})
    return _policy_runs(params, pol, parsed)


def _scenario_info(res: dict) -> dict:
    """What a result says about the scenarios themselves (the same for every
    policy): each one's intention class, and how many have route paths."""
    from pidt.fieldmetrics import CLASSES

    if "intention" not in res:
        return {"intention": [""] * len(res["offroad"]), "route_paths": 0}
    return {"intention": [CLASSES[int(c)] for c in res["intention"]],
            "route_paths": int(np.sum(res["route_paths"]))}


def by_intention(per_seed_class: list) -> dict:
    """{class: {"num_scenarios": n, metric: {"mean", "std"}}} over seeds, from
    each seed's aggregate_by_intention (the classes come from the log, so
    every seed has the same ones)."""
    out = {}
    for cls in per_seed_class[0]:
        runs = [{k: v for k, v in seed[cls].items() if k != "num_scenarios"} for seed in per_seed_class]
        out[cls] = {"num_scenarios": per_seed_class[0][cls]["num_scenarios"], **E.mean_std(runs)}
    return out


def worst_scene(scenario, res: dict, i: int, steps) -> dict:
    """viz.save_worst's inputs for scenario i of a keep_paths result: the SDC's
    path and events, and every box from the closed loop's own poses (the other
    agents where IDM put them, not where the log had them)."""
    log = scenario.log_trajectory
    sim = dataclasses.replace(log, **{k: res[f"objects_{k}"][i] for k in ("x", "y", "yaw", "valid")})
    return {"scenario": scenario, "sim": sim, "sim_xy": res["sdc_xy"][i], "overlap": res["overlap_steps"][i] > 0,
            "offroad": res["offroad_steps"][i] > 0, "steps": steps}


def save_worst_scenarios(out_dir: Path, parsed, res: dict, n: int, init_steps: int = 11) -> None:
    from pidt import viz

    # Worst first: failures, then the largest ADE.
    score = res["failure"] * 1e6 + np.nan_to_num(res["ade"])
    steps = np.arange(init_steps - 1, init_steps - 1 + res["sdc_xy"].shape[1])  # the reset state, then each step

    def scene(i):
        return worst_scene(parsed[i].scenario, res, i, steps)

    viz.save_worst(out_dir, score, scene, n=n, names=[p.scenario_id for p in parsed])
