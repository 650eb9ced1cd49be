"""benchmarks/collision_modes.py's classes: which object the SDC's box overlaps, where it is and how it heads."""

import importlib.util

import numpy as np
import pytest


@pytest.fixture(scope="module")
def cm(repo_root):
    spec = importlib.util.spec_from_file_location("collision_modes", repo_root / "benchmarks" / "collision_modes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _scene(*others):
    """The SDC (object 0) at the origin heading +x, 4.5 x 2 m, and others (x, y, yaw[, valid])."""
    rows = [(0.0, 0.0, 0.0, True)] + [o if len(o) == 4 else (*o, True) for o in others]
    x, y, yaw, valid = (np.array(c) for c in zip(*rows))
    n = len(rows)
    return (x.astype(np.float32), y.astype(np.float32), yaw.astype(np.float32), np.full(n, 4.5, np.float32),
            np.full(n, 2.0, np.float32), valid.astype(bool))


@pytest.mark.parametrize("other, speed, want", [
    ((4.0, 0.0, 0.05), 5.0, "into a lead"),
    ((-4.0, 0.3, 0.0), 5.0, "hit from behind"),
    ((0.5, 1.8, 0.1), 5.0, "side, same dir."),
    ((3.0, 1.0, np.pi / 2), 5.0, "crossing"),
    ((4.0, 0.2, np.pi - 0.1), 5.0, "oncoming"),
    ((-4.0, 0.0, 0.0), 0.2, "while standing"),
    ((8.0, 0.0, 0.0), 5.0, "unclassified"),            # 8 m ahead: no overlap
    ((4.0, 0.0, 0.0, False), 5.0, "unclassified"),     # an invalid slot overlaps nothing
])
def test_a_collision_is_classified_by_the_overlapped_box(cm, other, speed, want):
    assert cm.step_class(*_scene(other), sdc=0, sdc_speed=speed) == want


def test_the_nearest_overlapped_object_decides(cm):
    # A lead 4 m ahead and a crossing car both overlap the SDC: the nearer one is the partner.
    scene = _scene((4.0, 0.0, 0.0), (3.0, 0.4, np.pi / 2))  # crossing 3.0 m away
    assert cm.step_class(*scene, sdc=0, sdc_speed=5.0) == "crossing"
    far = _scene((4.0, 0.0, 0.0), (3.2, 2.9, np.pi / 2))  # crossing 4.3 m away
    assert cm.step_class(*far, sdc=0, sdc_speed=5.0) == "into a lead"
