"""Expert episodes on real scenarios against the original Waymax's numbers."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pidt import episodes, expert, extract
from pidt.config import Params
from pidt.sim import agents, geometry
from pidt.sim.rollout import object_metrics_over_time, rollout
from pidt.sim.state import reset
from pidt.womd import stack_scenarios

NUM = 8  # one rollout batch of real scenarios
# Its expert hits the curvature bound (0.3 1/m) at |a| < 6 m/s^2: the bound check below
# has something to check even where the acceleration stays inside its own bound.
AT_CURVATURE_BOUND = "c0d981c0139dfecd.tfrecord"


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory, womd_dir):
    """Runs the rollout stage's library path: extract 8 files, roll them out, read the shards."""
    tmp = tmp_path_factory.mktemp("expert")
    files = [str(f) for f in sorted(womd_dir.glob("*.tfrecord"))[:NUM - 1]] + [str(womd_dir / AT_CURVATURE_BOUND)]
    extract.extract_split(files, tmp / "scenarios", 1.0, max_num_rg_points=20000)
    manifest = expert.run_expert_dataset(tmp / "scenarios", tmp / "expert", Params())
    eps = list(episodes.iter_episodes(sorted((tmp / "expert").glob("*.array_record"))))
    return manifest, eps


def _ref(reference_dir, sid):
    path = Path(reference_dir) / f"{sid}.json"
    return json.loads(path.read_text())["rollout_expert_sdc_log_others"]


def _arr(values):
    return np.array([np.nan if v is None else v for v in values], float)


def test_sdc_trajectory_matches_waymax(expert_run, reference_dir):
    manifest, eps = expert_run
    assert manifest["num_episodes"] == NUM == len(eps)
    for arrays, meta in eps:
        ref = _ref(reference_dir, meta["scenario_id"])
        d = np.hypot(arrays["sdc_xy"][:, 0] - _arr(ref["sdc_x"]), arrays["sdc_xy"][:, 1] - _arr(ref["sdc_y"]))
        assert np.nanmax(d) < 0.05, meta["scenario_id"]


def test_rewards_agree_with_waymax_metrics(expert_run, reference_dir):
    _, eps = expert_run
    p = Params().reward
    for arrays, meta in eps:
        ref = _ref(reference_dir, meta["scenario_id"])
        # The reward of step t is scored on the state the action reached: t+1.
        div, div_ok = _arr(ref["log_divergence"])[1:], np.array(ref["log_divergence_valid"])[1:]
        off, ovl = _arr(ref["offroad"])[1:], _arr(ref["overlap"])[1:]
        want = (p.imitation * (div_ok & (np.nan_to_num(div, nan=1e9) < p.imitation_threshold_m))
                + p.offroad * (off > 0) + p.overlap * (ovl > 0))
        np.testing.assert_array_equal(arrays["reward"], want.astype(np.float32), err_msg=meta["scenario_id"])
        assert arrays["rtg"][0] == pytest.approx(arrays["reward"].sum())
        np.testing.assert_allclose(arrays["rtg"], np.cumsum(arrays["reward"][::-1])[::-1], atol=1e-4)


def test_episode_layout(expert_run):
    _, eps = expert_run
    arrays, meta = eps[0]
    assert meta["origin"] == "expert"
    assert arrays["obs.roadgraph"].shape == (80, 30, 10, 24) and arrays["obs.objects"].shape == (80, 15, 10, 6)
    np.testing.assert_array_equal(arrays["timestep"], np.arange(80))
    assert arrays["action_valid"].all()
    # The actions stay within the bicycle bounds, each bound on its own (a list
    # `<=` compares lexicographically: it never looks at the curvature while |a| < 6).
    peak = np.stack([np.abs(a["action"]).max(0) for a, _ in eps])  # [episodes, 2]
    assert np.all(peak <= np.array([6.0, 0.3]) + 1e-6), peak
    assert np.isclose(peak[:, 1].max(), 0.3)  # the curvature bound is reached (and held)
    # The PHNN target at t, one step ahead, is close to where the SDC went (it tracks its log).
    step = np.hypot(*arrays["future_xy"][:, 0].T)
    assert np.all(step[arrays["future_mask"][:, 0]] < 4.0)


