"""Streams WOMD tf.Example TFRecords into `pidt.datatypes.Scenario` arrays.

Conventions follow Waymax's loader (see docs/sim.md): 128 object rows, 91 steps
(10 past, 1 current, 80 future), yaw wrapped to [-pi, pi), box sizes replaced by
their mean over the object's valid steps (-1 if never valid), speed and
velocity heading recomputed from velocity, unknown type codes mapped to "other".
"""

from __future__ import annotations

import dataclasses
import glob
import os
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np
from tensorflow_datasets.proto import tf_example_pb2

from pidt import datatypes as dt
from pidt.errors import PidtError
from pidt.womd import features as F
from pidt.womd.tfrecord import RecordError, scan_records


class ScenarioFormatError(PidtError, ValueError):
    """A record parsed as tf.Example but does not match the WOMD spec."""

    def __init__(self, source: str, index: int, key: str, reason: str):
        self.source, self.index, self.key, self.reason = source, index, key, reason
        super().__init__(f"{source}: record {index}: key '{key}': {reason}")


@dataclasses.dataclass(frozen=True)
class ParsedScenario:
    scenario_id: str
    source: str  # file path
    index: int  # record index in the file
    scenario: dt.Scenario  # numpy arrays


@dataclasses.dataclass
class SkipReport:
    """What `on_error="skip"` left out, so a caller can report it."""

    skipped: list = dataclasses.field(default_factory=list)  # [(source, index, reason)]

    @property
    def count(self) -> int:
        return len(self.skipped)


def expand_paths(patterns: str | os.PathLike | Iterable[str | os.PathLike]) -> list[str]:
    """Files for paths or globs, sorted within each pattern; a pattern matching
    nothing is an error (a typo in params.yaml should not read zero files)."""
    if isinstance(patterns, (str, os.PathLike)):
        patterns = [patterns]
    files: list[str] = []
    for pattern in patterns:
        pattern = os.fspath(pattern)
        matches = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else (
            [pattern] if os.path.exists(pattern) else []
        )
        if not matches:
            raise FileNotFoundError(f"no WOMD files match '{pattern}'")
        files.extend(matches)
    return files


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class _Fields:
    """Checked access to the features of one record."""

    def __init__(self, example, source: str, index: int):
        self._features = example.features.feature
        self.source, self.index = source, index

    def error(self, key: str, reason: str) -> ScenarioFormatError:
        return ScenarioFormatError(self.source, self.index, key, reason)

    def get(self, feature: F.Feature, num_points: int) -> np.ndarray:
        if feature.key not in self._features:
            raise self.error(feature.key, "missing")
        value = self._features[feature.key]
        kind = value.WhichOneof("kind")
        if kind != feature.kind:
            raise self.error(feature.key, f"stored as {kind}, expected {feature.kind}")
        values = getattr(value, kind).value
        expected = feature.length(num_points)
        if len(values) != expected:
            raise self.error(feature.key, f"has {len(values)} values, expected {expected}")
        dtype = np.float32 if kind == "float_list" else np.int64
        return np.asarray(values, dtype=dtype)


def _roadgraph_point_count(fields: _Fields) -> int:
    key = "roadgraph_samples/valid"
    if key not in fields._features:
        raise fields.error(key, "missing")
    kind = fields._features[key].WhichOneof("kind")
    return len(getattr(fields._features[key], kind).value) if kind else 0


def _pad_or_trim(a: np.ndarray, size: int, fill) -> np.ndarray:
    if a.shape[0] >= size:
        return a[:size]
    pad = np.full((size - a.shape[0],) + a.shape[1:], fill, dtype=a.dtype)
    return np.concatenate([a, pad], axis=0)


def _mean_over_valid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    count = valid.sum(axis=-1, keepdims=True)
    total = np.where(valid, values, 0.0).sum(axis=-1, keepdims=True, dtype=np.float64)
    mean = np.where(count > 0, total / np.maximum(count, 1), -1.0).astype(np.float32)
    return np.broadcast_to(mean, values.shape).copy()


def _check_finite(fields: _Fields, values: np.ndarray, valid: np.ndarray, name: str) -> None:
    """A NaN or inf where the record says the object is valid would poison
    every rollout and loss that touches it; name the key, object and step."""
    bad = valid & ~np.isfinite(values)
    if not bad.any():
        return
    obj, step = (int(i) for i in np.argwhere(bad)[0])
    start = 0
    for period, steps in F.PERIODS:
        if step < start + steps:
            break
        start += steps
    raise fields.error(f"state/{period}/{name}",
                       f"non-finite value {values[obj, step]} for object {obj} at step {step - start}, "
                       "which is marked valid")


