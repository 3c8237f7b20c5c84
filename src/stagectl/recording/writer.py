"""Write a run to MCAP: per-tick state, events, resolved config, software version.

Encoding is done in blocks (see schema.py) and the file is flushed every
``flush_every_s`` of run time, which closes a chunk: a process killed mid-run
loses at most that much, and the reader recovers everything before the cut.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer

from stagectl import __version__
from stagectl.recording.schema import (
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    STATE_SCHEMA_NAME,
    STATE_TOPIC,
    encode_states,
    event_schema_bytes,
    state_descriptor_set,
)


class RunWriter:
    """One MCAP file per run. Use as a context manager; ``close`` is idempotent."""

    def __init__(
        self,
        path: str | Path,
        config: dict[str, Any],
        *,
        chunk_size: int = 1 << 20,
        flush_every_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"stagectl/{__version__}")
        state_schema = self._writer.register_schema(
            STATE_SCHEMA_NAME, "protobuf", state_descriptor_set()
        )
        event_schema = self._writer.register_schema(
            EVENT_SCHEMA_NAME, "jsonschema", event_schema_bytes()
        )
        self._state = self._writer.register_channel(STATE_TOPIC, "protobuf", state_schema)
        self._events = self._writer.register_channel(EVENT_TOPIC, "json", event_schema)
        self._extra: dict[str, int] = {}
        self._sequence = 0
        self._flush_every_ns = int(flush_every_s * 1e9)
        self._next_flush_ns = self._flush_every_ns
        self._closed = False
        self._writer.add_metadata("software", {"name": "stagectl", "version": __version__})
        self._writer.add_metadata("config", {"json": json.dumps(config, sort_keys=True)})

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def write_states(self, columns: np.ndarray, log_time_ns: np.ndarray) -> None:
        """Append a block of ticks: rows of ``columns`` in STATE_FIELDS order."""
        encoded = encode_states(columns).tobytes()
        size = len(encoded) // max(1, columns.shape[0])
        add = self._writer.add_message
        channel = self._state
        seq = self._sequence
        times = log_time_ns.tolist()
        for i, t in enumerate(times):
            add(channel, t, encoded[i * size : (i + 1) * size], t, seq + i)
        self._sequence = seq + len(times)
        if times and times[-1] >= self._next_flush_ns:
            self._writer.flush()  # type: ignore[no-untyped-call]
            self._next_flush_ns = times[-1] + self._flush_every_ns

    def flush(self) -> None:
        """Close the current chunk and push it to the file (bounds the loss on a kill)."""
        self._writer.flush()  # type: ignore[no-untyped-call]
        self._stream.flush()

    def write_event(
        self,
        log_time_ns: int,
        kind: str,
        name: str,
        *,
        source: str = "run",
        detail: dict[str, Any] | None = None,
        t_s: float | None = None,
    ) -> None:
        """An event; ``t_s`` is run time (defaults to the log time, as in headless runs)."""
        body = {
            "t_s": log_time_ns / 1e9 if t_s is None else t_s,
            "kind": kind,
            "name": name,
            "source": source,
            "detail": detail or {},
        }
        data = json.dumps(body, allow_nan=False, default=str).encode()
        self._writer.add_message(self._events, log_time_ns, data, log_time_ns)

    def write_json(self, topic: str, log_time_ns: int, body: dict[str, Any]) -> None:
        """A message on a further JSON topic (loop statistics and the like)."""
        if topic not in self._extra:
            schema = self._writer.register_schema(
                topic.strip("/").replace("/", "."), "jsonschema", b'{"type": "object"}'
            )
            self._extra[topic] = self._writer.register_channel(topic, "json", schema)
        data = json.dumps(body, default=str).encode()
        self._writer.add_message(self._extra[topic], log_time_ns, data, log_time_ns)

    def write_metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        finally:
            self._stream.close()
