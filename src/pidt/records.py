"""Binary record layout for arrays in array_record shards.

One record is one self-describing bundle of named numpy arrays plus a small
JSON header, so that shards need no schema file and a reader can check the
layout version before decoding anything.  Layout (all integers little-endian):

    bytes 0..7    magic  b"PIDTREC1"
    bytes 8..11   uint32 header length H
    next H bytes  header, UTF-8 JSON with sorted keys:
                  {"kind": str, "version": int, "meta": {...},
                   "arrays": [[name, dtype, shape], ...]}
    rest          each array's bytes, C order, little-endian, in header order

Encoding is deterministic (sorted JSON, fixed array order), so the same
arrays always give the same bytes — reruns of a stage produce byte-identical
shards.  `kind` and `version` name the payload (e.g. "scenario" v1, the
`pidt.womd` Scenario; "expert_episode" v1); readers reject other versions
with an error that names the shard and record.

Shards are read and written here (`iter_shard`, `ShardFile`), so that the
array_record library's RuntimeErrors (a checksum mismatch from a flipped
byte, a truncated file, a failed write) become ShardErrors naming the shard
and record.  Every stage writes its shards and DVC hashes them, so a corrupt
one is a damaged output, not bad data: it is an error whatever
data.on_error says, and `dvc repro` rewrites the modified output.
"""

from __future__ import annotations

import json
import struct as _struct
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from pidt.errors import PidtError

MAGIC = b"PIDTREC1"
# zstd level 1 keeps the shards ~5x smaller than raw (scenarios are mostly
# padding) at 1 ms per scenario (level 3: same size, 2.3 ms); group_size 1
# makes every record individually addressable for random access (grain).
ARRAY_RECORD_OPTIONS = "group_size:1,zstd:1"


class RecordLayoutError(PidtError, ValueError):
    """A record is not in the expected layout; the message names where."""


class ShardError(PidtError):
    """An array_record shard cannot be opened, read or written; names the shard (and record)."""


REWRITE_HINT = "the shard is damaged; `dvc repro` (or rerunning the stage that wrote it) rewrites it"


def error_reason(exc: Exception) -> str:
    # Riegeli's messages go on with "; at byte N; writing PATH; ...": the
    # first clause says what happened, the caller says where.
    return str(exc).split(";")[0].strip()


def open_reader(path):
    """(ArrayRecordReader, number of records) of a shard; ShardError if it cannot be opened."""
    from array_record.python.array_record_module import ArrayRecordReader

    try:
        reader = ArrayRecordReader(str(path))
        if not reader.ok():
            # Opening a truncated shard does not raise (and it reports 0
            # records); close() raises the reason.
            reader.close()
        return reader, reader.num_records()
    except RuntimeError as exc:  # truncated, or a corrupt footer
        raise ShardError(f"{path}: cannot open the shard: {error_reason(exc)} ({REWRITE_HINT})") from exc


def read_record(reader, path, index: int) -> bytes:
    try:
        return reader.read([index])[0]
    except RuntimeError as exc:  # checksum mismatch in the record's chunk
        raise ShardError(f"{path}: record {index}: {error_reason(exc)} ({REWRITE_HINT})") from exc


class ShardFile:
    """Writes records to one array_record shard (records.ARRAY_RECORD_OPTIONS);
    a failed write raises ShardError naming the shard."""

    def __init__(self, path):
        from array_record.python.array_record_module import ArrayRecordWriter

        self.path = path
        try:
            self._writer = ArrayRecordWriter(str(path), ARRAY_RECORD_OPTIONS)
        except RuntimeError as exc:
            raise ShardError(f"{path}: cannot create the shard: {error_reason(exc)}") from exc

    def write(self, payload: bytes) -> None:
        try:
            self._writer.write(payload)
        except RuntimeError as exc:  # e.g. "write() failed: File too large"
            raise ShardError(f"{self.path}: cannot write: {error_reason(exc)}") from exc

    def close(self) -> None:
        try:
            self._writer.close()
        except RuntimeError as exc:
            raise ShardError(f"{self.path}: cannot write: {error_reason(exc)}") from exc


