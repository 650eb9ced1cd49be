"""Stage two end to end on real scenarios (small): the ablation switches,
buffers after the run, resume after an interruption, and a start over when
stage one changed."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest
from flax import nnx

from pidt import adapt, buffers, expert, extract, runs
from pidt.config import ConfigError, Params, from_dict
from pidt.io import write_json
from pidt.scenario_store import read_scenario_dir
from pidt.train import fit, restore_model


def _raw(**adapt_kw):
    return {
        "obs": {"history": 3, "num_objects": 3, "num_polylines": 4, "points_per_polyline": 5,
                "roadgraph_candidates": 200},
        "model": {"tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8}, "phnn": {"hidden": 8}},
        "train": {"steps": 3, "batch_size": 8, "warmup_steps": 1, "checkpoint_every": 100, "log_every": 1,
                  "monitor_every": 0},  # no monitor split here (tests/test_train.py covers the monitor)
        "rollout": {"batch_size": 8},
        "adapt": {"num_scenarios": 16, "buffer_transitions": 640, "iterations": 3, "offline_ratio": 0.0,
                  "hes": {"capacity": 64, "every": 8, "ratio": 0.5}, **adapt_kw},
        "evaluate": {"seeds": [0]},
    }


def _params(**adapt_kw):
    return from_dict(Params, _raw(**adapt_kw))


def test_exploration_starts_at_half_of_num_scenarios():
    p = _params(num_scenarios=40)
    assert [s for s, _ in adapt.rounds(p)] == [0, 8, 16, 24, 32]
    assert [adapt.explores(p, s) for s, _ in adapt.rounds(p)] == [False, False, False, True, True]
    assert not any(adapt.explores(_params(num_scenarios=40, oirl=False), s) for s, _ in adapt.rounds(p))
    # 8 expert episodes (640 steps) per round, then 16: A = 640 fills every round.
    assert adapt.count_fills(p) == 5
    # Episodes are sim.rollout_steps long: 40-step episodes fill A every other expert round.
    p40 = from_dict(Params, {**_raw(num_scenarios=40), "sim": {"rollout_steps": 40}})
    assert adapt.episode_steps(p40) == 40 and adapt.count_fills(p40) == 3


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, womd_dir):
    tmp = tmp_path_factory.mktemp("adapt")
    p = _params()
    files = [str(f) for f in sorted(womd_dir.glob("*.tfrecord"))[:8]]
    extract.extract_split(files, tmp / "scenarios", 1.0, max_num_rg_points=20000)
    write_json(tmp / "expert" / "manifest.json",
               expert.run_expert_dataset(tmp / "scenarios", tmp / "expert", p))
    p1 = runs.stage_one_params(p, "dt", 0)
    loader = runs.expert_loader(p1, 0, expert_dir=tmp / "expert")
    fit(p1, loader.get_batch, tmp / "stage_one" / "checkpoints")
    return tmp, p


def _run(prepared, name, params=None, stage_one="stage_one", **kw):
    tmp, p = prepared
    return adapt.run_adapt(params or p, 0, tmp / stage_one, tmp / name, tmp / f"live-{name}",
                           scenario_dir=tmp / "scenarios", expert_dir=tmp / "expert", **kw)


def _leaves(net):
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(net))]


def _full(prepared):
    tmp, _ = prepared
    if not (tmp / "full" / "state.json").exists():  # a test run alone makes the full run too
        _run(prepared, "full")
    return json.loads((tmp / "full" / "state.json").read_text())


def test_batches_mix_hes_windows_at_the_ratio():
    from pidt.config import Hes

    rng = np.random.default_rng(0)
    traj = buffers.TrajectoryBuffer(10)
    traj.extend([0, 1, 2])
    single, overall = buffers.PriorityBuffer(4), buffers.PriorityBuffer(4)
    single.offer(np.array([[100, 1], [100, 2]]), np.array([1.0, 2.0]))
    overall.offer(np.array([[200, 3]]), np.array([1.0]))
    keys, n = adapt.batch_keys(rng, traj, single, overall, Hes(ratio=0.5), 8, 80)
    assert n == 4 and keys.shape == (8, 2)
    assert set(keys[:4, 0]) <= {0, 1, 2} and set(keys[4:6, 0]) == {100} and set(keys[6:, 0]) == {200}
    keys, n = adapt.batch_keys(rng, traj, single, overall, Hes(enabled=False, ratio=0.5), 8, 80)
    assert n == 0 and set(keys[:, 0]) <= {0, 1, 2}
    keys, n = adapt.batch_keys(rng, traj, buffers.PriorityBuffer(4), overall, Hes(ratio=0.5), 8, 80)
    assert n == 0  # nothing to draw from yet (before the first priority refresh)


def test_offline_share_draws_stage_one_expert_windows():
    from pidt.config import Hes

    traj = buffers.TrajectoryBuffer(10)
    traj.extend([0, 1, 2])
    single, overall = buffers.PriorityBuffer(4), buffers.PriorityBuffer(4)
    single.offer(np.array([[100, 1]]), np.array([1.0]))
    overall.offer(np.array([[200, 3]]), np.array([1.0]))
    keys, n = adapt.batch_keys(np.random.default_rng(0), traj, single, overall, Hes(ratio=0.25), 16, 80,
                               offline_ratio=0.5, offline=adapt.offline_buffer(5))
    assert n == 4 and keys.shape == (16, 2)
    off = keys[keys[:, 0] < 0]
    assert len(off) == 8 and set((-1 - off[:, 0]).tolist()) <= set(range(5))  # episodes 0..4 of data/expert
    assert off[:, 1].min() >= 0 and off[:, 1].max() < 80
    assert set(keys[:4, 0]) <= {0, 1, 2}  # the rest: uniform D_traj windows
    many = adapt.batch_keys(np.random.default_rng(1), traj, single, overall, Hes(enabled=False), 4000, 80,
                            offline_ratio=1.0, offline=adapt.offline_buffer(5))[0]
    assert set((-1 - many[:, 0]).tolist()) == set(range(5))  # every expert episode, not only D_traj's
    keys, _ = adapt.batch_keys(np.random.default_rng(0), traj, single, overall, Hes(enabled=False), 16, 80,
                               offline_ratio=0.0, offline=adapt.offline_buffer(5))
    assert (keys[:, 0] >= 0).all()


def test_explore_share_draws_the_explorations_windows():
    """adapt.explore_ratio: that share of a batch from the policy's episodes in
    D_traj, out of D_traj's uniform share; none while D_traj holds none."""
    from pidt.config import Hes

    traj = buffers.TrajectoryBuffer(10)
    traj.extend([0, 1, 2, 3])
    info = {0: {"origin": "expert"}, 1: {"origin": "policy"}, 2: {"origin": "expert"}, 3: {"origin": "policy"}}
    explored = adapt.explored_buffer(traj, info)
    assert explored.uids == [1, 3]
    single, overall = buffers.PriorityBuffer(4), buffers.PriorityBuffer(4)
    single.offer(np.array([[100, 1]]), np.array([1.0]))
    overall.offer(np.array([[200, 3]]), np.array([1.0]))
    keys, n = adapt.batch_keys(np.random.default_rng(0), traj, single, overall, Hes(ratio=0.25), 16, 80,
                               offline_ratio=0.5, offline=adapt.offline_buffer(5), explore_ratio=0.25,
                               explored=explored)
    assert n == 4 and keys.shape == (16, 2)
    assert set(keys[:4, 0]) == {1, 3}  # D_traj's whole uniform share went to the explorations
    assert (keys[keys[:, 0] < 0]).shape[0] == 8 and set(keys[4:8, 0]) <= {100, 200}
    many = adapt.batch_keys(np.random.default_rng(1), traj, single, overall, Hes(enabled=False), 4000, 80,
                            explore_ratio=0.5, explored=explored)[0]
    assert np.mean(np.isin(many[:, 0], [1, 3])) == pytest.approx(0.5 + 0.5 * 0.5, abs=0.03)
    none = adapt.explored_buffer(traj, {u: {"origin": "expert"} for u in range(4)})
    keys, _ = adapt.batch_keys(np.random.default_rng(0), traj, single, overall, Hes(enabled=False), 16, 80,
                               explore_ratio=0.25, explored=none)
    assert adapt.share_count(0.25, 16, none) == 0 and set(keys[:, 0]) <= {0, 1, 2, 3}


