"""Paired differences between two policies over the same scenarios.

The seed std the tables report is the spread of the training runs. It says nothing
about the scenarios: 64 of them are a sample, and two policies that differ in a
handful of scenarios can swap places on another sample of the same size. Both
policies drive the same scenarios, so their difference is paired: per scenario,
d_s = (mean over a's seeds of its event) - (the same for b), and the rate
difference is mean_s d_s. Its interval here is the percentile bootstrap over
scenarios (resampled with replacement, `num_resamples` times, a fixed seed, so the
report is the same on every run). Only the scenarios where the two differ (the
discordant ones) move it; scenarios both fail or both pass do not.

The seeds enter as their mean per scenario, so this interval is the scenario
sampling noise of the seed-averaged rates, not the training runs' spread: a gap is
worth reporting as an ordering when it is larger than the seed std (issue 15's rule)
and its interval excludes 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np

EPS = 1e-9  # pp: sums of seed means (thirds) leave rounding residue where a difference is 0
CHUNK = 1 << 22  # resampled indices held at once: a few tens of MB for any scenario count


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """Rate of a minus rate of b over the same scenarios, in percentage points."""

    a: str
    b: str
    metric: str
    mean: float  # pp: mean over scenarios of the seed-mean difference
    low: float  # pp: lower end of the bootstrap interval
    high: float  # pp: upper end
    level: float  # e.g. 0.95
    discordant: int  # scenarios where the seed means of a and b differ
    num_scenarios: int

    @property
    def excludes_zero(self) -> bool:
        return self.low > EPS or self.high < -EPS


def paired_difference(a: np.ndarray, b: np.ndarray, *, names=("a", "b"), metric: str = "failure",
                      num_resamples: int = 10_000, level: float = 0.95, seed: int = 0) -> PairedDifference:
    """a [seeds_a, N], b [seeds_b, N]: per-seed, per-scenario events (0/1 or a
    share), scenario i the same in both. Returns the difference in pp with the
    percentile bootstrap interval over scenarios."""
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    if a.shape[1] != b.shape[1] or a.shape[1] == 0:
        raise ValueError(f"paired_difference: {names[0]} has {a.shape[1]} scenarios, {names[1]} {b.shape[1]}; "
                         "a paired difference needs the same, non-empty set")
    if not 0 < level < 1:
        raise ValueError(f"paired_difference: level {level} is not in (0, 1)")
    d = a.mean(0) - b.mean(0)  # [N]
    n = d.shape[0]
    rng = np.random.default_rng(seed)
    rows = max(1, CHUNK // n)  # whole WOMD validation (44k scenarios) x 10k resamples would be 3.5 GB at once
    means = np.concatenate([d[rng.integers(0, n, (min(rows, num_resamples - i), n))].mean(1)
                            for i in range(0, num_resamples, rows)])
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return PairedDifference(a=names[0], b=names[1], metric=metric, mean=100.0 * float(d.mean()),
                            low=100.0 * float(low), high=100.0 * float(high), level=level,
                            discordant=int(np.count_nonzero(d)), num_scenarios=n)


def paired_from_rows(rows, pairs, others: str, metric: str = "failure", **kw) -> list[PairedDifference]:
    """The pairs (a, b) of policy names from per-scenario rows (dicts with policy,
    seed, others, scenario_id, metric: reports/per_scenario.csv's rows); a pair
    with a policy the rows lack is left out."""
    table: dict[str, dict[str, dict[str, float]]] = {}  # policy -> seed -> scenario -> value
    order: dict[str, None] = {}  # scenario ids in first-seen order
    for r in rows:
        if r["others"] != others:
            continue
        sid = r["scenario_id"]
        order.setdefault(sid, None)
        table.setdefault(r["policy"], {}).setdefault(str(r["seed"]), {})[sid] = float(r[metric])

    def matrix(policy):
        by_seed = table[policy]
        missing = [s for s, got in by_seed.items() if len(got) != len(order)]
        if missing:
            raise ValueError(f"paired_from_rows: policy {policy!r} seed(s) {missing} lack some of the "
                             f"{len(order)} scenarios vs {others}")
        return np.array([[got[sid] for sid in order] for got in by_seed.values()])

    return [paired_difference(matrix(a), matrix(b), names=(a, b), metric=metric, **kw)
            for a, b in pairs if a in table and b in table]