def test_sdc_row_metrics_equal_all_object_metrics(official_scenario):
    """The SDC-only metric path gives the same numbers as scoring every object."""
    state = reset(official_scenario.scenario, 8192)
    actor = agents.combine(agents.expert_actor(), agents.idm_actor())
    out = jax.jit(lambda s: rollout(s, actor, 20))(state)
    sdc = int(state.sdc_index)
    one = jax.jit(lambda f, t: object_metrics_over_time(f, sdc, t))(out.final_state, out.timesteps)
    for name, full in out.metrics.items():
        np.testing.assert_array_equal(one[name].valid, full.valid[:, sdc], err_msg=name)
        np.testing.assert_allclose(one[name].value, full.value[:, sdc], atol=1e-5, err_msg=name)


def test_one_vs_all_overlap_is_a_row_of_pairwise():
    rng = np.random.default_rng(0)
    n = 40
    x, y = rng.uniform(-10, 10, (2, n))
    yaw, length, width = rng.uniform(-3, 3, n), rng.uniform(1, 6, n), rng.uniform(1, 3, n)
    corners = geometry.box_corners(*(jnp.asarray(a, jnp.float32) for a in (x, y, yaw, length, width)))
    full = np.asarray(geometry.pairwise_overlap(corners, jnp.asarray(yaw, jnp.float32)))
    assert 0 < full.sum() - n < n * n - n  # some pairs overlap, some do not
    for i in range(n):
        np.testing.assert_array_equal(np.asarray(geometry.one_vs_all_overlap(corners, jnp.asarray(yaw, jnp.float32), i)),
                                      full[i])


def test_delta_dynamics_follows_the_log_exactly(official_scenario):
    """rollout.dynamics=delta: the SDC replays its log; labels are the bicycle inverse."""
    import dataclasses

    p = Params()
    p = dataclasses.replace(p, rollout=dataclasses.replace(p.rollout, dynamics="delta"))
    out = expert.expert_episodes(stack_scenarios([official_scenario.scenario]), p)
    log = official_scenario.scenario.log_trajectory
    sdc = int(np.argmax(official_scenario.scenario.object_metadata.is_sdc))
    ok = out["sdc_valid"][0]
    np.testing.assert_allclose(out["sdc_xy"][0][ok, 0], log.x[sdc, 10:][ok], atol=1e-3)
    assert out["metric.log_divergence"][0][ok].max() < 1e-3
    assert out["action_valid"][0].any() and np.isfinite(out["action"][0]).all()


def test_noisy_copies_keep_expert_labels(tmp_path, womd_dir):
    """rollout.noise: per scenario one clean and `copies` noisy episodes; the
    noisy ones execute label + AR(1) noise, drift off the log, and are
    labelled with the tracking expert's action at each state they reached;
    the data depend on (seed, scenario id, copy) only."""
    import dataclasses

    from pidt.config import from_dict

    files = [str(f) for f in sorted(womd_dir.glob("*.tfrecord"))[:2]]
    extract.extract_split(files, tmp_path / "scenarios", 1.0, max_num_rg_points=20000)
    p = from_dict(Params, {"rollout": {"expert": "tracking", "batch_size": 4,
                                       "noise": {"copies": 2}}})
    man = expert.run_expert_dataset(tmp_path / "scenarios", tmp_path / "expert", p)
    assert man["noise_copy"] == [0, 1, 2, 0, 1, 2] and man["scenario_ids"][0] == man["scenario_ids"][2]
    eps = [a for a, _ in episodes.iter_episodes(sorted((tmp_path / "expert").glob("*.array_record")))]
    clean, noisy = eps[0], eps[1]
    ok = clean["action_valid"]
    np.testing.assert_array_equal(clean["action"][ok], clean["target"][ok])
    assert np.abs(noisy["action"] - noisy["target"])[noisy["action_valid"]].mean() > 0.1
    drift = lambda ep: ep["metric.log_divergence"][1:].mean()  # noqa: E731
    assert drift(noisy) > 3 * drift(clean)
    # Labels are the tracking expert's action at the visited states (rebuilt
    # here from the episode's recorded SDC states and the scenario's log).
    from pidt.scenario_store import read_scenario_dir
    from pidt.sim.dynamics import BicycleModel, Kinematics, kinematics_at

    sc = next(iter(read_scenario_dir(tmp_path / "scenarios"))).scenario
    sdc = int(np.argmax(np.asarray(sc.object_metadata.is_sdc)))
    ks = np.arange(0, 79, 13)
    v = noisy["obs.sdc"][ks, -1, 3]
    yaw = noisy["sdc_yaw"][ks]
    now = Kinematics(noisy["sdc_xy"][ks, 0], noisy["sdc_xy"][ks, 1], yaw, v * np.cos(yaw), v * np.sin(yaw),
                     np.ones(len(ks), bool))
    ref = jax.tree.map(lambda a: a[sdc], kinematics_at(sc.log_trajectory, 10 + ks))
    nxt = jax.tree.map(lambda a: a[sdc], kinematics_at(sc.log_trajectory, 11 + ks))
    label, _ = agents.tracking_action(now, ref, nxt, BicycleModel(), agents.TrackingParams())
    np.testing.assert_allclose(noisy["target"][ks], label, atol=2e-3)
    # Same inputs, same bytes; another noise seed, other noise.
    again = expert.run_expert_dataset(tmp_path / "scenarios", tmp_path / "again", p)
    assert again["return_to_go_0"] == man["return_to_go_0"]
    other = dataclasses.replace(p, rollout=dataclasses.replace(p.rollout, noise=dataclasses.replace(
        p.rollout.noise, seed=1)))
    assert expert.run_expert_dataset(tmp_path / "scenarios", tmp_path / "other", other)[
        "return_to_go_0"]["per_episode"][1] != man["return_to_go_0"]["per_episode"][1]


