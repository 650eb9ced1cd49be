"""pidt.stats.paired: the paired difference of two policies over the same scenarios."""

import numpy as np
import pytest

from pidt import report
from pidt.stats import paired_difference, paired_from_rows


def _events(n, failing, seeds=3):
    x = np.zeros((seeds, n))
    x[:, list(failing)] = 1.0
    return x


def test_identical_policies_differ_by_nothing():
    a = _events(64, range(10))
    d = paired_difference(a, a.copy())
    assert (d.mean, d.low, d.high, d.discordant) == (0.0, 0.0, 0.0, 0)
    assert not d.excludes_zero


def test_a_clear_gap_excludes_zero_and_a_one_scenario_gap_does_not():
    # b fails the first 10 scenarios; a those and 20 more: 20 of 100 scenarios apart
    b = _events(100, range(10))
    d = paired_difference(_events(100, range(30)), b)
    assert d.mean == pytest.approx(20.0) and d.discordant == 20
    assert 10.0 < d.low < 20.0 < d.high < 30.0 and d.excludes_zero
    one = paired_difference(_events(100, range(11)), b)
    assert one.mean == pytest.approx(1.0) and one.discordant == 1
    assert one.low == 0.0 and not one.excludes_zero  # one scenario can be left out of a resample


def test_only_discordant_scenarios_widen_the_interval():
    # the same 2 pp gap: from 2 scenarios a fails alone, or from 10 against 8 the other way
    clean = paired_difference(_events(100, range(2)), _events(100, []))
    noisy = paired_difference(_events(100, range(10)), _events(100, range(10, 18)))
    assert clean.mean == pytest.approx(noisy.mean) == pytest.approx(2.0)
    assert noisy.discordant == 18 and (noisy.high - noisy.low) > 2 * (clean.high - clean.low)


def test_seeds_enter_as_their_mean_and_the_interval_is_reproducible():
    rng = np.random.default_rng(3)
    a, b = rng.random((3, 50)) < 0.3, rng.random((2, 50)) < 0.2
    d1, d2 = paired_difference(a, b, seed=7), paired_difference(a, b, seed=7)
    assert d1 == d2
    assert d1.mean == pytest.approx(100 * (a.mean(0) - b.mean(0)).mean())
    assert d1.low <= d1.mean <= d1.high


def test_a_pair_needs_the_same_scenarios():
    with pytest.raises(ValueError, match="same, non-empty set"):
        paired_difference(np.zeros((3, 5)), np.zeros((3, 6)))


def test_rows_as_the_report_writes_them():
    rows = []
    for policy, seeds, failing in (("bc", (0, 1, 2), {0, 1, 2}), ("dt", (0, 1, 2), {0}),
                                   ("log_expert", ("",), {0})):
        for seed in seeds:
            for others in ("idm", "playback"):
                for i in range(8):
                    rows.append({"policy": policy, "seed": seed, "others": others, "scenario_id": f"s{i}",
                                 "failure": float(others == "idm" and i in failing)})
    got = paired_from_rows(rows, (("bc", "dt"), ("dt", "pidt"), ("dt", "log_expert")), "idm")
    assert [(d.a, d.b) for d in got] == [("bc", "dt"), ("dt", "log_expert")]  # no pidt: left out
    assert got[0].mean == pytest.approx(25.0) and got[0].discordant == 2
    assert got[1].mean == 0.0
    assert paired_from_rows(rows, (("bc", "dt"),), "playback")[0].discordant == 0
    with pytest.raises(ValueError, match="lack some of the 8 scenarios"):
        paired_from_rows(rows[:-1], (("bc", "log_expert"),), "playback")


def test_the_report_says_which_gaps_hold():
    d = {"idm": [paired_difference(_events(100, range(30)), _events(100, range(10)), names=("bc", "dt"))]}
    std = lambda s: {"failure": {"mean": 0.0, "std": s}}
    text = report.render_paired(d, {"idm": {"bc": std(1.0), "dt": std(25.0)}},
                                {"bc": "BC (no return-to-go)", "dt": "DT (stage one)"})
    row = next(line for line in text.splitlines() if line.startswith("| BC − DT | vs IDM agents |"))  # short names
    assert "+20.00" in row and "20 of 100" in row
    assert row.endswith("| no (20.00 vs 25.00) | yes |")
    assert report.render_paired({}, {}, {}) == ""