def test_offline_uids_read_the_expert_episode_as_stored(tmp_path):
    eps = [{"reward": np.ones(3, np.float32), "rtg": np.array([7.0, 5.0, 1.0], np.float32),
            "action_valid": np.ones(3, bool)} for _ in range(2)]
    store = adapt.EpisodeStore(eps, tmp_path, 1.0)
    assert store.get(adapt.offline_uid(1), None) is eps[1]  # the rollout stage's rtg, not a copy
    assert not store.cache  # not kept beside the expert source's own cache


def test_exploration_copies_need_noise_and_keep_the_fills():
    """adapt.explore_noise.copies: copies of a scenario's exploration without
    noise would be one episode several times (refused); with noise they enlarge
    the fills that drain D_trans, not their number (the default's 4 fills x
    100 steps stay 400 steps)."""
    from pidt.config import ConfigError

    with pytest.raises(ConfigError, match="adapt.explore_noise.copies"):
        _params(explore_noise={"copies": 2})
    one = _params(num_scenarios=48, buffer_transitions=1280, explore_noise={"accel": 1.0})
    two = _params(num_scenarios=48, buffer_transitions=1280, explore_noise={"accel": 1.0, "copies": 2})
    assert adapt.count_fills(one) == adapt.count_fills(two) == 4


