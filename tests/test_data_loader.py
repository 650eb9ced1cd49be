"""Windows, determinism, obstacle shuffling and worker processes of pidt.data."""

import numpy as np
import pytest

from pidt import episodes
from pidt.data import ShuffleObstacleOrder, WindowLoader, make_window, window_dataset

S, N, H = 12, 4, 3


def _episode(k):
    rng = np.random.default_rng(k)
    obs = {
        "sdc": rng.normal(size=(S, H, 6)), "sdc_mask": np.ones((S, H), bool),
        "objects": rng.normal(size=(S, N, H, 6)), "objects_mask": rng.random((S, N, H)) > 0.2,
        "roadgraph": rng.normal(size=(S, 2, 3, 24)), "roadgraph_mask": np.ones((S, 2, 3), bool),
        "lights": rng.normal(size=(S, 2, 11)), "lights_mask": np.ones((S, 2), bool),
        "goal": rng.normal(size=(S, 2)),
        "route": rng.normal(size=(S, 4, 2)), "route_mask": rng.random((S, 4)) > 0.2,
    }
    ep = {f"obs.{f}": v.astype(np.float32) if v.dtype == np.float64 else v for f, v in obs.items()}
    ep.update(action=rng.normal(size=(S, 2)).astype(np.float32), action_valid=np.ones(S, bool),
              target=rng.normal(size=(S, 2)).astype(np.float32),
              reward=np.ones(S, np.float32), rtg=np.arange(S, 0, -1).astype(np.float32),
              timestep=np.arange(S, dtype=np.int32), future_xy=rng.normal(size=(S, 6, 2)).astype(np.float32),
              future_mask=np.ones((S, 6), bool))
    ep["obs.objects"][:, :, :, 0] = k * 100 + np.arange(N)[None, :, None]  # tag: episode, slot
    return ep


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("eps")
    w = episodes.ShardWriter(d, per_shard=2)
    for k in range(5):
        w.write(episodes.records.encode(episodes.EPISODE_KIND, episodes.EPISODE_VERSION, _episode(k),
                                        {"scenario_id": f"s{k}", "origin": "expert"}))
    w.close()
    return sorted(d.glob("*.array_record"))


def test_window_pads_the_episode_start():
    ep = _episode(0)
    w = make_window(ep, 2, context=5, horizon=4)
    np.testing.assert_array_equal(w["mask"], [False, False, True, True, True])
    np.testing.assert_array_equal(w["timestep"][2:], [0, 1, 2])
    np.testing.assert_array_equal(w["rtg"][2:], ep["rtg"][:3])
    assert (w["action"][:2] == 0).all() and w["future_xy"].shape == (5, 4, 2)
    # Masks stay boolean, padded steps included (they once became int64).
    assert all(w[k].dtype == bool for k in ("mask", "future_mask", "obs.objects_mask", "obs.route_mask"))
    np.testing.assert_array_equal(w["obs.objects_mask"][:2], False)
    np.testing.assert_array_equal(w["obs.objects"][2:], ep["obs.objects"][:3])
    # A window past the start is the episode's steps, unpadded.
    late = make_window(ep, 9, context=5, horizon=4)
    np.testing.assert_array_equal(late["obs.roadgraph"], ep["obs.roadgraph"][5:10])
    assert late["mask"].all()


def test_batches_are_deterministic_by_seed(shards):
    from pidt.data import EpisodeSource

    src = EpisodeSource(shards)
    assert len(src) == 5
    a = window_dataset(src, batch_size=4, seed=1, context=5, horizon=4)
    b = window_dataset(EpisodeSource(shards), batch_size=4, seed=1, context=5, horizon=4)
    c = window_dataset(src, batch_size=4, seed=2, context=5, horizon=4)
    for step in (0, 7, 20):  # 20 is in the second epoch (60 windows / 4)
        np.testing.assert_array_equal(a[step].obs.objects, b[step].obs.objects)
    assert not np.array_equal(a[0].obs.objects, c[0].obs.objects)
    # One epoch visits every (episode, end step) window exactly once.
    plain = window_dataset(src, batch_size=4, seed=1, context=1, horizon=1, shuffle_obstacles=False)
    seen = {(int(o[0, 0, 0, 0]) // 100, float(t)) for i in range(15) for o, t in
            zip(plain[i].obs.objects, plain[i].timestep[:, 0])}
    assert len(seen) == 60


def test_shuffle_keeps_each_obstacle_history_together():
    ep = _episode(3)
    win = make_window(ep, 9, context=5, horizon=2)
    out = ShuffleObstacleOrder().random_map(win, np.random.default_rng(0))
    tags = out["obs.objects"][:, :, 0, 0]  # [C, N] slot tags after shuffling
    perm = (tags[0] - 300).astype(int)
    assert sorted(perm) == list(range(N)) and list(perm) != list(range(N))
    for c in range(5):
        np.testing.assert_array_equal(out["obs.objects"][c], win["obs.objects"][c][perm])
        np.testing.assert_array_equal(out["obs.objects_mask"][c], win["obs.objects_mask"][c][perm])


def test_worker_processes_give_the_same_batches(shards):
    from pidt.data import EpisodeSource

    ds = window_dataset(EpisodeSource(shards), batch_size=4, seed=0, context=5, horizon=4)
    loader = WindowLoader(ds, workers=1)
    try:
        for step in (3, 4, 5, 9):
            np.testing.assert_array_equal(loader.get_batch(step).obs.objects, ds[step].obs.objects)
    finally:
        loader.close()


def test_episode_sequences_hold_whole_episodes(shards):
    """train.sequence: episode: each element is one whole episode (every step,
    its own action tokens and targets), each episode once per epoch."""
    from pidt.data import EpisodeSource

    src = EpisodeSource(shards)
    ds = window_dataset(src, batch_size=1, seed=0, context=5, horizon=4, sequence="episode",
                        shuffle_obstacles=False)
    seen = []
    for i in range(len(src)):
        w = ds[i]
        assert w.mask.shape == (1, S) and bool(w.mask.all())
        k = int(w.obs.objects[0, 0, 0, 0, 0]) // 100  # the episode's tag
        np.testing.assert_array_equal(w.target[0], src[k]["target"])
        np.testing.assert_array_equal(w.timestep[0], np.arange(S))
        seen.append(k)
    assert sorted(seen) == list(range(len(src)))


def test_closing_a_loader_empties_its_episode_cache(shards):
    from pidt.data import EpisodeSource

    source = EpisodeSource(shards, cache_size=8)
    loader = WindowLoader(window_dataset(source, batch_size=2, seed=0, context=3, horizon=2), source=source)
    loader.get_batch(0)
    assert len(source._cache) > 0
    loader.close()
    assert len(source._cache) == 0
