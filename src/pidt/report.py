"""reports/benchmark.md: this run's numbers in the layout of the paper's
Tables I-III, the paper's numbers beside them."""

from __future__ import annotations

from pidt.evaluate import MIN_ROUTE_M
from pidt.stats.paired import EPS

# Paper numbers (mean, std): off-road %, collision %, kinematic infeasibility %, ADE m, route progress %.
PAPER_TABLE2 = {  # vs IDM agents
    "BC (bicycle)": ((13.59, 12.71), (11.20, 5.34), (0.00, 0.00), (3.60, 1.11), (137.11, 33.78)),
    "DT": ((6.21, 0.35), (3.62, 0.18), (0.00, 0.00), (8.32, 0.68), (116.78, 7.43)),
    "OnlineDT": ((3.92, 0.25), (3.05, 0.14), (0.00, 0.00), (7.78, 0.60), (95.96, 9.29)),
    "PiDT": ((2.98, 0.23), (1.86, 0.08), (0.00, 0.00), (6.99, 0.69), (102.41, 4.66)),
}
PAPER_TABLE1 = {  # ablation: off-road %, collision %, ADE m
    "PiDT (DT, stage one)": ((6.21, 0.35), (3.62, 0.18), (8.32, 0.68)),
    "PiDT + OIRL": ((4.32, 0.27), (3.21, 0.17), (8.17, 0.72)),
    "PiDT + OIRL + HES": ((3.52, 0.26), (2.69, 0.10), (7.14, 0.63)),
    "PiDT + OIRL + HES + PHNN": ((2.98, 0.23), (1.86, 0.08), (6.99, 0.69)),
}
PAPER_TABLE3 = {"BC": ((4.35, 0.27), (99.00, 0.39)), "PiDT": ((3.17, 0.22), (104.63, 2.63))}
# Our policy names -> the paper's row they correspond to.
PAPER_NAME = {"bc": "BC (bicycle)", "dt": "DT", "onlinedt": "OnlineDT", "pidt": "PiDT"}

# The baseline rows (pidt.baselines, stage baselines).  Where the paper gives
# no std the entry is (value, None); None: no number in the paper.
PAPER_TABLE2.update({
    "Wayformer": ((7.89, None), (10.68, None), (5.40, None), (2.38, None), (123.58, None)),
    "LatentDriver": ((2.33, 0.13), (3.17, 0.04), (4.78, None), None, (99.57, 0.1)),
    "BC (Delta)": ((4.14, 2.04), (5.83, 1.09), (0.18, 0.16), (6.28, 1.93), (79.58, 24.98)),
    "BC (Delta, discrete)": ((4.42, 0.19), (5.97, 0.10), (66.25, 0.22), (2.98, 0.06), (98.82, 3.46)),
    "DQN (IDM)": ((3.74, 0.90), (6.50, 0.31), (0.00, 0.00), (9.83, 0.48), (177.91, 5.67)),
    "DQN (playback)": ((4.31, 1.09), (4.91, 0.70), (0.00, 0.00), (10.74, 0.53), (215.26, 38.20)),
    "PPO": ((3.95, None), (4.72, None), (0.00, None), None, (98.26, None)),
    "DQfD": ((3.83, 0.96), (2.99, 0.81), (0.00, 0.00), (5.3, 1.35), (98.77, 12.53)),
})
PAPER_TABLE3.update({"SAC": ((6.66, 0.44), (77.82, 8.21)), "BC-SAC": ((3.35, 0.31), (95.26, 8.64))})
PAPER_NAME.update({"wayformer": "Wayformer", "bc_delta": "BC (Delta)", "bc_delta_discrete": "BC (Delta, discrete)",
                   "dqn_idm": "DQN (IDM)", "dqn_playback": "DQN (playback)", "ppo": "PPO", "dqfd": "DQfD",
                   "sac": "SAC", "bc_sac": "BC-SAC"})
PAPER_NAME_TABLE3 = {"bc": "BC", "pidt": "PiDT", "sac": "SAC", "bc_sac": "BC-SAC"}
# Rows with the paper's numbers only (no public method to re-run): label -> paper key.
PAPER_ONLY = {"LatentDriver (paper's numbers only: no public method to re-run)": "LatentDriver"}

TABLE2_KEYS = ("offroad", "collision", "kinematic_infeasibility", "ade", "route_progress")


def ablation_name(adapt) -> str:
    parts = ["PiDT"]
    if adapt.oirl:
        parts.append("OIRL")
    if adapt.hes.enabled:
        parts.append("HES")
    if adapt.phnn:
        parts.append("PHNN")
    return " + ".join(parts) if len(parts) > 1 else "PiDT (stage two, expert data only)"