def test_speed_fade_keeps_sped_up_copies_behind_a_standing_log():
    """rollout.noise.speed_fade: a faster-than-log speed offset fades with the
    log's speed. Without it, a sped-up copy of a standing log creeps forward
    until dv = e_x / time_constant (every label there says "stay"); with it,
    no copy leaves the stop, and where the log is faster than speed_fade the
    episodes are unchanged."""
    import dataclasses

    from pidt.config import from_dict
    from pidt.sim.scene import straight_road

    standing = straight_road([(0.0, 0.0, 0.0, 4.5, 2.0), (40.0, 3.5, 5.0, 4.5, 2.0)])
    moving = straight_road([(0.0, 0.0, 8.0, 4.5, 2.0), (40.0, 3.5, 5.0, 4.5, 2.0)])
    keys = np.stack([expert.noise_key(0, "s", c) for c in range(8)])
    base = from_dict(Params, {"rollout": {"expert": "tracking", "noise": {"copies": 1, "speed": 1.0,
                                                                           "lateral": 0.0}}})
    faded = dataclasses.replace(base, rollout=dataclasses.replace(base.rollout, noise=dataclasses.replace(
        base.rollout.noise, speed_fade=3.0)))

    def run(scenario, p):
        return expert.expert_episodes(stack_scenarios([scenario] * 8), p, noise_keys=keys,
                                      noise_scale=np.ones(8, np.float32))

    ahead = lambda out: out["sdc_xy"][:, :, 0].max(axis=1)  # noqa: E731  (the log stands at x = 0)
    assert ahead(run(standing, base)).max() > 1.0  # some copy is sped up and creeps past the stop
    assert ahead(run(standing, faded)).max() < 0.05
    np.testing.assert_array_equal(run(moving, base)["sdc_xy"], run(moving, faded)["sdc_xy"])


class _TrackingDriver:
    """A hashable actor builder (as pidt.closed_loop.DTPolicy is) that drives
    the SDC with the tracking expert: a "policy" whose labels are known."""

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _TrackingDriver)

    def __call__(self, params):
        return agents.tracking_actor(agents.BicycleModel())


