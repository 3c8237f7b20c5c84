"""MCAP's record layouts (https://mcap.dev/spec), as stagectl writes and scans them.

Both sides in one place: the writer (mcap_writer.py) and the scanner (scan.py)
must agree byte for byte, and the spec's layouts are short enough to state.
Every record is ``opcode u8, length u64, body``; strings are ``u32 length +
UTF-8``; maps are ``u32 byte length + entries``.
"""

from __future__ import annotations

import mmap
import struct
from enum import IntEnum
from typing import NamedTuple

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = 9  # opcode u8 + length u64
MESSAGE_HEAD = 22  # channel u16, sequence u32, log time u64, publish time u64
FOOTER_BODY = 20  # summary start u64, summary offset start u64, summary crc u32
CHUNK_FIXED = 8 + 8 + 8 + 4  # start, end, uncompressed size, uncompressed crc
COMPRESSIONS = ("", "zstd", "lz4")


class Op(IntEnum):
    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    CHUNK_INDEX = 0x08
    ATTACHMENT = 0x09
    ATTACHMENT_INDEX = 0x0A
    STATISTICS = 0x0B
    METADATA = 0x0C
    METADATA_INDEX = 0x0D
    SUMMARY_OFFSET = 0x0E
    DATA_END = 0x0F


KNOWN_OPS = frozenset(int(op) for op in Op)


#: One message record, opcode to payload, for payloads of ``size`` bytes.
def message_dtype(size: int) -> np.dtype[np.void]:
    return np.dtype(
        [
            ("op", "u1"),
            ("length", "<u8"),
            ("channel", "<u2"),
            ("sequence", "<u4"),
            ("log_time", "<u8"),
            ("publish_time", "<u8"),
            ("data", f"V{size}"),
        ]
    )


class Schema(NamedTuple):
    id: int
    name: str
    encoding: str
    data: bytes


class Channel(NamedTuple):
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


# -- encoding -----------------------------------------------------------------------
def record(op: Op, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def string_map(values: dict[str, str]) -> bytes:
    inner = b"".join(string(k) + string(v) for k, v in values.items())
    return struct.pack("<I", len(inner)) + inner


def schema_body(s: Schema) -> bytes:
    return struct.pack("<H", s.id) + string(s.name) + string(s.encoding) + _bytes(s.data)


def channel_body(c: Channel) -> bytes:
    head = struct.pack("<HH", c.id, c.schema_id)
    return head + string(c.topic) + string(c.message_encoding) + string_map(c.metadata)


def _bytes(data: bytes) -> bytes:
    return struct.pack("<I", len(data)) + data


# -- decoding -----------------------------------------------------------------------
class Cursor:
    """Reads a record's body field by field; any overrun is a ValueError."""

    def __init__(
        self, data: bytes | memoryview | mmap.mmap, pos: int = 0, end: int | None = None
    ) -> None:
        self.data = data
        self.pos = pos
        self.end = len(data) if end is None else end

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise ValueError("a field runs past its record")
        out = bytes(self.data[self.pos : self.pos + n])
        self.pos += n
        return out

    def unpack(self, fmt: str) -> tuple[int, ...]:
        return struct.unpack(fmt, self.take(struct.calcsize(fmt)))

    def u16(self) -> int:
        return self.unpack("<H")[0]

    def u32(self) -> int:
        return self.unpack("<I")[0]

    def string(self) -> str:
        return self.take(self.u32()).decode()

    def string_map(self) -> dict[str, str]:
        inner = Cursor(self.take(self.u32()))
        out: dict[str, str] = {}
        while inner.pos < inner.end:
            key = inner.string()
            out[key] = inner.string()
        return out


def read_schema(c: Cursor) -> Schema:
    sid = c.u16()
    name, encoding = c.string(), c.string()
    return Schema(sid, name, encoding, c.take(c.u32()))


def read_channel(c: Cursor) -> Channel:
    cid, sid = c.u16(), c.u16()
    topic, encoding = c.string(), c.string()
    return Channel(cid, sid, topic, encoding, c.string_map())


def read_metadata(c: Cursor) -> tuple[str, dict[str, str]]:
    name = c.string()
    return name, c.string_map()
