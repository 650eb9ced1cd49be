import numpy as np

from pidt import buffers, rewards


def test_priority_buffer_keeps_the_highest_and_evicts_the_lowest():
    b = buffers.PriorityBuffer(3)
    b.offer([[0, 1], [0, 2], [0, 3]], [0.5, 0.1, 0.9])
    b.offer([[1, 0]], [0.3])  # beats 0.1: the lowest (0, 2) goes
    assert sorted(map(tuple, b.keys.tolist())) == [(0, 1), (0, 3), (1, 0)]
    b.offer([[1, 1]], [0.05])  # lower than everything: not admitted
    assert (1, 1) not in map(tuple, b.keys.tolist())
    np.testing.assert_allclose(sorted(b.priority), [0.3, 0.5, 0.9])
    # Order of the offer does not matter.
    c = buffers.PriorityBuffer(3)
    c.offer([[1, 1], [1, 0], [0, 3], [0, 2], [0, 1]], [0.05, 0.3, 0.9, 0.1, 0.5])
    assert sorted(map(tuple, c.keys.tolist())) == sorted(map(tuple, b.keys.tolist()))


def test_priorities_change_after_update_and_reorder():
    b = buffers.PriorityBuffer(4)
    b.offer([[0, 0], [0, 1], [0, 2]], [3.0, 2.0, 1.0])
    b.set_priorities(np.array([0.1, 5.0, 2.0]))  # in the current key order
    assert b.keys[0].tolist() == [0, 1] and b.priority[0] == 5.0
    rng = np.random.default_rng(0)
    picks = b.sample(rng, 2000)
    frac = np.mean([tuple(p) == (0, 1) for p in picks.tolist()])
    assert 0.6 < frac < 0.8  # 5 / 7.1 of the mass


def test_drop_evicted_episodes():
    b = buffers.PriorityBuffer(4)
    b.offer([[0, 0], [1, 0], [2, 0]], [1.0, 2.0, 3.0])
    b.drop_episodes([1])
    assert 1 not in b.keys[:, 0]


def test_trajectory_buffer_is_fifo_and_samples_its_windows():
    t = buffers.TrajectoryBuffer(3)
    assert t.extend([0, 1]) == [] and t.extend([2, 3, 4]) == [0, 1]
    w = t.sample_windows(np.random.default_rng(0), 500, 5)
    assert set(w[:, 0]) == {2, 3, 4} and set(w[:, 1]) == set(range(5))
    assert len(t.all_windows(5)) == 15


def test_relabel_mixed_expert_and_policy_episodes():
    expert = {"reward": np.array([1.0, 1.0, 0.0, 1.0], np.float32), "action_valid": np.ones(4, bool)}
    policy = {"reward": np.array([0.0, -10.0, -2.0, 1.0], np.float32), "action_valid": np.ones(4, bool)}
    trans = buffers.TransitionBuffer(8)
    trans.add(0, 4)
    assert not trans.full
    trans.add(1, 4)
    assert trans.full and trans.drain() == [0, 1] and trans.steps == 0
    for ep in (expert, policy):
        g = buffers.relabel(ep, 1.0)["rtg"]
        np.testing.assert_allclose(g, [ep["reward"][t:].sum() for t in range(4)])


def test_window_priorities():
    la, lma = buffers.window_priorities(np.array([[1.0, 3.0, 2.0]]), np.array([[True, False, True]]))
    assert la[0] == 2.0 and lma[0] == 3.0


def test_relabel_is_the_rollout_stages_relabeling_bit_for_bit():
    # The jitted relabel (once per episode in stage two) must give what the eager scan
    # does: expert episodes relabeled here meet the rollout stage's own g_t in one batch.
    rng = np.random.default_rng(3)
    for discount in (1.0, 0.95):
        ep = {"reward": rng.normal(size=80).astype(np.float32), "action_valid": rng.random(80) > 0.1}
        want = np.asarray(rewards.returns_to_go(ep["reward"][None], ep["action_valid"][None], discount))[0]
        np.testing.assert_array_equal(buffers.relabel(ep, discount)["rtg"], want)
