"""Message schemas of a stagectl MCAP file.

State (one message per control tick) is protobuf, so Foxglove/Lichtblick and
PlotJuggler decode it from the FileDescriptorSet stored in the schema. Every
field is always written, in field order, so each message has the same size:
that lets the writer encode a whole block of ticks with one numpy call and the
reader decode a block with one ``frombuffer`` (``StateLayout``).

Events and loop statistics are rare and go as JSON with a JSON schema.
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple

import numpy as np
from google.protobuf import descriptor_pb2

STATE_TOPIC = "/stage/state"
EVENT_TOPIC = "/stage/events"
STATS_TOPIC = "/loop/stats"  # the daemon's loop statistics, 10 Hz
HEALTH_TOPIC = "/backend/health"  # the backend's counters (bus load, error frames…), 2 Hz
STATE_SCHEMA_NAME = "stagectl.State"
EVENT_SCHEMA_NAME = "stagectl.Event"


class StateField(NamedTuple):
    name: str
    kind: str  # "double" | "float" | "fixed32" | "bool"
    doc: str
    resolution: float | None = None  # the grid values are rounded to (a power of 2)


#: Recorded resolutions. Rounding to a power-of-2 grid clears the low mantissa
#: bits that carry only noise below any sensor's resolution, which is what lets
#: zstd compress the rest (benchmarks/recording_size.py says how much):
#: forces 2^-12 N ≈ 0.24 mN (a 6-axis sensor resolves ~3 mN); positions
#: 2^-18 mm ≈ 3.8 nm (a 20-bit encoder on a 5 mm lead resolves 4.8 nm);
#: stiffness 2^-8 N/mm ≈ 0.004 N/mm; run time 2^-20 s ≈ 1 µs. Floats are float32
#: besides: 24 bits of mantissa, 2^-24 ≈ 6e-8 of the value, the coarser of the
#: two past 16 mm or 4 kN. Run time stays a double (float32 resolves a quarter
#: of a tick after an hour).
N_GRID = 2.0**-12
MM_GRID = 2.0**-18
STIFFNESS_GRID = 2.0**-8
S_GRID = 2.0**-20

#: The State message. Field numbers are positions + 1: never reorder, only append.
STATE_FIELDS: tuple[StateField, ...] = (
    StateField("t_s", "double", "time since the run started", S_GRID),
    StateField("force_n", "float", "f: measured contact force, positive pressing", N_GRID),
    StateField("force_desired_n", "float", "f_d after the ramp", N_GRID),
    StateField("position_mm", "float", "x: measured Z position", MM_GRID),
    StateField("position_command_mm", "float", "x_c = x_r + e + u_f", MM_GRID),
    StateField("position_reference_mm", "float", "x_r", MM_GRID),
    StateField("impedance_offset_mm", "float", "e", MM_GRID),
    StateField("stiffness_estimate_n_per_mm", "float", "k̂_e", STIFFNESS_GRID),
    StateField("location_estimate_mm", "float", "x̂_e (NaN until first contact)", MM_GRID),
    StateField("ilc_correction_mm", "float", "u_f", MM_GRID),
    StateField("stage_index", "fixed32", "index of the active stage"),
    StateField("in_contact", "bool", "contact detected by the controller"),
    StateField("force_true_n", "float", "true contact force (simulation only, else NaN)", N_GRID),
    StateField("feed_position_mm", "float", "X position of the plate", MM_GRID),
    StateField(
        "stiffness_true_n_per_mm",
        "float",
        "true k_e (simulation only, else NaN)",
        STIFFNESS_GRID,
    ),
    StateField("location_true_mm", "float", "true x_e (simulation only, else NaN)", MM_GRID),
    StateField("run_state", "fixed32", "supervisor state (stagectl.core.run_state.RunState)"),
    StateField("ilc_cycles", "fixed32", "completed ILC learning cycles"),
)
STATE_NAMES = tuple(f.name for f in STATE_FIELDS)

_WIRE = {"double": 1, "float": 5, "fixed32": 5, "bool": 0}
_VALUE_DTYPE = {"double": "<f8", "float": "<f4", "fixed32": "<u4", "bool": "u1"}
_F = descriptor_pb2.FieldDescriptorProto
_PROTO_TYPE = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "fixed32": _F.TYPE_FIXED32,
    "bool": _F.TYPE_BOOL,
}
_KIND_OF_TYPE = {v: k for k, v in _PROTO_TYPE.items()}


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


class StateLayout(NamedTuple):
    """numpy layout of one State message with every field present, in field order:
    per field its key bytes, then its value. Any protobuf parser reads such bytes
    (explicit zeros are legal on the wire); this layout reads them in one step."""

    dtype: np.dtype[Any]
    keys: dict[str, bytes]
    kinds: dict[str, str]

    @classmethod
    def of(cls, fields: list[tuple[str, int, str]]) -> StateLayout:
        """From (name, field number, kind) in wire order."""
        parts: list[tuple[str, str]] = []
        keys: dict[str, bytes] = {}
        for name, number, kind in fields:
            keys[name] = _varint((number << 3) | _WIRE[kind])
            parts.append((f"k_{name}", f"V{len(keys[name])}"))
            parts.append((name, _VALUE_DTYPE[kind]))
        return cls(np.dtype(parts), keys, {name: kind for name, _, kind in fields})

    def decode(self, payloads: np.ndarray) -> dict[str, np.ndarray] | None:
        """(n, size) payload bytes into float64 columns; None if they are not in this
        layout (another encoder's bytes: the caller falls back to protobuf)."""
        if payloads.ndim != 2 or payloads.shape[1] != self.dtype.itemsize:
            return None
        block = np.ascontiguousarray(payloads).view(self.dtype).reshape(-1)
        for name, key in self.keys.items():
            want = np.frombuffer(key, dtype=np.uint8)
            found = np.ascontiguousarray(block[f"k_{name}"]).view(np.uint8)
            if not np.array_equal(
                found.reshape(-1, want.size), np.broadcast_to(want, (block.size, want.size))
            ):
                return None
        return {name: block[name].astype(np.float64) for name in self.keys}


STATE_LAYOUT = StateLayout.of([(f.name, i, f.kind) for i, f in enumerate(STATE_FIELDS, start=1)])
STATE_MESSAGE_SIZE = STATE_LAYOUT.dtype.itemsize


def layout_of_schema(descriptor_set: bytes, name: str) -> StateLayout | None:
    """The fixed layout a file's own State schema implies (an older stagectl wrote
    doubles where today's writes floats), or None for a schema with a field that
    is not of fixed size."""
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    except Exception:  # noqa: BLE001 - protobuf's DecodeError, whatever the build
        return None
    short = name.rsplit(".", 1)[-1]
    for fd in fds.file:
        for msg in fd.message_type:
            if msg.name != short:
                continue
            fields = []
            for field in msg.field:
                kind = _KIND_OF_TYPE.get(field.type)
                if kind is None:
                    return None
                fields.append((field.name, field.number, kind))
            return StateLayout.of(fields)
    return None


def state_descriptor_set() -> bytes:
    """FileDescriptorSet of ``stagectl.State``, the schema data readers need."""
    fds = descriptor_pb2.FileDescriptorSet()
    fd = fds.file.add()
    fd.name = "stagectl/state.proto"
    fd.package = "stagectl"
    fd.syntax = "proto3"
    msg = fd.message_type.add()
    msg.name = "State"
    for number, f in enumerate(STATE_FIELDS, start=1):
        field = msg.field.add()
        field.name = f.name
        field.number = number
        field.type = _PROTO_TYPE[f.kind]
        field.label = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
    data: bytes = fds.SerializeToString()
    return data


def encode_states(columns: np.ndarray) -> np.ndarray:
    """Encode an (n, len(STATE_FIELDS)) float array into n fixed-size protobuf records."""
    block = np.empty(columns.shape[0], dtype=STATE_LAYOUT.dtype)
    for i, f in enumerate(STATE_FIELDS):
        block[f"k_{f.name}"] = STATE_LAYOUT.keys[f.name]
        col = columns[:, i]
        if f.resolution is not None:
            block[f.name] = np.round(col / f.resolution) * f.resolution
        elif f.kind in ("double", "float"):
            block[f.name] = col
        else:
            block[f.name] = np.nan_to_num(col).astype(np.int64)
    return block


#: Every kind of event, wherever it is recorded (a run's MCAP file, the session's
#: journal), headless or daemon, and what its ``name`` holds.
EVENT_KINDS: dict[str, str] = {
    "run": "the run's start or end (name start | end; detail.fault on a fault)",
    "stage": "a stage began (name: the stage's name; detail.index counts from 0)",
    "contact": "the controller's contact detection (name contact | lift-off)",
    "state": "the supervisor entered a state (name: its RunState)",
    "fault": "a fault latched (name: the fault, as in the README's fault table)",
    "operator": "an operator's command was applied (name: the command)",
    "rejected": "an operator's command was refused (name: the command)",
    "note": "a driver's message on why it failed (detail.message)",
    "recording": "a run's file opened or closed (journal only; detail.file)",
    "access": "a refused credential at the API or the dashboard (journal only)",
}

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": EVENT_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "run time: since the run started"},
        "kind": {
            "type": "string",
            "enum": list(EVENT_KINDS),
            "description": "; ".join(f"{k}: {v}" for k, v in EVENT_KINDS.items()),
        },
        "name": {"type": "string", "minLength": 1},
        "source": {
            "type": "string",
            "enum": ["run", "cli", "api", "dashboard", "signal", "daemon"],
            "description": "who caused it: the run itself, an operator (cli, api, dashboard),"
            " a signal, or the daemon",
        },
        "detail": {"type": "object"},
    },
    "required": ["t_s", "kind", "name", "source", "detail"],
    "additionalProperties": False,
}


def event_schema_bytes() -> bytes:
    return json.dumps(EVENT_SCHEMA).encode()
