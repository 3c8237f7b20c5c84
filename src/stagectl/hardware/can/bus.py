"""Open the python-can bus the config names, and watch it for errors.

:class:`BusMonitor` is a python-can listener beside canopen's own: it sees
every frame, counts them, and decodes the error frames interfaces deliver in
SocketCAN's format (linux/can/error.h): controller warning/passive states,
bus-off, restarts and the error counters. canopen drops error frames, so
without this the host would not know the bus is failing until a device goes
silent. Counters are plain ints written by the notifier thread and read by
the control loop; no locks on that path.
"""

from __future__ import annotations

from collections.abc import Container

import can

from stagectl.config.can_schema import CanSection
from stagectl.hardware import fault_codes as fc
from stagectl.hardware.can import protocol as p
from stagectl.hardware.interface import DriverError

BUS_ACTIVE, BUS_WARNING, BUS_PASSIVE, BUS_OFF = 0, 1, 2, 3
BUS_STATE_NAMES = ("error-active", "error-warning", "error-passive", "bus-off")


def open_bus(section: CanSection, interface: str, channel: str) -> can.BusABC:
    """``interface``/``channel``: the section's own, or where an emulator shares its bus."""
    try:
        return can.Bus(
            interface=interface,
            channel=channel,
            bitrate=section.bitrate,
            receive_own_messages=False,
        )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise DriverError(f"can: cannot open {interface} channel {channel!r}: {exc}") from None


class BusMonitor(can.Listener):
    def __init__(self, known_ids: Container[int] = frozenset()) -> None:
        self.frames = 0
        self.error_frames = 0
        self.unknown_frames = 0
        self.tx_errors = 0
        self.rx_errors = 0
        self.state = BUS_ACTIVE
        self.bus_off_count = 0
        self.known_ids = known_ids

    def on_message_received(self, msg: can.Message) -> None:
        self.frames += 1
        if msg.is_error_frame:
            self._error(msg)
        elif msg.is_extended_id or msg.arbitration_id not in self.known_ids:
            self.unknown_frames += 1

    def _error(self, msg: can.Message) -> None:
        self.error_frames += 1
        can_id, data = msg.arbitration_id, bytes(msg.data) + bytes(8)
        if can_id & p.CAN_ERR_CNT:
            self.tx_errors, self.rx_errors = data[6], data[7]
        if can_id & p.CAN_ERR_BUSOFF:
            self.state = BUS_OFF
            self.bus_off_count += 1
        elif can_id & p.CAN_ERR_RESTARTED:
            self.state = BUS_ACTIVE
        elif can_id & p.CAN_ERR_CRTL:
            ctrl = data[1]
            if ctrl & (p.CAN_ERR_CRTL_RX_PASSIVE | p.CAN_ERR_CRTL_TX_PASSIVE):
                self.state = max(self.state, BUS_PASSIVE)
            elif ctrl & (p.CAN_ERR_CRTL_RX_WARNING | p.CAN_ERR_CRTL_TX_WARNING):
                self.state = max(self.state, BUS_WARNING)
            elif ctrl & p.CAN_ERR_CRTL_ACTIVE:
                self.state = BUS_ACTIVE

    def on_error(self, exc: Exception) -> None:
        """The interface's receive thread failed: the bus is gone for us."""
        self.state = BUS_OFF

    @property
    def fault_code(self) -> int:
        """An EMCY-style code for the supervisor, 0 while the bus is usable."""
        if self.state == BUS_OFF:
            return fc.EMCY_BUS_OFF
        if self.state == BUS_PASSIVE:
            return fc.EMCY_ERROR_PASSIVE
        return 0
