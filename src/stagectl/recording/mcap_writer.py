"""A small MCAP writer built for one message per control tick.

mcap's own Writer packs every message with a handful of Python calls; at
1 kHz that cost 8× the simulation it records. Here a block of same-size
messages becomes one numpy array of finished message records (header and
payload), and its message index one more. Everything else follows the spec
as mcap's Writer does, with every CRC filled in: each chunk's, the data
section's and the summary's, so a reader can tell damage from data.

The layout: magic, header, then schemas and channels and metadata as they are
registered, chunks each followed by its message indexes; at ``finish`` the
data end, a summary (schemas, channels, statistics, chunk and metadata
indexes, summary offsets), the footer and the magic again.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO

import numpy as np
import zstandard

from stagectl.recording.mcap_records import (
    MAGIC,
    MESSAGE_HEAD,
    Channel,
    Op,
    Schema,
    channel_body,
    message_dtype,
    record,
    schema_body,
    string,
    string_map,
)

_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


class McapWriter:
    """Writes to ``stream`` (binary, positioned at 0). Not thread-safe."""

    def __init__(self, stream: IO[bytes], *, library: str, zstd_level: int = 3) -> None:
        self._out = stream
        self._offset = 0
        self._crc = 0
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._counts: dict[int, int] = {}
        self._first_ns: int | None = None
        self._last_ns = 0
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._metadata_count = 0
        # the open chunk: record pieces, and per channel its (log times, offsets) pieces
        self._pieces: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[np.ndarray]] = {}
        self._chunk_first: int | None = None
        self._chunk_last = 0
        self._finished = False
        self._write(MAGIC)
        self._write(record(Op.HEADER, string("") + string(library)))

    # -- definitions ------------------------------------------------------------
    def schema(self, name: str, encoding: str, data: bytes, schema_id: int | None = None) -> int:
        sid = schema_id if schema_id is not None else len(self.schemas) + 1
        s = Schema(sid, name, encoding, data)
        self.schemas[sid] = s
        self._write(record(Op.SCHEMA, schema_body(s)))
        return sid

    def channel(
        self,
        topic: str,
        encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
        channel_id: int | None = None,
    ) -> int:
        cid = channel_id if channel_id is not None else len(self.channels) + 1
        c = Channel(cid, schema_id, topic, encoding, dict(metadata or {}))
        self.channels[cid] = c
        self._counts.setdefault(cid, 0)
        self._write(record(Op.CHANNEL, channel_body(c)))
        return cid

    def metadata(self, name: str, values: dict[str, str]) -> None:
        body = string(name) + string_map(values)
        offset = self._offset
        rec = record(Op.METADATA, body)
        self._write(rec)
        self._metadata_count += 1
        self._metadata_indexes.append(
            record(Op.METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + string(name))
        )

    # -- messages ---------------------------------------------------------------
    def messages(
        self, channel_id: int, log_time_ns: np.ndarray, payloads: np.ndarray, first_sequence: int
    ) -> None:
        """A block of messages on one channel: ``payloads`` is an (n, size) uint8 array
        (or n fixed-size structured records), ``log_time_ns`` their times."""
        n = int(log_time_ns.shape[0])
        if n == 0:
            return
        blob = np.ascontiguousarray(payloads).view(np.uint8).reshape(n, -1)
        size = blob.shape[1]
        block = np.empty(n, dtype=message_dtype(size))
        block["op"] = int(Op.MESSAGE)
        block["length"] = MESSAGE_HEAD + size
        block["channel"] = channel_id
        block["sequence"] = (first_sequence + np.arange(n)) & 0xFFFFFFFF
        block["log_time"] = log_time_ns
        block["publish_time"] = log_time_ns
        block["data"] = blob.view(f"V{size}").reshape(n)
        entries = np.empty(n, dtype=_INDEX_ENTRY)
        entries["log_time"] = log_time_ns
        entries["offset"] = self._size + np.arange(n, dtype=np.uint64) * block.itemsize
        self._add(
            channel_id, block.tobytes(), entries, int(log_time_ns.min()), int(log_time_ns.max())
        )

    def message(self, channel_id: int, log_time_ns: int, data: bytes, sequence: int = 0) -> None:
        head = struct.pack("<HIQQ", channel_id, sequence & 0xFFFFFFFF, log_time_ns, log_time_ns)
        entries = np.array([(log_time_ns, self._size)], dtype=_INDEX_ENTRY)
        self._add(channel_id, record(Op.MESSAGE, head + data), entries, log_time_ns, log_time_ns)

    def raw_records(
        self, data: bytes, index: dict[int, tuple[np.ndarray, np.ndarray]], start: int, end: int
    ) -> None:
        """Records copied whole from another file's chunk (recover), with their index:
        per channel, log times and offsets of its messages within ``data``."""
        base = self._size
        for cid, (times, offsets) in index.items():
            entries = np.empty(times.shape[0], dtype=_INDEX_ENTRY)
            entries["log_time"] = times
            entries["offset"] = offsets.astype(np.uint64) + base
            self._index.setdefault(cid, []).append(entries)
            self._counts[cid] = self._counts.get(cid, 0) + int(times.shape[0])
        self._pieces.append(data)
        self._size += len(data)
        self._span(start, end)

    def _add(self, cid: int, data: bytes, entries: np.ndarray, first: int, last: int) -> None:
        self._pieces.append(data)
        self._size += len(data)
        self._index.setdefault(cid, []).append(entries)
        self._counts[cid] = self._counts.get(cid, 0) + int(entries.shape[0])
        self._span(first, last)

    def _span(self, first: int, last: int) -> None:
        self._chunk_first = first if self._chunk_first is None else min(self._chunk_first, first)
        self._chunk_last = max(self._chunk_last, last)
        self._first_ns = first if self._first_ns is None else min(self._first_ns, first)
        self._last_ns = max(self._last_ns, last)

    # -- chunks -----------------------------------------------------------------
    def flush_chunk(self) -> None:
        """Close the open chunk: compress it and write it with its message indexes."""
        if not self._pieces:
            return
        raw = b"".join(self._pieces)
        packed = self._zstd.compress(raw)
        start = self._chunk_first or 0
        body = (
            struct.pack("<QQQI", start, self._chunk_last, len(raw), zlib.crc32(raw))
            + string("zstd")
            + struct.pack("<Q", len(packed))
        )
        chunk_offset = self._offset
        self._write(struct.pack("<BQ", Op.CHUNK, len(body) + len(packed)))
        self._write(body)
        self._write(packed)
        chunk_length = self._offset - chunk_offset
        index_offsets: list[bytes] = []
        index_start = self._offset
        for cid in sorted(self._index):
            entries = np.concatenate(self._index[cid])
            entries = entries[np.argsort(entries["log_time"], kind="stable")]
            index_offsets.append(struct.pack("<HQ", cid, self._offset))
            payload = entries.tobytes()
            self._write(
                struct.pack("<BQHI", Op.MESSAGE_INDEX, 2 + 4 + len(payload), cid, len(payload))
            )
            self._write(payload)
        offsets_map = b"".join(index_offsets)
        self._chunk_indexes.append(
            record(
                Op.CHUNK_INDEX,
                struct.pack("<QQQQ", start, self._chunk_last, chunk_offset, chunk_length)
                + struct.pack("<I", len(offsets_map))
                + offsets_map
                + struct.pack("<Q", self._offset - index_start)
                + string("zstd")
                + struct.pack("<QQ", len(packed), len(raw)),
            )
        )
        self._pieces, self._size, self._index = [], 0, {}
        self._chunk_first, self._chunk_last = None, 0

    def flush(self) -> None:
        self.flush_chunk()
        self._out.flush()

    # -- the end ------------------------------------------------------------------
    def finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        self.flush_chunk()
        self._write(record(Op.DATA_END, struct.pack("<I", self._crc)))
        self._crc = 0  # from here on, the summary's CRC
        summary_start = self._offset
        groups: list[tuple[Op, int, int]] = []

        def group(op: Op, records: list[bytes]) -> None:
            if records:
                start = self._offset
                self._write(b"".join(records))
                groups.append((op, start, self._offset - start))

        group(Op.SCHEMA, [record(Op.SCHEMA, schema_body(s)) for s in self.schemas.values()])
        group(Op.CHANNEL, [record(Op.CHANNEL, channel_body(c)) for c in self.channels.values()])
        group(Op.STATISTICS, [record(Op.STATISTICS, self._statistics())])
        group(Op.CHUNK_INDEX, self._chunk_indexes)
        group(Op.METADATA_INDEX, self._metadata_indexes)
        offset_start = self._offset
        for op, start, length in groups:
            self._write(record(Op.SUMMARY_OFFSET, struct.pack("<BQQ", op, start, length)))
        footer_head = struct.pack("<BQQQ", Op.FOOTER, 20, summary_start, offset_start)
        summary_crc = zlib.crc32(footer_head, self._crc)
        self._write(footer_head + struct.pack("<I", summary_crc))
        self._write(MAGIC)
        self._out.flush()

    def _statistics(self) -> bytes:
        counts = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(self._counts.items()))
        return (
            struct.pack(
                "<QHIIIIQQ",
                sum(self._counts.values()),
                len(self.schemas),
                len(self.channels),
                0,
                self._metadata_count,
                len(self._chunk_indexes),
                self._first_ns or 0,
                self._last_ns,
            )
            + struct.pack("<I", len(counts))
            + counts
        )

    # -- bytes out ----------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        """Every byte goes through here: the running CRC is the data section's until
        the data end record, the summary's after it."""
        self._out.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)
