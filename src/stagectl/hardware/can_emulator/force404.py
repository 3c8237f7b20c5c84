"""An emulated CiA 404-style force sensor: the force in counts at 0x6130sub1, TPDO on SYNC.

The mapping and the transmission type are whatever the master configured by
SDO (:class:`EmulatedNode`). The value is the physics' sensor reading
divided by newton_per_count along the configured sign, plus a fixed offset,
so the host's scale and tare undo it to the count.
"""

from __future__ import annotations

import threading
from typing import Any

import canopen

from stagectl.hardware.can import protocol as p
from stagectl.hardware.can_emulator.node import EmulatedNode


class EmulatedForceNode(EmulatedNode):
    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        eds_path: str,
        newton_per_count: float,
        sign: int,
        offset_counts: int,
    ) -> None:
        super().__init__(network, node_id, eds_path)
        self.per_count = newton_per_count
        self.sign = sign
        self.offset = offset_counts
        self.force_n = 0.0
        self.late_s = 0.0
        self.malformed = False

    def sample(self, force_n: float) -> None:
        self.force_n = force_n

    @property
    def counts(self) -> int:
        return round(self.sign * self.force_n / self.per_count) + self.offset

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        return self.counts if index == p.AI_INPUT_PV and subindex == 1 else None

    def on_sync(self) -> None:
        self.apply_rpdos()
        if self.malformed and self.operational:
            for m in self.tpdos:
                if m.cob_id is not None:  # an enabled map always has one
                    self.network.send_message(m.cob_id, b"\x01\x02\x03")  # 3 bytes for an INTEGER32
        elif self.late_s > 0:
            threading.Timer(self.late_s, self.transmit).start()
        else:
            self.transmit()