def test_offline_and_hes_shares_must_leave_room():
    from pidt.config import ConfigError

    with pytest.raises(ConfigError, match="adapt.offline_ratio"):
        _params(offline_ratio=0.6)  # + hes.ratio 0.5
    assert _params(offline_ratio=0.6, hes={"enabled": False}).adapt.offline_ratio == 0.6
    with pytest.raises(ConfigError, match=r"^adapt\.explore_ratio: 0\.3 \+ offline_ratio 0\.5 \+ hes\.ratio 0\.25 > 1"):
        _params(offline_ratio=0.5, explore_ratio=0.3, hes={"ratio": 0.25})
    assert _params(offline_ratio=0.5, explore_ratio=0.25, hes={"ratio": 0.25}).adapt.explore_ratio == 0.25


def test_episodes_are_relabeled_with_the_run_discount(tmp_path):
    ep = {"reward": np.array([1.0, 0.0, 2.0], np.float32), "action_valid": np.ones(3, bool)}
    info = {"origin": "expert", "source": 0}
    g = adapt.EpisodeStore([ep], tmp_path, 0.5).get(0, info)["rtg"]
    np.testing.assert_allclose(g, [1.0 + 0.25 * 2.0, 0.5 * 2.0, 2.0])


def _trained_phnn(tmp, name, p):
    """(stage two's network, whether its PHNN moved away from its initialisation)."""
    from pidt.models.build import build_model

    p2 = adapt.stage_two_params(p, 0)
    net = restore_model(tmp / name / "checkpoints", p2)
    if net.phnn is None:
        return net, None
    fresh = build_model(p2).phnn  # run_adapt's initial PHNN (same seed)
    return net, any(not np.array_equal(a, b) for a, b in zip(_leaves(net.phnn), _leaves(fresh)))


