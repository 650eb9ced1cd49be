"""Stage two end to end on real scenarios (small): exploration switch,
buffers after the run, and resume after an interruption."""

import json

import jax
import numpy as np
import pytest
from flax import nnx

from pidt import adapt, expert, extract, runs
from pidt.config import Params, from_dict
from pidt.io import write_json
from pidt.train import fit, restore_model


def _params(**adapt_kw):
    return from_dict(Params, {
        "obs": {"history": 3, "num_objects": 3, "num_polylines": 4, "points_per_polyline": 5,
                "roadgraph_candidates": 200},
        "model": {"tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8}, "phnn": {"hidden": 8}},
        "train": {"steps": 3, "batch_size": 8, "warmup_steps": 1, "checkpoint_every": 100, "log_every": 1},
        "rollout": {"batch_size": 8},
        "adapt": {"num_scenarios": 16, "buffer_transitions": 640, "iterations": 3,
                  "hes": {"capacity": 64, "every": 8, "ratio": 0.5}, **adapt_kw},
        "evaluate": {"seeds": [0]},
    })


def test_exploration_starts_at_half_of_num_scenarios():
    p = _params(num_scenarios=40)
    assert [s for s, _ in adapt.rounds(p)] == [0, 8, 16, 24, 32]
    assert [adapt.explores(p, s) for s, _ in adapt.rounds(p)] == [False, False, False, True, True]
    assert not any(adapt.explores(_params(num_scenarios=40, oirl=False), s) for s, _ in adapt.rounds(p))
    # 8 expert episodes (640 steps) per round, then 16: A = 640 fills every round.
    assert adapt.count_fills(p) == 5


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, womd_dir):
    tmp = tmp_path_factory.mktemp("adapt")
    p = _params()
    files = [str(f) for f in sorted(womd_dir.glob("*.tfrecord"))[:8]]
    extract.extract_split(files, tmp / "scenarios", 1.0, max_num_rg_points=20000)
    write_json(tmp / "expert" / "manifest.json",
               expert.run_expert_dataset(tmp / "scenarios", tmp / "expert", p))
    p1 = runs.with_seed(p, 0, variant="dt", phnn=False)
    loader = runs.expert_loader(p1, 0, expert_dir=tmp / "expert")
    fit(p1, loader.get_batch, tmp / "stage_one" / "checkpoints")
    return tmp, p


def _run(prepared, name, **kw):
    tmp, p = prepared
    return adapt.run_adapt(p, 0, tmp / "stage_one", tmp / name, tmp / f"live-{name}",
                           scenario_dir=tmp / "scenarios", expert_dir=tmp / "expert", **kw)


def test_small_run_fills_the_buffers(prepared):
    st = _run(prepared, "full")
    assert st.round == 2 and st.train_step == 6
    origins = [st.episodes[str(u)]["origin"] for u in st.traj["uids"]]
    assert origins.count("expert") == 16 and origins.count("policy") == 8  # policy data in round 2 only
    assert len(st.single["keys"]) == 64 and len(st.overall["keys"]) == 64
    pr = np.asarray(st.single["priority"])
    assert np.all(np.diff(pr) <= 0) and pr[0] > pr[-1]  # highest first, a real spread
    assert "explore/return" in st.history[1] and "explore/return" not in st.history[0]
    # Policy episodes are stored and relabeled: g_t = sum of later rewards.
    tmp, _ = prepared
    from pidt import buffers, episodes

    uid = next(u for u in st.traj["uids"] if st.episodes[str(u)]["origin"] == "policy")
    ep, meta = episodes.decode_episode((tmp / "full" / "episodes" / f"{uid:07d}.rec").read_bytes())
    assert meta["origin"] == "policy"
    g = buffers.relabel(ep)["rtg"]
    np.testing.assert_allclose(g, np.cumsum(ep["reward"][::-1])[::-1], atol=1e-4)


def test_interrupted_run_resumes_to_the_same_result(prepared):
    tmp, p = prepared
    if not (tmp / "full" / "state.json").exists():  # run alone: make the uninterrupted run too
        _run(prepared, "full")
    st1 = _run(prepared, "interrupted", stop_after_round=1)
    assert st1.round == 1
    st2 = _run(prepared, "interrupted")  # the rerun picks up at round 1
    assert st2.round == 2
    full = json.loads((tmp / "full" / "state.json").read_text())
    resumed = json.loads((tmp / "interrupted" / "state.json").read_text())
    for key in ("traj", "single", "overall", "train_step", "next_uid"):
        assert full[key] == resumed[key], key
    p2 = adapt.stage_two_params(p, 0)
    a = nnx.state(restore_model(tmp / "full" / "checkpoints", p2))
    b = nnx.state(restore_model(tmp / "interrupted" / "checkpoints", p2))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
