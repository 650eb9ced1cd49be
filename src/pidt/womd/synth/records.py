"""Records: a `Scene` as a WOMD v1.x tf.Example, and the split files.

The records have exactly the keys, lengths and value kinds of real WOMD
tf.Example files (`RECORD_SPEC`): 128 object rows, 20000 roadgraph points
(padded with -1 / invalid), 16 traffic-light slots; and, as WOMD >= 1.3.1
records do, the SDC's route paths `path_samples/*` (45 paths x 800 points,
`paths`).  The map is rotated and
shifted at random, as WOMD's coordinates are.  A map with more than 20000
points keeps its polylines nearest the SDC.

Serialisation writes the protobuf wire format directly (keys sorted, packed
lists), byte for byte what `SerializeToString(deterministic=True)` writes
(tests/womd/test_synth.py checks it), in a fraction of the time.
"""

from __future__ import annotations

import hashlib
import os
from typing import Iterable

import numpy as np

from pidt import parallel
from pidt.womd import features as F
from pidt.womd.synth.curves import Curve, wrap
from pidt.womd.synth.maps import Map, SIGNAL
from pidt.womd.synth.paths import sdc_path_samples
from pidt.womd.synth.scene import VEHICLE, Scene, build_scene
from pidt.womd.synth.traffic import NUM_STEPS

NUM_OBJECTS = F.NUM_OBJECTS
NUM_LIGHTS = F.NUM_TRAFFIC_LIGHTS
NUM_RG_POINTS = 20000

# Traffic-light codes (WOMD).
TL_UNKNOWN, TL_ARROW_STOP, TL_ARROW_CAUTION, TL_ARROW_GO = 0, 1, 2, 3
TL_STOP, TL_CAUTION, TL_GO, TL_FLASHING_STOP, TL_FLASHING_CAUTION = 4, 5, 6, 7, 8

FLOAT, INT, BYTES = "float_list", "int64_list", "bytes_list"


def record_spec() -> dict:
    """Every key of a real WOMD tf.Example record, plus the SDC route paths
    of WOMD >= 1.3.1 (`path_samples/*`, 45 x 800): key -> (kind, length)."""
    spec = {f.key: (f.kind, f.length(NUM_RG_POINTS)) for f in F.feature_spec()}
    spec[F.SCENARIO_ID_KEY] = (BYTES, 1)
    spec["state/difficulty_level"] = (INT, NUM_OBJECTS)
    for key, (kind, per_point) in F.PATH_KEYS.items():
        spec[key] = (kind, F.NUM_PATHS * F.NUM_PATH_POINTS * per_point if per_point else F.NUM_PATHS)
    return spec


RECORD_SPEC = record_spec()


