"""Random access into a long recording without loading it: `stagectl replay`'s reader.

One pass over the file (streamed from the start, so a cut file works too)
notes where each chunk lies and what time it covers, and keeps only what is
small: the events, the loop statistics' scalars, and an overview of the
state at OVERVIEW_HZ. A window of full-rate state is then read on demand from
the few chunks that cover it, with a small cache, so an hour at 1 kHz
(3.6 M ticks, about 0.5 GB of State messages) replays in tens of MB.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections import OrderedDict
from io import BytesIO
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from stagectl.core.run_state import RunState
from stagectl.recording.reader import RecordingError, decode_states, json_object
from stagectl.recording.schema import EVENT_TOPIC, STATE_NAMES, STATE_TOPIC, STATS_TOPIC

OVERVIEW_HZ = 20.0
CACHED_CHUNKS = 64
_MESSAGE = 0x05
_CHANNEL = 0x04
_SCHEMA = 0x03
_MESSAGE_HEADER = 22  # channel id u16, sequence u32, log time u64, publish time u64


def run_state_name(code: float | None) -> str:
    """The supervisor state a State message's ``run_state`` holds, by name."""
    if code is None or not math.isfinite(code):
        return "—"
    try:
        return RunState(int(code)).name
    except ValueError:
        return f"state {int(code)}"


class ChunkRef(NamedTuple):
    first_t_s: float  # run time of its first state message
    last_t_s: float
    offset: int  # file offset of the chunk record's opcode
    length: int  # bytes of the whole record


