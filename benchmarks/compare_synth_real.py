"""Compares synthetic scenarios with real WOMD ones; prints a markdown table.

    python benchmarks/compare_synth_real.py --real '../shared/data/womd/*.tfrecord' \
        --synth 'data/synth/validation/*.tfrecord'

Definitions (all from the parsed Scenario, as pidt reads it):
- speeds: |velocity| over valid steps; "other vehicles" = type 1 objects that
  are not the SDC (parked cars included, as in WOMD).
- |a|: |speed(t+1) - speed(t)| / 0.1 s over pairs of valid steps.
- |k| (curvature): |wrap(velocity heading(t+1) - velocity heading(t))| divided by
  the distance travelled, over pairs of valid steps where both speeds > 2 m/s
  (slower steps make the velocity heading noisy in real logs).
- valid agents: objects valid at the current step (t = 10).
- junction: some two lane-centre polylines (types 1-3, different ids) have
  points within 20 m whose directions differ by 45..135 degrees (crossing, not
  opposite lanes); lane points taken every 5th sample.
"""

from __future__ import annotations

import argparse

import numpy as np

from pidt import womd


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def has_junction(rg, radius=20.0, stride=5) -> bool:
    sel = rg.valid & np.isin(rg.types, (1, 2, 3))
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


def summarize(patterns) -> dict:
    sdc_v, oth_v, sdc_a, oth_a, sdc_k, oth_k = [], [], [], [], [], []
    agents, points, edges, lights, junctions = [], [], [], [], []
    for ps in womd.read_scenarios(patterns):
        sc = ps.scenario
        log, meta, rg = sc.log_trajectory, sc.object_metadata, sc.roadgraph_points
        speed = np.hypot(log.vel_x, log.vel_y).astype(np.float64)
        heading = np.arctan2(log.vel_y, log.vel_x).astype(np.float64)
        both = log.valid[:, 1:] & log.valid[:, :-1]
        accel = np.abs(np.diff(speed, axis=1)) / 0.1
        travel = 0.05 * (speed[:, 1:] + speed[:, :-1])
        fast = both & (speed[:, 1:] > 2.0) & (speed[:, :-1] > 2.0)
        turn = np.abs(np.angle(np.exp(1j * np.diff(heading, axis=1))))
        curv = turn / np.where(fast, travel, 1.0)
        sdc = meta.is_sdc
        other = (meta.object_types == 1) & ~sdc
        for rows, v, a, k in ((sdc, sdc_v, sdc_a, sdc_k), (other, oth_v, oth_a, oth_k)):
            v.append(speed[rows][log.valid[rows]])
            a.append(accel[rows][both[rows]])
            k.append(curv[rows][fast[rows]])
        agents.append(int(log.valid[:, 10].sum()))
        points.append(int(rg.valid.sum()))
        edges.append(int((rg.valid & np.isin(rg.types, (15, 16))).sum()))
        lights.append(bool(sc.log_traffic_light.valid.any()))
        junctions.append(has_junction(rg))
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)
    sv, ov = cat(sdc_v), cat(oth_v)
    return {
        "scenarios": len(agents),
        "SDC speed mean / p95 (m/s)": f"{sv.mean():.1f} / {_pct(sv, 95):.1f}",
        "other-vehicle speed mean / p95 (m/s)": f"{ov.mean():.1f} / {_pct(ov, 95):.1f}",
        "SDC p95 abs accel (m/s^2)": f"{_pct(cat(sdc_a), 95):.2f}",
        "other-vehicle p95 abs accel (m/s^2)": f"{_pct(cat(oth_a), 95):.2f}",
        "SDC p95 abs curvature (1/m)": f"{_pct(cat(sdc_k), 95):.4f}",
        "other-vehicle p95 abs curvature (1/m)": f"{_pct(cat(oth_k), 95):.4f}",
        "valid agents per scene at t=10 (mean, min-max)":
            f"{np.mean(agents):.1f} ({min(agents)}-{max(agents)})",
        "valid map points per scene (mean, min-max)":
            f"{np.mean(points):.0f} ({min(points)}-{max(points)})",
        "road-edge points per scene (mean)": f"{np.mean(edges):.0f}",
        "share of scenes with traffic lights": f"{np.mean(lights):.2f}",
        "share of scenes with a junction": f"{np.mean(junctions):.2f}",
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--real", required=True, help="glob of real WOMD tf.Example files")
    parser.add_argument("--synth", required=True, help="glob of synthetic files")
    args = parser.parse_args(argv)
    real, syn = summarize(args.real), summarize(args.synth)
    print("| | real WOMD | synthetic |")
    print("|---|---|---|")
    for key in real:
        print(f"| {key} | {real[key]} | {syn[key]} |")


if __name__ == "__main__":
    main()