def test_small_run_fills_the_buffers(prepared):
    st = _run(prepared, "full")
    assert st.round == 2 and st.train_step == 6
    origins = [st.episodes[str(u)]["origin"] for u in st.traj["uids"]]
    assert origins.count("expert") == 16 and origins.count("policy") == 8  # policy data in round 2 only
    assert len(st.single["keys"]) == 64 and len(st.overall["keys"]) == 64
    pr = np.asarray(st.single["priority"])
    assert np.all(np.diff(pr) <= 0) and pr[0] > pr[-1]  # highest first, a real spread
    assert "explore/return" in st.history[1] and "explore/return" not in st.history[0]
    # HES: every training batch takes hes.ratio (0.5) of its windows from D_single / D_overall.
    assert [h["train/hes_share"] for h in st.history] == [0.5, 0.5]
    assert [h["train/offline_share"] for h in st.history] == [0.0, 0.0]  # adapt.offline_ratio 0: the paper
    # PHNN: trained jointly (its loss logged, its weights moved).
    assert all("train/phnn_loss" in h for h in st.history)
    tmp, p = prepared
    assert _trained_phnn(tmp, "full", p)[1] is True
    # Policy episodes are stored and relabeled: g_t = sum of later rewards.
    tmp, _ = prepared
    from pidt import buffers, episodes

    uid = next(u for u in st.traj["uids"] if st.episodes[str(u)]["origin"] == "policy")
    ep, meta = episodes.decode_episode((tmp / "full" / "episodes" / f"{uid:07d}.rec").read_bytes())
    assert meta["origin"] == "policy"
    g = buffers.relabel(ep, 1.0)["rtg"]
    np.testing.assert_allclose(g, np.cumsum(ep["reward"][::-1])[::-1], atol=1e-4)
    # adapt.explore_rtg conditioned: the store labels the same record with what
    # the exploring policy was fed (target minus what it had earned), not hindsight.
    info = st.episodes[str(uid)]
    fed = adapt.EpisodeStore([], tmp / "full", 1.0, policy_target=80.0).get(uid, info)["rtg"]
    np.testing.assert_allclose(fed, 80.0 - np.concatenate([[0.0], np.cumsum(ep["reward"])[:-1]]), atol=1e-4)
    assert fed[0] == 80.0 and not np.allclose(fed, g)


def test_explore_share_return_labels_and_weight_average_reach_the_run(prepared):
    """adapt.explore_ratio, explore_rtg and ema_decay, each wired into the loop:
    the explorations' share appears once D_traj holds them; conditioned labels
    and the weight average each change what stage two trains (one switch apart)."""
    tmp, _ = prepared
    runs_ = {}
    for name, kw in {"mix-avg-fed": dict(explore_rtg="conditioned", ema_decay=0.9),
                     "mix-avg": dict(ema_decay=0.9), "mix": {}}.items():
        p = _params(explore_ratio=0.25, **kw)
        st = _run(prepared, name, params=p)
        assert [h["train/explore_share"] for h in st.history] == [0.0, 0.25]  # none before round 2's explorations
        assert adapt.stage_two_params(p, 0).train.ema_decay == kw.get("ema_decay", 0.0)
        runs_[name] = _leaves(restore_model(tmp / name / "checkpoints", adapt.stage_two_params(p, 0)))
    differ = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(runs_[a], runs_[b]))
    assert differ("mix-avg-fed", "mix-avg") and differ("mix-avg", "mix")


@pytest.mark.parametrize("switches", [dict(oirl=False, hes=True, phnn=False),
                                      dict(oirl=False, hes=False, phnn=True, offline=True)])
