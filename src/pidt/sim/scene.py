"""Small hand-made scenarios for tests and examples: a straight road along +x.

Road edges run along y = +half_width (pointing -x) and y = -half_width
(pointing +x), so the road lies to the left of both edge directions, as
offroad expects.  Objects drive along +x at constant speed.
"""

from __future__ import annotations

import numpy as np

from pidt import datatypes as dt


def straight_road(objects, num_steps=91, half_width=5.0, road_length=400.0, spacing=0.5,
                  sdc=0, num_points=None):
    """objects: list of (x0, y0, speed, length, width) at step 0; row `sdc` is the SDC."""
    n = len(objects)
    t = np.arange(num_steps) * 0.1
    x0, y0, v, length, width = (np.asarray(c, np.float32)[:, None] for c in zip(*objects))
    f32 = lambda a: np.broadcast_to(a, (n, num_steps)).astype(np.float32).copy()
    traj = dt.Trajectory(
        x=f32(x0 + v * t), y=f32(y0), z=f32(0.0), vel_x=f32(v), vel_y=f32(0.0), yaw=f32(0.0),
        length=f32(length), width=f32(width), height=f32(1.5),
        valid=np.ones((n, num_steps), bool),
        timestamp_micros=np.broadcast_to((t * 1e6).astype(np.int32), (n, num_steps)).copy(),
    )
    meta = dt.ObjectMetadata(
        ids=np.arange(n, dtype=np.int32), object_types=np.ones(n, np.int32),
        is_sdc=np.arange(n) == sdc, is_modeled=np.zeros(n, bool), is_valid=np.ones(n, bool),
        objects_of_interest=np.zeros(n, bool),
    )
    xs = np.arange(-road_length / 2, road_length / 2, spacing, dtype=np.float32)
    m = xs.shape[0]
    px = np.concatenate([xs[::-1], xs])
    py = np.concatenate([np.full(m, half_width), np.full(m, -half_width)]).astype(np.float32)
    dx = np.concatenate([np.full(m, -1.0), np.full(m, 1.0)]).astype(np.float32)
    points = num_points or 2 * m
    pad = lambda a, fill: np.concatenate([a, np.full(points - a.shape[0], fill, a.dtype)])
    rg = dt.RoadgraphPoints(
        x=pad(px, -1), y=pad(py, -1), z=pad(np.zeros(2 * m, np.float32), -1),
        dir_x=pad(dx, -1), dir_y=pad(np.zeros(2 * m, np.float32), -1),
        dir_z=pad(np.zeros(2 * m, np.float32), -1),
        types=pad(np.full(2 * m, 15, np.int32), -1),
        ids=pad(np.repeat(np.array([1, 2], np.int32), m), -1),
        valid=pad(np.ones(2 * m, bool), False),
    )
    lights = dt.TrafficLights(
        x=np.zeros((1, num_steps), np.float32), y=np.zeros((1, num_steps), np.float32),
        z=np.zeros((1, num_steps), np.float32), state=np.zeros((1, num_steps), np.int32),
        lane_ids=np.zeros((1, num_steps), np.int32), valid=np.zeros((1, num_steps), bool),
    )
    return dt.Scenario(traj, meta, rg, lights)