def parse_example(
    payload: bytes,
    source: str = "<bytes>",
    index: int = 0,
    max_num_rg_points: int | None = None,
    keep: Callable[[str], bool] | None = None,
) -> ParsedScenario | None:
    """Parses one serialized tf.Example into a Scenario.

    max_num_rg_points: pad (invalid, -1) or trim the roadgraph to this many
    points; None keeps the record's own count.
    keep: if given, called with the scenario id before the arrays are decoded;
    False returns None (a subset filter then skips most of the parsing work).
    """
    example = tf_example_pb2.Example()
    try:
        example.ParseFromString(payload)
    except Exception as e:  # protobuf raises its own DecodeError
        raise ScenarioFormatError(source, index, "<record>", f"not a tf.Example ({e})") from e
    id_feature = example.features.feature.get(F.SCENARIO_ID_KEY)
    if id_feature is not None and id_feature.bytes_list.value:
        scenario_id = id_feature.bytes_list.value[0].decode("utf-8", "replace")
    else:
        scenario_id = f"{os.path.splitext(os.path.basename(source))[0]}_{index}"
    if keep is not None and not keep(scenario_id):
        return None
    fields = _Fields(example, source, index)
    spec = {f.key: f for f in F.feature_spec()}
    n = _roadgraph_point_count(fields)

    def get(key):
        return fields.get(spec[key], n)

    def state(name, dtype=np.float32):
        parts = [
            get(f"state/{period}/{name}").reshape(F.NUM_OBJECTS, steps)
            for period, steps in F.PERIODS
        ]
        return np.concatenate(parts, axis=1).astype(dtype)

    def lights(name, dtype):
        parts = [
            get(f"traffic_light_state/{period}/{name}").reshape(steps, F.NUM_TRAFFIC_LIGHTS)
            for period, steps in F.PERIODS
        ]
        return np.concatenate(parts, axis=0).T.astype(dtype)  # [L, T]

    valid = state("valid", np.int64) == 1
    used = {}
    for name in ("x", "y", "z", "velocity_x", "velocity_y", "bbox_yaw", "length", "width", "height"):
        used[name] = state(name)
        _check_finite(fields, used[name], valid, name)
    sizes = {k: _mean_over_valid(used[k], valid) for k in ("length", "width", "height")}
    log = dt.Trajectory(
        x=used["x"], y=used["y"], z=used["z"],
        vel_x=used["velocity_x"], vel_y=used["velocity_y"],
        yaw=wrap_angle(used["bbox_yaw"]).astype(np.float32),
        length=sizes["length"], width=sizes["width"], height=sizes["height"],
        valid=valid,
        timestamp_micros=state("timestamp_micros", np.int64).astype(np.int32),
    )

    types = get("state/type").astype(np.int32)
    types = np.where((types >= dt.OBJECT_UNSET) & (types <= dt.OBJECT_OTHER), types,
                     dt.OBJECT_OTHER).astype(np.int32)
    ttp = get("state/tracks_to_predict")
    meta = dt.ObjectMetadata(
        ids=get("state/id").astype(np.int32),
        object_types=types,
        is_sdc=get("state/is_sdc") == 1,
        is_modeled=ttp == 1,
        is_valid=ttp != -1,
        objects_of_interest=get("state/objects_of_interest") == 1,
    )

    xyz = get("roadgraph_samples/xyz").reshape(n, 3)
    direction = get("roadgraph_samples/dir").reshape(n, 3)
    rg_types = get("roadgraph_samples/type").astype(np.int32)
    rg_types = np.where((rg_types >= 0) & (rg_types <= dt.RG_MAX_KNOWN_TYPE), rg_types,
                        dt.RG_UNKNOWN).astype(np.int32)
    rg_ids = get("roadgraph_samples/id").astype(np.int32)
    rg_valid = get("roadgraph_samples/valid") == 1
    for key, values in (("roadgraph_samples/xyz", xyz), ("roadgraph_samples/dir", direction)):
        bad = rg_valid & ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise fields.error(key, f"non-finite value at point {int(np.argmax(bad))}, which is marked valid")
    size = n if max_num_rg_points is None else max_num_rg_points
    xyz = _pad_or_trim(xyz, size, -1.0)
    direction = _pad_or_trim(direction, size, -1.0)
    roadgraph = dt.RoadgraphPoints(
        x=xyz[:, 0].copy(), y=xyz[:, 1].copy(), z=xyz[:, 2].copy(),
        dir_x=direction[:, 0].copy(), dir_y=direction[:, 1].copy(), dir_z=direction[:, 2].copy(),
        types=_pad_or_trim(rg_types, size, -1),
        ids=_pad_or_trim(rg_ids, size, -1),
        valid=_pad_or_trim(rg_valid, size, False),
    )

    traffic = dt.TrafficLights(
        x=lights("x", np.float32), y=lights("y", np.float32), z=lights("z", np.float32),
        state=lights("state", np.int32), lane_ids=lights("id", np.int32),
        valid=lights("valid", np.int64) == 1,
    )

    return ParsedScenario(
        scenario_id=scenario_id, source=source, index=index,
        scenario=dt.Scenario(log_trajectory=log, object_metadata=meta,
                             roadgraph_points=roadgraph, log_traffic_light=traffic,
                             sdc_paths=_paths(fields)),
    )


