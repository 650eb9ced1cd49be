"""params.yaml -> typed, frozen config: defaults, strictness, messages."""

import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Literal, Optional

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from pidt.config import (
    ConfigError,
    Params,
    Section,
    from_dict,
    load_params,
    param,
)


def load_text(tmp_path, text):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    return load_params(path)


def test_repo_params_yaml_loads_with_paper_values(repo_root):
    p = load_params(repo_root / "params.yaml")
    # Paper eqs. (3)-(5) and the 10 + 1 + 80 step layout.
    assert (p.reward.imitation, p.reward.imitation_threshold_m) == (1.0, 0.2)
    assert (p.reward.offroad, p.reward.overlap) == (-2.0, -10.0)
    assert (p.sim.init_steps, p.sim.rollout_steps) == (11, 80)
    assert p.sim.dynamics == p.section("sim.dynamics")


def _leaf_keys(obj, prefix=""):
    for f in dataclasses.fields(obj):
        if "internal" in f.metadata:  # set by the code, not a params.yaml key
            continue
        value = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        if isinstance(value, Section):
            yield from _leaf_keys(value, key + ".")
        else:
            yield key


def test_repo_params_yaml_lists_every_key(repo_root):
    # DVC tracks and diffs only the keys that are written down, so every knob
    # of the schema should appear in params.yaml, not just live as a default.
    raw = yaml.safe_load((repo_root / "params.yaml").read_text())
    for key in _leaf_keys(Params()):
        node = raw
        for part in key.split("."):
            assert isinstance(node, dict) and part in node, f"{key} missing from params.yaml"
            node = node[part]


def test_empty_file_gives_defaults(tmp_path):
    assert load_text(tmp_path, "") == Params()
    assert load_text(tmp_path, "reward:\n") == Params()


def test_missing_keys_take_defaults(tmp_path):
    p = load_text(tmp_path, "reward: {overlap: -5}\n")
    assert p.reward.overlap == -5.0 and isinstance(p.reward.overlap, float)
    assert p.reward.offroad == -2.0
    assert p.sim == Params().sim


