"""Read a stagectl MCAP back: complete, cut, or damaged.

Everything goes through scan.py, which checks each chunk's CRC before its
contents are used: a damaged chunk is skipped and named, never decoded into
numbers, and the stretch of run time it held is reported as missing. A file
cut by a crash or a full disk yields every chunk that was completely written.

``complete`` means one thing: footer, summary and closing magic present and
intact, no damage, and the run's end event recorded. Every other case names
its ``problem``. A file that is MCAP but not a stagectl recording is refused
with one line saying so.
"""

from __future__ import annotations

import bisect
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from stagectl.recording.mcap_records import Channel, Schema
from stagectl.recording.scan import ChunkMessages, RecordingError, Verdict, scan
from stagectl.recording.schema import (
    EVENT_TOPIC,
    STATE_NAMES,
    STATE_SCHEMA_NAME,
    STATE_TOPIC,
    StateLayout,
    layout_of_schema,
)

__all__ = ["RecordingError", "RunLog", "decode_states", "json_object", "read_run"]


class RunLog(NamedTuple):
    path: Path
    states: dict[str, np.ndarray]  # one column per STATE field
    log_time_ns: np.ndarray  # Unix epoch ns
    events: list[dict[str, Any]]
    metadata: dict[str, dict[str, str]]
    topics: dict[str, list[dict[str, Any]]]  # further JSON topics
    complete: bool  # intact to its closing magic, with the run's end event
    problem: str | None  # what falls short, if anything does
    missing: list[str]  # the stretches of run time lost to damage, one line each

    @property
    def config(self) -> dict[str, Any]:
        raw = self.metadata.get("config", {}).get("json")
        return config_of(raw)


def config_of(raw: str | None) -> dict[str, Any]:
    """The config metadata's object ({} where it is missing or not a JSON object)."""
    if raw is None:
        return {}
    try:
        body = json.loads(raw)
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def json_object(data: bytes) -> dict[str, Any] | None:
    """A JSON message's object, or None if it is not one (bad bytes, a list, a number)."""
    try:
        body = json.loads(data)
    except ValueError:
        return None
    return body if isinstance(body, dict) else None


