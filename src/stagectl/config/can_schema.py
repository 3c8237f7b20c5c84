"""The ``[can]`` section: bus, the two CiA 402 drives, the force sensor, the emulator.

File paths (EDS, DBC) are resolved against the config file's folder when the
config is loaded from a file, so ``configs/can-emulated.toml`` finds
``../drivers/…`` from any working directory.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, get_args

from pydantic import Field, field_validator, model_validator

from stagectl.config.strict import NonNegative, Position, Positive, Strict

NodeId = Annotated[int, Field(ge=1, le=127)]
DRIVE_EDS = (
    "../drivers/stagectl-cia402.eds"  # relative to the config file: configs/ beside drivers/
)
FORCE_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


class CanHomingSection(Strict):
    """How an axis finds its zero: absolute, or the drive's CiA 402 homing mode (6)."""

    # "absolute": the drive's position is the stage's from power-on (an absolute
    # encoder, or a drive that keeps its zero); "cia402": its zero is unknown until
    # the drive has run its homing method, and a run refuses to start before.
    mode: Literal["absolute", "cia402"] = "absolute"
    # 0x6098, as CiA 402 numbers them: 17/18 home on the negative/positive limit
    # switch, 19-30 on a home switch, 33/34 on the index pulse, 35/37 here and now.
    method: Annotated[int, Field(ge=-128, le=127)] = 17
    position_mm: Position = 0.0  # 0x607C: what the axis reads where homing ends
    search_speed_mm_per_s: Positive = 2.0  # 0x6099 sub1: toward the switch
    zero_speed_mm_per_s: Positive = 0.5  # 0x6099 sub2: back to its edge
    acceleration_mm_per_s2: Positive = 50.0  # 0x609A
    timeout_s: Annotated[float, Field(gt=0, le=600)] = 60.0  # homing must finish in this


class CanAxisSection(Strict):
    """One servo drive on the bus, run in Cyclic Synchronous Position mode."""

    node_id: NodeId
    eds: str = Field(min_length=1)  # the drive's EDS/DCF
    # 20 bits: at 10 mm/rev a count is 0.01 µm, 0.01 N at 1000 N/mm. A 3200-count
    # encoder (3 µm, 3 N there) cannot hold a force to a tenth of a newton.
    encoder_counts_per_rev: Annotated[int, Field(ge=1, le=1 << 24)] = 1 << 20
    gear_ratio: Positive = 1.0  # motor revolutions per lead-screw revolution
    lead_mm_per_rev: Positive = 10.0
    direction: Literal[1, -1] = 1  # -1 if the drive counts up when the axis moves down
    heartbeat_ms: Annotated[int, Field(ge=10, le=10000)] = 100  # the drive's 0x1017
    # The drive's own following-error window (0x6065), a second line behind the
    # supervisor's tracking clamp.
    following_error_window_mm: Positive = 0.5
    # The drive watches the host: no heartbeat from the host for this long (0x1016)
    # and it does `abort_connection` (0x6007). 0: the drive does not watch (a drive
    # without 0x1016); then a host that hangs leaves it holding its last target.
    consumer_heartbeat_ms: Annotated[int, Field(ge=0, le=65535)] = 200
    abort_connection: Literal["quick_stop", "disable_voltage", "fault", "none"] = "quick_stop"
    # Where a quick stop ends (0x605A, written where the EDS has it): "hold" (6) stays
    # in QUICK STOP ACTIVE, the axis held under power where it stopped, for the host
    # to lift the tool from there; "disable" (2) ends in SWITCH ON DISABLED, power
    # off (an axis whose brake holds it). A Z axis without a brake drops when disabled.
    quick_stop: Literal["hold", "disable"] = "hold"
    homing: CanHomingSection = CanHomingSection()


class CanSensorSection(Strict):
    """The force sensor: an ATI-style raw-CAN 6-gauge cell or a CANopen TPDO."""

    kind: Literal["ati_canoem", "canopen"] = "ati_canoem"
    force_axis: Literal["fx", "fy", "fz", "tx", "ty", "tz"] = "fz"
    sign: Literal[1, -1] = 1  # +1 if the chosen axis reads positive when the tool presses
    max_age_s: Positive = 0.005  # an older sample is treated as missing
    # -- ATI Net CANOEM (DBC-described request/response frames) --
    dbc: str = "../drivers/sensors/ati-canoem.dbc"
    base_id: Annotated[int, Field(ge=0, le=0x7F)] = 0x20
    # "read": ask the sensor for its calibration matrix and counts at start-up.
    calibration: (
        Literal["read"] | Annotated[list[list[float]], Field(min_length=6, max_length=6)]
    ) = "read"
    counts_per_force: Positive | None = None  # None: read from the sensor (opcode 0x7)
    counts_per_torque: Positive | None = None
    # Tare: average the unloaded gauges at start-up, or use fixed bias counts.
    tare: Literal["startup", "fixed"] = "startup"
    tare_samples: Annotated[int, Field(ge=1, le=10000)] = 50
    bias_counts: Annotated[list[float], Field(min_length=6, max_length=6)] = [0.0] * 6
    # -- CANopen (CiA 404 style): the force in counts at 0x6130sub1, in a TPDO on SYNC;
    # tare = "fixed" takes bias_counts[0] as its zero --
    node_id: NodeId = 3
    eds: str = "../drivers/sensors/stagectl-force404.eds"
    newton_per_count: Positive = 0.001

    @field_validator("calibration", mode="before")
    @classmethod
    def _matrix(cls, value: object) -> object:
        # Checked here, before the union: it would refuse a bad matrix with its other
        # branch's complaint ("Input should be 'read'"), which says nothing of the matrix.
        problem = None if value == "read" else _matrix_problem(value)
        if problem is not None:
            raise ValueError(problem)
        return value


