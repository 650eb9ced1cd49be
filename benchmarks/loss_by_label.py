"""Where a trained model's action loss lives in its own training data (a diagnostic).

Run in a repository after `dvc repro` (or `dvc repro train_dt`):

    python benchmarks/loss_by_label.py models/stage_one/dt:0
    python benchmarks/loss_by_label.py .dev_lever/d0:0 -S model.tiny.dropout=0.0   # a dev_lever row, other params

MODEL is DIR:SEED, the stage-one checkpoints of DIR/seed-SEED ("bc" in DIR's last part = the
BC variant). --windows windows are drawn from data/expert (uniform over episode and end
step, --seed), and the loss of each window's last step is split by what labels it:
"executed" steps (the label is the action that was executed: the clean expert episodes)
and "corrected" steps (the rollout.noise copies, labelled with the tracking expert's
correction back to the log at that time), per action component in the model's units
(asinh(a / model.action_scale)), beside each component's label variance (the loss of the
best constant), by speed band, and the ten largest.

Why: HES (stage two) ranks windows by this loss; the corrections' speed part depends on
where the log is at that time, which the observation does not hold, so their loss stays
high (docs/model.md, h rows). Last line: JSON {"executed": {...}, "corrected": {...},
"by_speed": [...], "largest": [...], "mean", "median"}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml

SPEED_BANDS = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 40.0))  # m/s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="DIR:SEED")
    ap.add_argument("--windows", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-S", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    import jax
    from flax import nnx

    sys.path.insert(0, str(Path(__file__).parent))
    import dev_lever
    from pidt import adapt, config, runs
    from pidt.data import EpisodeSource
    from pidt.data.loader import make_window, to_window
    from pidt.train import restore_model, step_action_loss

    folder, _, seed = args.model.rpartition(":")
    if not folder or not seed.isdigit():
        raise SystemExit(f"loss_by_label: model {args.model!r}: expected DIR:SEED")
    params = config.from_dict(config.Params, dev_lever.apply_sets(yaml.safe_load(Path("params.yaml").read_text()),
                                                                  args.sets))
    p = runs.stage_one_params(params, "bc" if "bc" in Path(folder).name else "dt", int(seed))
    net = restore_model(Path(folder) / f"seed-{seed}" / "checkpoints", p)
    src = EpisodeSource(sorted(Path("data/expert").glob("*.array_record")), cache_size=256)
    rng = np.random.default_rng(args.seed)
    keys = np.stack([rng.integers(0, len(src), args.windows), rng.integers(0, p.sim.rollout_steps, args.windows)], -1)
    graphdef, state = nnx.split(net.dt)
    cfg = net.dt.cfg

    @jax.jit
    def predict(state, win):
        m = nnx.merge(graphdef, state)
        pred = m(win.obs, win.rtg, win.action, win.timestep, win.mask)
        return pred, step_action_loss(pred, win.target, m.cfg, win.obs.sdc[..., -1, 3], p.train.action_loss)

    out = {k: [] for k in ("loss", "speed", "target", "pred", "action")}
    chunk = 256
    for i in range(0, len(keys), chunk):
        part = keys[i:i + chunk]
        part = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)])  # one compiled shape
        items = [make_window(src[int(e)], int(t), p.model.context, p.model.phnn.horizon) for e, t in part]
        win = to_window({k: np.stack([w[k] for w in items]) for k in items[0]})
        pred, loss = predict(state, win)
        n = min(chunk, len(keys) - i)
        out["loss"].append(np.asarray(loss)[:n, -1])
        out["speed"].append(np.asarray(win.obs.sdc)[:n, -1, -1, 3])
        out["target"].append(np.asarray(win.target)[:n, -1])
        out["pred"].append(np.asarray(pred)[:n, -1])
        out["action"].append(np.asarray(win.action)[:n, -1])
    loss, speed, target, pred, action = (np.concatenate(out[k]) for k in ("loss", "speed", "target", "pred", "action"))
    t_units, p_units = np.asarray(cfg.normalize_action(target)), np.asarray(cfg.normalize_action(pred))
    executed = adapt.executed_label(target, action)

    def part(mask):
        err = (p_units[mask] - t_units[mask]) ** 2
        return {"share": float(mask.mean()), "loss_accel": float(err[:, 0].mean()), "loss_curvature": float(err[:, 1].mean()),
                "label_var_accel": float(t_units[mask, 0].var()), "label_var_curvature": float(t_units[mask, 1].var())}

    result = {"model": args.model, "windows": int(len(keys)), "mean": float(loss.mean()), "median": float(np.median(loss)),
              "executed": part(executed), "corrected": part(~executed), "by_speed": []}
    for lo, hi in SPEED_BANDS:
        m = (speed >= lo) & (speed < hi)
        result["by_speed"].append({"mps": [lo, hi], "share": float(m.mean()),
                                   "mean_loss": float(loss[m].mean()) if m.any() else float("nan"),
                                   "share_of_loss": float(loss[m].sum() / loss.sum())})
    top = np.argsort(-loss)[:10]  # the largest single-step losses: what HES ranked first with every step counting
    result["largest"] = [{"loss": float(loss[j]), "speed": float(speed[j]), "executed": bool(executed[j]),
                          "label": target[j].tolist(), "pred": pred[j].tolist()} for j in top]
    for name in ("executed", "corrected"):
        r = result[name]
        print(f"{name}: {100 * r['share']:.0f} % of steps, loss {r['loss_accel']:.2f} (accel) / {r['loss_curvature']:.2f} "
              f"(curvature), label variance {r['label_var_accel']:.2f} / {r['label_var_curvature']:.2f}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
