"""Short training runs of each baseline family on toy synthetic scenarios:
the loss falls, and an interrupted run resumes to the same weights."""

import json

import jax
import numpy as np
import pytest

from pidt.config import Params, from_dict

TOY = {
    "obs": {"history": 3, "num_objects": 3, "num_polylines": 4, "points_per_polyline": 5,
            "roadgraph_candidates": 200},
    "sim": {"rollout_steps": 16},
    "rollout": {"batch_size": 4, "expert": "tracking", "noise": {"copies": 1}},
    "model": {"tiny": {"width": 16, "blocks": 1, "heads": 2, "point_width": 8}},
    "evaluate": {"seeds": [0]},
    "baselines": {
        "rows": ["wayformer"], "hidden": 16, "num_envs": 4, "greedy_every": 1, "greedy_envs": 4,
        "checkpoint_every": 1,
        "bc": {"steps": 100, "batch_size": 16, "lr": 0.003},
        # A target network that stays put while the loss is watched: TD errors against fixed targets.
        "dqfd": {"batch_size": 16, "updates_per_iteration": 1, "pretrain_updates": 0, "target_every": 10_000,
                 "replay_capacity": 256, "n_step": 3, "lr": 0.001},
        "ppo": {"minibatch_size": 32, "epochs": 1, "lr": 0.001},
        # Critic targets that barely move (Polyak step and temperature near 0): a regression to watch.
        "sac": {"batch_size": 16, "updates_per_iteration": 1, "replay_capacity": 256, "bc_batch_size": 16,
                "lr": 0.001, "tau": 0.0001, "init_temperature": 0.001, "alpha_lr": 1e-6},
    },
}


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    from pidt import expert, extract
    from pidt.baselines.trainers import Context
    from pidt.womd.synth.records import write_split

    tmp = tmp_path_factory.mktemp("baselines")
    params = from_dict(Params, TOY)
    (tmp / "synth").mkdir()
    files = write_split(tmp / "synth", "train", 4, 4, 0)
    extract.extract_split([str(f) for f in files], tmp / "scenarios", 1.0, max_num_rg_points=20000)
    manifest = expert.run_expert_dataset(tmp / "scenarios", tmp / "expert", params)
    (tmp / "expert" / "manifest.json").write_text(json.dumps(manifest))  # as stages/rollout.py writes it
    return params, Context(params, tmp / "scenarios", tmp / "expert"), tmp


def _trainer(ctx, name):
    from pidt.baselines.rows import ROWS
    from pidt.baselines.trainers import make_trainer

    params, context, _ = ctx
    return make_trainer(ROWS[name], params, context, 0)


def _losses(learn, state, n, key_name):
    out = []
    for i in range(n):
        state, m = learn(state, i)
        out.append(float(jax.device_get(m)[key_name]))
    return out


def test_expert_data_is_the_noise_free_episodes(ctx):
    params, context, tmp = ctx
    manifest = json.loads((tmp / "expert" / "manifest.json").read_text())
    assert manifest["noise_copy"].count(0) == 4 and len(manifest["noise_copy"]) == 8
    assert context.expert.num_episodes == 4


def test_bc_loss_falls(ctx):
    tr = _trainer(ctx, "wayformer")
    losses = _losses(tr.iteration, tr.init(), tr.iterations, "loss")
    assert losses[-1] < 0.5 * losses[0], losses


def test_dqfd_losses_fall_on_a_fixed_replay(ctx):
    """One rollout in replay, then gradient steps against a fixed target: the
    TD and large-margin losses fall (DQN's learner with DQfD's terms)."""
    tr = _trainer(ctx, "dqfd")
    state, m0 = tr.iteration(tr.init(), 0)
    assert np.isfinite(float(m0["loss"])) and "margin_loss" in m0 and "n_step_loss" in m0
    learn = lambda st, i: tr._learn(st, jax.random.key(i), 20, tr.demo)
    ms = []
    for i in range(6):
        state, m = learn(state, i)
        ms.append(jax.device_get(m))
    assert ms[-1]["loss"] < 0.7 * ms[0]["loss"], [float(m["loss"]) for m in ms]
    assert ms[-1]["margin_loss"] < ms[0]["margin_loss"]