def _route_count(results) -> str:
    """The number of scenarios the route-progress means are over (the same for every policy)."""
    counts = {round(r["route_progress_scenarios"]["mean"]) for o in results.values() for r in o.values()
              if "route_progress_scenarios" in r}
    return "/".join(str(c) for c in sorted(counts)) if counts else "all"


def _ms(v) -> str:
    if isinstance(v, dict):
        return f"{v['mean']:.2f} ± {v['std']:.2f}"
    if v is None:
        return "—"
    return f"{v[0]:.2f}" if v[1] is None else f"{v[0]:.2f} ± {v[1]:.2f}"


def _paper_means(paper) -> str:
    return " / ".join("—" if x is None else f"{x[0]:.2f}" for x in paper) if paper else "—"


def render(results: dict, labels: dict, adapt, num_scenarios: int, seeds, data_note: str,
           rollout_steps: int = 80, extra: str = "") -> str:
    """results[others][policy][metric] = {"mean", "std"}; labels[policy] = display name;
    rollout_steps: the controlled steps of each closed-loop run (sim.rollout_steps);
    extra: markdown appended after the tables (the baselines' notes)."""
    idm, playback = results["idm"], results["playback"]
    lines = [
        "# Closed-loop benchmark",
        "",
        f"This run: {num_scenarios} validation scenarios, {rollout_steps} steps, no early termination; learned "
        f"policies trained with seeds {list(seeds)} (mean ± std over seeds). {data_note}",
        "Rates are the share of scenarios with at least one event (%). Route progress is the mean over "
        f"the scenarios whose logged SDC path after the start is at least {MIN_ROUTE_M:g} m long "
        f"({_route_count(results)} of {num_scenarios}; a standing SDC has no route to make progress "
        "on). Paper numbers are on the "
        "whole WOMD v1.2 validation split; numbers from a different dataset or a CPU-sized model "
        "are not comparable in value, only in layout.",
        "",
        "## Table I — ablation (vs IDM agents)",
        "",
        "| Agent | Off-road % | Collision % | ADE (m) | paper off-road % | paper collision % | paper ADE (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    this_row = ablation_name(adapt)
    for row, paper in PAPER_TABLE1.items():
        policy = "dt" if row.startswith("PiDT (DT") else ("pidt" if row == this_row else None)
        ours = idm.get(policy) if policy else None
        cells = [_ms(ours[k]) if ours else "run `dvc exp run -S ...` (see README)" if not policy else "—"
                 for k in ("offroad", "collision", "ade")]
        if not ours:
            cells = ["not in this run"] + ["", ""]
        lines.append(f"| {row} | " + " | ".join(cells) + " | " + " | ".join(_ms(x) for x in paper) + " |")
    lines += [
        "",
        f"This run's stage-two switches: **{this_row}** (adapt.oirl={adapt.oirl}, "
        f"adapt.hes.enabled={adapt.hes.enabled}, adapt.phnn={adapt.phnn}). The other rows are "
        "experiments: see the README's ablation commands.",
        "",
        "## Table II — vs IDM agents",
        "",
        "| Agent | Off-road % | Collision % | Kin. infeasibility % | ADE (m) | Route progress % | paper (off-road / collision / KI / ADE / progress) |",
        "|---|---|---|---|---|---|---|",
    ]
    for policy, res in idm.items():
        paper = PAPER_TABLE2.get(PAPER_NAME.get(policy, ""))
        lines.append(f"| {labels[policy]} | " + " | ".join(_ms(res[k]) for k in TABLE2_KEYS)
                     + f" | {_paper_means(paper)} |")
    for label, key in PAPER_ONLY.items():
        lines.append(f"| {label} | " + " | ".join(["—"] * len(TABLE2_KEYS)) + f" | {_paper_means(PAPER_TABLE2[key])} |")
    lines += [
        "",
        "## Table III — vs log-playback agents",
        "",
        "| Agent | Failure % | Route progress % | paper failure % | paper route progress % |",
        "|---|---|---|---|---|",
    ]
    for policy, res in playback.items():
        paper = PAPER_TABLE3.get(PAPER_NAME_TABLE3.get(policy, ""))
        pf, pr = (_ms(paper[0]), _ms(paper[1])) if paper else ("—", "—")
        lines.append(f"| {labels[policy]} | {_ms(res['failure'])} | {_ms(res['route_progress'])} | {pf} | {pr} |")
    lines.append("")
    if extra:
        lines += [extra, ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# The metrics other benchmarks report (pidt.fieldmetrics, docs/metrics.md).

FIELD_LABELS = {
    "route_progress": "Route progress %",
    "sdc_progression": "sdc_progression %",
    "off_route": "Off-route %",
    "wrong_way": "Wrong-way %",
    "arrival_mean": "mAR %",
    "at_fault_collision": "At-fault coll. %",
    "red_light": "Red light %",
    "min_ttc": "Min TTC (s)",
    "ttc_step_rate": "TTC < bound, steps %",
    "comfort_violation": "Comfort viol. %",
    "direction_compliance": "Direction compl. %",
    "making_progress": "Making progress %",
    "score": "Score %",
}
ROUTE_TABLE = ("route_progress", "sdc_progression", "off_route", "wrong_way")
RULE_TABLE = ("at_fault_collision", "red_light", "min_ttc", "ttc_step_rate", "comfort_violation",
              "direction_compliance", "making_progress", "score")


def _cell(v) -> str:
    import math

    if isinstance(v, dict) and not (math.isfinite(v["mean"]) and math.isfinite(v["std"])):
        return "—"
    return _ms(v)


def _arrival_keys(res: dict) -> list:
    keys = sorted((k for k in res if k.startswith("arrival_") and k != "arrival_mean"),
                  key=lambda k: int(k.split("_")[1]))
    return keys + (["arrival_mean"] if "arrival_mean" in res else [])


def _label(key: str) -> str:
    if key.startswith("arrival_") and key != "arrival_mean":
        return f"AR{key.split('_')[1]} %"
    return FIELD_LABELS.get(key, key)


def _rows(results: dict, labels: dict, keys, first_cells=None) -> list:
    lines = []
    for policy, res in results.items():
        lead = first_cells(policy) if first_cells else [labels.get(policy, policy)]
        lines.append("| " + " | ".join(lead + [_cell(res.get(k)) if k in res else "—" for k in keys]) + " |")
    return lines


def render_field_metrics(results: dict, labels: dict, num_with_paths: int, num_scenarios: int) -> str:
    """The "field metrics" tables (vs IDM and vs playback): route metrics and
    arrival rates, rules and the aggregate score; `num_with_paths` of the
    `num_scenarios` validation scenarios have route paths."""
    any_res = next(iter(results["idm"].values()))
    if "score" not in any_res:
        return ""
    if num_with_paths == num_scenarios:
        source = ("Waymax's `sdc_progression` on the scenarios' route paths (all "
                  f"{num_scenarios} have `path_samples`)")
    elif num_with_paths == 0:
        source = ("the logged SDC path (no scenario has route paths; `sdc_progression`, off-route "
                  "and wrong-way need them and are blank)")
    else:
        source = (f"Waymax's `sdc_progression` on the {num_with_paths} of {num_scenarios} scenarios "
                  "with route paths, the logged SDC path on the others")
    route = list(ROUTE_TABLE) + _arrival_keys(any_res)
    lines = [
        "",
        "## Field metrics — what other Waymax-based benchmarks report",
        "",
        f"Route progress here and in Tables II-III: {source}. Definitions and thresholds: "
        "docs/metrics.md (Waymax route metrics; LatentDriver arrival rates AR_x = progress above x "
        "with no off-road and no collision; V-Max / nuPlan-style rules and the aggregate score "
        "= hard failures multiplied x weighted soft terms). Rates are % of scenarios, except "
        "the step rate; min TTC is the scenario mean of the per-scenario minimum (capped).",
        "",
    ]
    for others, title in (("idm", "vs IDM agents"), ("playback", "vs log-playback agents")):
        res = results[others]
        lines += [f"### Route and arrival — {title}", "",
                  "| Agent | " + " | ".join(_label(k) for k in route) + " |",
                  "|---" * (len(route) + 1) + "|"]
        lines += _rows(res, labels, route)
        lines += ["", f"### Rules and score — {title}", "",
                  "| Agent | " + " | ".join(_label(k) for k in RULE_TABLE) + " |",
                  "|---" * (len(RULE_TABLE) + 1) + "|"]
        lines += _rows(res, labels, RULE_TABLE)
        lines.append("")
    return "\n".join(lines) + "\n"


PAPER_LABELS = {"offroad": "Off-road %", "collision": "Collision %", "kinematic_infeasibility": "Kin. infeasibility %",
                "ade": "ADE (m)", "route_progress": "Route progress %", "failure": "Failure %"}


def render_by_intention(results: dict, labels: dict, adapt) -> str:
    """Every table (I, II, III, field metrics) again, by the SDC's intention
    class, with each class's scenario count."""
    from pidt.fieldmetrics import CLASSES, LABELS

    any_res = next(iter(results["idm"].values()))
    if "by_intention" not in any_res:
        return ""
    classes = [c for c in CLASSES if c in any_res["by_intention"]]
    count = lambda c: any_res["by_intention"][c]["num_scenarios"]
    label = lambda k: PAPER_LABELS.get(k) or _label(k)

    def table(title, others, keys, policies=None, note=None):
        res = results[others]
        policies = [p for p in (policies or res) if p in res]
        out = [f"### {title}", ""] + ([note, ""] if note else [])
        out += ["| Intention (scenarios) | Agent | " + " | ".join(label(k) for k in keys) + " |",
                "|---" * (len(keys) + 2) + "|"]
        for c in classes:
            for p in policies:
                cls_res = res[p]["by_intention"].get(c, {})
                cells = [_cell(cls_res[k]) if k in cls_res else "—" for k in keys]
                out.append(f"| {LABELS[c]} ({count(c)}) | {labels.get(p, p)} | " + " | ".join(cells) + " |")
        return out + [""]

    lines = ["", "## By SDC intention", "",
             "The tables above per intention class of the logged SDC (docs/metrics.md): "
             + ", ".join(f"{LABELS[c].lower()} {count(c)}" for c in classes) + " scenarios.", ""]
    lines += table("Table I by intention — ablation (vs IDM agents)", "idm", ("offroad", "collision", "ade"),
                   ["dt", "pidt"], f"Rows: stage one's DT and this run's stage two ({ablation_name(adapt)}).")
    lines += table("Table II by intention — vs IDM agents", "idm", TABLE2_KEYS)
    lines += table("Table III by intention — vs log-playback agents", "playback", ("failure", "route_progress"))
    route = list(ROUTE_TABLE) + _arrival_keys(any_res)
    for others, title in (("idm", "vs IDM agents"), ("playback", "vs log-playback agents")):
        lines += table(f"Field metrics by intention: route and arrival — {title}", others, route)
        lines += table(f"Field metrics by intention: rules and score — {title}", others, RULE_TABLE)
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# Paired differences over scenarios (pidt.stats.paired).

# The ordering the paper's Table II shows, failure vs IDM: BC > DT > PiDT; then PiDT
# against the two references.
ORDERING_PAIRS = (("bc", "dt"), ("dt", "pidt"), ("bc", "pidt"))
PAIRED_ROWS = ORDERING_PAIRS + (("constant_velocity", "pidt"), ("pidt", "log_expert"))
# Short names for the pair column (the full labels carry the run's switches).
PAIR_NAMES = {"bc": "BC", "dt": "DT", "pidt": "PiDT", "constant_velocity": "Constant velocity",
              "log_expert": "Log expert"}


def render_paired(diffs: dict, results: dict, labels: dict) -> str:
    """diffs[others] = [PairedDifference]; results as `render` takes them (for the seed stds);
    labels name policies PAIR_NAMES does not."""
    name = lambda p: PAIR_NAMES.get(p, labels.get(p, p))
    rows = []
    for others, title in (("idm", "vs IDM agents"), ("playback", "vs log-playback agents")):
        for d in diffs.get(others, []):
            std = max(results[others][d.a][d.metric]["std"], results[others][d.b][d.metric]["std"])
            gap_ok = "yes" if d.mean - std > EPS else "no"
            rows.append(f"| {name(d.a)} − {name(d.b)} | {title} | {d.mean:+.2f} | "
                        f"[{d.low:+.2f}, {d.high:+.2f}] | {d.discordant} of {d.num_scenarios} | "
                        f"{gap_ok} ({d.mean:.2f} vs {std:.2f}) | {'yes' if d.excludes_zero else 'no'} |")
    if not rows:
        return ""
    level = round(100 * next(d for ds in diffs.values() for d in ds).level)
    return "\n".join([
        "## Paired differences over scenarios (failure %)",
        "",
        "Each pair drives the same scenarios: the difference of the seed-mean failure per "
        f"scenario, averaged, with its {level} % percentile-bootstrap interval over scenarios "
        "(pidt.stats.paired). The seed std is the training runs' spread; the interval is the "
        "scenario sample's. An ordering holds when the gap exceeds the larger seed std and "
        "the interval excludes 0.",
        "",
        f"| Pair | Agents | Difference (pp) | {level} % interval (pp) | Scenarios that differ "
        "| Gap > larger seed std | Interval excludes 0 |",
        "|---|---|---|---|---|---|---|",
        *rows, ""])