def test_misspelt_key_names_it_and_suggests(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_text(tmp_path, "reward:\n  overlpa: -10\n")
    msg = str(err.value)
    assert "reward.overlpa" in msg
    assert "did you mean 'overlap'" in msg
    assert "imitation_threshold_m" in msg  # lists the known keys


def test_unknown_top_level_and_nested_key(tmp_path):
    with pytest.raises(ConfigError, match=r"^rewrd: unknown key; did you mean 'reward'"):
        load_text(tmp_path, "rewrd: 1\n")
    with pytest.raises(ConfigError, match=r"^sim\.dynamics\.max_acel: .*'max_accel'"):
        load_text(tmp_path, "sim: {dynamics: {max_acel: 3}}\n")


def test_yielding_labels_need_the_expert_labels(tmp_path):
    """adapt.explore_yield bounds the expert's labels: with the policy's own
    labels there is nothing to bound, and the error names the parameter."""
    with pytest.raises(ConfigError, match=r"^adapt\.explore_yield\.ttc_s: 1\.5 needs explore_labels expert"):
        load_text(tmp_path, "adapt: {explore_labels: policy, explore_yield: {ttc_s: 1.5}}\n")
    assert load_text(tmp_path, "adapt: {explore_labels: expert, explore_yield: {ttc_s: 1.5}}\n").adapt.explore_yield.ttc_s == 1.5
    with pytest.raises(ConfigError, match=r"^rollout\.noise\.yield_labels\.ttc_s: 2\.0 bounds the noisy copies"):
        load_text(tmp_path, "rollout: {noise: {copies: 0, yield_labels: {ttc_s: 2.0}}}\n")
    with pytest.raises(ConfigError, match=r"^adapt\.explore_yield\.before_fault_s: 1\.0 needs explore_labels expert"):
        load_text(tmp_path, "adapt: {explore_labels: policy, explore_yield: {before_fault_s: 1.0}}\n")


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(
    "text, key, expected",
    [
        ("sim: {dynamics: {max_accel: fast}}", "sim.dynamics.max_accel", "expected float"),
        ("sim: {rollout_steps: 8.5}", "sim.rollout_steps", "expected int"),
        ("sim: {rollout_steps: true}", "sim.rollout_steps", "expected int"),
        ("reward: {overlap: true}", "reward.overlap", "expected float"),
        ("synth: {seed: '3'}", "synth.seed", "expected int"),
        ("data: {womd: {train: 3}}", "data.womd.train", "expected str"),
        ("data: {on_error: ignore}", "data.on_error", "'raise', 'skip'"),
        ("sim: 5", "sim", "expected a mapping"),
    ],
)
def test_wrong_type_names_key(tmp_path, text, key, expected):
    with pytest.raises(ConfigError) as err:
        load_text(tmp_path, text + "\n")
    msg = str(err.value)
    assert msg.startswith(key + ":"), msg
    assert expected in msg


@pytest.mark.parametrize(
    "text, key, allowed",
    [
        ("reward: {discount: 1.5}", "reward.discount", "0.0 < value <= 1.0"),
        ("reward: {discount: 0}", "reward.discount", "0.0 < value <= 1.0"),
        ("sim: {rollout_steps: 81}", "sim.rollout_steps", "1 <= value <= 80"),
        ("sim: {rollout_steps: 0}", "sim.rollout_steps", "1 <= value <= 80"),
        ("sim: {dynamics: {dt: 0}}", "sim.dynamics.dt", "0.0 < value <= 1.0"),
        ("data: {max_num_rg_points: 20001}", "data.max_num_rg_points", "1 <= value <= 20000"),
        ("reward: {overlap: 10}", "reward.overlap", "value <= 0.0"),
        ("synth: {seed: -1}", "synth.seed", "0 <= value"),
    ],
)
def test_out_of_range_names_key_and_range(tmp_path, text, key, allowed):
    with pytest.raises(ConfigError) as err:
        load_text(tmp_path, text + "\n")
    msg = str(err.value)
    assert msg.startswith(key + ":"), msg
    assert "out of range" in msg and allowed in msg, msg


def test_nan_rejected(tmp_path):
    with pytest.raises(ConfigError, match=r"^reward\.imitation: NaN"):
        load_text(tmp_path, "reward: {imitation: .nan}\n")


def test_top_level_seed_is_not_a_key(tmp_path):
    # It used to be accepted and then ignored: every run's seed comes from
    # evaluate.seeds (pidt.runs.with_seed), so `-S seed=1` did nothing.
    with pytest.raises(ConfigError, match=r"^seed: not a params.yaml key \(the training seeds are evaluate.seeds"):
        load_text(tmp_path, "seed: 3\n")
    assert Params().seed == 0  # the per-run field stays, for the code to set


def test_timestep_embedding_covers_the_rollout(tmp_path):
    with pytest.raises(ConfigError, match=r"^model\.max_timestep: 40 is less than sim\.rollout_steps 80"):
        load_text(tmp_path, "model: {max_timestep: 40}\n")
    assert load_text(tmp_path, "model: {max_timestep: 40}\nsim: {rollout_steps: 40}\n").model.max_timestep == 40


def test_cross_field_step_budget(tmp_path):
    with pytest.raises(ConfigError, match=r"^sim\.rollout_steps: .*<= 91"):
        load_text(tmp_path, "sim: {init_steps: 20, rollout_steps: 80}\n")
    assert load_text(tmp_path, "sim: {init_steps: 20, rollout_steps: 71}\n").sim.rollout_steps == 71


def test_dqn_without_any_td_term_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"^baselines\.dqn\.one_step_weight: 0 leaves no TD loss .*n_step 1"):
        load_text(tmp_path, "baselines: {dqn: {one_step_weight: 0, n_step: 1}}\n")
    with pytest.raises(ConfigError, match=r"^baselines\.dqfd\.one_step_weight: .*n_step_weight 0\.0"):
        load_text(tmp_path, "baselines: {dqfd: {one_step_weight: 0, n_step_weight: 0}}\n")
    assert load_text(tmp_path, "baselines: {dqn: {one_step_weight: 0}}\n").baselines.dqn.one_step_weight == 0.0


