"""Message schemas of a stagectl MCAP file.

State (one message per control tick) is protobuf, so Foxglove/Lichtblick and
PlotJuggler decode it from the FileDescriptorSet stored in the schema. Every
field is always written, in field order, so each message has the same size:
that lets the writer encode a whole block of ticks with one numpy call and the
reader decode a block with one ``frombuffer``. Any protobuf parser still
reads the bytes (explicit zeros are legal on the wire).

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
    kind: str  # "double" | "fixed32" | "bool"
    doc: str


#: The State message. Field numbers are positions + 1: never reorder, only append.
STATE_FIELDS: tuple[StateField, ...] = (
    StateField("t_s", "double", "time since the run started"),
    StateField("force_n", "double", "f: measured contact force, positive pressing"),
    StateField("force_desired_n", "double", "f_d after the ramp"),
    StateField("position_mm", "double", "x: measured Z position"),
    StateField("position_command_mm", "double", "x_c = x_r + e + u_f"),
    StateField("position_reference_mm", "double", "x_r"),
    StateField("impedance_offset_mm", "double", "e"),
    StateField("stiffness_estimate_n_per_mm", "double", "k̂_e"),
    StateField("location_estimate_mm", "double", "x̂_e (NaN until first contact)"),
    StateField("ilc_correction_mm", "double", "u_f"),
    StateField("stage_index", "fixed32", "index of the active stage"),
    StateField("in_contact", "bool", "contact detected by the controller"),
    StateField("force_true_n", "double", "true contact force (simulation only, else NaN)"),
    StateField("feed_position_mm", "double", "X position of the plate"),
    StateField("stiffness_true_n_per_mm", "double", "true k_e (simulation only, else NaN)"),
    StateField("location_true_mm", "double", "true x_e (simulation only, else NaN)"),
    StateField("run_state", "fixed32", "supervisor state (stagectl.core.run_state.RunState)"),
    StateField("ilc_cycles", "fixed32", "completed ILC learning cycles"),
)
STATE_NAMES = tuple(f.name for f in STATE_FIELDS)

_WIRE = {"double": 1, "fixed32": 5, "bool": 0}
_VALUE_DTYPE = {"double": "<f8", "fixed32": "<u4", "bool": "u1"}
_PROTO_TYPE = {
    "double": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "fixed32": descriptor_pb2.FieldDescriptorProto.TYPE_FIXED32,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
}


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


def _layout() -> tuple[np.dtype[Any], dict[str, bytes]]:
    fields: list[tuple[str, str]] = []
    keys: dict[str, bytes] = {}
    for number, f in enumerate(STATE_FIELDS, start=1):
        key = _varint((number << 3) | _WIRE[f.kind])
        keys[f.name] = key
        fields.append((f"k_{f.name}", f"V{len(key)}"))
        fields.append((f.name, _VALUE_DTYPE[f.kind]))
    return np.dtype(fields), keys


#: numpy layout of one encoded State message: key bytes then value, per field.
STATE_WIRE_DTYPE, STATE_KEYS = _layout()
STATE_MESSAGE_SIZE = STATE_WIRE_DTYPE.itemsize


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
    block = np.empty(columns.shape[0], dtype=STATE_WIRE_DTYPE)
    for i, f in enumerate(STATE_FIELDS):
        block[f"k_{f.name}"] = STATE_KEYS[f.name]
        col = columns[:, i]
        if f.kind == "double":
            block[f.name] = col
        else:
            block[f.name] = np.nan_to_num(col).astype(np.int64)
    return block


EVENT_SCHEMA: dict[str, Any] = {
    "title": EVENT_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "time since the run started"},
        "kind": {"type": "string", "enum": ["stage", "contact", "fault", "operator", "run"]},
        "name": {"type": "string"},
        "source": {"type": "string", "description": "who caused it: run, operator, api, cli"},
        "detail": {"type": "object"},
    },
    "required": ["t_s", "kind", "name"],
}


def event_schema_bytes() -> bytes:
    return json.dumps(EVENT_SCHEMA).encode()
