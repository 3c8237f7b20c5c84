"""An emulated ATI Net CANOEM force/torque sensor: request in, gauge frames out.

It answers the host's requests as the real interface board does (ATI
9610-05-1030): opcode 0x0 gets two frames with the six strain gauges, 0x2
the calibration matrix row by row, 0x7 the counts per force and torque, 0xF
the firmware version. Replies are big-endian and built here with ``struct``;
the host decodes them with cantools from drivers/sensors/ati-canoem.dbc, so a
disagreement between the DBC and the protocol shows up as wrong forces.

The gauges come from the physics: the force vector has the contact force on
the configured axis and nothing else, and SG = C⁻¹·(FT·counts) + offset,
rounded to int16, so the host's calibration and tare undo exactly what this
does, down to the gauge quantisation.
"""

from __future__ import annotations

import random
import struct
import threading

import canopen
import numpy as np

from stagectl.hardware.can import protocol as p

# A plausible transducer: strong diagonal, a few per cent cross-talk.
CALIBRATION = np.array(
    [
        [5000.0, 60.0, -40.0, 20.0, -15.0, 10.0],
        [-55.0, 5000.0, 35.0, -10.0, 25.0, -20.0],
        [30.0, -45.0, 5000.0, 15.0, -10.0, 5.0],
        [2.0, -1.5, 1.0, 100.0, 2.0, -1.0],
        [-1.0, 2.5, -2.0, -1.5, 100.0, 1.5],
        [1.5, -1.0, 0.5, 1.0, -2.0, 100.0],
    ]
)
COUNTS_PER_FORCE = 1_000_000
COUNTS_PER_TORQUE = 1_000_000
FIRMWARE = (1, 4, 2)


class EmulatedAtiSensor:
    def __init__(
        self, network: canopen.Network, base_id: int, axis: int, sign: int, offsets: list[int]
    ) -> None:
        self.network = network
        self.base = base_id
        self.axis = axis
        self.sign = sign
        self.offsets = np.array(offsets, dtype=float)
        self._inverse = np.linalg.inv(CALIBRATION)
        self._per_unit = [float(COUNTS_PER_FORCE)] * 3 + [float(COUNTS_PER_TORQUE)] * 3
        self._column = [float(v) for v in self._inverse[:, axis]]
        self._offsets = [float(v) for v in self.offsets]
        self.force_n = 0.0
        self.silent = False
        self.late_s = 0.0
        self.malformed = False
        for opcode in (p.ATI_READ_GAUGES, p.ATI_READ_MATRIX, p.ATI_COUNTS, p.ATI_FIRMWARE):
            network.subscribe(p.ati_id(base_id, opcode), self._on_request)

    def sample(self, force_n: float) -> None:
        """The force the gauges feel from now on (set at each SYNC from the physics)."""
        self.force_n = force_n

    def gauges(self) -> list[int]:
        """SG = C⁻¹·(FT·counts) + offset, rounded to int16. Only the configured axis
        carries force, so that is one column of C⁻¹ times one number, in plain floats:
        it runs for every request on the notifier thread, where numpy's per-call cost
        was the larger part of the reply."""
        ft = self.sign * self.force_n * self._per_unit[self.axis]
        return [
            min(max(round(c * ft + o), -32768), 32767)
            for c, o in zip(self._column, self._offsets, strict=True)
        ]

    def _on_request(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) > 1:
            return  # a reply of another board on a shared ID; requests carry 0 or 1 byte
        if self.silent:
            return
        frames = self._replies(can_id & 0xF, data)
        if self.late_s > 0:
            threading.Timer(self.late_s, self._send, (frames,)).start()
        else:
            self._send(frames)

    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        for opcode, payload in frames:
            self.network.send_message(p.ati_id(self.base, opcode), payload)

    def _replies(self, opcode: int, data: bytes | bytearray) -> list[tuple[int, bytes]]:
        if opcode == p.ATI_READ_GAUGES:
            sg = self.gauges()
            a = struct.pack(">Hhhh", 0, sg[0], sg[2], sg[4])
            b = struct.pack(">hhh", sg[1], sg[3], sg[5])
            if self.malformed:
                a, b = a[:5], bytes(random.getrandbits(8) for _ in range(random.randint(0, 8)))
            return [(p.ATI_READ_GAUGES, a), (p.ATI_GAUGES_B, b)]
        if opcode == p.ATI_READ_MATRIX and data and data[0] < 6:
            row = CALIBRATION[data[0]]
            return [
                (p.ATI_READ_MATRIX + k, struct.pack(">ff", row[2 * k], row[2 * k + 1]))
                for k in range(3)
            ]
        if opcode == p.ATI_COUNTS:
            return [(p.ATI_COUNTS, struct.pack(">II", COUNTS_PER_FORCE, COUNTS_PER_TORQUE))]
        if opcode == p.ATI_FIRMWARE:
            return [(p.ATI_FIRMWARE, struct.pack(">BBH", *FIRMWARE))]
        return []
