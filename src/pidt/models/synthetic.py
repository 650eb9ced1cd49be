"""Random observations and training windows of the right shapes and ranges
(numpy, deterministic in the seed), for tests and benchmarks."""

from __future__ import annotations

import numpy as np

from pidt.obs_types import LIGHT_FEATURES, OBJECT_FEATURES, ROADGRAPH_FEATURES, ObsConfig, Observation, Window


def random_observation(cfg: ObsConfig, batch_shape: tuple, rng: np.random.Generator) -> Observation:
    b = tuple(batch_shape)
    h, n, p, k, l = cfg.history, cfg.num_objects, cfg.num_polylines, cfg.points_per_polyline, cfg.num_lights
    f32 = np.float32

    def boxes(shape):
        x = np.empty(shape + (OBJECT_FEATURES,), f32)
        x[..., :2] = rng.normal(0, 20, shape + (2,))
        x[..., 2] = rng.uniform(-np.pi, np.pi, shape)
        x[..., 3] = rng.uniform(0, 15, shape)
        x[..., 4] = rng.uniform(3, 6, shape)
        x[..., 5] = rng.uniform(1.5, 2.5, shape)
        return x

    rg = np.zeros(b + (p, k, ROADGRAPH_FEATURES), f32)
    rg[..., :2] = rng.normal(0, 30, b + (p, k, 2))
    ang = rng.uniform(-np.pi, np.pi, b + (p, k))
    rg[..., 2], rg[..., 3] = np.cos(ang), np.sin(ang)
    types = rng.integers(0, ROADGRAPH_FEATURES - 4, b + (p, k))
    np.put_along_axis(rg[..., 4:], types[..., None], 1.0, axis=-1)
    lights = np.zeros(b + (l, LIGHT_FEATURES), f32)
    lights[..., :2] = rng.normal(0, 30, b + (l, 2))
    np.put_along_axis(lights[..., 2:], rng.integers(0, LIGHT_FEATURES - 2, b + (l, 1)), 1.0, axis=-1)
    return Observation(
        sdc=boxes(b + (h,)), sdc_mask=rng.random(b + (h,)) < 0.9,
        objects=boxes(b + (n, h)), objects_mask=rng.random(b + (n, h)) < 0.7,
        roadgraph=rg, roadgraph_mask=rng.random(b + (p, k)) < 0.8,
        lights=lights, lights_mask=rng.random(b + (l,)) < 0.5,
        goal=rng.normal(0, 50, b + (2,)).astype(f32),
        route=rng.normal(0, 20, b + (cfg.route_points, 2)).astype(f32),
        route_mask=rng.random(b + (cfg.route_points,)) < 0.9)


def random_window(cfg: ObsConfig, batch: int, context: int, horizon: int, seed: int) -> Window:
    """A batch of windows whose target action depends on the observation (so
    it can be learnt); the first window is left-padded by two steps."""
    rng = np.random.default_rng(seed)
    obs = random_observation(cfg, (batch, context), rng)
    speed = obs.sdc[..., -1, 3]
    action = np.stack([np.tanh(obs.goal[..., 0] / 50) * 3.0,
                       np.tanh(obs.goal[..., 1] / 50) * 0.1], -1).astype(np.float32)
    mask = np.ones((batch, context), bool)
    mask[0, :2] = False
    t = np.arange(1, horizon + 1, dtype=np.float32) * 0.1
    future_x = speed[..., None] * t + 0.5 * action[..., :1] * t**2
    future_xy = np.stack([future_x, np.zeros_like(future_x)], -1).astype(np.float32)
    start = rng.integers(0, 80 - context, batch)
    return Window(
        obs=obs, action=action, target=action, rtg=rng.uniform(-20, 80, (batch, context)).astype(np.float32),
        reward=rng.uniform(-2, 1, (batch, context)).astype(np.float32),
        timestep=(start[:, None] + np.arange(context)).astype(np.int32), mask=mask,
        future_xy=future_xy, future_mask=rng.random((batch, context, horizon)) < 0.9)
