"""Read a stagectl MCAP back, complete or cut.

The reader streams records from the start of the file rather than seeking to
the summary at its end, so a file cut by a crash or a full disk still yields
every chunk that was completely written. What stopped the read is reported,
never raised, unless nothing at all could be read.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from stagectl.recording.schema import (
    EVENT_TOPIC,
    STATE_FIELDS,
    STATE_KEYS,
    STATE_MESSAGE_SIZE,
    STATE_NAMES,
    STATE_TOPIC,
    STATE_WIRE_DTYPE,
)


class RecordingError(Exception):
    """The file is not a readable stagectl recording."""


class RunLog(NamedTuple):
    path: Path
    states: dict[str, np.ndarray]  # one column per STATE field
    log_time_ns: np.ndarray
    events: list[dict[str, Any]]
    metadata: dict[str, dict[str, str]]
    topics: dict[str, list[dict[str, Any]]]  # further JSON topics
    complete: bool  # the footer was reached
    problem: str | None  # why reading stopped early, if it did

    @property
    def config(self) -> dict[str, Any]:
        raw = self.metadata.get("config", {}).get("json")
        return {} if raw is None else dict(json.loads(raw))


def _decode_fast(blobs: list[bytes]) -> dict[str, np.ndarray] | None:
    if any(len(b) != STATE_MESSAGE_SIZE for b in blobs):
        return None
    block = np.frombuffer(b"".join(blobs), dtype=STATE_WIRE_DTYPE)
    for f in STATE_FIELDS:
        key = np.frombuffer(STATE_KEYS[f.name], dtype=np.uint8)
        found = np.ascontiguousarray(block[f"k_{f.name}"]).view(np.uint8).reshape(-1, key.size)
        if not np.array_equal(found, np.broadcast_to(key, found.shape)):
            return None
    return {f.name: block[f.name].astype(np.float64) for f in STATE_FIELDS}


def _decode_slow(blobs: list[bytes], schema: Schema | None) -> dict[str, np.ndarray]:
    """Any valid protobuf encoding of the State schema (for files not written by us)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    if schema is None:
        raise RecordingError("state messages without a schema")
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    cols: dict[str, list[float]] = {name: [] for name in STATE_NAMES}
    for blob in blobs:
        msg = cls.FromString(blob)
        for name in STATE_NAMES:
            cols[name].append(float(getattr(msg, name, float("nan"))))
    return {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}


def json_object(data: bytes) -> dict[str, Any] | None:
    """A JSON message's object, or None if it is not one (bad bytes, a list, a number)."""
    try:
        body = json.loads(data)
    except ValueError:
        return None
    return body if isinstance(body, dict) else None


def decode_states(blobs: list[bytes], schema: Schema | None) -> dict[str, np.ndarray]:
    """State messages into columns: one numpy call for ours, protobuf for anyone's."""
    fast = _decode_fast(blobs)
    return fast if fast is not None else _decode_slow(blobs, schema)


def read_run(path: str | Path) -> RunLog:
    """Read every complete record of ``path``; see RunLog.complete / .problem."""
    p = Path(path)
    try:
        stream = open(p, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RecordingError(f"{p}: cannot open: {exc.strerror or exc}") from None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    state_blobs: list[bytes] = []
    state_times: list[int] = []
    events: list[dict[str, Any]] = []
    topics: dict[str, list[dict[str, Any]]] = {}
    complete = False
    problem: str | None = None
    records = 0
    try:
        for record in StreamReader(stream).records:
            records += 1
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue
                if channel.topic == STATE_TOPIC:
                    state_blobs.append(record.data)
                    state_times.append(record.log_time)
                elif channel.message_encoding == "json":
                    body = json_object(record.data)
                    if body is None:
                        continue  # one bad message does not lose the rest
                    if channel.topic == EVENT_TOPIC:
                        events.append(body)
                    else:
                        topics.setdefault(channel.topic, []).append(body)
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Footer):
                complete = True
    except (McapError, EOFError, struct.error, zlib.error, ValueError, OSError) as exc:
        problem = f"{type(exc).__name__}: {exc}".strip().rstrip(":")
    except Exception as exc:  # noqa: BLE001 - a decompressor's own error types, among others
        problem = f"{type(exc).__name__}: {exc}"
    finally:
        stream.close()
    if records == 0:
        raise RecordingError(f"{p}: not an MCAP file ({problem or 'empty'})")
    if not complete and problem is None:
        problem = "file ends before its footer"
    state_schema = None
    for ch in channels.values():
        if ch.topic == STATE_TOPIC:
            state_schema = schemas.get(ch.schema_id)
    states = _decode_fast(state_blobs) if state_blobs else None
    if states is None:
        states = (
            _decode_slow(state_blobs, state_schema)
            if state_blobs
            else {name: np.zeros(0) for name in STATE_NAMES}
        )
    return RunLog(
        p,
        states,
        np.asarray(state_times, dtype=np.int64),
        events,
        metadata,
        topics,
        complete,
        problem,
    )