def test_yielding_labels_brake_only_on_a_collision_course():
    """adapt.explore_yield: the SDC drives its log at 10 m/s toward a car that
    crosses its lane at x = 30 m (first overlap at 2.675 s), followed by a
    faster car 14 m behind (1.4 s from its rear at the first control step).
    With ttc_s 1.52 the DAgger labels' acceleration is bounded by -4 exactly
    at the control steps 1.2-2.6 s, where the crossing
    car is less than 1.52 s away; the follower behind, closer still in time,
    never makes it yield; curvature labels and executed actions are the
    expert's; ttc_s 0 leaves every label the expert's. In stage one's data
    only the noisy copies yield."""
    import dataclasses

    from pidt.config import from_dict
    from pidt.sim.scene import straight_road

    sc = straight_road([(0.0, 0.0, 10.0, 4.5, 2.0), (30.0, -30.0, 0.0, 4.5, 2.0), (-14.0, 0.0, 14.0, 4.5, 2.0)])
    t = np.arange(91, dtype=np.float32) * 0.1
    log = sc.log_trajectory
    y, vy, yaw = (np.asarray(a).copy() for a in (log.y, log.vel_y, log.yaw))
    y[1], vy[1], yaw[1] = -30.0 + 10.0 * t, 10.0, np.pi / 2
    sc = dataclasses.replace(sc, log_trajectory=dataclasses.replace(log, y=y, vel_y=vy, yaw=yaw))
    batch = stack_scenarios([sc] * 2)

    def labels(ttc_s):
        p = from_dict(Params, {"rollout": {"expert": "tracking", "batch_size": 2}})
        return expert.expert_episodes(batch, p, _TrackingDriver(), None, others="playback",
                                      policy_labels="expert", label_yield=(ttc_s, -4.0, 0.5, 0.0, 0.25))

    plain, yielding = labels(0.0), labels(1.52)
    ok = plain["action_valid"][0]
    np.testing.assert_allclose(plain["target"][0][ok], plain["action"][0][ok], atol=1e-4)
    np.testing.assert_array_equal(yielding["action"], plain["action"])
    np.testing.assert_array_equal(yielding["target"][..., 1], plain["target"][..., 1])
    bounded = np.flatnonzero(yielding["target"][0, :, 0] != plain["target"][0, :, 0])
    np.testing.assert_array_equal(bounded + 10, np.arange(12, 27))  # sim steps 1.2-2.6 s
    np.testing.assert_allclose(yielding["target"][0, bounded, 0], -4.0)
    # Stage one's data (rollout.noise.yield_labels): the expert's clean copy keeps the
    # log's labels; a noisy copy, drifting toward the same crossing car, yields.
    p = from_dict(Params, {"rollout": {"expert": "tracking", "batch_size": 2, "noise": {"copies": 1}}})
    keys = np.stack([expert.noise_key(0, "s", c) for c in range(2)])
    copies = dict(noise_keys=keys, noise_scale=np.array([0.0, 1.0], np.float32))
    data = expert.expert_episodes(batch, p, **copies)
    data_yield = expert.expert_episodes(batch, p, label_yield=(1.52, -4.0, 0.5, 0.0, 0.25), **copies)
    np.testing.assert_array_equal(data_yield["target"][0], data["target"][0])
    changed = data_yield["target"][1, :, 0] != data["target"][1, :, 0]
    assert changed.sum() >= 5 and (data_yield["target"][1, changed, 0] <= -4.0).all()


def test_hindsight_labels_brake_before_the_collisions_the_sdc_causes():
    """adapt.explore_yield.before_fault_s: the scene of the test above, where
    the SDC's front meets the crossing car at state 2.7 s and the faster
    follower runs into its rear at 2.4 s. With before_fault_s 1.0 exactly the
    ten control steps leading to the states 1.8-2.7 s (steps 1.7-2.6 s) have
    their acceleration bounded; the rear-end collision, the follower's fault,
    bounds nothing (without the crossing car no label changes though the
    episode still collides); curvature labels and executed actions stay."""
    import dataclasses

    from pidt.config import from_dict
    from pidt.sim.scene import straight_road

    def scene(crossing: bool):
        sc = straight_road([(0.0, 0.0, 10.0, 4.5, 2.0), (30.0, -30.0, 0.0, 4.5, 2.0),
                            (-14.0, 0.0, 14.0, 4.5, 2.0)])
        t = np.arange(91, dtype=np.float32) * 0.1
        log = sc.log_trajectory
        y, vy, yaw, valid = (np.asarray(a).copy() for a in (log.y, log.vel_y, log.yaw, log.valid))
        y[1], vy[1], yaw[1] = -30.0 + 10.0 * t, 10.0, np.pi / 2
        valid[1] = crossing
        return dataclasses.replace(sc, log_trajectory=dataclasses.replace(log, y=y, vel_y=vy, yaw=yaw,
                                                                          valid=valid))

    def labels(batch, before_fault_s):
        p = from_dict(Params, {"rollout": {"expert": "tracking", "batch_size": 2}})
        return expert.expert_episodes(batch, p, _TrackingDriver(), None, others="playback",
                                      policy_labels="expert", label_yield=(0.0, -4.0, 0.5, before_fault_s, 0.25))

    batch = stack_scenarios([scene(True), scene(False)])
    plain, hindsight = labels(batch, 0.0), labels(batch, 1.0)
    assert plain["metric.overlap"][1].any()  # the follower still hits the SDC without the crossing car
    np.testing.assert_array_equal(hindsight["action"], plain["action"])
    np.testing.assert_array_equal(hindsight["target"][..., 1], plain["target"][..., 1])
    np.testing.assert_array_equal(hindsight["target"][1], plain["target"][1])
    bounded = np.flatnonzero(hindsight["target"][0, :, 0] != plain["target"][0, :, 0])
    np.testing.assert_array_equal(bounded + 10, np.arange(17, 27))
    np.testing.assert_allclose(hindsight["target"][0, bounded, 0], -4.0)