def test_ablation_switches_change_what_the_loop_does(prepared, switches):
    """Table I's switches, each doing what the paper says and nothing else:
    adapt.oirl adds the policy's exploration episodes, adapt.hes.enabled mixes
    hes.ratio of HES windows into every batch, adapt.phnn trains a PHNN
    jointly.  With the full run (all on) these two runs tell the three
    switches apart: every pair of switches differs in one of them."""
    tmp, _ = prepared
    offline = switches.get("offline", False)
    p = _params(oirl=switches["oirl"], phnn=switches["phnn"], offline_ratio=0.5 if offline else 0.0,
                hes={"capacity": 64, "every": 8, "ratio": 0.5, "enabled": switches["hes"]})
    name = "ablation-" + "-".join(k for k, v in switches.items() if v)
    st = _run(prepared, name, params=p)
    assert st.round == 2 and st.train_step == 6
    # No exploration: expert episodes only, no explore metrics, no policy records.
    assert {st.episodes[str(u)]["origin"] for u in st.traj["uids"]} == {"expert"}
    assert not any(k.startswith("explore/") for h in st.history for k in h)
    assert not list((tmp / name / "episodes").iterdir())
    if switches["hes"]:
        assert len(st.single["keys"]) == 64 and [h["train/hes_share"] for h in st.history] == [0.5, 0.5]
    else:
        assert st.single["keys"] == [] and st.overall["keys"] == []  # never filled
        assert [h["train/hes_share"] for h in st.history] == [0.0, 0.0]
    # adapt.offline_ratio: that share of every batch from stage one's expert data (data/expert).
    assert [h["train/offline_share"] for h in st.history] == ([0.5, 0.5] if offline else [0.0, 0.0])
    net, phnn_trained = _trained_phnn(tmp, name, p)
    if switches["phnn"]:
        assert phnn_trained is True and all("train/phnn_loss" in h for h in st.history)
    else:
        assert net.phnn is None and not any("train/phnn_loss" in h for h in st.history)


def test_exploration_drives_against_the_agents_of_explore_others(prepared):
    """adapt.explore_others: the same policy (the weights after round 0 agree,
    the seed does) explores the same scenario against IDM agents instead of
    the log: the SDC starts where it did, the other cars then move otherwise."""
    from pidt import episodes

    tmp, _ = prepared
    full = _full(prepared)
    st = _run(prepared, "explore-idm", params=_params(explore_others="idm"))
    uid = next(u for u in st.traj["uids"] if st.episodes[str(u)]["origin"] == "policy")
    assert full["episodes"][str(uid)] == st.episodes[str(uid)]  # the same scenario
    idm, _ = episodes.decode_episode((tmp / "explore-idm" / "episodes" / f"{uid:07d}.rec").read_bytes())
    log, _ = episodes.decode_episode((tmp / "full" / "episodes" / f"{uid:07d}.rec").read_bytes())
    np.testing.assert_array_equal(idm["obs.sdc"][0], log["obs.sdc"][0])
    assert not np.allclose(idm["obs.objects"], log["obs.objects"])


def test_exploration_noise_perturbs_the_executed_action_and_labels_it(prepared):
    """adapt.explore_noise: the same policy explores the same scenario, but its
    executed actions carry the AR(1) offset (within the bicycle's bounds), the
    policy labels are those executed actions, a second copy of the scenario's
    exploration draws other noise, and a rerun draws the same noise."""
    from pidt import episodes

    tmp, _ = prepared
    full = _full(prepared)
    noisy = _params(explore_noise={"accel": 1.0, "curvature": 0.02, "copies": 2})
    st = _run(prepared, "explore-noise", params=noisy)
    uid = next(u for u in st.traj["uids"] if st.episodes[str(u)]["origin"] == "policy")
    assert full["episodes"][str(uid)] == st.episodes[str(uid)]  # the same scenario
    read = lambda name: episodes.decode_episode((tmp / name / "episodes" / f"{uid:07d}.rec").read_bytes())[0]
    ep, clean = read("explore-noise"), read("full")
    np.testing.assert_array_equal(ep["obs.sdc"][0], clean["obs.sdc"][0])
    np.testing.assert_array_equal(ep["target"], ep["action"])  # policy labels: the executed action
    assert np.abs(ep["action"][:, 0] - clean["action"][:, 0]).mean() > 0.3  # m/s^2, sigma 1
    assert (np.abs(ep["action"]).max(0) <= np.array([6.0, 0.3], np.float32)).all()  # the bicycle's bounds
    copies = [u for u in st.traj["uids"] if st.episodes[str(u)] == st.episodes[str(uid)]]
    assert len(copies) == 2 and copies[0] == uid  # copy 0 first: the keys of a single exploration
    other = episodes.decode_episode(
        (tmp / "explore-noise" / "episodes" / f"{copies[1]:07d}.rec").read_bytes())[0]
    np.testing.assert_array_equal(other["obs.sdc"][0], ep["obs.sdc"][0])
    assert not np.allclose(other["action"], ep["action"])
    again = _run(prepared, "explore-noise-again", params=noisy)
    assert again.history == st.history
    np.testing.assert_array_equal(read("explore-noise-again")["action"], ep["action"])
    assert adapt.explore_noise_args(_params().adapt.explore_noise, 0, 1, ["a"]) == {}  # sigma 0: the paper's


