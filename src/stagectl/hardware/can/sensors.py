"""The force sensor on the bus: an ATI-style 6-gauge raw-CAN cell, or a CANopen TPDO.

CANopen (CiA 404 style): the sensor's TPDO1 is mapped to 0x6130sub1 (the
force in counts), transmission type 1, so it samples at every SYNC; tare is
an average of SDO reads at start-up, or a fixed count from the config.

Both give the loop the same thing through :meth:`ForceSensor.latest`: the
contact force in N (configured axis and sign) and a sample number that
advances only with a fresh, complete, well-formed sample younger than
``max_age_s``. Anything else (no reply, a late one, a frame of the wrong size)
leaves the number where it was, so the supervisor's watchdog sees a missing
sample, counts it and stops the stage if it lasts.

ATI Net CANOEM (drivers/sensors/ati-canoem.dbc, decoded with cantools): each tick the
host requests the gauges (opcode 0x0) right after SYNC; the reply is two
frames. At start-up it reads the calibration matrix (0x2, row by row) and the
counts per force/torque (0x7) unless the config gives them, and tares by
averaging unloaded gauges unless the config gives fixed bias counts:
FT = C·(SG − bias) / counts, rows 0–2 per force, 3–5 per torque.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import canopen
import cantools
import numpy as np

from stagectl.config.can_schema import FORCE_AXES, CanSensorSection
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.pdo import map_pdos
from stagectl.hardware.interface import DriverError

REPLY_TIMEOUT_S = 0.1


def load_dbc(path: Path) -> cantools.database.can.Database:
    """The sensor's DBC, refused with one line if it does not load or lacks a reply."""
    try:
        db = cantools.database.load_file(str(path))
    except (OSError, cantools.database.errors.Error, ValueError) as exc:
        raise DriverError(f"can.sensor.dbc: {path.name}: {exc}") from None
    if not isinstance(db, cantools.database.can.Database):
        raise DriverError(f"can.sensor.dbc: {path.name}: not a CAN database")
    for op in (p.ATI_READ_GAUGES, p.ATI_GAUGES_B, p.ATI_COUNTS, 2, 3, 4):
        try:
            db.get_message_by_frame_id(p.ati_id(p.ATI_DBC_BASE, op))
        except KeyError:
            raise DriverError(
                f"can.sensor.dbc: {path.name}: no message for opcode 0x{op:X}"
                f" (frame 0x{p.ati_id(p.ATI_DBC_BASE, op):03X})"
            ) from None
    return db


class ForceSensor:
    """What the CAN driver needs of any force sensor."""

    kind = "abstract"

    def __init__(self, section: CanSensorSection) -> None:
        self.section = section
        self.max_age_ns = round(section.max_age_s * 1e9)
        self.samples = 0  # complete, well-formed samples received
        self.malformed = 0  # frames dropped: wrong size, out of order, error status
        self.stale = 0  # samples that arrived older than max_age_s
        self.missing = 0  # reads that found no new sample
        self.force_n = 0.0
        self.sample_ns = 0  # when the newest sample was taken (its request, for a polled one)
        self._reported = -1
        self._seen = 0
        # Samples carry no time stamp: the n-th sample answers the n-th request (or
        # SYNC), so a sample is as old as the request it answers. A dropped request
        # makes later samples look older than they are, which errs on the safe side.
        self._requested: deque[int] = deque(maxlen=64)

    def configure(self) -> None: ...

    def request(self) -> None:
        """Called once per tick right after SYNC: the moment this tick's sample is taken."""
        self._requested.append(time.monotonic_ns())

    def _sampled(self, force_n: float) -> None:
        """A fresh, complete sample arrived (notifier thread)."""
        self.force_n = force_n
        self.sample_ns = self._requested.popleft() if self._requested else 0
        self.samples += 1

    def latest(self, now_ns: int) -> tuple[float, int]:
        """(force in N, sample number) as the loop should see them now.

        The number advances only for a new sample younger than max_age_s; the
        force of a sample that is not fresh is never passed on as fresh.
        """
        if self.samples == self._seen:
            self.missing += 1
        elif now_ns - self.sample_ns <= self.max_age_ns:
            self._reported = self.samples
        else:
            self.stale += 1
        self._seen = self.samples
        return self.force_n, self._reported


