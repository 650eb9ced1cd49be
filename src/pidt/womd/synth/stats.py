"""Per-scenario statistics that compare synthetic scenes with real WOMD ones.

Definitions (from the parsed `datatypes.Scenario`, as pidt reads it):
- turn: |wrap(SDC box yaw at its last valid step - box yaw at t = 10)|;
  the share rows count scenarios above 45 and 20 degrees.
- stopped: the SDC's speed is < 0.5 m/s in more than 20 % of its valid steps.
- curvature: the SDC's p95 over consecutive valid steps that moved > 0.2 m of
  |wrap(yaw change)| / distance; scenarios whose SDC never moves have none.
- moving share: of the objects valid at t = 10, those whose path (summed
  over consecutive valid steps) is longer than 2 m.
- mean speed: the SDC's mean speed over its valid steps.
- path length: the SDC's distance travelled after t = 10.
- map points: valid roadgraph samples.
- junction: some two lane-centre polylines (types 1-3, different ids) have
  points within 20 m whose directions differ by 45..135 degrees (crossing,
  not opposite lanes); lane points taken every 5th sample.
"""

from __future__ import annotations

import numpy as np

CURRENT = 10

# Measured on the 53 real WOMD scenarios in ../shared/data/womd (docs/data.md):
# the shares a synthetic sample is held to without the real files at hand
# (tests/womd/test_synth.py checks them against the files when present).
REAL_TURN_SHARE = 0.30  # SDC heading change > 45 degrees
REAL_STOP_SHARE = 0.17  # SDC stopped in > 20 % of its steps

# name -> (key in scenario_stats, threshold for a share row or None)
ROWS = {
    "SDC heading change > 45 deg (share)": ("turn_deg", 45.0),
    "SDC heading change > 20 deg (share)": ("turn_deg", 20.0),
    "SDC stopped in > 20 % of steps (share)": ("stopped_fraction", 0.2),
    "SDC p95 curvature (1/m)": ("curvature_p95", None),
    "moving share of valid objects": ("moving_share", None),
    "SDC mean speed (m/s)": ("mean_speed", None),
    "SDC path length after t=10 (m)": ("path_m", None),
    "valid map points": ("map_points", None),
    "scenes with a junction (share)": ("junction", 0.5),
}


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def has_junction(rg, radius=20.0, stride=5) -> bool:
    sel = np.asarray(rg.valid) & np.isin(rg.types, (1, 2, 3))
    idx = np.nonzero(sel)[0][::stride]
    if idx.size < 2:
        return False
    x, y = rg.x[idx].astype(np.float64), rg.y[idx].astype(np.float64)
    dx, dy, ids = rg.dir_x[idx], rg.dir_y[idx], rg.ids[idx]
    norm = np.hypot(dx, dy)
    ok = norm > 0.5
    x, y, dx, dy, ids, norm = x[ok], y[ok], dx[ok], dy[ok], ids[ok], norm[ok]
    dx, dy = dx / norm, dy / norm
    for start in range(0, x.size, 512):
        sl = slice(start, start + 512)
        near = (x[sl, None] - x[None]) ** 2 + (y[sl, None] - y[None]) ** 2 < radius ** 2
        cos = dx[sl, None] * dx[None] + dy[sl, None] * dy[None]
        crossing = np.abs(cos) < np.cos(np.pi / 4)
        if (near & crossing & (ids[sl, None] != ids[None])).any():
            return True
    return False


def scenario_stats(sc) -> dict:
    """The statistics of one `datatypes.Scenario` (numpy arrays)."""
    log, meta, rg = sc.log_trajectory, sc.object_metadata, sc.roadgraph_points
    i = int(np.argmax(meta.is_sdc))
    v = np.asarray(log.valid[i], bool)
    x, y, yaw = (np.asarray(a[i], np.float64) for a in (log.x, log.y, log.yaw))
    speed = np.hypot(log.vel_x[i], log.vel_y[i]).astype(np.float64)
    last = int(np.nonzero(v)[0][-1]) if v.any() else CURRENT
    both = v[1:] & v[:-1]
    step = np.hypot(np.diff(x), np.diff(y))
    moved = both & (step > 0.2)
    curv = np.abs(_wrap(np.diff(yaw)))[moved] / step[moved]
    valid = np.asarray(log.valid, bool)
    ox, oy = np.asarray(log.x, np.float64), np.asarray(log.y, np.float64)
    travel = np.where(valid[:, 1:] & valid[:, :-1],
                      np.hypot(np.diff(ox, axis=1), np.diff(oy, axis=1)), 0.0).sum(axis=1)
    present = valid[:, CURRENT]
    return {
        "turn_deg": float(np.degrees(abs(_wrap(yaw[last] - yaw[CURRENT])))),
        "stopped_fraction": float(np.mean(speed[v] < 0.5)) if v.any() else 0.0,
        "curvature_p95": float(np.percentile(curv, 95)) if curv.size else float("nan"),
        "moving_share": float(np.mean(travel[present] > 2.0)) if present.any() else float("nan"),
        "mean_speed": float(speed[v].mean()) if v.any() else float("nan"),
        "path_m": float(step[CURRENT:][both[CURRENT:]].sum()),
        "map_points": float(np.asarray(rg.valid).sum()),
        "junction": float(has_junction(rg)),
    }


def summarize(stats: list) -> dict:
    """Rows over scenarios: shares as {"share", "n"}, the others as
    {"median", "p10", "p25", "p75", "p90", "n"} (scenarios where defined)."""
    out = {}
    for name, (key, threshold) in ROWS.items():
        a = np.array([s[key] for s in stats], float)
        a = a[np.isfinite(a)]
        if threshold is not None:
            out[name] = {"share": float(np.mean(a > threshold)) if a.size else float("nan"),
                         "n": int(a.size)}
        else:
            q = np.percentile(a, [10, 25, 50, 75, 90]) if a.size else [float("nan")] * 5
            out[name] = {"median": float(q[2]), "p10": float(q[0]), "p25": float(q[1]),
                         "p75": float(q[3]), "p90": float(q[4]), "n": int(a.size)}
    return out


def accepted(name: str, real: dict, synthetic: dict) -> bool:
    """Issue 14's acceptance for one row: a share within 0.10 of the real one
    (the > 45 degree turn share also inside 0.25-0.40); a median inside the
    real interquartile range."""
    if "share" in real:
        ok = abs(synthetic["share"] - real["share"]) <= 0.10
        if "45 deg" in name:
            ok &= 0.25 <= synthetic["share"] <= 0.40
        return bool(ok)
    return bool(real["p25"] <= synthetic["median"] <= real["p75"])