def test_worst_driven_keeps_the_lowest_returns_in_driven_order():
    r = np.array([5.0, -3.0, 2.0, -3.0, 9.0, -8.0])
    np.testing.assert_array_equal(adapt.worst_driven(r, 3), [1, 3, 5])  # -3, -3, -8
    np.testing.assert_array_equal(adapt.worst_driven(r, 2), [1, 5])  # the tie: the earlier -3
    np.testing.assert_array_equal(adapt.worst_driven(r, 6), np.arange(6))  # all: the paper's order
    order = np.random.default_rng([0, adapt.EXTRA_CANDIDATES_STREAM]).permutation(10)
    assert adapt.extra_candidates(order, 3, 8, 1) == []  # 1 candidate per slot: nothing more
    picks = adapt.extra_candidates(order, 1, 4, 3)  # round 1: 8 more, positions 8..15 cycled over 10
    assert picks == [int(order[j % 10]) for j in range(8, 16)]


def test_exploration_candidates_keep_the_worst_driven(prepared):
    """adapt.explore_candidates 2: each exploring round drives twice the
    scenarios and keeps as many episodes as a single exploration would, those
    with the lowest returns. The 8 training scenarios here are both the
    round's and the further candidates, so the candidates' returns are the
    full run's explorations twice, and the kept ones its 4 worst, each twice."""
    from pidt import episodes

    tmp, _ = prepared
    full = _full(prepared)
    st = _run(prepared, "explore-candidates", params=_params(explore_candidates=2))
    read = lambda name, u: episodes.decode_episode((tmp / name / "episodes" / f"{u:07d}.rec").read_bytes())[0]
    policy = lambda s: [u for u in s["traj"]["uids"] if s["episodes"][str(u)]["origin"] == "policy"]
    kept = policy(dataclasses.asdict(st))
    assert len(kept) == len(policy(full)) == 8  # the fills keep their size
    driven = np.array([read("full", u)["reward"].sum() for u in policy(full)])
    got = np.array([read("explore-candidates", u)["reward"].sum() for u in kept])
    np.testing.assert_allclose(np.sort(got), np.sort(np.tile(driven, 2))[:8], atol=1e-4)
    h = st.history[1]
    np.testing.assert_allclose(h["explore/candidate_return"], full["history"][1]["explore/return"], atol=1e-4)
    np.testing.assert_allclose(h["explore/return"], got.mean(), atol=1e-4)
    assert h["explore/return"] < h["explore/candidate_return"]
    assert "explore/candidate_return" not in full["history"][1]  # 1 = the paper's loop, unchanged


def test_held_out_slots_cycle_a_permutation_of_the_pool():
    order = np.random.default_rng([0, adapt.HELD_OUT_STREAM]).permutation(5)
    assert adapt.held_out_slots(order, 8, 12, 16, 1) == [int(order[n % 5]) for n in range(8, 12)]
    # a further candidate per slot: the one num_scenarios slots on, after the round's own
    assert adapt.held_out_slots(order, 8, 10, 16, 2) == [int(order[n % 5]) for n in (8, 9, 24, 25)]