def _matrix_problem(value: object) -> str | None:
    """What is wrong with a calibration matrix, in one line; None if nothing is."""
    need = "it needs 6 rows of 6 numbers"
    if not isinstance(value, list):
        return 'the calibration must be "read" or a matrix of 6 rows of 6 numbers'
    if len(value) != 6:
        return f"the calibration matrix has {len(value)} rows; {need}"
    for i, row in enumerate(value, start=1):
        if not isinstance(row, list):
            return f"the calibration matrix's row {i} is {row!r}, not a row of 6 numbers"
        if len(row) != 6:
            return f"the calibration matrix's row {i} has {len(row)} numbers; {need}"
        for j, x in enumerate(row, start=1):
            where = f"the calibration matrix's row {i}, column {j}"
            if isinstance(x, bool) or not isinstance(x, int | float):
                return f"{where} is {x!r}, not a number"
            if not math.isfinite(x):
                return f"{where} is {x}; every entry must be a finite number"
    return None


class CanFaultInjection(Strict):
    """A fault the emulated rig injects at ``at_s`` of run time (bring-up kinds: at once)."""

    kind: Literal[
        "heartbeat_loss",  # the drive stops sending heartbeats
        "drive_silent",  # the drive stops sending anything (TPDOs and heartbeats)
        "drive_fault",  # EMCY + statusword fault bit (value: EMCY code, 0 = 0x7300)
        "bus_off",  # the controller reports bus-off (SocketCAN error frame)
        "bus_error_passive",  # error counters above 127
        "sensor_silent",  # the sensor stops answering
        "sensor_late",  # the sensor answers `value` seconds late
        "sensor_malformed",  # the sensor's frames have the wrong length
        "random_frames",  # `value` frames a tick of other traffic, and one malformed of ours
        "refuse_enable",  # bring-up: the drive never reaches OPERATION ENABLED
        "sdo_abort",  # bring-up: the drive aborts SDO writes to object `value`
    ]
    at_s: NonNegative = 0.0
    duration_s: NonNegative = 1e9  # most faults last; 0 = one shot
    axis: Literal["z", "x"] = "z"
    value: float = 0.0


#: Faults the emulated rig injects, in the order the dashboard lists them.
CAN_INJECTION_KINDS: tuple[str, ...] = get_args(CanFaultInjection.model_fields["kind"].annotation)


class CanEmulatorSection(Strict):
    """The software rig: drives and sensor on the same bus, moved by the simulator's physics."""

    # Start it with the daemon, in a process of its own, on a wire of this machine
    # (python-can interface stagectl-udp) that the control process opens.
    enabled: bool = False
    port: Annotated[int, Field(ge=0, le=65535)] = 0  # its wire's UDP port; 0: any free one
    gauge_offset_counts: Annotated[list[int], Field(min_length=6, max_length=6)] = [0] * 6
    faults: list[CanFaultInjection] = []


class CanSection(Strict):
    interface: str = Field(default="virtual", min_length=1)  # any python-can interface
    channel: str = Field(default="stagectl", min_length=1)
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 1_000_000
    z: CanAxisSection = CanAxisSection(node_id=1, eds=DRIVE_EDS)
    x: CanAxisSection = CanAxisSection(node_id=2, eds=DRIVE_EDS)
    sensor: CanSensorSection = CanSensorSection()
    emulator: CanEmulatorSection = CanEmulatorSection()
    # The host's own heartbeat, sent from the control loop (so it stops when the loop
    # does), as this node-ID: what the drives' consumer heartbeat watches.
    host_node_id: NodeId = 127
    host_heartbeat_ms: Annotated[int, Field(ge=1, le=10000)] = 50
    sdo_timeout_s: Annotated[float, Field(gt=0, le=10)] = 0.3
    bringup_timeout_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    # A drive is lost when no heartbeat came for this many of its heartbeat periods,
    # or no TPDO for pdo_timeout_ticks control ticks in a row (counted in ticks, not
    # time, so a stall of this process does not look like a silent drive).
    heartbeat_tolerance: Annotated[float, Field(ge=1.5, le=20)] = 3.0
    pdo_timeout_ticks: Annotated[int, Field(ge=2, le=1000)] = 10
    # Warn above this bus load at start-up; above 100 % the config is refused.
    bus_load_warn: Annotated[float, Field(gt=0, le=1)] = 0.7

    @model_validator(mode="after")
    def _nodes(self) -> CanSection:
        ids = [self.z.node_id, self.x.node_id, self.host_node_id]
        if self.sensor.kind == "canopen":
            ids.append(self.sensor.node_id)
        if len(set(ids)) != len(ids):
            raise ValueError("the drives', the sensor's and host_node_id must differ")
        for name, axis in (("z", self.z), ("x", self.x)):
            watch = axis.consumer_heartbeat_ms
            if watch and watch < 2 * self.host_heartbeat_ms:
                raise ValueError(
                    f"{name}.consumer_heartbeat_ms {watch} must be 0 or at least twice"
                    f" host_heartbeat_ms ({self.host_heartbeat_ms}): one late heartbeat"
                    " would stop the drive"
                )
        if self.emulator.enabled and self.interface != "virtual":
            raise ValueError(
                'emulator.enabled needs interface = "virtual": the software rig\'s devices sit'
                " on a wire of their own, in its own process; on a real bus the devices are real"
            )
        return self
