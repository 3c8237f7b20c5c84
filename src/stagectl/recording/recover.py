"""`stagectl recover`: rebuild a valid MCAP from everything intact in a cut or
damaged one.

The input is scanned as every reader scans it (scan.py): each chunk is checked
against its CRC, a damaged one is dropped and named, and the scan goes on past
it, so every intact chunk before and after the damage is kept. Intact chunks
are copied record for record into a fresh file with a new index and summary;
schemas, channels and metadata are written again with their ids.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from stagectl import __version__
from stagectl.recording.mcap_records import Channel, Schema
from stagectl.recording.mcap_writer import McapWriter
from stagectl.recording.reader import missing_stretches
from stagectl.recording.scan import ChunkMessages, RecordingError, Verdict, scan
from stagectl.recording.schema import STATE_TOPIC


class Recovered(NamedTuple):
    messages: int
    state_messages: int
    last_time_s: float  # log time of the last message, relative to the first
    dropped: str | None  # what the input lacked or lost, in one line (None: it was intact)


class _Copy:
    def __init__(self, writer: McapWriter) -> None:
        self.writer = writer
        self.schemas: set[int] = set()
        self.channels: dict[int, Channel] = {}
        self.messages = 0
        self.states = 0
        self.first: int | None = None
        self.last = 0
        self.spans: list[tuple[int, int, int]] = []  # file offset, first and last log time

    def on_schema(self, schema: Schema) -> None:
        if schema.id not in self.schemas:
            self.schemas.add(schema.id)
            self.writer.schema(schema.name, schema.encoding, schema.data, schema_id=schema.id)

    def on_channel(self, channel: Channel) -> None:
        if channel.id not in self.channels:
            self.channels[channel.id] = channel
            self.writer.channel(
                channel.topic,
                channel.message_encoding,
                channel.schema_id,
                channel.metadata,
                channel_id=channel.id,
            )

    def on_metadata(self, name: str, values: dict[str, str]) -> None:
        self.writer.metadata(name, values)

    def on_chunk(self, messages: ChunkMessages) -> None:
        known = {c: v for c, v in messages.by_channel.items() if c in self.channels}
        if not known:
            return
        index = {cid: (times, offsets) for cid, (times, offsets, _) in known.items()}
        start = min(int(t.min()) for t, _ in index.values())
        end = max(int(t.max()) for t, _ in index.values())
        if len(known) == len(messages.by_channel):
            self.writer.raw_records(messages.data, index, start, end)
        else:  # drop messages of channels never defined: no reader could decode them
            for cid in known:
                for t, blob in zip(known[cid][0].tolist(), messages.payloads(cid), strict=True):
                    self.writer.message(cid, t, blob)
        self.writer.flush_chunk()
        for cid, (times, _) in index.items():
            self.messages += times.shape[0]
            if self.channels[cid].topic == STATE_TOPIC:
                self.states += times.shape[0]
        self.first = start if self.first is None else min(self.first, start)
        self.last = max(self.last, end)
        self.spans.append((messages.offset, start, end))

    def lost(self, verdict: Verdict) -> str | None:
        """The verdict's problem, and each damaged chunk as the stretch of log time
        (from the first message kept) that went with it, as the reader names it."""
        found = verdict.problem()
        if found is None or not verdict.damage:
            return found
        origin = self.first or 0
        spans = [(o, (a - origin) / 1e9, (b - origin) / 1e9) for o, a, b in self.spans]
        return f"{found}; missing: " + "; ".join(missing_stretches(verdict, spans))


def recover(source: str | Path, target: str | Path) -> Recovered:
    src, dst = Path(source), Path(target)
    if src.resolve() == dst.resolve():
        raise RecordingError("recover needs a different output file (the input is kept)")
    try:
        out = open(dst, "wb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RecordingError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    with out:
        writer = McapWriter(out, library=f"stagectl-recover/{__version__}")
        copy = _Copy(writer)
        try:
            verdict = scan(src, copy)
        except RecordingError:
            out.close()
            dst.unlink(missing_ok=True)
            raise
        dropped = copy.lost(verdict)
        if dropped is not None:  # the new file is intact; what it lacks stays on record
            writer.metadata("recovery", {"source": src.name, "dropped": dropped})
        writer.finish()
    span = 0.0 if copy.first is None else (copy.last - copy.first) / 1e9
    return Recovered(copy.messages, copy.states, span, dropped)