def test_held_out_pool_explores_scenes_stage_one_never_saw(prepared, womd_dir):
    """adapt.explore_pool held_out: the explorations drive the held-out pool's
    scenarios (here 8 real scenarios of other files than the 8 stage one was
    trained on), the expert episodes that enter D_trans stay the training
    scenarios', and the fills keep their size."""
    tmp, _ = prepared
    full = _full(prepared)
    pool = tmp / "explore"
    if not pool.exists():
        files = [str(f) for f in sorted(womd_dir.glob("*.tfrecord"))[8:16]]
        extract.extract_split(files, pool, 1.0, max_num_rg_points=20000)
    pool_ids = {s.scenario_id for s in read_scenario_dir(pool)}
    train_ids = {s.scenario_id for s in read_scenario_dir(tmp / "scenarios")}
    assert pool_ids and not pool_ids & train_ids
    raw = _raw(explore_pool="held_out")
    raw["extract"] = {"explore_scenarios": 8}
    st = dataclasses.asdict(_run(prepared, "held-out", params=from_dict(Params, raw), explore_dir=pool))
    by_origin = lambda s, o: [s["episodes"][str(u)] for u in s["traj"]["uids"] if s["episodes"][str(u)]["origin"] == o]
    policy, expert_eps = by_origin(st, "policy"), by_origin(st, "expert")
    assert len(policy) == len(by_origin(full, "policy")) == 8
    assert {e["scenario_id"] for e in policy} <= pool_ids  # every exploration on a held-out scene
    assert expert_eps == by_origin(full, "expert")  # the expert episodes as in the default loop
    with pytest.raises(ConfigError, match="adapt.explore_pool: held_out.*extract.explore_scenarios"):
        from_dict(Params, _raw(explore_pool="held_out"))  # nothing extracted to explore
    (tmp / "no-explore").mkdir(exist_ok=True)  # an extract that wrote no held-out scenes: one line, no run
    with pytest.raises(SystemExit, match="adapt.explore_pool held_out: .*no-explore holds no scenarios"):
        _run(prepared, "held-out-empty", params=from_dict(Params, raw), explore_dir=tmp / "no-explore")


def test_run_interrupted_inside_a_round_resumes_to_the_same_result(prepared, monkeypatch):
    """Killed after round 2's training saved its checkpoint but before the
    loop state of round 2 was written: the rerun drops that checkpoint,
    redoes round 2 and ends where the uninterrupted run does."""
    tmp, p = prepared
    full = _full(prepared)
    real_write, writes = adapt.write_json, []

    def killed_on_second_state(path, obj):
        writes.append(path)
        if len(writes) == 2:
            raise KeyboardInterrupt("killed before round 2's state was written")
        real_write(path, obj)

    monkeypatch.setattr(adapt, "write_json", killed_on_second_state)
    with pytest.raises(KeyboardInterrupt):
        _run(prepared, "interrupted")
    monkeypatch.setattr(adapt, "write_json", real_write)
    cut = json.loads((tmp / "interrupted" / "state.json").read_text())
    assert cut["round"] == 1 and cut["train_step"] == 3
    assert (tmp / "interrupted" / "checkpoints" / "6").is_dir()  # the unfinished round's checkpoint
    st = _run(prepared, "interrupted")
    assert st.round == 2
    resumed = json.loads((tmp / "interrupted" / "state.json").read_text())
    for key in ("traj", "single", "overall", "train_step", "next_uid", "history"):
        assert full[key] == resumed[key], key
    p2 = adapt.stage_two_params(p, 0)
    a = restore_model(tmp / "full" / "checkpoints", p2)
    b = restore_model(tmp / "interrupted" / "checkpoints", p2)
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_finished_run_is_a_no_op_and_a_new_stage_one_starts_it_over(prepared):
    """Stage two's train section is its own (adapt.lr, ...), so a change of
    train.lr reaches it only through stage one's weights: the fingerprint
    holds them by content, and the finished run starts over."""
    tmp, p = prepared
    full = _full(prepared)
    shutil.copytree(tmp / "full", tmp / "rerun")
    ckpt = tmp / "rerun" / "checkpoints" / "6"
    before = sorted((f.relative_to(ckpt), f.stat().st_mtime_ns) for f in ckpt.rglob("*"))
    st = _run(prepared, "rerun")  # same inputs: nothing to do
    assert dataclasses.asdict(st) == full
    assert sorted((f.relative_to(ckpt), f.stat().st_mtime_ns) for f in ckpt.rglob("*")) == before

    # `-S train.lr=...`: stage one retrains (same checkpoint folder names), then stage two.
    p_lr = from_dict(Params, {**_raw(), "train": {**_raw()["train"], "lr": 3e-3}})
    p1 = runs.stage_one_params(p_lr, "dt", 0)
    loader = runs.expert_loader(p1, 0, expert_dir=tmp / "expert")
    fit(p1, loader.get_batch, tmp / "stage_one_lr" / "checkpoints")
    loader.close()
    assert sorted(x.name for x in (tmp / "stage_one_lr" / "checkpoints").iterdir()) == \
        sorted(x.name for x in (tmp / "stage_one" / "checkpoints").iterdir())
    assert adapt.stage_two_params(p_lr, 0).train == adapt.stage_two_params(p, 0).train
    st = _run(prepared, "rerun", params=p_lr, stage_one="stage_one_lr")
    assert st.round == 2 and st.train_step == 6
    assert st.history != full["history"]  # trained again, from the new stage one
    p2 = adapt.stage_two_params(p_lr, 0)
    old = restore_model(tmp / "full" / "checkpoints", p2)
    new = restore_model(tmp / "rerun" / "checkpoints", p2)
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(old), _leaves(new)))