class AtiCanoemSensor(ForceSensor):
    kind = "ati_canoem"

    def __init__(self, network: canopen.Network, section: CanSensorSection, dbc: Path) -> None:
        super().__init__(section)
        self.network = network
        self.base = section.base_id
        self.db = load_dbc(dbc)  # checked: it has every reply this class decodes
        self._gauge_msgs = {
            op: self.db.get_message_by_frame_id(p.ati_id(p.ATI_DBC_BASE, op))
            for op in (p.ATI_READ_GAUGES, p.ATI_GAUGES_B)
        }
        self.axis = FORCE_AXES.index(section.force_axis)
        self.calibration = np.eye(6)
        self.per_unit = np.ones(6)
        self.bias = np.array(section.bias_counts, dtype=float)
        self._half: tuple[int, int, int, int] | None = None
        self._asking = False  # a start-up request is waiting for its replies
        self._replies: dict[int, bytes] = {}
        self._reply_event = threading.Event()
        self._row = np.zeros(6)  # the chosen axis' calibration row / counts, for the hot path
        for op in (p.ATI_READ_GAUGES, p.ATI_GAUGES_B, p.ATI_COUNTS):
            network.subscribe(p.ati_id(self.base, op), self._on_frame)
        for k in range(3):
            network.subscribe(p.ati_id(self.base, p.ATI_READ_MATRIX + k), self._on_frame)
        self._request_gauges = p.ati_id(self.base, p.ATI_READ_GAUGES)

    # -- start-up -----------------------------------------------------------
    def _ask(self, opcode: int, data: bytes, replies: tuple[int, ...]) -> dict[int, Any]:
        self._replies = {}
        self._reply_event.clear()
        self._asking = True
        try:
            self.network.send_message(p.ati_id(self.base, opcode), data)
            deadline = time.monotonic() + REPLY_TIMEOUT_S
            while not all(r in self._replies for r in replies):
                if not self._reply_event.wait(max(0.0, deadline - time.monotonic())):
                    raise DriverError(
                        f"force sensor (ATI CANOEM, base 0x{self.base:02X}): no reply to opcode"
                        f" 0x{opcode:X} within {REPLY_TIMEOUT_S * 1000:g} ms"
                    )
                self._reply_event.clear()
        finally:
            self._asking = False
        out: dict[int, Any] = {}
        for r in replies:
            msg = self.db.get_message_by_frame_id(p.ati_id(p.ATI_DBC_BASE, r))
            try:
                out[r] = msg.decode(self._replies[r], decode_choices=False)
            except Exception as exc:  # noqa: BLE001 - cantools raises several kinds
                raise DriverError(f"force sensor: bad reply on opcode 0x{r:X}: {exc}") from None
        return out

    def configure(self) -> None:
        s = self.section
        if s.calibration == "read":
            rows = []
            for r in range(6):
                got = self._ask(p.ATI_READ_MATRIX, bytes([r]), (2, 3, 4))
                rows.append([got[2]["C0"], got[2]["C1"], got[3]["C2"], got[3]["C3"]])
                rows[-1] += [got[4]["C4"], got[4]["C5"]]
            self.calibration = np.array(rows, dtype=float)
        else:
            self.calibration = np.array(s.calibration, dtype=float)
        cpf, cpt = s.counts_per_force, s.counts_per_torque
        if cpf is None or cpt is None:
            got = self._ask(p.ATI_COUNTS, b"", (p.ATI_COUNTS,))[p.ATI_COUNTS]
            cpf = cpf or float(got["CountsPerForce"])
            cpt = cpt or float(got["CountsPerTorque"])
        if not cpf or not cpt:
            raise DriverError("force sensor: counts per force/torque of 0 (bad calibration)")
        self.per_unit = np.array([cpf] * 3 + [cpt] * 3, dtype=float)
        if s.tare == "startup":
            gauges = [self._gauges_now() for _ in range(s.tare_samples)]
            self.bias = np.mean(gauges, axis=0)
        self._row = s.sign * self.calibration[self.axis] / self.per_unit[self.axis]

    def _gauges_now(self) -> np.ndarray:
        got = self._ask(p.ATI_READ_GAUGES, b"\x00", (p.ATI_READ_GAUGES, p.ATI_GAUGES_B))
        a, b = got[p.ATI_READ_GAUGES], got[p.ATI_GAUGES_B]
        return np.array([a["SG0"], b["SG1"], a["SG2"], b["SG3"], a["SG4"], b["SG5"]], dtype=float)

    # -- per tick (notifier thread, then the loop) -----------------------------
    def request(self) -> None:
        super().request()
        self.network.send_message(self._request_gauges, b"\x00")

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        opcode = can_id & 0xF
        if opcode in (p.ATI_READ_GAUGES, p.ATI_GAUGES_B):
            self._on_gauges(opcode, data)
        else:
            self._replies[opcode] = bytes(data)
            self._reply_event.set()

    def _on_gauges(self, opcode: int, data: bytes | bytearray) -> None:
        msg = self._gauge_msgs[opcode]
        if len(data) != msg.length:
            self.malformed += 1
            self._half = None
            return
        if self._asking:  # tare at start-up reads the gauges through _ask
            self._replies[opcode] = bytes(data)
            self._reply_event.set()
        v: Any = msg.decode(bytes(data), decode_choices=False, scaling=False)
        if opcode == p.ATI_READ_GAUGES:
            self._half = (v["Status"], v["SG0"], v["SG2"], v["SG4"])
            return
        if self._half is None:
            self.malformed += 1  # the second frame without the first
            return
        status, sg0, sg2, sg4 = self._half
        self._half = None
        if status & p.ATI_STATUS_ANY_ERROR:
            self.malformed += 1
            return
        sg = np.array((sg0, v["SG1"], sg2, v["SG3"], sg4, v["SG5"]), dtype=float)
        self._sampled(float(self._row @ (sg - self.bias)))


