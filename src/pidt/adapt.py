"""Stage two: online imitative RL (the paper's Algorithm 1) with hybrid
experience sampling and joint DT + PHNN training.

The loop runs over rounds of `rollout.batch_size` scenarios (the training
scenarios, shuffled by the seed and cycled) until `adapt.num_scenarios`:

1. every scenario's expert episode (stage `rollout`) goes into D_trans;
2. from half of num_scenarios on (with adapt.oirl), the current policy also
   drives each scenario in closed loop (others: adapt.explore_others, log
   playback by default; conditioned on adapt.explore_target_return) and that
   episode goes into D_trans too (with adapt.explore_candidates k > 1 it
   drives k times as many training scenarios and keeps the round's count
   with the lowest returns);
3. when D_trans holds A = adapt.buffer_transitions transitions, hindsight
   return relabeling moves its episodes into D_traj (FIFO) and clears it;
   with HES, priorities of D_traj's windows (a sample of them, plus the
   current buffer members) are recomputed by the current model when
   adapt.hes.every episodes arrived since the last refresh, and offered to
   D_single (by the largest single-step action loss) and D_overall (by the
   summed loss); then adapt.iterations training steps run on batches that
   mix uniform D_traj windows with adapt.hes.ratio of HES windows and
   adapt.offline_ratio of windows drawn uniformly from stage one's whole
   expert data, with ShuffleObstacleOrder applied.

With adapt.phnn the network carries the PHNN, trained jointly (loss in
pidt.train) and refining the applied action.  Resume: after every round the
loop state (buffers, counters, uids) is written atomically to state.json and
the model is checkpointed at the matching training step; a rerun continues
from there with the same batches, so it ends where an uninterrupted run does.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from pidt import buffers, episodes, expert, runs
from pidt.data.loader import ShuffleObstacleOrder, make_window, to_window
from pidt.io import atomic_write, write_json
from pidt.womd.reader import stack_scenarios

log = logging.getLogger(__name__)


@dataclasses.dataclass
class LoopState:
    round: int = 0
    next_uid: int = 0
    train_step: int = 0
    since_refresh: int = 0
    episodes: dict = dataclasses.field(default_factory=dict)  # uid -> {"origin", "source"}
    trans: dict = dataclasses.field(default_factory=dict)
    traj: dict = dataclasses.field(default_factory=dict)
    single: dict = dataclasses.field(default_factory=dict)
    overall: dict = dataclasses.field(default_factory=dict)
    history: list = dataclasses.field(default_factory=list)


def stage_two_params(params, seed: int):
    """The effective Params of stage two for one seed: stage two's own
    optimiser settings (adapt.lr, adapt.warmup_steps, every fill's
    iterations, adapt.ema_decay, adapt.overshoot_accel_weight) in the train section, the PHNN per adapt.phnn."""
    a = params.adapt
    p = runs.with_seed(params, seed, variant="dt", phnn=a.phnn)
    fills = count_fills(params)
    train = dataclasses.replace(p.train, lr=a.lr, warmup_steps=a.warmup_steps,
                                steps=max(1, fills * a.iterations), ema_decay=a.ema_decay,
                                overshoot_accel_weight=a.overshoot_accel_weight,
                                phnn_weight=p.train.phnn_weight if a.phnn else 0.0)
    return dataclasses.replace(p, train=train)


def rounds(params) -> list[tuple[int, int]]:
    b, n = params.rollout.batch_size, params.adapt.num_scenarios
    return [(s, min(s + b, n)) for s in range(0, n, b)]


LABEL_TOLERANCE = np.array(episodes.LABEL_TOLERANCE, np.float32)  # (m/s^2, 1/m): a label equal to the executed action


def executed_label(target: np.ndarray, action: np.ndarray) -> np.ndarray:
    """[...] true where a step's label is the action that was executed."""
    return np.all(np.abs(target - action) <= LABEL_TOLERANCE, -1)


