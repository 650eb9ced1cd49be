"""The report's notes on the baseline rows: what each was trained with, how
far it is from the paper, and whether the RL rows beat a uniform-random
policy of their action space (reports/benchmark.md, after Tables II-III)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pidt.baselines.rows import RANDOM_REFERENCES, selected

# A row is "far from the paper" when an event rate is more than FAR_FACTOR
# times the paper's and FAR_POINTS percentage points above it.
FAR_FACTOR, FAR_POINTS = 2.0, 5.0
# An RL row "beats" the uniform-random policy of its action space when its
# failure rate is at least this many points lower, against IDM and playback.
BEATS_POINTS = 10.0


def _summaries(models: Path, row: str, seeds) -> list[dict]:
    out = []
    for seed in seeds:
        f = Path(models) / row / f"seed-{seed}" / "summary.json"
        if f.exists():
            out.append(json.loads(f.read_text()))
    return out


def _far(ours: float, paper) -> bool:
    return paper is not None and ours > FAR_FACTOR * paper[0] and ours > paper[0] + FAR_POINTS


def cpu_scale_section(results: dict, params, models: Path) -> str:
    from pidt.report import PAPER_NAME, PAPER_TABLE2, PAPER_TABLE3

    idm, pb = results["idm"], results["playback"]
    space_ref = {space: name for name, (space, _) in RANDOM_REFERENCES.items()}
    lines = [
        "## Baseline rows at CPU scale",
        "",
        "Each row is trained here by its own algorithm (pidt.baselines, stage `baselines`; docs/baselines.md) "
        "with the DT's scene encoder (same observation, `model.size` preset), on this run's training "
        "scenarios and expert episodes, for the budget below (`baselines.*` in params.yaml): thousands of env "
        "steps and hundreds of gradient steps per seed on a 2-core CPU, where the paper trains on 20% of WOMD "
        "on a GPU. Values are not comparable with the paper's, only the layout is; rows marked *far* have an "
        f"event rate over {FAR_FACTOR:g}x the paper's (and {FAR_POINTS:g} points above it). RL rows are also "
        "compared with the uniform-random policy of their action space (failure = off-road or collision, %).",
        "",
        "| Row | env steps / seed | gradient steps / seed | train s / seed | training return, first → last "
        "quarter | failure vs IDM | failure vs playback | random policy's failure (IDM / playback) | vs the paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in selected(params):
        if row.name not in idm:
            continue
        s = _summaries(models, row.name, params.evaluate.seeds)
        mean = lambda k: float(np.mean([x[k] for x in s])) if s else float("nan")
        f_idm, f_pb = idm[row.name]["failure"]["mean"], pb[row.name]["failure"]["mean"]
        ref = space_ref.get(row.space) if row.rl else None
        if ref and ref in idm:
            r_idm, r_pb = idm[ref]["failure"]["mean"], pb[ref]["failure"]["mean"]
            rtxt = f"{r_idm:.1f} / {r_pb:.1f} (row {f_idm - r_idm:+.1f} / {f_pb - r_pb:+.1f})"
        else:
            rtxt = "—"
        quarters = [x["return_quarters"] for x in s if x.get("return_quarters")]
        qtxt = (f"{np.mean([q[0] for q in quarters]):.1f} → {np.mean([q[1] for q in quarters]):.1f}"
                if quarters else "—")
        notes = []
        if row.rl:
            rises = bool(quarters) and np.mean([q[1] for q in quarters]) > np.mean([q[0] for q in quarters])
            beats = bool(ref and ref in idm) and (f_idm <= r_idm - BEATS_POINTS and f_pb <= r_pb - BEATS_POINTS)
            notes.append("learns (return rises, beats random)" if rises and beats else
                         "does NOT learn at this budget: " + ", ".join(
                             t for t, ok in (("return does not rise", rises), ("does not beat random", beats))
                             if not ok))
        p2 = PAPER_TABLE2.get(PAPER_NAME.get(row.name, ""))
        if p2:
            for label, i, key in (("off-road", 0, "offroad"), ("collision", 1, "collision")):
                if _far(idm[row.name][key]["mean"], p2[i]):
                    notes.append(f"far: {label} {idm[row.name][key]['mean']:.1f} vs paper {p2[i][0]:.2f}")
        p3 = PAPER_TABLE3.get({"sac": "SAC", "bc_sac": "BC-SAC"}.get(row.name, ""))
        if p3 and _far(f_pb, p3[0]):
            notes.append(f"far: failure vs playback {f_pb:.1f} vs paper {p3[0][0]:.2f}")
        lines.append(f"| {row.label} | {mean('env_steps'):.0f} | {mean('gradient_steps'):.0f} | {mean('wall_s'):.0f} "
                     f"| {qtxt} | {f_idm:.1f} | {f_pb:.1f} | {rtxt} | {'; '.join(notes) or 'within the margin of the paper'} |")
    return "\n".join(lines)
