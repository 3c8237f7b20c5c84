"""The emulator's in-process bus: python-can's virtual bus without the deep copy.

python-can's VirtualBus hands every receiver a ``copy.deepcopy`` of each frame
sent (11 µs a frame here); at 500 Hz the emulated rig puts a dozen frames a
cycle through two such buses (its own and the one python-can-remote shares), so
the copies alone took a fifth of the emulator's CPU. A frame is built again
from its fields instead (2.6 µs): same queues, same channels, same semantics,
so a plain ``interface="virtual"`` bus on the channel still sees every frame.

Registered as python-can interface ``stagectl-loopback`` (pyproject's
``can.interface`` entry point), so python-can-remote's server can open it by
name.
"""

from __future__ import annotations

import queue
import time
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

INTERFACE = "stagectl-loopback"


class LoopbackBus(VirtualBus):
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        # python-can 4.6's VirtualBus.send, with its deepcopy replaced; it offers no
        # hook for the copy alone
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            frame = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=bytearray(msg.data),
                is_fd=msg.is_fd,
                is_rx=bus_queue is not self.queue,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            try:
                bus_queue.put(frame, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


def open_loopback(channel: str, **config: Any) -> LoopbackBus:
    return LoopbackBus(channel=channel, receive_own_messages=False, **config)