def ranked_steps(win, priority_steps: str) -> np.ndarray:
    """[W, C] the steps whose action loss ranks a window in HES
    (adapt.hes.priority_steps): every real step, or only those labelled with
    the executed action."""
    mask = np.asarray(win.mask)
    if priority_steps == "executed":
        mask = mask & executed_label(np.asarray(win.target), np.asarray(win.action))
    return mask


def phnn_supervised_where_executed(batch: dict) -> dict:
    """The PHNN is fed the DT's prediction of the label (`target`) and
    supervised with the motion that followed the executed `action`. Where the
    two differ (the noisy copies of rollout.noise, expert-labelled
    exploration) that pair would teach it to undo the label's correction, and
    the refined action would steer back onto the drift (measured: 100 %
    off-road, docs/stage_two.md), so those steps leave its loss (future_mask
    false); the action loss keeps them."""
    same = executed_label(batch["target"], batch["action"])
    return {**batch, "future_mask": batch["future_mask"] & same[..., None]}


def explore_noise_args(noise, seed: int, round_index: int, scenario_ids, copy: int = 0) -> dict:
    """expert_episodes' noise arguments for one round's explorations
    (adapt.explore_noise): none while both sigmas are 0 (the paper), else a
    key per (noise seed, training seed, round, scenario, copy), so reruns and
    resumed runs draw the same noise."""
    if noise.accel == 0.0 and noise.curvature == 0.0:
        return {}
    tag = f"/copy-{copy}" if copy else ""  # copy 0: the keys of a single exploration
    keys = np.stack([expert.noise_key(noise.seed, f"{sid}/explore-seed-{seed}{tag}", round_index)
                     for sid in scenario_ids])
    return {"noise_keys": keys, "noise_scale": np.ones(len(scenario_ids), np.float32),
            "explore_noise": (noise.accel, noise.curvature, noise.correlation)}


EXPLORE_STATS = ("reward", "metric.offroad", "metric.overlap", "metric.log_divergence")  # logged per round
EXTRA_CANDIDATES_STREAM = 11  # the seed stream of adapt.explore_candidates' further scenarios
HELD_OUT_STREAM = 12  # the seed stream of adapt.explore_pool held_out's permutation
EXPLORE_DIR = Path("data/scenarios/explore")


def held_out_slots(order: np.ndarray, start: int, end: int, num_scenarios: int, candidates: int) -> list[int]:
    """Indices into the held-out pool (adapt.explore_pool held_out) of the
    scenarios one exploring round drives: slot n of the run (start <= n < end)
    takes the permutation's (n mod pool)-th, each further candidate k the one
    num_scenarios * k slots on; a function of (seed, round), so a resumed run
    drives the same ones."""
    return [int(order[(n + k * num_scenarios) % len(order)]) for k in range(candidates) for n in range(start, end)]


def extra_candidates(extra_order: np.ndarray, round_index: int, batch_size: int, candidates: int) -> list[int]:
    """Expert-episode indices of one exploring round's further scenarios
    (adapt.explore_candidates - 1 batches), from their own permutation of the
    training scenarios, cycled: a function of (seed, round), so a resumed run
    drives the same ones. One may be a scenario of the round itself (then
    driven twice: without exploration noise the same episode)."""
    count = (candidates - 1) * batch_size
    first = round_index * count
    return [int(extra_order[(first + j) % len(extra_order)]) for j in range(count)]


def worst_driven(returns: np.ndarray, keep: int) -> np.ndarray:
    """Indices of the `keep` lowest returns, in the order driven (ties: the
    earlier); all of them when keep covers every episode."""
    chosen = np.argsort(returns, kind="stable")[:keep]
    return np.sort(chosen)


def explores(params, first_scenario: int) -> bool:
    return params.adapt.oirl and first_scenario >= params.adapt.num_scenarios // 2


def episode_steps(params) -> int:
    """Transitions per episode: the rollout stage's and the exploration's
    sim.rollout_steps."""
    return params.sim.rollout_steps


