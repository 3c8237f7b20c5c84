"""One emulated CiA 402 servo drive: a canopen LocalNode with the 402 state machine.

canopen's LocalNode gives the SDO server, NMT slave, heartbeat producer and
EMCY producer; the 402 behaviour is ours, in its read/write callbacks:
- the state machine follows the controlword (CiA 402 Fig. 5), including the
  fault reset edge and quick stop; the quick stop option code 0x605A decides
  where a quick stop ends: 0 in SWITCH ON DISABLED at once, 1-4 there once the
  axis has stopped (transition 12, at the next SYNC: this drive stops at once),
  5-8 in QUICK STOP ACTIVE, the only options from which "enable operation"
  returns to OPERATION ENABLED (transition 16);
- in OPERATION ENABLED with mode 8 (CSP) the drive follows the target taken at
  SYNC; in any other state it holds the position it had when it stopped;
- the following error (0x6065 window, 0x6066 time-out) latches a fault, and
  faults go out as EMCY with 0x603F and the error register set.
- in mode 6 (homing) the rising edge of controlword bit 4 starts the method
  0x6098 names; the rig moves the axis (it knows where the switch is) and
  statusword bits 12 and 10 say when it is done. Until then an axis whose
  config homes reads from an unknown zero (``zero_counts``).
The PDO service is :class:`EmulatedNode`'s: the mapping is whatever the master
wrote by SDO, so a wrong mapping shows up as wrong data.
"""

from __future__ import annotations

import struct
from typing import Any

import canopen

from stagectl.hardware import fault_codes as fc
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can_emulator.node import EmulatedNode

ERROR_REGISTER = 0x1001
#: Homing methods this drive knows (0x6098): the limit switches, and "here".
HOMING_METHODS = frozenset({17, 18, 35, 37})
ABORT_VALUE_RANGE = 0x06090030  # SDO abort: value range of parameter exceeded
#: 0x605A values this drive has (CiA 402: -32768..-1 manufacturer's, none here; 9.. reserved)
QUICK_STOP_OPTIONS = range(0, 9)
STAYS_IN_QUICK_STOP = range(5, 9)
#: objects whose writes outside these values abort: (its format, the values)
_RANGES: dict[int, tuple[str, range | frozenset[int]]] = {
    p.HOMING_METHOD: ("<b", HOMING_METHODS),
    p.QUICK_STOP_OPTION: ("<h", QUICK_STOP_OPTIONS),
    # 0 coast, 1 slow-down ramp, 2 quick stop ramp, 3/4 current/voltage limit: each
    # ends in FAULT; this drive's axis stops at once whichever (it has no load to coast)
    p.FAULT_REACTION_OPTION: ("<h", range(0, 5)),
}