def test_many_scenarios_resample_in_chunks_with_the_same_interval(monkeypatch):
    """A chunk of resamples at a time (memory bounded for a whole WOMD split): the interval
    is the bootstrap's either way, within its Monte Carlo noise."""
    from pidt.stats import paired

    rng = np.random.default_rng(0)
    a, b = (rng.random((3, 2000)) < 0.2).astype(float), (rng.random((3, 2000)) < 0.15).astype(float)
    whole = paired_difference(a, b, num_resamples=2000)
    monkeypatch.setattr(paired, "CHUNK", 2000 * 7)  # 7 resamples per chunk, the last one shorter
    chunked = paired_difference(a, b, num_resamples=2000)
    assert chunked.mean == whole.mean
    assert chunked.low == pytest.approx(whole.low, abs=0.3) and chunked.high == pytest.approx(whole.high, abs=0.3)
    assert whole.low > 0  # a 5 pp gap on 2000 scenarios


def test_the_cli_scores_a_range_of_scenarios(tmp_path, capsys, repo_root):
    """benchmarks/paired.py --scenarios LO:HI: the pair on those scenarios only
    (positions in the rows' order), as a lever's held-out part is checked."""
    import csv
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("paired_cli", repo_root / "benchmarks" / "paired.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    for policy, failing in (("a", {0, 1, 2, 3}), ("b", {4})):  # a worse on 0-3, b worse on 4
        with (tmp_path / f"{policy}.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, ["policy", "seed", "others", "scenario_id", "failure"])
            w.writeheader()
            for seed in (0, 1, 2):
                for i in range(8):
                    w.writerow({"policy": policy, "seed": seed, "others": "idm", "scenario_id": f"s{i}",
                                "failure": float(i in failing)})
    files = [str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]

    def mean(*extra):
        assert cli.main([*files, "--pairs", "a:b", "--others", "idm", *extra]) == 0
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["pairs"][0]
        return out["mean"], out["num_scenarios"]

    assert mean() == (37.5, 8)  # (4 - 1) of 8
    assert mean("--scenarios", "0:4") == (100.0, 4)
    assert mean("--scenarios", "4:8") == (-25.0, 4)
    with pytest.raises(SystemExit, match="expected LO:HI"):
        cli.main([*files, "--pairs", "a:b", "--scenarios", "4:2"])
    with pytest.raises(SystemExit, match="fewer scenarios"):
        cli.main([*files, "--pairs", "a:b", "--scenarios", "8:12"])


def test_the_cli_joins_two_ranges_by_rename_and_gives_each_policy_per_seed(tmp_path, capsys, repo_root):
    """benchmarks/paired.py --rename OLD:NEW: a row scored on a second range under
    another tag joins its first range's rows, and each policy of the pairs gets its
    rate per seed with mean and population std (the evaluate stage's)."""
    import csv
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("paired_cli", repo_root / "benchmarks" / "paired.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)

    def write(name, policy, ids, failing):  # failing: {seed: scenario ids that fail}
        with (tmp_path / f"{name}.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, ["policy", "seed", "others", "scenario_id", "failure"])
            w.writeheader()
            for seed in (0, 1, 2):
                for sid in ids:
                    w.writerow({"policy": policy, "seed": seed, "others": "idm", "scenario_id": sid,
                                "failure": float(sid in failing.get(seed, ()))})

    first, second = [f"s{i}" for i in range(4)], [f"t{i}" for i in range(4)]
    write("a1", "a", first, {0: {"s0"}, 1: {"s0", "s1"}})
    write("a2", "a", second, {2: {"t0"}})
    write("b1", "b", first, {})
    write("b2", "b2nd", second, {})
    files = [str(tmp_path / f"{n}.csv") for n in ("a1", "a2", "b1", "b2")]
    with pytest.raises(SystemExit, match="lack some of the 8 scenarios"):  # b2nd's rows are not b's
        cli.main([*files, "--pairs", "a:b", "--others", "idm"])
    capsys.readouterr()
    assert cli.main([*files, "--rename", "b2nd:b", "--pairs", "a:b", "--others", "idm"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["pairs"][0]["num_scenarios"] == 8 and out["pairs"][0]["mean"] == 16.67  # 4 of 24 seed-scenarios
    a, b = out["policies"]
    assert (a["policy"], a["per_seed"], a["mean"]) == ("a", [12.5, 25.0, 12.5], 16.67)
    assert a["std"] == round(float(np.std([12.5, 25.0, 12.5])), 2) and b["per_seed"] == [0.0, 0.0, 0.0]
    with pytest.raises(SystemExit, match="expected OLD:NEW"):
        cli.main([*files, "--rename", "b2nd", "--pairs", "a:b"])
