"""Where a policy's collisions are, against the log expert's, on the dev scenarios.

    python benchmarks/collision_modes.py pidt --dev-count 1024 [--dev-start 1024] [--seeds 0,1,2]
    python benchmarks/collision_modes.py dt --dev-count 1024 --others playback

Run in a repository after `dvc repro` (it scores the pipeline's own models, as
`dev_lever.py --pipeline-models` does, on dev_lever's dev scenarios: never validation).
The policy (bc, dt, pidt, or a reference: log_expert, constant_velocity) and the log
expert are driven closed loop, 80 steps, against --others agents. Each collision is
classified at its first step by the object the SDC overlaps there (the nearest of them):

  into a lead      same direction (|relative heading| < 30 deg), the other ahead (bearing < 45 deg)
  hit from behind  same direction, the other behind (bearing > 135 deg)
  side, same dir.  same direction, beside
  crossing         relative heading 30-150 deg
  oncoming         relative heading > 150 deg
  while standing   the SDC slower than 0.5 m/s at that step (any partner)
  unclassified     no overlapping box found again at that step

and split into those in scenarios where the log expert does not collide ("policy only":
what imitation could still remove) and those it shares. Beside the classes: the SDC's
offset from its logged position at that step along the logged heading (+ ahead of the log's
schedule, - behind) and across it, the medians per class.

Last line: JSON {"policy", "others", "num_dev", "dev_start", "seeds", "log_expert_collision", "collision" (%),
"policy_only": {class: mean count per seed}, "shared": {...}, "log_only": mean count,
"per_seed": the same counts seed by seed, "offset_m": {class: {"along", "across"}}}.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

CLASSES = ("into a lead", "hit from behind", "side, same dir.", "crossing", "oncoming", "while standing",
           "unclassified")


def classify(rel_heading: float, bearing: float, sdc_speed: float) -> str:
    """The class of one collision (angles in rad, both wrapped to [-pi, pi])."""
    if sdc_speed < 0.5:
        return "while standing"
    h = abs(np.degrees(rel_heading))
    if h > 150:
        return "oncoming"
    if h > 30:
        return "crossing"
    b = abs(np.degrees(bearing))
    return "into a lead" if b < 45 else "hit from behind" if b > 135 else "side, same dir."


def step_class(x, y, yaw, length, width, valid, sdc: int, sdc_speed: float) -> str:
    """The class of the SDC's collision at one step (every object's box [O]): with the
    nearest of the valid objects its box overlaps; "unclassified" when none does."""
    from pidt.sim import geometry

    corners = geometry.box_corners(x, y, yaw, length, width)
    hit = np.asarray(geometry.one_vs_all_overlap(corners, yaw, sdc)) & np.asarray(valid, bool)
    hit[sdc] = False
    if not hit.any():
        return "unclassified"
    cand = np.flatnonzero(hit)
    p = int(cand[np.argmin(np.hypot(x[cand] - x[sdc], y[cand] - y[sdc]))])
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi
    bearing = wrap(np.arctan2(y[p] - y[sdc], x[p] - x[sdc]) - yaw[sdc])
    return classify(float(wrap(yaw[p] - yaw[sdc])), float(bearing), sdc_speed)


def collision_fields(final: dict, _flags: dict) -> dict:
    """evaluate's FieldFn: per scenario of the batch, the first collision's class
    (an index into CLASSES, -1 for none) and the SDC's offset from its logged place
    at that step along and across the logged heading (m)."""
    import jax

    final = jax.tree.map(np.asarray, final)
    st = final["state"]
    tr, log = st.sim_trajectory, st.log_trajectory
    m = final["metrics"]["overlap"]  # [B, S + 1], index 0 the start state
    hits = (m.value[:, 1:] > 0) & m.valid[:, 1:]  # what evaluate's collision flag counts
    num = hits.shape[0]
    kind, along, across = np.full(num, -1), np.full(num, np.nan), np.full(num, np.nan)
    for j in np.flatnonzero(hits.any(-1)):
        t = int(final["timesteps"][j][1 + int(np.argmax(hits[j]))])
        at = lambda a: a[j][:, t]
        sdc = int(np.argmax(st.object_metadata.is_sdc[j]))
        x, y = at(tr.x), at(tr.y)
        speed = float(np.hypot(at(tr.vel_x)[sdc], at(tr.vel_y)[sdc]))
        kind[j] = CLASSES.index(step_class(x, y, at(tr.yaw), at(tr.length), at(tr.width), at(tr.valid), sdc, speed))
        if CLASSES[kind[j]] != "unclassified":  # the metric's overlap, not found again here
            dx, dy, lyaw = x[sdc] - at(log.x)[sdc], y[sdc] - at(log.y)[sdc], at(log.yaw)[sdc]
            along[j] = dx * np.cos(lyaw) + dy * np.sin(lyaw)
            across[j] = -dx * np.sin(lyaw) + dy * np.cos(lyaw)
    return {"collision_class": kind, "collision_along": along, "collision_across": across}


def first_collisions(builder, weights, parsed, others: str, init_steps: int, num_steps: int) -> list:
    """Per scenario: None, or the first collision's (class, along, across)."""
    from pidt import evaluate as E

    r = E.evaluate_scenarios(builder, weights, parsed, others=others, init_steps=init_steps, num_steps=num_steps,
                             field_fn=collision_fields)
    return [None if k < 0 else (CLASSES[k], float(a), float(c))
            for k, a, c in zip(r["collision_class"], r["collision_along"], r["collision_across"])]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="bc, dt, pidt, log_expert or constant_velocity")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--others", default="idm")
    ap.add_argument("--dev-count", type=int, default=64)
    ap.add_argument("--dev-start", type=int, default=0)
    args = ap.parse_args(argv)

    import dev_lever
    from pidt import evaluate as E
    from pidt.config import Params, from_dict
    from pidt.pipeline_eval import REFERENCES

    if args.policy not in ("bc", "dt", "pidt", *REFERENCES):
        raise SystemExit(f"collision_modes: policy {args.policy!r}: expected bc, dt, pidt, {', '.join(REFERENCES)}")
    params = from_dict(Params, yaml.safe_load(Path("params.yaml").read_text()))
    dev = dev_lever.dev_scenarios(argparse.Namespace(dev=None, dev_count=args.dev_count, dev_start=args.dev_start),
                                  params)
    sim = params.sim
    drive = lambda b, w: first_collisions(b, w, dev, args.others, sim.init_steps, sim.rollout_steps)
    expert = drive(E.log_expert, None)
    if args.policy in REFERENCES:
        seeds, entries = [None], [(None, getattr(E, args.policy), None, 0.0)]
    else:
        seeds = [int(s) for s in args.seeds.split(",")]
        entries = list(dev_lever._pipeline_policies(params, "dt" if args.policy == "pidt" else args.policy,
                                                    seeds, args.policy == "pidt"))
    only = {c: [] for c in CLASSES}
    shared = {c: [] for c in CLASSES}
    offsets = {c: [] for c in CLASSES}
    collisions, log_only = [], []
    for seed, builder, weights, _ in entries:
        got = drive(builder, weights)
        for kind in (only, shared):
            for c in CLASSES:
                kind[c].append(0)
        log_only.append(sum(1 for g, e in zip(got, expert) if g is None and e is not None))
        collisions.append(100.0 * sum(g is not None for g in got) / len(got))
        for g, e in zip(got, expert):
            if g is None:
                continue
            (only if e is None else shared)[g[0]][-1] += 1
            if g[0] != "unclassified":
                offsets[g[0]].append(g[1:])
        print(f"{args.policy} seed {seed}: collisions {sum(g is not None for g in got)} of {len(got)}, "
              f"policy only {sum(v[-1] for v in only.values())}, shared {sum(v[-1] for v in shared.values())}, "
              f"log expert only {log_only[-1]}", flush=True)
    mean = lambda v: round(float(np.mean(v)), 2)
    print(f"\n| class | policy only (mean of {len(seeds)} seed(s)) | shared with the log expert | "
          "median offset from the log along / across, m |\n|---|---|---|---|")
    for c in CLASSES:
        o = np.array(offsets[c]).reshape(-1, 2)
        med = f"{np.median(o[:, 0]):+.1f} / {np.median(np.abs(o[:, 1])):.2f}" if len(o) else ""
        print(f"| {c} | {mean(only[c])} | {mean(shared[c])} | {med} |")
    print(f"| (log expert only) | {mean(log_only)} | | |\n")
    out = {"policy": args.policy, "others": args.others, "num_dev": len(dev), "dev_start": args.dev_start,
           "seeds": seeds, "log_expert_collision": round(100.0 * sum(e is not None for e in expert) / len(dev), 2),
           "collision": {"mean": mean(collisions), "std": round(float(np.std(collisions)), 2)},
           "policy_only": {c: mean(v) for c, v in only.items()}, "shared": {c: mean(v) for c, v in shared.items()},
           "log_only": mean(log_only),
           "per_seed": {"policy_only": only, "shared": shared, "log_only": log_only, "collision": collisions},
           "offset_m": {c: {"along": round(float(np.median(np.array(v)[:, 0])), 2),
                            "across": round(float(np.median(np.abs(np.array(v)[:, 1]))), 2)}
                        for c, v in offsets.items() if v}}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