class RunIndex:
    """What one pass learnt of a recording; :meth:`window` reads state on demand."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.chunks: list[ChunkRef] = []
        self.events: list[dict[str, Any]] = []
        self.stats: list[dict[str, Any]] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.complete = False
        self.problem: str | None = None
        self.ticks = 0
        self.first_t_s = 0.0
        self.last_t_s = 0.0
        self.overview: dict[str, np.ndarray] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._rate_hz: float | None = None

    # -- building ----------------------------------------------------------------
    @classmethod
    def build(cls, path: str | Path) -> RunIndex:
        index = cls(Path(path))
        try:
            stream = open(index.path, "rb")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from None
        parts: list[dict[str, np.ndarray]] = []
        records = 0
        try:
            reader = StreamReader(stream, emit_chunks=True)
            offset = 8  # after the magic
            for record in reader.records:
                end = stream.tell()
                records += 1
                if isinstance(record, Chunk):
                    part = index._take_chunk(record, offset, end - offset)
                    if part is not None:
                        parts.append(part)
                elif isinstance(record, Metadata):
                    index.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Schema):
                    index._schemas[record.id] = record
                elif isinstance(record, Channel):
                    index._channels[record.id] = record
                elif isinstance(record, Message):
                    index._take_message(record.channel_id, record.data)
                elif isinstance(record, Footer):
                    index.complete = True
                offset = end
        except (McapError, EOFError, struct.error, zlib.error, ValueError, OSError) as exc:
            index.problem = f"{type(exc).__name__}: {exc}".strip().rstrip(":")
        except Exception as exc:  # noqa: BLE001 - a decompressor's own error types
            index.problem = f"{type(exc).__name__}: {exc}"
        finally:
            stream.close()
        if records == 0:
            raise RecordingError(f"{path}: not an MCAP file ({index.problem or 'empty'})")
        if not index.complete and index.problem is None:
            index.problem = "file ends before its footer"
        index.overview = (
            {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            if parts
            else {name: np.zeros(0) for name in STATE_NAMES}
        )
        index.events.sort(key=lambda e: float(e.get("t_s", 0.0)))
        return index

    def _take_chunk(self, chunk: Chunk, offset: int, length: int) -> dict[str, np.ndarray] | None:
        columns = self._decode_chunk(chunk, collect=True)
        if columns is None:
            return None
        t = columns["t_s"]
        self.chunks.append(ChunkRef(float(t[0]), float(t[-1]), offset, length))
        if not self.ticks:
            self.first_t_s = float(t[0])
        self.last_t_s = float(t[-1])
        self.ticks += t.size
        size = t.size
        rate = self.rate_hz
        stride = max(1, round(rate / OVERVIEW_HZ)) if rate > 0 else 50
        first = (size - self.ticks) % stride  # one phase across chunks
        return {k: v[first::stride].copy() for k, v in columns.items()}

    def _decode_chunk(self, chunk: Chunk, *, collect: bool) -> dict[str, np.ndarray] | None:
        """The chunk's state columns; with ``collect``, keep its events and statistics."""
        stream, size = get_chunk_data_stream(chunk)
        data = stream.read(size)
        blobs: list[bytes] = []
        state_ids = {cid for cid, ch in self._channels.items() if ch.topic == STATE_TOPIC}
        pos = 0
        unpack = struct.unpack_from
        while pos + 9 <= size:
            opcode, length = unpack("<BQ", data, pos)
            body = pos + 9
            pos = body + length
            if pos > size:
                raise RecordingError("a chunk's record runs past its end")
            if opcode == _MESSAGE:
                (channel_id,) = unpack("<H", data, body)
                if channel_id in state_ids:
                    blobs.append(data[body + _MESSAGE_HEADER : pos])
                elif collect:
                    self._take_message(channel_id, data[body + _MESSAGE_HEADER : pos])
            elif opcode in (_CHANNEL, _SCHEMA):
                self._take_definition(opcode, data[body:pos])
                state_ids = {cid for cid, ch in self._channels.items() if ch.topic == STATE_TOPIC}
        if not blobs:
            return None
        return decode_states(blobs, self._state_schema())

    def _take_definition(self, opcode: int, body: bytes) -> None:
        stream = ReadDataStream(BytesIO(body))
        if opcode == _CHANNEL:
            channel = Channel.read(stream)
            self._channels[channel.id] = channel
        else:
            schema = Schema.read(stream)
            self._schemas[schema.id] = schema

    def _take_message(self, channel_id: int, data: bytes) -> None:
        channel = self._channels.get(channel_id)
        if channel is None or channel.message_encoding != "json":
            return
        body = json_object(data)
        if body is None:
            return  # one bad message does not lose the rest
        if channel.topic == EVENT_TOPIC:
            self.events.append(body)
        elif channel.topic == STATS_TOPIC:
            self.stats.append({k: v for k, v in body.items() if not isinstance(v, list)})

    def _state_schema(self) -> Schema | None:
        for ch in self._channels.values():
            if ch.topic == STATE_TOPIC:
                return self._schemas.get(ch.schema_id)
        return None

    # -- reading -------------------------------------------------------------------
    @property
    def config(self) -> dict[str, Any]:
        raw = self.metadata.get("config", {}).get("json")
        try:
            return {} if raw is None else dict(json.loads(raw))
        except ValueError:
            return {}

    @property
    def rate_hz(self) -> float:
        if "config" in self.metadata:
            if self._rate_hz is None:
                self._rate_hz = self._configured_rate()
            return self._rate_hz
        return 1000.0

    def _configured_rate(self) -> float:
        run = self.config.get("run", {})
        rate = run.get("rate_hz") if isinstance(run, dict) else None
        return float(rate) if isinstance(rate, int | float) and rate > 0 else 1000.0

    def window(self, from_s: float, to_s: float) -> dict[str, np.ndarray]:
        """Full-rate state with from_s ≤ t_s ≤ to_s, read from the chunks that hold it."""
        if not self.chunks:
            return {name: np.zeros(0) for name in STATE_NAMES}
        parts = [
            self._chunk(i)
            for i, c in enumerate(self.chunks)
            if c.last_t_s >= from_s and c.first_t_s <= to_s
        ]
        parts = [p for p in parts if p["t_s"].size]
        if not parts:
            return {name: np.zeros(0) for name in STATE_NAMES}
        joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        keep = (joined["t_s"] >= from_s) & (joined["t_s"] <= to_s)
        return {k: v[keep] for k, v in joined.items()}

    def _chunk(self, i: int) -> dict[str, np.ndarray]:
        cached = self._cache.get(i)
        if cached is not None:
            self._cache.move_to_end(i)
            return cached
        ref = self.chunks[i]
        with open(self.path, "rb") as f:
            f.seek(ref.offset)
            raw = f.read(ref.length)
        chunk = next(iter(StreamReader(BytesIO(raw), skip_magic=True, emit_chunks=True).records))
        if not isinstance(chunk, Chunk):
            raise RecordingError(f"{self.path}: the file changed since it was indexed")
        decoded = self._decode_chunk(chunk, collect=False)
        columns = decoded if decoded else {name: np.zeros(0) for name in STATE_NAMES}
        self._cache[i] = columns
        if len(self._cache) > CACHED_CHUNKS:
            self._cache.popitem(last=False)
        return columns
