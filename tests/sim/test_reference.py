"""pidt.sim against the original Waymax on every real scenario (issue 3's bar).

Runs the reference CLI on every file of the WOMD folder and compares with the
numbers the original Waymax computed on the same files.
"""

import json

import numpy as np
import pytest

from pidt.sim import reference


@pytest.fixture(scope="module")
def reports(womd_dir, reference_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    files = sorted(womd_dir.glob("*.tfrecord"))
    reference.main([str(f) for f in files] + ["--out", str(out)])
    pairs = []
    for f in sorted(out.glob("*.json")):
        ref = reference_dir / f.name
        if ref.exists():
            pairs.append((json.loads(f.read_text()), json.loads(ref.read_text())))
    assert len(pairs) == len(files), "every scenario needs a report and a reference"
    return pairs


def _arr(values):
    return np.array([np.nan if v is None else v for v in values], float)


def test_same_layout(reports):
    def keys(d, prefix=""):
        out = set()
        for k, v in d.items():
            if k in ("versions", "config", "roadgraph_type_counts_valid",
                     "object_type_counts_valid"):
                continue
            out.add(prefix + k)
            if isinstance(v, dict):
                out |= keys(v, prefix + k + ".")
        return out

    for mine, ref in reports:
        assert keys(ref) <= keys(mine), ref["scenario_id"]


def test_ik_actions(reports):
    for mine, ref in reports:
        a, b = mine["ik_actions_sdc"], ref["ik_actions_sdc"]
        assert a["valid"] == b["valid"]
        for key in ("accel_clipped", "steering_clipped"):
            np.testing.assert_allclose(_arr(a[key]), _arr(b[key]), atol=1e-3,
                                       err_msg=f"{ref['scenario_id']} {key}")


def test_log_replay_flags(reports):
    for key in ("overlap", "offroad"):
        same = total = 0
        for mine, ref in reports:
            a, b = mine["log_replay"], ref["log_replay"]
            valid = np.array(b[f"{key}_valid"]) & np.array(ref["sdc"]["valid"])
            same += int((_arr(a[key])[valid] == _arr(b[key])[valid]).sum())
            total += int(valid.sum())
        assert same / total >= 0.995, (key, same, total)


def test_expert_with_playback_sdc_path(reports):
    for mine, ref in reports:
        a, b = mine["rollout_expert_sdc_log_others"], ref["rollout_expert_sdc_log_others"]
        err = np.hypot(_arr(a["sdc_x"]) - _arr(b["sdc_x"]), _arr(a["sdc_y"]) - _arr(b["sdc_y"]))
        assert np.nanmax(err) <= 0.05, (ref["scenario_id"], np.nanmax(err))


def test_expert_with_idm_others(reports):
    same = total = 0
    for mine, ref in reports:
        a, b = mine["rollout_expert_sdc_idm_others"], ref["rollout_expert_sdc_idm_others"]
        sid = ref["scenario_id"]
        same += int((_arr(a["overlap"]) == _arr(b["overlap"])).sum())
        total += len(b["overlap"])
        da = a["non_sdc_mean_displacement_from_log_window"]
        db = b["non_sdc_mean_displacement_from_log_window"]
        assert abs(da - db) <= max(0.02 * abs(db), 0.05), (sid, da, db)
        for key in ("overlap_object_step_rate", "offroad_object_step_rate"):
            ra, rb = a["all_objects_window"][key], b["all_objects_window"][key]
            assert abs(ra - rb) <= 0.005, (sid, key, ra, rb)
    assert same / total >= 0.99, (same, total)