def count_fills(params) -> int:
    steps, fills = 0, 0
    for start, end in rounds(params):
        explorations = params.adapt.explore_noise.copies if explores(params, start) else 0
        steps += (end - start) * episode_steps(params) * (1 + explorations)
        if steps >= params.adapt.buffer_transitions:
            fills, steps = fills + 1, 0
    return fills


def offline_uid(index: int) -> int:
    """The key uid of stage one's expert episode `index` (data/expert order):
    negative, so it never meets a uid of the loop's own episodes."""
    return -1 - index


def offline_buffer(num_episodes: int) -> buffers.TrajectoryBuffer:
    """Stage one's expert episodes as a trajectory buffer of their offline uids."""
    buf = buffers.TrajectoryBuffer(num_episodes)
    buf.extend([offline_uid(i) for i in range(num_episodes)])
    return buf


def share_count(ratio: float, batch_size: int, buffer) -> int:
    """Windows of a batch drawn from `buffer` at `ratio` (none while it is
    absent or empty): stage one's expert data (offline_ratio, the batch's last
    ones) or the explorations in D_traj (explore_ratio)."""
    return int(round(ratio * batch_size)) if buffer is not None and buffer.uids else 0


def explored_buffer(traj, info: dict) -> buffers.TrajectoryBuffer:
    """The policy's episodes among D_traj's, as a trajectory buffer of their uids."""
    uids = [u for u in traj.uids if info[u]["origin"] == "policy"]
    buf = buffers.TrajectoryBuffer(max(1, len(uids)))
    buf.extend(uids)
    return buf


def batch_keys(rng: np.random.Generator, traj, single, overall, hes, batch_size: int,
               steps: int, offline_ratio: float = 0.0, offline=None,
               explore_ratio: float = 0.0, explored=None) -> tuple[np.ndarray, int]:
    """(uid, end step) keys [batch_size, 2] of one training batch and how many
    of them come from the HES buffers: with hes.enabled (and both buffers
    holding windows), round(hes.ratio * batch_size) windows, half from
    D_single and half from D_overall (each by priority); with offline_ratio,
    round(offline_ratio * batch_size) windows uniformly over every window of
    `offline` (offline_buffer: stage one's expert episodes); with
    explore_ratio (and `explored`, the explorations' episodes in D_traj,
    holding any), round(explore_ratio * batch_size) windows uniformly over
    every window of `explored`; the rest uniformly from D_traj."""
    n_hes = int(round(hes.ratio * batch_size)) if hes.enabled and len(single) and len(overall) else 0
    n_off = share_count(offline_ratio, batch_size, offline)
    n_exp = share_count(explore_ratio, batch_size, explored)
    n_one = n_hes // 2
    keys = [traj.sample_windows(rng, batch_size - n_hes - n_off - n_exp, steps)]
    if n_exp:
        keys.append(explored.sample_windows(rng, n_exp, steps))
    if n_hes:
        keys += [single.sample(rng, n_one), overall.sample(rng, n_hes - n_one)]
    if n_off:
        keys.append(offline.sample_windows(rng, n_off, steps))
    return np.concatenate(keys), n_hes