def scenario_id(seed: int, index: int) -> str:
    return hashlib.sha256(f"pidt-synth:{seed}:{index}".encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------
# Roadgraph and signals


def _polylines(m: Map):
    """(type, id, xy [n, 2]) for every roadgraph polyline, lanes first."""
    out = [(lane.type, lane.id, lane.curve.xy) for lane in m.lanes]
    next_id = (max(ln.id for ln in m.lanes) + 1) if m.lanes else 1
    for rg_type, geom in m.features:
        xy = geom.xy if isinstance(geom, Curve) else np.asarray(geom, float)
        out.append((rg_type, next_id, xy))
        next_id += 1
    return out


def _within_budget(polys, centre):
    """Polylines nearest `centre` (by their nearest point) that fit the
    NUM_RG_POINTS budget, in their original order."""
    sizes = np.array([p[2].shape[0] for p in polys])
    if sizes.sum() <= NUM_RG_POINTS:
        return polys
    near = np.array([np.hypot(*(p[2] - centre).T).min() for p in polys])
    keep, used = np.zeros(len(polys), bool), 0
    for i in np.argsort(near, kind="stable"):
        if used + sizes[i] <= NUM_RG_POINTS:
            keep[i], used = True, used + sizes[i]
    return [p for p, k in zip(polys, keep) if k]


def _roadgraph(m: Map, centre, rot, shift, z0):
    polys = _within_budget(_polylines(m), centre)
    xyz = np.full((NUM_RG_POINTS, 3), -1.0)
    direction = np.full((NUM_RG_POINTS, 3), -1.0)
    types = np.full(NUM_RG_POINTS, -1, np.int64)
    ids = np.full(NUM_RG_POINTS, -1, np.int64)
    valid = np.zeros(NUM_RG_POINTS, np.int64)
    if not polys:
        return xyz, direction, types, ids, valid
    sizes = np.array([p[2].shape[0] for p in polys])
    n = int(sizes.sum())
    w = np.concatenate([p[2] for p in polys]) @ rot.T + shift
    seg = np.diff(w, axis=0)
    norm = np.hypot(seg[:, 0], seg[:, 1])[:, None]
    d = np.zeros((n, 3))
    d[:-1, :2] = seg / np.maximum(norm, 1e-12)
    d[np.cumsum(sizes) - 1] = 0.0  # a polyline's last point: no next point
    xyz[:n, :2], xyz[:n, 2] = w, z0
    direction[:n] = d
    types[:n] = np.repeat([p[0] for p in polys], sizes)
    ids[:n] = np.repeat([p[1] for p in polys], sizes)
    valid[:n] = 1
    return xyz, direction, types, ids, valid


def _traffic_lights(scene: Scene, rng, rot, shift, z0):
    """[T, 16] state / valid / id and x, y, z of each signalised connector's
    stop point: the SDC's own first, then the nearest to it."""
    m = scene.map
    state = np.full((NUM_STEPS, NUM_LIGHTS), -1, np.int64)
    valid = np.zeros((NUM_STEPS, NUM_LIGHTS), np.int64)
    ids = np.full((NUM_STEPS, NUM_LIGHTS), -1, np.int64)
    pos = np.full((NUM_STEPS, NUM_LIGHTS, 3), -1.0)
    conns = [i for i, ln in enumerate(m.lanes) if ln.connector and ln.control == SIGNAL]
    if not conns:
        return state, valid, ids, pos
    here = np.array([scene.x[0, 10], scene.y[0, 10]])
    own = set(scene.sdc_route)
    dist = [(i not in own, float(np.hypot(*(m.lanes[i].curve.xy[0] - here))), i) for i in conns]
    for slot, (_, _, i) in enumerate(sorted(dist)[:NUM_LIGHTS]):
        ln = m.lanes[i]
        colour = scene.lights[ln.signal]
        codes = (np.array([TL_ARROW_GO, TL_ARROW_CAUTION, TL_ARROW_STOP]) if ln.movement == "L"
                 else np.array([TL_GO, TL_CAUTION, TL_STOP]))
        col = codes[colour]
        if rng.random() < 0.05:  # the perception system lost this light for a while
            a = int(rng.integers(NUM_STEPS))
            col[a:a + int(rng.integers(5, 30))] = TL_UNKNOWN
        state[:, slot] = col
        valid[:, slot] = 1
        ids[:, slot] = ln.id
        p = ln.curve.xy[0] @ rot.T + shift
        pos[:, slot] = (p[0], p[1], z0)
    return state, valid, ids, pos


def _choose_interesting(x, y, valid, types, sdc, rng):
    """tracks_to_predict (<= 8) and objects_of_interest (<= 2) rows."""
    cur = valid[:, F.NUM_PAST]
    fut = valid[:, F.NUM_PAST + 1:].mean(axis=1)
    moved = np.hypot(x[:, -1] - x[:, 0], y[:, -1] - y[:, 0])
    dist = np.hypot(x[:, F.NUM_PAST] - x[sdc, F.NUM_PAST], y[:, F.NUM_PAST] - y[sdc, F.NUM_PAST])
    ok = cur & (fut > 0.99) & ((moved > 2.0) | (types != VEHICLE))
    ok[sdc] = False
    order = [i for i in np.argsort(dist, kind="stable") if ok[i]]
    ttp = [sdc] + order[:int(rng.integers(0, 8))]
    ooi = order[:int(rng.integers(0, 3))] if rng.random() < 0.5 else []
    return ttp, ooi


# ---------------------------------------------------------------------------
# Wire format


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


_MINUS_ONE = np.array([0xFF] * 9 + [0x01], np.uint8)  # varint of -1 (two's complement)


def _varints(a: np.ndarray) -> bytes:
    """Protobuf varints of int64 values (negative ones as 10-byte two's complement)."""
    a = a.astype(np.int64)
    if a.size and a.min() >= 0 and a.max() < 128:
        return a.astype(np.uint8).tobytes()
    # Padding: a tail of -1 (empty object rows, unused roadgraph points).
    tail = int(np.argmax(a[::-1] != -1)) if a.size and (a != -1).any() else a.size
    if tail:
        return _varints_body(a[:a.size - tail]) + _MINUS_ONE.tobytes() * tail
    return _varints_body(a)


def _varints_body(a: np.ndarray) -> bytes:
    if not a.size:
        return b""
    if a.min() >= 0 and a.max() < 128:
        return a.astype(np.uint8).tobytes()
    neg = a < 0
    u = a.view(np.uint64)
    nbytes = np.ones(a.shape[0], np.int64)
    for k in range(1, 10):
        big = u >= np.uint64(1 << (7 * k))
        if not big.any():
            break
        nbytes += big
    end = np.cumsum(nbytes)
    out = np.empty(int(end[-1]) if a.size else 0, np.uint8)
    start = end - nbytes
    pos = ~neg
    if neg.all():
        width = 0
    else:
        width = int(nbytes[pos].max())
    if width:
        up = u[pos]
        k = np.arange(width)
        groups = ((up[:, None] >> (k.astype(np.uint64) * np.uint64(7))[None, :])
                  & np.uint64(0x7F)).astype(np.uint8)
        nb = nbytes[pos][:, None]
        groups |= np.where(k[None, :] < nb - 1, 0x80, 0).astype(np.uint8)
        keep = k[None, :] < nb
        out[(start[pos][:, None] + k[None, :])[keep]] = groups[keep]
    if neg.any():
        if (a[neg] != -1).any():
            raise ValueError("only -1 is expected among negative int64 values")
        out[(start[neg][:, None] + np.arange(10)[None, :]).reshape(-1)] = np.tile(
            _MINUS_ONE, int(neg.sum()))
    return out.tobytes()


def _field(tag: int, payload: bytes) -> bytes:
    return bytes([tag]) + _varint(len(payload)) + payload


def _feature(kind: str, value) -> bytes:
    if kind == BYTES:
        inner = _field(0x0A, value)
        return _field(0x0A, inner)
    arr = np.asarray(value).reshape(-1)
    if kind == FLOAT:
        data = arr.astype("<f4").tobytes()
        inner = _field(0x0A, data) if arr.size else b""
        return _field(0x12, inner)
    data = _varints(arr)
    inner = _field(0x0A, data) if arr.size else b""
    return _field(0x1A, inner)


def serialize(values: dict) -> bytes:
    """tf.Example bytes of `values` (every RECORD_SPEC key, lengths checked)."""
    entries = []
    for key in sorted(RECORD_SPEC, key=lambda k: k.encode()):
        kind, length = RECORD_SPEC[key]
        v = values[key]
        if kind != BYTES and np.asarray(v).size != length:
            raise AssertionError(f"{key}: {np.asarray(v).size} values, expected {length}")
        entry = _field(0x0A, key.encode()) + _field(0x12, _feature(kind, v))
        entries.append(_field(0x0A, entry))
    return _field(0x0A, b"".join(entries))


def serialize_protobuf(values: dict) -> bytes:
    """The same record through the protobuf library (reference for `serialize`)."""
    from tensorflow_datasets.proto import tf_example_pb2

    ex = tf_example_pb2.Example()
    feats = ex.features.feature
    for key, (kind, length) in RECORD_SPEC.items():
        v = values[key]
        if kind == BYTES:
            feats[key].bytes_list.value.append(v)
            continue
        arr = np.asarray(v).reshape(-1)
        if kind == FLOAT:
            feats[key].float_list.value.extend(arr.astype(np.float32).tolist())
        else:
            feats[key].int64_list.value.extend(arr.astype(np.int64).tolist())
    return ex.SerializeToString(deterministic=True)


# ---------------------------------------------------------------------------
# Scenario -> record


def record_values(scene: Scene, seed: int, index: int) -> dict:
    """Every RECORD_SPEC key's values for a scene."""
    rng = np.random.default_rng([int(seed), int(index), 0x5EC0])
    m = scene.map
    base = int(rng.integers(1, 200))
    # World frame: a random rotation and offset, as WOMD's coordinates are
    # (drawn first, so it does not depend on how many objects there are).
    theta = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    shift = rng.uniform(-6000, 6000, 2)
    z0 = rng.uniform(-60, 60)
    for i, lane in enumerate(m.lanes):
        lane.id = base + i
    sdc = 0
    x, y, valid = scene.x, scene.y, scene.valid
    # At most 128 rows: the nearest to the SDC at the current step.
    dist = np.hypot(x[:, F.NUM_PAST] - x[sdc, F.NUM_PAST], y[:, F.NUM_PAST] - y[sdc, F.NUM_PAST])
    dist = np.where(valid[:, F.NUM_PAST], dist, dist + 1e4)
    rows = [int(r) for r in np.argsort(dist, kind="stable") if r != sdc][:NUM_OBJECTS - 1]
    rng.shuffle(rows)
    sdc_row = int(rng.integers(0, min(4, len(rows) + 1)))
    rows.insert(sdc_row, sdc)
    rows = np.asarray(rows)
    n = rows.shape[0]

    def full(value, dtype=np.float64):
        return np.full((NUM_OBJECTS, NUM_STEPS), value, dtype)

    wx = x[rows] * rot[0, 0] + y[rows] * rot[0, 1] + shift[0]
    wy = x[rows] * rot[1, 0] + y[rows] * rot[1, 1] + shift[1]
    v = valid[rows]
    vx, vy = scene.vx[rows], scene.vy[rows]
    wvx = vx * rot[0, 0] + vy * rot[0, 1]
    wvy = vx * rot[1, 0] + vy * rot[1, 1]
    height = scene.height[rows]
    fields = {}
    for name, val in (("x", wx), ("y", wy), ("z", np.broadcast_to(z0 + height[:, None] / 2,
                                                                 v.shape)),
                      ("velocity_x", wvx), ("velocity_y", wvy),
                      ("bbox_yaw", wrap(scene.yaw[rows] + theta)),
                      ("speed", np.hypot(wvx, wvy)), ("vel_yaw", np.arctan2(wvy, wvx)),
                      ("length", np.broadcast_to(scene.length[rows, None], v.shape)),
                      ("width", np.broadcast_to(scene.width[rows, None], v.shape)),
                      ("height", np.broadcast_to(height[:, None], v.shape))):
        a = full(-1.0)
        a[:n] = np.where(v, val, -1.0)
        fields[name] = a
    vfull = full(0, np.int64)
    vfull[:n] = v
    fields["valid"] = vfull
    ts = full(-1, np.int64)
    ts[:n] = np.where(v, np.arange(NUM_STEPS) * 100000, -1)
    fields["timestamp_micros"] = ts

    values = {}
    begin = 0
    for period, steps in F.PERIODS:
        for name, arr in fields.items():
            values[f"state/{period}/{name}"] = arr[:, begin:begin + steps]
        begin += steps

    obj_types = scene.type[rows]
    ttp_rows, ooi_rows = _choose_interesting(fields["x"][:n], fields["y"][:n], v, obj_types,
                                             sdc_row, rng)
    ids = rng.choice(np.arange(1, 4000), size=n, replace=False)
    meta = {k: np.full(NUM_OBJECTS, -1, np.int64) for k in
            ("id", "type", "is_sdc", "tracks_to_predict", "objects_of_interest",
             "difficulty_level")}
    meta["id"][:n] = ids
    meta["type"][:n] = obj_types
    meta["is_sdc"][:n] = 0
    meta["is_sdc"][sdc_row] = 1
    meta["tracks_to_predict"][:n] = 0
    meta["tracks_to_predict"][ttp_rows] = 1
    meta["objects_of_interest"][:n] = 0
    meta["objects_of_interest"][ooi_rows] = 1
    meta["difficulty_level"][:n] = 0
    meta["difficulty_level"][ttp_rows] = rng.integers(1, 3, len(ttp_rows)) * \
        (rng.random(len(ttp_rows)) < 0.15)
    for k, arr in meta.items():
        values[f"state/{k}"] = arr

    centre = np.array([x[sdc, F.NUM_PAST], y[sdc, F.NUM_PAST]])
    xyz, direction, rg_types, rg_ids, rg_valid = _roadgraph(m, centre, rot, shift, z0)
    values["roadgraph_samples/xyz"] = xyz
    values["roadgraph_samples/dir"] = direction
    values["roadgraph_samples/type"] = rg_types
    values["roadgraph_samples/id"] = rg_ids
    values["roadgraph_samples/valid"] = rg_valid

    ps = sdc_path_samples(m, [scene.sdc_route] + [r for _, r in scene.sdc_changes],
                          (scene.x[sdc, 0], scene.y[sdc, 0]))
    pxy = ps.xy @ rot.T + shift
    pxyz = np.concatenate([pxy, np.full(ps.valid.shape + (1,), z0)], -1)
    lane_ids = np.array([ln.id for ln in m.lanes] + [-1], np.int64)
    values["path_samples/xyz"] = np.where(ps.valid[..., None], pxyz, -1.0)
    values["path_samples/valid"] = ps.valid.astype(np.int64)
    values["path_samples/id"] = np.where(ps.valid, lane_ids[ps.lane], -1)
    values["path_samples/arc_length"] = ps.arc_length
    values["path_samples/on_route"] = ps.on_route.astype(np.int64)

    tl_state, tl_valid, tl_ids, tl_pos = _traffic_lights(scene, rng, rot, shift, z0)
    begin = 0
    for period, steps in F.PERIODS:
        sl = slice(begin, begin + steps)
        values[f"traffic_light_state/{period}/state"] = tl_state[sl]
        values[f"traffic_light_state/{period}/valid"] = tl_valid[sl]
        values[f"traffic_light_state/{period}/id"] = tl_ids[sl]
        for c, name in enumerate("xyz"):
            values[f"traffic_light_state/{period}/{name}"] = tl_pos[sl, :, c]
        values[f"traffic_light_state/{period}/timestamp_micros"] = np.arange(
            begin, begin + steps) * 100000
        begin += steps
    values[F.SCENARIO_ID_KEY] = scenario_id(seed, index).encode()
    return values


def generate(seed: int, index: int, kind: str | None = None) -> bytes:
    """One serialized tf.Example scenario; a pure function of (seed, index, kind)."""
    return serialize(record_values(build_scene(seed, index, kind), seed, index))


def generate_many(seed: int, indices: Iterable[int]):
    for i in indices:
        yield generate(seed, i)


VALIDATION_OFFSET = 1_000_000_000  # generator indices of the validation split start here


SPLIT_STARTS = {"train": 0, "validation": VALIDATION_OFFSET, "dev": 2 * VALIDATION_OFFSET}


def split_indices(split: str, count: int, first: int = 0) -> range:
    """Generator indices of a split: train 0.., validation VALIDATION_OFFSET..,
    dev 2 * VALIDATION_OFFSET.. (disjoint).  dev is for choosing levers and
    hyperparameters, so that validation only reports.  `first` skips that many of the
    split's scenarios (a second range of dev scenarios to confirm a lever chosen on the
    first)."""
    if split not in SPLIT_STARTS:
        raise ValueError(f"split must be one of {', '.join(SPLIT_STARTS)}, got {split!r}")
    if first < 0:
        raise ValueError(f"first must be >= 0 (scenarios of the split to skip), got {first}")
    if first + count > VALIDATION_OFFSET:
        raise ValueError(f"at most {VALIDATION_OFFSET} scenarios per split, got {first} + {count}")
    start = SPLIT_STARTS[split] + first
    return range(start, start + count)


def _write_shard(path: str, seed: int, indices: list) -> str:
    """One shard file of write_split (module level: worker processes pickle it by name)."""
    from pidt.womd.tfrecord import frame

    with open(path, "wb") as f:
        for i in indices:
            f.write(frame(generate(seed, i)))
    return path


def write_split(out_dir, split: str, count: int, per_file: int, seed: int,
                progress=None, workers: int = 1, first: int = 0) -> list:
    """Writes `count` scenarios of `split` as `<split>-00000-of-0000N.tfrecord` shards
    of `per_file` records into out_dir; returns the file paths.  `progress` (e.g. a
    tqdm bar) gets .update(n) per shard of n scenarios.  workers > 1: shards are
    written side by side in that many processes (pidt.parallel); every shard is a
    pure function of (seed, its indices), so the files are the same bytes.  `first`:
    the split's scenarios from that one on (split_indices)."""
    if per_file < 1:
        raise ValueError(f"scenarios_per_file must be >= 1, got {per_file}")
    indices = list(split_indices(split, count, first))
    shards = [indices[i:i + per_file] for i in range(0, len(indices), per_file)]
    jobs = [(os.path.join(os.fspath(out_dir), f"{split}-{k:05d}-of-{len(shards):05d}.tfrecord"), seed, shard)
            for k, shard in enumerate(shards)]
    on_result = None if progress is None else (lambda job, _: progress.update(len(job[2])))
    return parallel.run_parallel(_write_shard, jobs, workers, on_result=on_result)
