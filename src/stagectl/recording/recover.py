"""`stagectl recover`: rewrite a cut MCAP into a valid one with everything that survived.

Streams the input's records from the start (the footer and summary of a cut
file are missing, so nothing can be looked up), and writes the schemas,
channels, messages and metadata it finds into a fresh, finished file.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import NamedTuple

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from stagectl import __version__
from stagectl.recording.reader import RecordingError
from stagectl.recording.schema import STATE_TOPIC


class Recovered(NamedTuple):
    messages: int
    state_messages: int
    last_time_s: float  # log time of the last message, relative to the first
    complete: bool
    problem: str | None


def recover(source: str | Path, target: str | Path) -> Recovered:
    src, dst = Path(source), Path(target)
    if src.resolve() == dst.resolve():
        raise RecordingError("recover needs a different output file (the input is kept)")
    try:
        stream = open(src, "rb")  # noqa: SIM115
    except OSError as exc:
        raise RecordingError(f"{src}: cannot open: {exc.strerror or exc}") from None
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    state_channels: set[int] = set()
    pending_channels: dict[int, Channel] = {}
    count = states = 0
    first = last = None
    complete = False
    problem: str | None = None
    records = 0
    with stream, open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"stagectl-recover/{__version__}")
        try:
            for record in StreamReader(stream).records:
                records += 1
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel):
                    pending_channels[record.id] = record
                elif isinstance(record, Message):
                    ch = record.channel_id
                    if ch not in channels and ch in pending_channels:
                        c = pending_channels[ch]
                        channels[ch] = writer.register_channel(
                            c.topic,
                            c.message_encoding,
                            schemas.get(c.schema_id, 0),
                            dict(c.metadata),
                        )
                        if c.topic == STATE_TOPIC:
                            state_channels.add(ch)
                    if ch not in channels:
                        continue
                    writer.add_message(
                        channels[ch],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    count += 1
                    states += ch in state_channels
                    first = record.log_time if first is None else min(first, record.log_time)
                    last = record.log_time if last is None else max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Footer):
                    complete = True
        except (McapError, EOFError, struct.error, zlib.error, ValueError, OSError) as exc:
            problem = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # noqa: BLE001 - decompressors' own errors
            problem = f"{type(exc).__name__}: {exc}"
        writer.finish()  # type: ignore[no-untyped-call]
    if records == 0:
        dst.unlink(missing_ok=True)
        raise RecordingError(f"{src}: not an MCAP file ({problem or 'empty'})")
    if not complete and problem is None:
        problem = "file ends before its footer"
    span = 0.0 if first is None or last is None else (last - first) / 1e9
    return Recovered(count, states, span, complete, problem)