class CanopenForceSensor(ForceSensor):
    """A CiA 404-style measuring device: the force in counts at 0x6130sub1, TPDO on SYNC."""

    kind = "canopen"
    ENTRIES = ((p.AI_INPUT_PV, 1, 32),)

    def __init__(
        self, network: canopen.Network, section: CanSensorSection, od: canopen.ObjectDictionary
    ) -> None:
        super().__init__(section)
        self.network = network
        self.node = canopen.RemoteNode(section.node_id, od)
        network.add_node(self.node)
        self.cob = p.TPDO1_BASE + section.node_id
        self.scale = section.sign * section.newton_per_count
        self.bias = section.bias_counts[0]
        network.subscribe(self.cob, self._on_tpdo)

    def configure(self) -> None:
        what = f"force sensor (node {self.node.id})"
        try:
            self.node.nmt.state = "PRE-OPERATIONAL"
            map_pdos(self.network, self.node, what, None, (self.cob, self.ENTRIES))
            if self.section.tare == "startup":
                counts = [
                    int(self.node.sdo[p.AI_INPUT_PV][1].raw)
                    for _ in range(self.section.tare_samples)
                ]
                self.bias = float(np.mean(counts))
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
            raise DriverError(f"{what}: SDO failed: {exc}") from None
        self.node.nmt.state = "OPERATIONAL"

    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 4:
            self.malformed += 1
            return
        counts = int.from_bytes(data, "little", signed=True)
        self._sampled(self.scale * (counts - self.bias))


def make_sensor(
    network: canopen.Network, section: CanSensorSection, od: canopen.ObjectDictionary | None
) -> ForceSensor:
    """The configured sensor; ``od`` is the sensor's object dictionary (CANopen kind)."""
    if section.kind == "ati_canoem":
        return AtiCanoemSensor(network, section, Path(section.dbc))
    assert od is not None
    return CanopenForceSensor(network, section, od)