def _paths(fields: _Fields) -> dt.Paths | None:
    """The record's `path_samples/*` as Paths [P, K], or None when it has none.

    P is the length of path_samples/on_route and K follows from the other
    keys, so any P x K reads (Waymax's spec: 45 x 800); a record with some
    path keys but not all is an error naming the missing one."""
    present = [k for k in F.PATH_KEYS if k in fields._features]
    if not present:
        return None
    if len(present) < len(F.PATH_KEYS):
        missing = next(k for k in F.PATH_KEYS if k not in present)
        raise fields.error(missing, f"missing (the record has {', '.join(present)})")
    raw = {}
    for key, (kind, _) in F.PATH_KEYS.items():
        value = fields._features[key]
        got = value.WhichOneof("kind")
        if got != kind:
            raise fields.error(key, f"stored as {got}, expected {kind}")
        raw[key] = np.asarray(getattr(value, kind).value, np.float32 if kind == "float_list" else np.int64)
    num_paths = raw["path_samples/on_route"].shape[0]
    if num_paths == 0:
        raise fields.error("path_samples/on_route", "has no values (no paths)")
    total = raw["path_samples/valid"].shape[0]
    if total % num_paths:
        raise fields.error("path_samples/valid", f"has {total} values, not a multiple of {num_paths} paths")
    points = total // num_paths
    for key, (_, per_point) in F.PATH_KEYS.items():
        expected = num_paths * points * per_point if per_point else num_paths
        if raw[key].shape[0] != expected:
            raise fields.error(key, f"has {raw[key].shape[0]} values, expected {expected} "
                                    f"({num_paths} paths x {points} points)")
    xyz = raw["path_samples/xyz"].reshape(num_paths, points, 3)
    return dt.Paths(
        x=xyz[..., 0].copy(), y=xyz[..., 1].copy(), z=xyz[..., 2].copy(),
        ids=raw["path_samples/id"].reshape(num_paths, points).astype(np.int32),
        valid=raw["path_samples/valid"].reshape(num_paths, points) == 1,
        arc_length=raw["path_samples/arc_length"].reshape(num_paths, points),
        on_route=(raw["path_samples/on_route"] == 1).reshape(num_paths, 1),
    )


def read_scenarios(
    patterns: str | os.PathLike | Iterable[str | os.PathLike],
    max_num_rg_points: int | None = None,
    on_error: str = "raise",
    report: SkipReport | None = None,
) -> Iterator[ParsedScenario]:
    """Streams every scenario of the files matching `patterns`, in order.

    on_error="raise" stops at the first bad record with an error naming the
    file, record and key; "skip" records it in `report` and goes on.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    for path in expand_paths(patterns):
        for index, payload, error in scan_records(path):
            try:
                if error is not None:
                    raise error
                yield parse_example(payload, path, index, max_num_rg_points)
            except (RecordError, ScenarioFormatError) as e:
                if on_error == "raise":
                    raise
                if report is not None:
                    report.skipped.append((path, index, str(e)))


def empty_paths(num_paths: int = 1, num_points: int = 1) -> dt.Paths:
    """Paths with no valid point: what a scenario without route paths gets
    when it shares a batch with scenarios that have them."""
    f = np.full((num_paths, num_points), -1.0, np.float32)
    return dt.Paths(x=f, y=f.copy(), z=f.copy(), ids=np.full((num_paths, num_points), -1, np.int32),
                    valid=np.zeros((num_paths, num_points), bool), arc_length=f.copy(),
                    on_route=np.zeros((num_paths, 1), bool))


def _pad_paths(p: dt.Paths | None, num_paths: int, num_points: int) -> dt.Paths:
    if p is None:
        return empty_paths(num_paths, num_points)
    if (p.num_paths, p.num_points) == (num_paths, num_points):
        return p
    out = empty_paths(num_paths, num_points)

    def put(dst, src):  # src [k, n] into the top-left corner of dst
        dst = dst.copy()
        dst[:src.shape[0], :src.shape[1]] = src
        return dst

    return dt.Paths(x=put(out.x, p.x), y=put(out.y, p.y), z=put(out.z, p.z), ids=put(out.ids, p.ids),
                    valid=put(out.valid, p.valid), arc_length=put(out.arc_length, p.arc_length),
                    on_route=put(out.on_route, p.on_route))


def stack_scenarios(scenarios: Sequence[dt.Scenario]) -> dt.Scenario:
    """Stacks scenarios (same roadgraph size) into one batched Scenario.

    Route paths: when some scenarios have them, every scenario's are padded
    (invalid points) to the batch's largest P x K, and scenarios without get
    paths with no valid point; when none has them, sdc_paths stays None."""
    import jax

    paths = [s.sdc_paths for s in scenarios]
    if any(p is not None for p in paths) and not all(
            p is not None and (p.num_paths, p.num_points) == (paths[0].num_paths, paths[0].num_points)
            for p in paths):
        num_paths = max(p.num_paths for p in paths if p is not None)
        num_points = max(p.num_points for p in paths if p is not None)
        scenarios = [s.replace(sdc_paths=_pad_paths(p, num_paths, num_points)) for s, p in zip(scenarios, paths)]
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *scenarios)