def test_int_accepted_for_float(tmp_path):
    p = load_text(tmp_path, "sim: {dynamics: {max_accel: 4}}\n")
    assert p.sim.dynamics.max_accel == 4.0 and type(p.sim.dynamics.max_accel) is float


def test_frozen(tmp_path):
    p = load_text(tmp_path, "")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.seed = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.reward.overlap = 0.0


def test_section_access():
    p = Params()
    assert p.section("reward") is p.reward
    assert p.section("sim.dynamics.dt") == 0.1
    with pytest.raises(ConfigError, match=r"^sim\.dynamic: unknown key; did you mean 'dynamics'"):
        p.section("sim.dynamic")
    assert p.as_dict()["sim"]["dynamics"]["max_steering"] == 0.3


def test_invalid_yaml_is_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_text(tmp_path, "reward: [unclosed\n")


# A toy schema exercising the types real sections do not use yet, so that
# later issues can rely on them.
@dataclass(frozen=True)
class _Inner(Section):
    k: int = param(1, min=0, lt=10)


@dataclass(frozen=True)
class _Toy(Section):
    names: tuple[str, ...] = ("a",)
    pair: tuple[int, float] = (1, 2.0)
    maybe: Optional[float] = param(None, gt=0)
    mode: Literal["x", "y"] = "x"
    flag: bool = False
    inner: _Inner = field(default_factory=_Inner)
    nonempty: tuple[str, ...] = param(("z",), nonempty=True)


def test_toy_schema_types():
    t = from_dict(
        _Toy,
        {"names": ["p", "q"], "pair": [3, 4], "maybe": 2, "mode": "y", "flag": True, "inner": {"k": 9}},
    )
    assert t == _Toy(names=("p", "q"), pair=(3, 4.0), maybe=2.0, mode="y", flag=True, inner=_Inner(9))
    assert from_dict(_Toy, {"maybe": None}).maybe is None


@pytest.mark.parametrize(
    "raw, pattern",
    [
        ({"names": "p"}, r"^names: expected a list"),
        ({"names": ["p", 1]}, r"^names\[1\]: expected str"),
        ({"pair": [1]}, r"^pair: expected a list of 2 items"),
        ({"maybe": -1}, r"^maybe: .*out of range; allowed: 0 < value"),
        ({"maybe": "x"}, r"^maybe: expected float.* or null"),
        ({"flag": 1}, r"^flag: expected bool"),
        ({"inner": {"k": 10}}, r"^inner\.k: .*0 <= value < 10"),
        ({"nonempty": []}, r"^nonempty: must not be empty"),
    ],
)
def test_toy_schema_errors(raw, pattern):
    with pytest.raises(ConfigError, match=pattern):
        from_dict(_Toy, raw)


@given(st.integers(min_value=-1000, max_value=1000))
def test_rollout_steps_range_property(n):
    ok = 1 <= n <= 80
    try:
        p = from_dict(Params, {"sim": {"rollout_steps": n}})
    except ConfigError as exc:
        assert not ok and str(exc).startswith("sim.rollout_steps:")
    else:
        assert ok and p.sim.rollout_steps == n


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_discount_range_property(x):
    ok = not math.isnan(x) and 0.0 < x <= 1.0
    try:
        p = from_dict(Params, {"reward": {"discount": x}})
    except ConfigError as exc:
        assert not ok and re.match(r"^reward\.discount: ", str(exc))
    else:
        assert ok and p.reward.discount == x