def test_phnn_is_supervised_only_where_the_label_was_executed():
    # Step 0: label == executed action; step 1: a noisy copy's corrective label.
    action = np.array([[[0.5, 0.01], [0.5, 0.01]]], np.float32)
    target = np.array([[[0.5, 0.01], [-1.0, -0.05]]], np.float32)
    future_mask = np.ones((1, 2, 3), bool)
    out = adapt.phnn_supervised_where_executed({"action": action, "target": target, "future_mask": future_mask})
    np.testing.assert_array_equal(out["future_mask"], [[[True] * 3, [False] * 3]])
    assert out["target"] is target and future_mask.all()  # labels kept, input untouched


def test_hes_priority_steps_executed_ranks_by_executed_steps_only():
    """A window whose largest loss is on a noisy-copy correction (label !=
    executed action): with priority_steps all that loss ranks it, with
    executed only the executed steps' losses do; padded steps never count."""
    from types import SimpleNamespace

    action = np.zeros((1, 4, 2), np.float32)
    target = action.copy()
    target[0, 2] = [-3.0, 0.1]  # a correction back to the log
    win = SimpleNamespace(mask=np.array([[False, True, True, True]]), target=target, action=action)
    loss = np.array([[9.0, 1.0, 5.0, 2.0]])
    np.testing.assert_array_equal(np.concatenate(buffers.window_priorities(loss, adapt.ranked_steps(win, "all"))),
                                  [5.0, 8.0])
    np.testing.assert_array_equal(np.concatenate(buffers.window_priorities(loss, adapt.ranked_steps(win, "executed"))),
                                  [2.0, 3.0])


def test_hes_pool_all_offers_stage_one_windows(prepared):
    """adapt.hes.pool all (the default): stage one's expert windows (negative
    uids) compete for the HES buffers beside D_traj's; traj (the paper)
    offers D_traj's only."""
    for buf in ("single", "overall"):
        uids = [u for u, _ in _full(prepared)[buf]["keys"]]
        assert len(uids) == 64 and any(u < 0 for u in uids) and any(u >= 0 for u in uids)
    st = _run(prepared, "hes-traj", params=_params(hes={"capacity": 64, "every": 8, "ratio": 0.5, "pool": "traj"}))
    assert len(st.single.get("keys", [])) == 64 and all(u >= 0 for u, _ in st.single["keys"] + st.overall["keys"])