class EpisodeStore:
    """uid -> relabeled episode (flat arrays, g_t with reward.discount);
    expert episodes come from the expert shards, policy episodes are written
    to run_dir/episodes/ as records."""

    def __init__(self, expert_source, run_dir: Path, discount: float, policy_target: float | None = None):
        self.expert = expert_source
        self.discount = discount
        # adapt.explore_rtg conditioned: policy episodes get the return-to-go
        # their driver was fed from this target (buffers.conditioned_rtg).
        self.policy_target = policy_target
        self.dir = Path(run_dir) / "episodes"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cache: dict[int, dict] = {}

    def put_policy(self, uid: int, ep: dict, scenario_id: str) -> None:
        blob = episodes.encode_episode(ep, scenario_id, "policy")
        with atomic_write(self.dir / f"{uid:07d}.rec", "wb") as f:
            f.write(blob)
        self.cache[uid] = buffers.relabel(episodes.decode_episode(blob)[0], self.discount, self.policy_target)

    def get(self, uid: int, info: dict | None) -> dict:
        if uid < 0:  # stage one's expert episode -1 - uid, relabeled by the rollout stage (same discount)
            return self.expert[-1 - uid]
        if uid not in self.cache:
            if info["origin"] == "expert":
                self.cache[uid] = buffers.relabel(self.expert[info["source"]], self.discount)
            else:
                blob = (self.dir / f"{uid:07d}.rec").read_bytes()
                self.cache[uid] = buffers.relabel(episodes.decode_episode(blob, f"{self.dir}/{uid:07d}.rec")[0],
                                                  self.discount, self.policy_target)
        return self.cache[uid]

    def forget(self, uids) -> None:
        for u in uids:
            self.cache.pop(u, None)


def adapt_summary(params, seed: int, stage_one_dir: Path, run_dir: Path, live_dir: Path) -> dict:
    """run_adapt's outcome as plain numbers: what a worker process
    (pidt.parallel) sends back instead of the whole loop state."""
    st = run_adapt(params, seed, stage_one_dir, run_dir, live_dir)
    return {"round": st.round, "train_step": st.train_step, "traj_episodes": len(st.traj.get("uids", [])),
            "last": st.history[-1] if st.history else {}}


