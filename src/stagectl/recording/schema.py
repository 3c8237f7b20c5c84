"""Message schemas of a stagectl MCAP file.

State (one message per control tick) is protobuf, so Foxglove/Lichtblick and
PlotJuggler decode it from the FileDescriptorSet stored in the schema. Every
field is always written, in field order, so each message has the same size:
that lets the writer encode a whole block of ticks with one numpy call and the
reader decode a block with one ``frombuffer`` (``StateLayout``).

Events, loop statistics and backend health are rare and go as JSON, each with
a JSON schema (draft 2020-12) that names every key and its type, so a viewer or
a validator can tell a good message from a bad one.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from google.protobuf import descriptor_pb2

from stagectl.core.generators import GENERATOR_NAMES
from stagectl.core.run_state import RunState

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
    StateField(
        "force_zero_drift_n",
        "float",
        "the sensor zero's drift the controller takes out of f ([drift]; 0 when off)",
        N_GRID,
    ),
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
    "run": "the run's start or end (name start | end; detail.fault on a fault; at the"
    " start detail.recipe_changes: how many stage settings the run starts with that"
    " differ from the recorded config, each then a setting event)",
    "stage": "a stage began (name: the stage's name; detail.stage its number from 1,"
    " detail.index from 0)",
    "setting": "a stage's setting as the run starts with it, where it differs from the"
    " recorded config (name: force_desired_n | generator | ilc)",
    "contact": "the controller's contact detection (name contact | lift-off)",
    "state": "the supervisor entered a state (name: its RunState)",
    "fault": "a fault latched (name: the fault, as in the README's fault table)",
    "operator": "an operator's command was applied (name: the command)",
    "rejected": "an operator's command was refused (name: the command)",
    "note": "a driver's message on why it failed (detail.message)",
    "recording": "a run's file opened or closed (journal only; detail.file)",
    "access": "a refused credential at the API or the dashboard (journal only)",
}

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

_RUN_STATE_NAMES = [s.name for s in RunState]

#: Every key an event's ``detail`` may carry, whatever its kind.
_DETAIL_KEYS: dict[str, dict[str, Any]] = {
    "stage": {"type": "integer", "minimum": 1, "description": "the stage's number, from 1"},
    "index": {"type": "integer", "minimum": 0, "description": "the stage begun, from 0"},
    "fault": {
        "type": ["string", "null"],
        "minLength": 1,
        "description": "the fault the run ended with (null: none)",
    },
    "ticks": {"type": "integer", "minimum": 0, "description": "the run's ticks (headless)"},
    "recipe": {"type": "string", "description": "the run's recipe (headless)"},
    "reason": {"type": "string", "minLength": 1, "description": "why, in words"},
    "recipe_changes": {
        "type": "integer",
        "minimum": 0,
        "description": "stage settings a run starts with that differ from its config",
    },
    "message": {"type": "string", "description": "a driver's or the daemon's words"},
    "force_n": {"type": "number", "description": "the measured force at the event"},
    "axis": {"enum": ["z", "x", None], "description": "the axis (null: not known)"},
    "backend_code": {
        "type": "string",
        "pattern": "^0x[0-9A-F]{4,}$",
        "description": "the backend's own fault code (a drive's EMCY code)",
    },
    "ilc": {"type": "boolean", "description": "the stage's ILC switched on or off"},
    "generator": {
        "anyOf": [{"enum": list(GENERATOR_NAMES)}, {"type": "number"}],
        "description": "the reference generator chosen (a number: one with no name)",
    },
    "force_desired_n": {"type": "number", "description": "the f_d set"},
    "step_mm": {"type": "number", "description": "a jog's step"},
    "position_mm": {"type": "number", "description": "a move's target"},
    "file": {"type": "string", "minLength": 1, "description": "the run's file name"},
    "client": {"type": "string", "description": "who gave the wrong token"},
    "path": {"type": "string", "description": "the API path asked for"},
    "in_a_row": {"type": "integer", "minimum": 1, "description": "wrong tokens in a row"},
    "injection": {
        "type": ["string", "null"],
        "minLength": 1,
        "description": "the fault injected (the backend's name for it)",
    },
    "duration_s": {"type": "number", "minimum": 0, "description": "how long an injection lasts"},
    "value": {"type": "number", "description": "an injection's value (a spike's N, a factor)"},
}

_COMMAND_DETAIL = (
    "stage",
    "ilc",
    "generator",
    "force_desired_n",
    "axis",
    "step_mm",
    "position_mm",
    "injection",
    "duration_s",
    "value",
)

#: Per kind: the detail keys it may carry, those it must, and what its name may be.
_EVENT_SHAPES: dict[str, tuple[tuple[str, ...], tuple[str, ...], list[str] | None]] = {
    "run": (
        ("stage", "fault", "ticks", "recipe", "reason", "recipe_changes"),
        (),
        ["start", "end"],
    ),
    "stage": (("index", "stage"), ("index",), None),
    "setting": (
        ("stage", "force_desired_n", "generator", "ilc"),
        ("stage",),
        ["force_desired_n", "generator", "ilc"],
    ),
    "contact": (("force_n", "stage"), ("force_n",), ["contact", "lift-off"]),
    "state": (("stage",), (), _RUN_STATE_NAMES),
    "fault": (("stage", "axis", "backend_code", "message"), (), None),
    "operator": (_COMMAND_DETAIL, (), None),
    "rejected": ((*_COMMAND_DETAIL, "reason"), (), None),
    "note": (("message",), ("message",), None),
    "recording": (("file",), ("file",), ["open", "close"]),
    "access": (("client", "path", "in_a_row"), ("client", "in_a_row"), None),
}


def _event_shape(kind: str) -> dict[str, Any]:
    allowed, required, names = _EVENT_SHAPES[kind]
    detail: dict[str, Any] = {"propertyNames": {"enum": list(allowed)}}
    if required:
        detail["required"] = list(required)
    then: dict[str, Any] = {"properties": {"detail": detail}}
    if names is not None:
        then["properties"]["name"] = {"enum": names}
    return {"if": {"properties": {"kind": {"const": kind}}}, "then": then}


EVENT_SCHEMA: dict[str, Any] = {
    "$schema": JSON_SCHEMA_DIALECT,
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
            "enum": ["run", "cli", "api", "dashboard", "signal", "daemon", "local"],
            "description": "who caused it: the run itself, an operator (cli, api, dashboard),"
            " a signal, the daemon, or a client on this machine without a credential (the"
            " E-stop of a daemon that listens on loopback only)",
        },
        "detail": {
            "type": "object",
            "properties": _DETAIL_KEYS,
            "additionalProperties": False,
            "description": "what the kind says of itself; which keys each kind carries"
            " is in the allOf below",
        },
    },
    "required": ["t_s", "kind", "name", "source", "detail"],
    "additionalProperties": False,
    "allOf": [_event_shape(kind) for kind in EVENT_KINDS],
}

#: /loop/stats: the daemon's loop statistics over one 100 ms window of the loop's clock.
STATS_SCHEMA_NAME = "loop.stats"
#: /backend/health: the backend's counters, one number per name its driver declares.
HEALTH_SCHEMA_NAME = "backend.health"


def stats_schema(bins_us: tuple[int, ...] | None = None) -> dict[str, Any]:
    """The loop statistics' schema; with the histogram's bin edges where the writer
    knows them (without: any edges, for a file whose own schema was lost)."""
    counts: dict[str, Any] = {"type": "array", "items": {"type": "integer", "minimum": 0}}
    edges: dict[str, Any] = {"type": "array", "items": {"type": "number"}}
    if bins_us is not None:
        counts.update(minItems=len(bins_us) + 1, maxItems=len(bins_us) + 1)
        edges = {"const": list(bins_us)}
    edges["description"] = "upper bin edges; the last bin is open-ended"
    us = {"type": "number"}
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": STATS_SCHEMA_NAME,
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "run time of the window's last tick"},
            "ticks": {"type": "integer", "minimum": 1, "description": "ticks in the window"},
            "lateness_p50_us": us,
            "lateness_p99_us": us,
            "lateness_max_us": us,
            "histogram_bins_us": edges,
            "histogram": {**counts, "description": "ticks per lateness bin"},
            "rate_hz": {"type": "number", "minimum": 0, "description": "ticks per second"},
            "overruns": {"type": "integer", "minimum": 0, "description": "missed, in all"},
            "overrun_streak_max": {"type": "integer", "minimum": 0},
            "lost_rows": {
                "type": "integer",
                "minimum": 0,
                "description": "rows the recorder could not read in time, in all",
            },
            "lateness_us": {
                "type": "array",
                "items": {"type": "number"},
                "description": "every tick's lateness (daemon.record_lateness)",
            },
        },
        "required": [
            "t_s",
            "ticks",
            "lateness_p50_us",
            "lateness_p99_us",
            "lateness_max_us",
            "histogram_bins_us",
            "histogram",
            "rate_hz",
            "overruns",
            "overrun_streak_max",
            "lost_rows",
        ],
        "additionalProperties": False,
    }


def health_schema(fields: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The backend health's schema: ``t_s`` and, named, the numbers the driver declares
    (its HEALTH_FIELDS, which differ by backend); without names, any numbers (for a
    file whose own schema was lost)."""
    number = {"type": "number"}
    schema: dict[str, Any] = {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": HEALTH_SCHEMA_NAME,
        "type": "object",
        "properties": {"t_s": {"type": "number", "description": "run time"}},
        "required": ["t_s"],
        "additionalProperties": number,
    }
    if fields is not None:
        schema["properties"].update(dict.fromkeys(fields, number))
        schema["required"] += [name for name in fields if name != "t_s"]
        schema["additionalProperties"] = False
    return schema


def json_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema).encode()


def event_schema_bytes() -> bytes:
    return json_bytes(EVENT_SCHEMA)


class Definition(NamedTuple):
    """A topic as RunWriter defines it. ``id`` is its channel's id and its schema's,
    fixed per topic, so that a file whose definitions were lost can have them
    defined again under the ids its messages carry."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@functools.cache
def definitions() -> Mapping[str, Definition]:
    """stagectl's own definitions, by topic (the JSON ones in their general form)."""
    found = (
        Definition(
            1, STATE_TOPIC, "protobuf", STATE_SCHEMA_NAME, "protobuf", state_descriptor_set()
        ),
        Definition(2, EVENT_TOPIC, "json", EVENT_SCHEMA_NAME, "jsonschema", event_schema_bytes()),
        Definition(
            3, STATS_TOPIC, "json", STATS_SCHEMA_NAME, "jsonschema", json_bytes(stats_schema())
        ),
        Definition(
            4, HEALTH_TOPIC, "json", HEALTH_SCHEMA_NAME, "jsonschema", json_bytes(health_schema())
        ),
    )
    return {d.topic: d for d in found}
