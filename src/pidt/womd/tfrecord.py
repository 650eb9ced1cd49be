"""TFRecord framing with CRC checks, without TensorFlow.

A record is: uint64 little-endian payload length, uint32 masked CRC-32C of
those 8 bytes, the payload, uint32 masked CRC-32C of the payload.
"""

from __future__ import annotations

import os
import struct
from typing import Iterator

import google_crc32c

from pidt.errors import PidtError

_MASK_DELTA = 0xA282EAD8


class RecordError(PidtError, ValueError):
    """A TFRecord file is corrupt or truncated; names the file and record."""

    def __init__(self, path: str | os.PathLike, index: int, reason: str):
        self.path = str(path)
        self.index = index
        self.reason = reason
        super().__init__(f"{self.path}: record {index}: {reason}")


def masked_crc32c(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def frame(payload: bytes) -> bytes:
    """One framed record (used by the scenario writer and by tests)."""
    header = struct.pack("<Q", len(payload))
    return (
        header
        + struct.pack("<I", masked_crc32c(header))
        + payload
        + struct.pack("<I", masked_crc32c(payload))
    )


def write_records(path: str | os.PathLike, payloads) -> None:
    from pidt.io import errors_name

    with errors_name(path), open(path, "wb") as f:
        for p in payloads:
            f.write(frame(p))


def scan_records(path: str | os.PathLike, verify: bool = True):
    """Yields (index, payload, error) for each record of a TFRecord file.

    `error` is None for a good record.  A payload CRC mismatch spoils only that
    record, so scanning goes on; a bad header or a truncated file makes the
    rest unreadable, so the error is yielded last.
    """
    with open(path, "rb") as f:
        index = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                yield index, None, RecordError(
                    path, index, f"truncated header ({len(header)} of 12 bytes)"
                )
                return
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if verify and masked_crc32c(header[:8]) != length_crc:
                yield index, None, RecordError(path, index, "length CRC mismatch (corrupt header)")
                return
            payload = f.read(length)
            if len(payload) < length:
                yield index, None, RecordError(
                    path, index, f"truncated payload ({len(payload)} of {length} bytes)"
                )
                return
            footer = f.read(4)
            if len(footer) < 4:
                yield index, None, RecordError(path, index, "truncated payload CRC")
                return
            if verify and masked_crc32c(payload) != struct.unpack("<I", footer)[0]:
                yield index, None, RecordError(path, index, "payload CRC mismatch (corrupt data)")
            else:
                yield index, payload, None
            index += 1


def iter_records(path: str | os.PathLike, verify: bool = True) -> Iterator[bytes]:
    """Yields the payloads of a TFRecord file; raises RecordError on the first bad one."""
    for _, payload, error in scan_records(path, verify):
        if error is not None:
            raise error
        yield payload
