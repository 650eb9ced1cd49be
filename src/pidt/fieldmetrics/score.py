"""Arrival rates and the aggregate score: pure functions of per-scenario numbers
(numpy or jax arrays), so they are tested on hand-made values.

Arrival (LatentDriver): AR_x = 1 when the SDC's route progress exceeds x at
some step and the episode has no off-road and no collision; mAR is the mean
of AR_x over the thresholds.

Aggregate score, nuPlan style, per scenario in [0, 1]:

    score = (1 - at_fault_collision) * (1 - offroad) * (1 - red_light)
            * direction_compliance * making_progress
            * (w_p * min(max(progress, 0), 1) + w_t * (1 - ttc_violation)
               + w_c * (1 - comfort_violation)) / (w_p + w_t + w_c)

with making_progress = 1 when route progress >= min_progress, and
direction_compliance in {0, 0.5, 1}.  The first line holds the hard
failures (each zeroes the score), the second the soft terms, weighted
(pidt.config.ScoreWeights: nuPlan's 5 / 5 / 2).  A missing progress (NaN:
the SDC invalid at the end) counts as 0.
"""

from __future__ import annotations

import jax.numpy as jnp


def arrival_key(threshold: float) -> str:
    return f"arrival_{round(100 * threshold)}"


def arrivals(progress, progress_valid, offroad, collision, thresholds) -> dict:
    """{arrival_<pct>: 0/1, arrival_mean} from the progress at each step
    [..., S] (and its valid flag) and whether the episode went off-road or
    collided (0/1)."""
    clean = (1 - offroad) * (1 - collision)
    out = {}
    for x in thresholds:
        reached = jnp.any((progress > x) & progress_valid, axis=-1)
        out[arrival_key(x)] = reached.astype(jnp.float32) * clean
    out["arrival_mean"] = sum(out.values()) / len(thresholds)
    return out


def making_progress(progress, min_progress):
    return (jnp.nan_to_num(progress, nan=0.0) >= min_progress).astype(jnp.float32)


def aggregate_score(*, at_fault_collision, offroad, red_light, direction_compliance, progress,
                    ttc_violation, comfort_violation, min_progress, weights):
    """The score above (0..1) for per-scenario values (0/1 flags, compliance, progress ratio)."""
    p = jnp.clip(jnp.nan_to_num(progress, nan=0.0), 0.0, 1.0)
    hard = ((1 - at_fault_collision) * (1 - offroad) * (1 - red_light) * direction_compliance
            * making_progress(progress, min_progress))
    w = weights
    soft = (w.progress * p + w.ttc * (1 - ttc_violation) + w.comfort * (1 - comfort_violation)) / (
        w.progress + w.ttc + w.comfort)
    return hard * soft