def _decode_slow(blobs: list[bytes], schema: Schema) -> dict[str, np.ndarray]:
    """Any valid protobuf encoding of a State schema (for files not written by us)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    try:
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
    except Exception as exc:  # noqa: BLE001 - protobuf's own error types vary by build
        raise RecordingError(f"its state messages do not decode ({type(exc).__name__})") from None
    return {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}


def decode_states(
    chunk: ChunkMessages, channel_id: int, schema: Schema, layout: StateLayout | None
) -> dict[str, np.ndarray]:
    """One chunk's state messages into columns: one numpy step for a fixed layout
    (ours, today's or an older one), protobuf for anyone else's."""
    fixed = chunk.fixed_payloads(channel_id)
    columns = layout.decode(fixed) if fixed is not None and layout is not None else None
    if columns is None:
        columns = _decode_slow(chunk.payloads(channel_id), schema)
    n = chunk.by_channel[channel_id][0].shape[0]
    return {name: columns.get(name, np.full(n, np.nan)) for name in STATE_NAMES}


class StagectlVisitor:
    """What every reader of a stagectl file keeps from the scan (scan.Visitor): its
    schemas, channels and metadata; and its state, decoded with the layout the
    file's own schema implies, found once per channel."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self._layouts: dict[int, StateLayout | None] = {}

    def on_schema(self, schema: Schema) -> None:
        self.schemas[schema.id] = schema

    def on_channel(self, channel: Channel) -> None:
        self.channels[channel.id] = channel

    def on_metadata(self, name: str, values: dict[str, str]) -> None:
        self.metadata[name] = values

    def json_bodies(self, messages: ChunkMessages, channel_id: int) -> Iterator[dict[str, Any]]:
        """The JSON objects a chunk holds on a channel; one bad message loses no other."""
        for blob in messages.payloads(channel_id):
            body = json_object(blob)
            if body is not None:
                yield body

    def states(self, messages: ChunkMessages, channel: Channel) -> dict[str, np.ndarray] | None:
        """A chunk's state columns, or None for another tool's state channel (which
        check_ours refuses once the scan is over)."""
        schema = self.schemas.get(channel.schema_id)
        if schema is None or foreign_state(channel, schema) is not None:
            return None
        if channel.id not in self._layouts:
            self._layouts[channel.id] = layout_of_schema(schema.data, schema.name)
        return decode_states(messages, channel.id, schema, self._layouts[channel.id])

    def check_ours(self, path: Path) -> None:
        check_ours(path, self.metadata, self.channels, self.schemas)


class _Collect(StagectlVisitor):
    """The scan's visitor: what read_run keeps."""

    def __init__(self) -> None:
        super().__init__()
        self.parts: list[dict[str, np.ndarray]] = []
        self.times: list[np.ndarray] = []
        self.events: list[dict[str, Any]] = []
        self.topics: dict[str, list[dict[str, Any]]] = {}
        self.spans: list[tuple[int, float, float]] = []  # file offset, first and last t_s

    def on_chunk(self, messages: ChunkMessages) -> None:
        for cid, (times, _, _) in messages.by_channel.items():
            channel = self.channels.get(cid)
            if channel is None:
                continue
            if channel.topic == STATE_TOPIC:
                part = self.states(messages, channel)
                if part is not None:
                    self._keep(messages.offset, part, times)
            elif channel.message_encoding == "json":
                kept = (
                    self.events
                    if channel.topic == EVENT_TOPIC
                    else self.topics.setdefault(channel.topic, [])
                )
                kept.extend(self.json_bodies(messages, cid))

    def _keep(self, offset: int, part: dict[str, np.ndarray], times: np.ndarray) -> None:
        self.parts.append(part)
        self.times.append(times)
        t = part["t_s"]
        if t.size:
            self.spans.append((offset, float(np.nanmin(t)), float(np.nanmax(t))))


def foreign_state(channel: Channel, schema: Schema | None) -> str | None:
    """Why a /stage/state channel is not stagectl's, or None if it is."""
    if channel.message_encoding != "protobuf" or schema is None:
        return f"its {STATE_TOPIC} messages are {channel.message_encoding}, not protobuf"
    if schema.name != STATE_SCHEMA_NAME:
        return f"its {STATE_TOPIC} messages are {schema.name!r}, not {STATE_SCHEMA_NAME}"
    return None


def check_ours(
    path: Path,
    metadata: dict[str, dict[str, str]],
    channels: dict[int, Channel],
    schemas: dict[int, Schema],
) -> None:
    """Raise the one-line verdict for an MCAP file that is not a stagectl recording:
    one without stagectl's metadata and state, or with another tool's state topic."""
    for channel in channels.values():
        if channel.topic == STATE_TOPIC:
            why = foreign_state(channel, schemas.get(channel.schema_id))
            if why is not None:
                raise RecordingError(f"{path}: not a stagectl recording: {why}")
    ours = metadata.get("software", {}).get("name") == "stagectl"
    if not ours and not any(c.topic == STATE_TOPIC for c in channels.values()):
        what = ", ".join(sorted({c.topic for c in channels.values()})) or "no channels"
        raise RecordingError(f"{path}: not a stagectl recording (no stagectl metadata; {what})")


def read_run(path: str | Path) -> RunLog:
    """Read every intact record of ``path``; see RunLog.complete / .problem / .missing."""
    p = Path(path)
    seen = _Collect()
    verdict = scan(p, seen)
    seen.check_ours(p)
    states = (
        {k: np.concatenate([part[k] for part in seen.parts]) for k in STATE_NAMES}
        if seen.parts
        else {name: np.zeros(0) for name in STATE_NAMES}
    )
    times = np.concatenate(seen.times) if seen.times else np.zeros(0, dtype=np.int64)
    order = np.argsort(times, kind="stable")
    if order.size and (np.diff(order) != 1).any():
        states = {k: v[order] for k, v in states.items()}
        times = times[order]
    seen.events.sort(key=_event_time)
    missing = missing_stretches(verdict, seen.spans)
    problem = problem_of(verdict, seen.metadata, seen.events, missing)
    return RunLog(
        p,
        states,
        times,
        seen.events,
        seen.metadata,
        seen.topics,
        problem is None,
        problem,
        missing,
    )


def recovery_note(metadata: dict[str, dict[str, str]]) -> list[str]:
    """What `recover` recorded the file it rebuilt this one from had lost."""
    found = metadata.get("recovery", {})
    if not found.get("dropped"):
        return []
    return [f"recovered from {found.get('source', 'another file')}, which had: {found['dropped']}"]


def _event_time(e: dict[str, Any]) -> float:
    t = e.get("t_s")
    return float(t) if isinstance(t, int | float) else 0.0


def problem_of(
    verdict: Verdict,
    metadata: dict[str, dict[str, str]],
    events: list[dict[str, Any]],
    missing: list[str],
) -> str | None:
    """Everything a file falls short in, one line; None only for a complete file."""
    parts: list[str] = []
    found = verdict.problem()
    if found is not None:
        parts.append(found)
    if missing:
        parts.append("missing: " + "; ".join(missing))
    parts.extend(recovery_note(metadata))
    if not any(e.get("kind") == "run" and e.get("name") == "end" for e in events):
        parts.append("no run end event")
    raw = metadata.get("config", {}).get("json")
    if raw is not None and not config_of(raw):
        parts.append("its config metadata is not a JSON object")
    return "; ".join(parts) or None


def missing_stretches(verdict: Verdict, spans: list[tuple[int, float, float]]) -> list[str]:
    """Each damaged place as the run time it took with it: from the last tick of the
    intact chunk before it in the file to the first tick of the one after."""
    out: list[str] = []
    offsets = [s[0] for s in spans]
    for d in verdict.damage:
        i = bisect.bisect_left(offsets, d.offset)
        before = spans[i - 1][2] if i > 0 else None
        after = spans[i][1] if i < len(spans) else None
        if before is not None and after is not None:
            span = f"t = {before:.3f}–{after:.3f} s"
        elif before is not None:
            span = f"after t = {before:.3f} s"
        elif after is not None:
            span = f"before t = {after:.3f} s"
        else:
            span = "all of the run"
        out.append(f"{span} (damaged chunk at byte {d.offset}: {d.reason})")
    return out