def encode(kind: str, version: int, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None) -> bytes:
    spec, flat = [], []
    for name in arrays:
        a = np.asarray(arrays[name])
        if a.dtype == np.float64:
            raise TypeError(f"array {name!r}: float64 is not stored; cast to float32 first")
        a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        spec.append([name, a.dtype.str, list(a.shape)])
        flat.append(a.reshape(-1).view(np.uint8))
    header = json.dumps({"kind": kind, "version": version, "meta": dict(meta or {}), "arrays": spec},
                        sort_keys=True, separators=(",", ":")).encode("utf-8")
    # One copy of the array bytes into a preallocated buffer (not tobytes + join).
    out = np.empty(12 + len(header) + sum(f.size for f in flat), np.uint8)
    out[:8] = np.frombuffer(MAGIC, np.uint8)
    out[8:12] = np.frombuffer(_struct.pack("<I", len(header)), np.uint8)
    out[12:12 + len(header)] = np.frombuffer(header, np.uint8)
    offset = 12 + len(header)
    for f in flat:
        out[offset:offset + f.size] = f
        offset += f.size
    return out.tobytes()


def decode(data: bytes, kind: str, version: int, where: str = "record") -> tuple[dict[str, np.ndarray], dict]:
    """Returns (arrays, meta); `where` names the record in error messages."""
    if data[:8] != MAGIC:
        raise RecordLayoutError(f"{where}: not a pidt record (bad magic {data[:8]!r})")
    (hlen,) = _struct.unpack("<I", data[8:12])
    try:
        header = json.loads(data[12:12 + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordLayoutError(f"{where}: corrupt header: {exc}") from exc
    if header.get("kind") != kind or header.get("version") != version:
        raise RecordLayoutError(
            f"{where}: holds {header.get('kind')!r} v{header.get('version')}, expected {kind!r} v{version}"
            " (re-run the stage that wrote it)")
    arrays, offset = {}, 12 + hlen
    for name, dtype, shape in header["arrays"]:
        dt = np.dtype(dtype)
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        if offset + n > len(data):
            raise RecordLayoutError(f"{where}: array {name!r} runs past the end of the record")
        arrays[name] = np.frombuffer(data, dtype=dt, count=n // dt.itemsize, offset=offset).reshape(shape)
        offset += n
    if offset != len(data):
        raise RecordLayoutError(f"{where}: {len(data) - offset} trailing bytes")
    return arrays, header["meta"]


def iter_shard(path) -> Iterator[tuple[str, bytes]]:
    """(where, payload) for each record of an array_record shard, in order;
    `where` ("PATH: record i") is what decode errors name; a damaged
    shard raises ShardError."""
    reader, n = open_reader(path)
    try:
        for i in range(n):
            yield f"{path}: record {i}", read_record(reader, path, i)
    finally:
        reader.close()


def flatten_pytree(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """Flattens nested flax.struct dataclasses into {"a.b": array} in field order.
    An optional sub-dataclass that is None (e.g. a scenario without route
    paths) writes no arrays."""
    import dataclasses

    out: dict[str, np.ndarray] = {}
    for f in dataclasses.fields(tree):
        value = getattr(tree, f.name)
        key = f"{prefix}{f.name}"
        if value is None:
            continue
        if dataclasses.is_dataclass(value):
            out.update(flatten_pytree(value, key + "."))
        else:
            out[key] = np.asarray(value)
    return out


def _optional_dataclass(tp):
    """The dataclass X of an `X | None` hint, else None."""
    import dataclasses
    import typing

    args = typing.get_args(tp)
    if type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and dataclasses.is_dataclass(rest[0]):
            return rest[0]
    return None


def unflatten_pytree(cls: type, arrays: Mapping[str, np.ndarray], prefix: str = "", where: str = "record") -> Any:
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        optional = _optional_dataclass(tp)
        if optional is not None:  # absent from the record: None
            present = any(name.startswith(key + ".") for name in arrays)
            kwargs[f.name] = unflatten_pytree(optional, arrays, key + ".", where) if present else None
        elif dataclasses.is_dataclass(tp):
            kwargs[f.name] = unflatten_pytree(tp, arrays, key + ".", where)
        else:
            if key not in arrays:
                raise RecordLayoutError(f"{where}: array {key!r} is missing")
            kwargs[f.name] = arrays[key]
    return cls(**kwargs)