def run_adapt(params, seed: int, stage_one_dir: Path, run_dir: Path, live_dir: Path,
              scenario_dir: Path = Path("data/scenarios/train"), expert_dir: Path = runs.EXPERT_DIR,
              stop_after_round: int | None = None, explore_dir: Path = EXPLORE_DIR) -> LoopState:
    """Runs (or resumes) stage two for one seed.  `stop_after_round` ends the
    run early, as an interruption would (tests).

    The run resumes only when its fingerprint (pidt.runs) is unchanged: stage
    two's effective params, its code, the expert and scenario data, and stage
    one's params and final weights (by content); otherwise it starts over.
    With adapt.explore_pool held_out the explorations drive `explore_dir`'s
    scenarios (its content is in the fingerprint too)."""
    import jax
    import jax.numpy as jnp
    from dvclive import Live
    from flax import nnx

    from pidt import closed_loop
    from pidt.data import EpisodeSource
    from pidt.scenario_store import read_scenario_dir
    from pidt.models.build import build_model
    from pidt.monitor import maybe_monitor
    from pidt.train import fit, restore_model, step_action_loss

    a = params.adapt
    p = stage_two_params(params, seed)
    p_one = runs.stage_one_params(params, "dt", seed)
    steps = episode_steps(params)
    stage_one = restore_model(Path(stage_one_dir) / "checkpoints", p_one)
    held_out = a.oirl and a.explore_pool == "held_out"
    data = {"expert": runs.data_fingerprint(expert_dir), "scenarios": runs.data_fingerprint(scenario_dir)}
    if held_out:
        data["explore"] = runs.data_fingerprint(explore_dir)
    fingerprint = runs.run_fingerprint(
        "adapt", p, seed, data=data,
        stage_one={"params": runs.stage_params("train_dt", p_one, seed), "weights": runs.weights_hash(stage_one)})
    resumed = runs.prepare_run_dir(run_dir, fingerprint)
    ckpt = Path(run_dir) / "checkpoints"
    state_path = Path(run_dir) / "state.json"
    st = LoopState(**json.loads(state_path.read_text())) if resumed and state_path.exists() else LoopState()
    _drop_checkpoints_after(ckpt, st.train_step)

    manifest = json.loads((Path(expert_dir) / "manifest.json").read_text())
    # With an offline share every expert episode is read again and again: keep them decoded.
    expert_src = EpisodeSource(sorted(Path(expert_dir).glob("*.array_record")),
                               cache_size=p.train.episode_cache if a.offline_ratio else 256)
    got = np.asarray(expert_src[0]["reward"]).shape[0]
    if got != steps:
        raise SystemExit(f"adapt: {expert_dir} holds episodes of {got} steps but sim.rollout_steps is "
                         f"{steps}; rerun stages/rollout.py")
    scenarios = {s.scenario_id: s for s in read_scenario_dir(scenario_dir)}
    ids = manifest["scenario_ids"]
    order = np.random.default_rng(seed).permutation(len(ids))
    extra_order = np.random.default_rng([seed, EXTRA_CANDIDATES_STREAM]).permutation(len(ids))
    pool = []
    if held_out:
        try:
            pool = list(read_scenario_dir(explore_dir))
        except FileNotFoundError:  # no folder, or an extract that found no held-out scene
            pass
    if held_out and not pool:
        raise SystemExit(f"adapt: adapt.explore_pool held_out: {explore_dir} holds no scenarios "
                         f"(extract.explore_scenarios {params.extract.explore_scenarios}, train_fraction "
                         f"{params.extract.train_fraction}); rerun stages/extract.py")
    pool_order = np.random.default_rng([seed, HELD_OUT_STREAM]).permutation(len(pool))
    explore_target = closed_loop.resolve_target_return(a.explore_target_return, Path(expert_dir) / "manifest.json")
    store = EpisodeStore(expert_src, run_dir, p.reward.discount,
                         policy_target=explore_target if a.explore_rtg == "conditioned" else None)

    trans, traj = buffers.TransitionBuffer(a.buffer_transitions), buffers.TrajectoryBuffer(a.traj_capacity)
    offline = offline_buffer(len(expert_src))
    single, overall = buffers.PriorityBuffer(a.hes.capacity), buffers.PriorityBuffer(a.hes.capacity)
    for buf, s in ((trans, st.trans), (traj, st.traj), (single, st.single), (overall, st.overall)):
        if s:
            buf.load(s)
    info = {int(k): v for k, v in st.episodes.items()}

    # The current network: stage two's latest checkpoint, or stage one's DT
    # (plus a freshly initialised PHNN when adapt.phnn).
    if st.train_step > 0:
        net = restore_model(ckpt, p, step=st.train_step)
    else:
        net = build_model(p)
        net.dt = stage_one.dt
    init_net = net
    builder, _ = closed_loop.dt_policy(net, p, target_return=explore_target)
    monitor = maybe_monitor(p)
    context, horizon = p.model.context, p.model.phnn.horizon
    shuffle = ShuffleObstacleOrder()

    def windows(keys, rng=None, whole=False):
        """Windows of `context` steps ending at each key's step; whole: each key's whole episode
        (train.sequence episode; HES keys then select the episodes holding their windows)."""
        if whole:
            items = [make_window(store.get(int(u), info.get(int(u))), steps - 1, steps, horizon) for u, _ in keys]
        else:
            items = [make_window(store.get(int(u), info.get(int(u))), int(e), context, horizon) for u, e in keys]
        if rng is not None:
            items = [shuffle.random_map(w, rng) for w in items]
        return to_window(phnn_supervised_where_executed({k: np.stack([w[k] for w in items]) for k in items[0]}))

    @jax.jit
    def step_losses(weights, win):
        m = nnx.merge(builder.graphdef, weights)
        pred = m.dt(win.obs, win.rtg, win.action, win.timestep, win.mask)
        return step_action_loss(pred, win.target, m.dt.cfg, win.obs.sdc[..., -1, 3], p.train.action_loss)

    def refresh_priorities(weights, rng):
        pool = traj.sample_windows(rng, min(4 * a.hes.capacity, len(traj.uids) * steps), steps)
        if a.hes.pool == "all":  # stage one's windows compete too (uniform over all of them)
            pool = np.concatenate([pool, offline.sample_windows(rng, 4 * a.hes.capacity, steps)])
        for buf in (single, overall):
            if len(buf):
                pool = np.concatenate([pool, buf.keys])
        pool = np.unique(pool, axis=0)
        la, lma = [], []
        for i in range(0, len(pool), 256):
            chunk = pool[i:i + 256]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], 256 - len(chunk), 0)])
            win = windows(pad)
            l = np.asarray(step_losses(weights, win))[: len(chunk)]
            s_, o_ = buffers.window_priorities(l, ranked_steps(win, a.hes.priority_steps)[: len(chunk)])
            la.append(s_), lma.append(o_)
        single.offer(pool, np.concatenate(la))
        overall.offer(pool, np.concatenate(lma))

    def explore(parsed, weights, round_index: int, copy: int):
        """The policy's explorations of `parsed` scenarios, rollout.batch_size at a
        time (the last batch padded): their episodes and per-step EXPLORE_STATS."""
        size = params.rollout.batch_size
        eps, driven = [], []
        for c in range(0, len(parsed), size):
            chunk = parsed[c:c + size]
            padded = chunk + [chunk[-1]] * (size - len(chunk))
            out = expert.expert_episodes(
                stack_scenarios([x.scenario for x in padded]), p, builder, weights,
                others=a.explore_others, policy_labels=a.explore_labels,
                label_yield=a.explore_yield.as_tuple(),
                **explore_noise_args(a.explore_noise, seed, round_index, [x.scenario_id for x in padded], copy))
            eps += episodes.split_batch(out, len(chunk))
            driven.append({k: out[k][:len(chunk)] for k in EXPLORE_STATS})
        return eps, {k: np.concatenate([d[k] for d in driven]) for k in EXPLORE_STATS}

    def get_batch_factory(snapshot_seed: int, drawn: dict):
        # D_traj does not change during a fill's training steps: its explorations are listed once.
        explored = explored_buffer(traj, info) if a.explore_ratio else None

        def get_batch(k: int):
            rng = np.random.default_rng([seed, snapshot_seed, k])
            keys, n_hes = batch_keys(rng, traj, single, overall, a.hes, p.train.batch_size, steps,
                                     a.offline_ratio, offline, a.explore_ratio, explored)
            drawn["windows"] += len(keys)
            drawn["hes"] += n_hes
            # not `uid < 0`: with hes.pool all, HES windows can be stage one's too
            drawn["offline"] += share_count(a.offline_ratio, p.train.batch_size, offline)
            drawn["explore"] += share_count(a.explore_ratio, p.train.batch_size, explored)
            return windows(keys, rng, whole=p.train.sequence == "episode")

        return get_batch

    log.info("adapt seed %d: %s", seed, f"resuming at round {st.round}, training step {st.train_step}"
             if resumed else "new run")
    if resumed:  # the curves of rounds past the saved loop state are logged again
        runs.trim_live_history(live_dir, st.round - 1)
    with Live(dir=str(live_dir), save_dvc_exp=False, dvcyaml=None, resume=resumed) as live:
        live.step = st.round  # dvclive step = round, also after a resume
        for r, (start, end) in enumerate(rounds(params)):
            if r < st.round:
                continue
            weights = nnx.to_pure_dict(nnx.split(net)[1])
            picks = [int(order[n % len(ids)]) for n in range(start, end)]  # expert episode indices
            batch_ids = [ids[i] for i in picks]
            new_uids, round_log = [], {}
            for i in picks:
                uid = st.next_uid
                st.next_uid += 1
                info[uid] = {"origin": "expert", "source": i, "scenario_id": ids[i]}
                new_uids.append(uid)
            if explores(params, start):
                if held_out:  # scenes stage one never saw; the expert episodes above stay the training ones
                    slots = held_out_slots(pool_order, start, end, a.num_scenarios, a.explore_candidates)
                    candidates = [pool[i] for i in slots]
                    parsed = candidates[:end - start]
                else:
                    parsed = [scenarios[sid] for sid in batch_ids]
                    candidates = parsed + [scenarios[ids[i]] for i in extra_candidates(
                        extra_order, r, params.rollout.batch_size, a.explore_candidates)]
                outs, candidate_returns = [], []
                for copy in range(a.explore_noise.copies):  # copies > 1: other noise, same scenarios
                    eps, driven = explore(candidates, weights, r, copy)
                    returns = driven["reward"].sum(1)
                    keep = worst_driven(returns, len(parsed))
                    for j in keep:
                        uid = st.next_uid
                        st.next_uid += 1
                        info[uid] = {"origin": "policy", "scenario_id": candidates[j].scenario_id}
                        store.put_policy(uid, eps[j], candidates[j].scenario_id)
                        new_uids.append(uid)
                    outs.append({k: v[keep] for k, v in driven.items()})
                    candidate_returns.append(returns)
                out = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
                round_log = {
                    "explore/return": float(out["reward"].sum(1).mean()),
                    "explore/offroad_rate": float((out["metric.offroad"][:, 1:] > 0).mean()),
                    "explore/overlap_rate": float((out["metric.overlap"][:, 1:] > 0).mean()),
                    "explore/log_divergence": float(out["metric.log_divergence"][:, 1:].mean()),
                }
                if a.explore_candidates > 1:  # every candidate's return, kept or not
                    round_log["explore/candidate_return"] = float(np.concatenate(candidate_returns).mean())
            for uid in new_uids:
                trans.add(uid, steps)
            st.since_refresh += len(new_uids)
            if trans.full:
                moved = trans.drain()
                evicted = traj.extend(moved)
                for buf in (single, overall):
                    buf.drop_episodes(evicted)
                store.forget(evicted)
                if a.hes.enabled and st.since_refresh >= a.hes.every:
                    refresh_priorities(weights, np.random.default_rng([seed, r, 7]))
                    st.since_refresh = 0
                drawn = {"windows": 0, "hes": 0, "offline": 0, "explore": 0}
                result = fit(p, get_batch_factory(r, drawn), ckpt, until_step=st.train_step + a.iterations,
                             init_from=init_net if st.train_step == 0 else None)
                net = result.net
                log.info("adapt seed %d round %d: trained steps %d-%d", seed, r,
                         result.resumed_from or st.train_step, st.train_step + a.iterations)
                st.train_step += a.iterations
                round_log.update({f"train/{k}": v for k, v in result.metrics.items()})
                round_log["train/hes_share"] = drawn["hes"] / max(drawn["windows"], 1)
                round_log["train/offline_share"] = drawn["offline"] / max(drawn["windows"], 1)
                if a.explore_ratio:
                    round_log["train/explore_share"] = drawn["explore"] / max(drawn["windows"], 1)
                every = p.train.monitor_every
                last = r == len(rounds(params)) - 1
                if monitor is not None and (last or st.train_step // every > (st.train_step - a.iterations) // every):
                    round_log.update({f"monitor/{k}": v for k, v in monitor(net).items()})
            # x axis of every curve: stage two's training step at the end of the round
            live.step = st.train_step
            round_log["buffers/d_traj_episodes"] = len(traj.uids)
            round_log["buffers/hes_single"] = len(single)
            for k, v in round_log.items():
                live.log_metric(k, v)
            live.next_step()
            st.round = r + 1
            st.history.append({"round": r, **round_log})
            st.episodes = {str(k): v for k, v in info.items()}
            st.trans, st.traj, st.single, st.overall = trans.state(), traj.state(), single.state(), overall.state()
            write_json(state_path, dataclasses.asdict(st))
            if stop_after_round is not None and r + 1 >= stop_after_round:
                break
    return st


def _drop_checkpoints_after(ckpt: Path, step: int) -> None:
    """Checkpoints past the saved loop state belong to a round that did not
    finish; the resumed round retrains them from the same batches."""
    if ckpt.exists():
        for d in ckpt.iterdir():
            if d.name.isdigit() and int(d.name) > step:
                shutil.rmtree(d)