def test_dqn_takes_its_n_step_term_from_its_own_section(ctx):
    """baselines.dqn.n_step 1 is plain DQN (one-step TD only); n > 1 adds the
    n-step double-Q term, as DQfD's section does for DQfD."""
    import dataclasses

    from pidt.baselines.rows import ROWS
    from pidt.baselines.trainers import make_trainer

    params, context, _ = ctx

    def with_dqn(**kw):
        b = params.baselines
        dqn = dataclasses.replace(b.dqn, batch_size=16, updates_per_iteration=1, replay_capacity=256, **kw)
        return dataclasses.replace(params, baselines=dataclasses.replace(b, dqn=dqn))

    plain = make_trainer(ROWS["dqn_playback"], with_dqn(n_step=1, n_step_weight=0.0), context, 0)
    _, m = plain.iteration(plain.init(), 0)
    assert plain.learner.cfg.window == 2 and "n_step_loss" not in m
    multi = make_trainer(ROWS["dqn_idm"], with_dqn(n_step=3, n_step_weight=1.0), context, 0)
    _, m = multi.iteration(multi.init(), 0)
    assert multi.learner.cfg.window == 4 and np.isfinite(float(m["n_step_loss"])) and float(m["n_step_loss"]) > 0


def test_ppo_value_loss_falls(ctx):
    tr = _trainer(ctx, "ppo")
    state = tr.init()
    batch = tr.rollout(state["params"]["policy"], 0, 1.0)
    vl = []
    for i in range(8):  # the same on-policy batch again and again: the value head fits its returns
        state, m = tr._learn(state, batch, jax.random.key(i))
        vl.append(float(m["value_loss"]))
    assert vl[-1] < 0.75 * vl[0] and all(b < a for a, b in zip(vl, vl[1:])), vl
    assert np.isfinite(vl).all()


def test_bc_sac_losses_fall_on_a_fixed_replay(ctx):
    tr = _trainer(ctx, "bc_sac")
    state, _ = tr.iteration(tr.init(), 0)
    ms = []
    for i in range(6):
        state, m = tr._learn(state, jax.random.key(i), 20, tr.expert)
        ms.append(jax.device_get(m))
    assert ms[-1]["bc_loss"] < ms[0]["bc_loss"], [float(m["bc_loss"]) for m in ms]
    assert ms[-1]["critic_loss"] < ms[0]["critic_loss"], [float(m["critic_loss"]) for m in ms]


def test_interrupted_run_resumes_to_the_same_weights(ctx, monkeypatch):
    from pidt.baselines import run as RUN
    from pidt.baselines.rows import ROWS

    params, context, tmp = ctx
    row = ROWS["wayformer"]
    data = {"data": "d", "expert": "e"}
    whole = RUN.run_row(params, row, 0, context, tmp / "whole", tmp / "live_whole", data)

    real = RUN._finite

    def crash_at_2(metrics, r, seed, i):
        if i == 2:
            raise KeyboardInterrupt
        real(metrics, r, seed, i)

    monkeypatch.setattr(RUN, "_finite", crash_at_2)
    with pytest.raises(KeyboardInterrupt):
        RUN.run_row(params, row, 0, context, tmp / "cut", tmp / "live_cut", data)
    monkeypatch.setattr(RUN, "_finite", real)
    resumed = RUN.run_row(params, row, 0, context, tmp / "cut", tmp / "live_cut", data)
    assert resumed["resumed_from"] == 2 and whole["resumed_from"] is None
    from pidt.baselines.trainers import policy_builder

    _, like = policy_builder(row, params, 0)
    a = RUN.load_policy(tmp / "whole" / "policy", like)
    b = RUN.load_policy(tmp / "cut" / "policy", like)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    # The curve of the resumed run has each step once, with the uninterrupted run's values.
    def curve(d):
        rows = [r.split("\t") for r in (tmp / d / "plots" / "metrics" / "train" / "loss.tsv").read_text().splitlines()]
        keep = [i for i, name in enumerate(rows[0]) if name != "timestamp"]
        return [[r[i] for i in keep] for r in rows]

    assert curve("live_cut") == curve("live_whole")
    # A finished run is not trained again.
    again = RUN.run_row(params, row, 0, context, tmp / "cut", tmp / "live_cut", data)
    assert again == json.loads((tmp / "cut" / "summary.json").read_text())