class EmulatedDrive(EmulatedNode):
    def __init__(self, network: canopen.Network, node_id: int, eds_path: str) -> None:
        super().__init__(network, node_id, eds_path)
        self.state = "SWITCH ON DISABLED"
        self.mode = 0
        self.controlword = 0
        self.actual_counts = 0
        self.hold_counts = 0  # where the drive holds when it is not following
        self.target_counts = 0  # taken over at SYNC
        self.fault_code = 0
        self.following_since_ns: int | None = None  # outside the window since then
        self.lost_producers: set[int] = set()  # heartbeats 0x1016 watches that stopped
        self.refuse_enable = False  # injected: enabling never completes
        self.sdo_abort_index: int | None = None  # injected: writes to this object abort
        self.zero_counts = 0  # what the encoder reads minus the true position, in counts
        self.homing_requested = False  # bit 4 rose in mode 6: the rig starts the method
        self.homing_attained = False
        self.homing_active = False

    def boot(self, position_counts: int = 0) -> None:
        self.actual_counts = self.hold_counts = self.target_counts = position_counts
        super().boot()

    # -- object dictionary callbacks --------------------------------------
    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == p.STATUSWORD:
            return self.statusword
        if index == p.POSITION_ACTUAL:
            return self.actual_counts
        if index == p.MODES_DISPLAY:
            return self.mode
        if index == p.ERROR_CODE:
            return self.fault_code
        if index == ERROR_REGISTER:
            return 0x01 if self.fault_code else 0
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if index == self.sdo_abort_index:
            raise canopen.SdoAbortedError(0x08000020)  # data cannot be stored
        if index == p.CONTROLWORD:
            self._controlword(struct.unpack("<H", data)[0])
        elif (
            index in _RANGES and struct.unpack(_RANGES[index][0], data)[0] not in _RANGES[index][1]
        ):
            raise canopen.SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == p.MODES_OF_OPERATION:
            self.mode = struct.unpack("<b", data)[0]
            self.hold_counts = self.actual_counts  # a new mode starts from where it is
        elif index == p.TARGET_POSITION:
            self.target_counts = struct.unpack("<i", data)[0]

    # -- the 402 state machine ---------------------------------------------
    @property
    def statusword(self) -> int:
        mask_value = p.SW_STATES[self.state][1]
        sw = mask_value | (1 << 4 if self.state in _POWERED else 0) | (1 << 9)  # remote
        if self.state == "OPERATION ENABLED" and self.mode == p.MODE_CSP:
            sw |= p.SW_TARGET_FOLLOWED
        if self.mode == p.MODE_HOMING:
            sw |= p.SW_HOMING_ATTAINED if self.homing_attained else 0
            sw |= 0 if self.homing_active else p.SW_TARGET_REACHED
        if self.fault_code == fc.EMCY_FOLLOWING_ERROR:
            sw |= p.SW_FOLLOWING_ERROR
        return sw

    def _controlword(self, cw: int) -> None:
        previous, self.controlword = self.controlword, cw
        s = self.state
        start = cw & p.CW_HOMING_START and not previous & p.CW_HOMING_START
        if start and s == "OPERATION ENABLED" and self.mode == p.MODE_HOMING:
            self.homing_requested, self.homing_attained = True, False
        if s == "FAULT":
            if cw & p.CW_FAULT_RESET and not previous & p.CW_FAULT_RESET:
                self.fault_code = 0
                self.node.emcy.reset()  # EMCY 0x0000: a master's active error clears
                self._enter("SWITCH ON DISABLED")
            return
        if s == "FAULT REACTION ACTIVE":
            return
        if cw & 0x02 == 0:  # disable voltage
            self._enter("SWITCH ON DISABLED")
        elif cw & 0x06 == 0x02:  # quick stop
            if s == "OPERATION ENABLED":
                self._quick_stop()  # transition 11
            elif s != "QUICK STOP ACTIVE":  # a quick stop under way goes on
                self._enter("SWITCH ON DISABLED")  # transitions 7 and 10
        elif cw & 0x87 == 0x06:  # shutdown
            if s in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                self._enter("READY TO SWITCH ON")
        elif cw & 0x8F == 0x07:  # switch on / disable operation
            if s in ("READY TO SWITCH ON", "OPERATION ENABLED"):
                self._enter("SWITCHED ON")
        elif cw & 0x8F == 0x0F and (
            s in ("READY TO SWITCH ON", "SWITCHED ON")
            or (s == "QUICK STOP ACTIVE" and self.quick_stop_option in STAYS_IN_QUICK_STOP)
        ):
            self._enter("SWITCHED ON" if self.refuse_enable else "OPERATION ENABLED")

    @property
    def quick_stop_option(self) -> int:
        """0x605A as stored; the EDS's default until the master writes it."""
        # without the object, CiA 402's default 2: the quick stop ramp, then disabled
        return self.stored_signed_or(p.QUICK_STOP_OPTION, 0, 2)

    def _quick_stop(self) -> None:
        """From OPERATION ENABLED, as 0x605A says: option 0 disables the drive function
        at once; any other enters QUICK STOP ACTIVE and stops the axis (at once here)."""
        if self.quick_stop_option == 0:
            self._enter("SWITCH ON DISABLED")
        else:
            self._enter("QUICK STOP ACTIVE")

    def _enter(self, state: str) -> None:
        if self.state == "OPERATION ENABLED" and state != self.state:
            self.hold_counts = self.actual_counts  # stop following: hold where it is
            self.homing_requested = self.homing_active = False  # a stop ends a homing
        self.state = state

    def fault(self, code: int) -> None:
        """Latch a fault: FAULT REACTION ACTIVE → FAULT, EMCY out, hold position."""
        self._enter("FAULT REACTION ACTIVE")
        self.fault_code = code
        if not self.stopped:  # CiA 301: no EMCY in NMT STOPPED; the fault stays latched
            self.node.emcy.send(code, 0x01)
        self._enter("FAULT")

    # -- consumer heartbeat (CiA 301 0x1016) and abort connection (CiA 402 0x6007) --
    def watch_heartbeats(self, heard: dict[int, int], now_ns: int) -> None:
        """Each producer 0x1016 names, watched from its first heartbeat on (CiA 301):
        silent for longer than its time, the drive signals EMCY 0x8130 and does what
        0x6007 says; once per loss, until that producer is heard again."""
        for sub in range(1, (self.stored_or_none(p.HEARTBEAT_CONSUMER, 0) or 0) + 1):
            entry = self.stored_or_none(p.HEARTBEAT_CONSUMER, sub) or 0
            producer, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
            last = heard.get(producer)
            if not producer or not ms or last is None:
                continue
            if now_ns - last <= ms * 1_000_000:
                self.lost_producers.discard(producer)
            elif producer not in self.lost_producers:
                self.lost_producers.add(producer)
                self._master_lost()

    def _master_lost(self) -> None:
        code = self.stored_signed_or(p.ABORT_CONNECTION, 0, 0)
        if code == p.ABORT_CODES["fault"]:
            self.fault(fc.EMCY_HEARTBEAT)
            return
        if not self.stopped:  # communication error (bit 4) + generic
            self.node.emcy.send(fc.EMCY_HEARTBEAT, 0x11)
        if self.state not in _POWERED:
            return
        if code == p.ABORT_CODES["quick_stop"]:
            if self.state == "OPERATION ENABLED":
                self._quick_stop()
        elif code == p.ABORT_CODES["disable_voltage"]:
            self._enter("SWITCH ON DISABLED")

    def _on_reset(self, application: bool) -> None:
        if application:  # RESET NODE: the drive's application starts over
            self.fault_code = 0
            self.controlword = 0
            self.mode = 0
            self.hold_counts = self.target_counts = self.actual_counts
            self.state = "SWITCH ON DISABLED"
            self.homing_attained = self.homing_requested = self.homing_active = False

    # -- per SYNC --------------------------------------------------------
    def on_sync(self, window_counts: int, timeout_ms: int, now_ns: int) -> int:
        """Apply the RPDOs, check the following error; returns the position to drive to.

        The error must stay outside 0x6065's window for 0x6066's time, as on a real
        drive: measured in time, not in SYNCs, so a master that sends SYNC slower
        than its own configured cycle still gets the fault on time.
        """
        self.apply_rpdos()
        if self.state == "QUICK STOP ACTIVE" and self.quick_stop_option not in STAYS_IN_QUICK_STOP:
            self._enter("SWITCH ON DISABLED")  # transition 12: the axis has stopped
        if self.state != "OPERATION ENABLED" or self.mode != p.MODE_CSP:
            self.following_since_ns = None
            return self.hold_counts
        if abs(self.target_counts - self.actual_counts) > window_counts:
            if self.following_since_ns is None:
                self.following_since_ns = now_ns
            elif now_ns - self.following_since_ns >= timeout_ms * 1_000_000:
                self.following_since_ns = None
                self.fault(fc.EMCY_FOLLOWING_ERROR)
                return self.hold_counts
        else:
            self.following_since_ns = None
        return self.target_counts


_POWERED = frozenset(
    {"SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"}
)
