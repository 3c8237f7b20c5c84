"""One CiA 402 servo drive, host side: bring-up by SDO, then CSP on SYNC.

Bring-up (:meth:`Cia402Axis.configure`, :meth:`enable`) runs before the timed
loop and may block: NMT to PRE-OPERATIONAL, heartbeat producer, mode 8 (CSP),
interpolation period, following-error window and software limits, each
written by SDO and read back, because drives silently clamp or ignore values;
then the PDO mapping (RPDO1 = controlword + target, TPDO1 = statusword +
position actual, transmission type 1) through canopen's PDO API, read back
too; then NMT OPERATIONAL. Enabling walks the 402 state machine by SDO with
the target first set to the actual position, so the drive does not jump to a
stale target, and reads 0x6061 back rather than trusting the setter.

We do not use canopen's BaseNode402 state setter: with a synchronous
statusword TPDO it waits for TPDOs that only come when SYNC runs, and SYNC is
the control loop's, which is not running yet (../shared/CAN.md).

Cyclic (:meth:`send`, the TPDO callback) is a struct pack/unpack per frame:
the layout is the one :func:`.pdo.map_pdos` mapped and verified.
"""

from __future__ import annotations

import time

import canopen
from canopen.emcy import EmcyError

from stagectl.config.can_schema import CanAxisSection
from stagectl.hardware import fault_codes as fc
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.pdo import map_pdos
from stagectl.hardware.can.scaling import AxisScale
from stagectl.hardware.interface import DriverError

POLL_S = 0.005


class Cia402Axis:
    def __init__(
        self,
        network: canopen.Network,
        name: str,
        section: CanAxisSection,
        od: canopen.ObjectDictionary,
        period_s: float,
        sdo_timeout_s: float,
        bringup_timeout_s: float,
        heartbeat_tolerance: float,
        pdo_timeout_ticks: int,
        host_node_id: int,
    ) -> None:
        self.name = name
        self.host_node_id = host_node_id
        self.section = section
        self.scale = AxisScale.of(
            section.encoder_counts_per_rev,
            section.gear_ratio,
            section.lead_mm_per_rev,
            section.direction,
        )
        self.period_s = period_s
        self.bringup_timeout_s = bringup_timeout_s
        self.node = canopen.RemoteNode(section.node_id, od)
        network.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        self.network = network
        self.rpdo_cob = p.RPDO1_BASE + section.node_id
        self.tpdo_cob = p.TPDO1_BASE + section.node_id
        self.heartbeat_lost_ns = round(heartbeat_tolerance * section.heartbeat_ms * 1e6)
        self.pdo_timeout_ticks = pdo_timeout_ticks
        self._silent_ticks = 0
        self._tpdos_seen = 0
        # Written by the notifier thread, read by the loop.
        self.statusword = 0
        self.position_counts = 0
        self.tpdos = 0
        self.malformed = 0
        self.heartbeat_ns = 0
        self.heartbeats = 0
        self.nmt_state = -1
        self.emcy_count = 0
        self.emcy_code = 0  # the last EMCY with an error (not an error reset)
        self.controlword = p.CW_SHUTDOWN
        self.target_counts = 0
        # An absolute axis is homed from power-on; a cia402 one once homing.py says so.
        self.homed = section.homing.mode == "absolute"
        network.subscribe(self.tpdo_cob, self._on_tpdo)
        # canopen's RemoteNode already listens to the heartbeat: we take its callback
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self.node.emcy.add_callback(self._on_emcy)

    # -- receive (notifier thread) ------------------------------------------
    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != p.TPDO_LAYOUT.size:
            self.malformed += 1
            return
        self.statusword, self.position_counts = p.TPDO_LAYOUT.unpack(data)
        self.tpdos += 1

    def _on_heartbeat(self, state: int) -> None:
        self.heartbeat_ns = time.monotonic_ns()  # our clock, not the frame's timestamp
        self.heartbeats += 1
        self.nmt_state = state

    def _on_emcy(self, error: EmcyError) -> None:
        self.emcy_count += 1
        if error.code & 0xFF00:
            self.emcy_code = error.code

    # -- SDO helpers ------------------------------------------------------------
    def _what(self, index: int, sub: int | None) -> str:
        od = self.node.object_dictionary
        name = getattr(od.get(index), "name", "?")
        where = f"0x{index:04X}" + (f"sub{sub}" if sub is not None else "")
        return f"drive {self.name} (node {self.node.id}): {where} {name}"

    def _var(self, index: int, sub: int | None) -> canopen.sdo.base.Variable:
        v = self.node.sdo[index]
        return v[sub] if sub is not None else v  # type: ignore[no-any-return]

    def read(self, index: int, sub: int | None = None) -> int:
        try:
            return int(self._var(index, sub).raw)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
            raise DriverError(f"{self._what(index, sub)}: SDO read failed: {exc}") from None

    def write(self, index: int, sub: int | None, value: int, check: bool = True) -> None:
        """SDO write, then read back: a drive that clamps or ignores a value is an error."""
        try:
            self._var(index, sub).raw = value
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
            raise DriverError(
                f"{self._what(index, sub)}: SDO write of {value} failed: {exc}"
            ) from None
        if check:
            back = self.read(index, sub)
            if back != value:
                raise DriverError(f"{self._what(index, sub)}: wrote {value}, drive reports {back}")

    # -- bring-up -------------------------------------------------------------
    def configure(self, limits_mm: tuple[float, float]) -> None:
        node, od = self.node, self.node.object_dictionary
        node.nmt.state = "PRE-OPERATIONAL"
        self.write(p.HEARTBEAT_PRODUCER, None, self.section.heartbeat_ms)
        self._wait_heartbeat()
        self._watch_host()
        self.write(p.MODES_OF_OPERATION, None, p.MODE_CSP, check=False)
        if p.QUICK_STOP_OPTION in od:
            self.write(p.QUICK_STOP_OPTION, None, p.QUICK_STOP_OPTIONS[self.section.quick_stop])
        if p.FAULT_REACTION_OPTION in od:
            # its own fault stops the axis on the quick stop ramp, not coasting (0 on
            # some drives): a coasting Z under a pressing tool is not stopped
            self.write(p.FAULT_REACTION_OPTION, None, p.FAULT_REACTION_QUICK_STOP)
        period_us = round(self.period_s * 1e6)
        if p.INTERPOLATION_PERIOD in od:
            value, exponent = _interpolation_period(period_us)
            self.write(p.INTERPOLATION_PERIOD, 1, value)
            self.write(p.INTERPOLATION_PERIOD, 2, exponent)
        if p.CYCLE_PERIOD in od:
            self.write(p.CYCLE_PERIOD, None, period_us)
        if p.FOLLOWING_ERROR_WINDOW in od:
            window = round(self.section.following_error_window_mm * abs(self.scale.counts_per_mm))
            self.write(p.FOLLOWING_ERROR_WINDOW, None, window)
        lo, hi = sorted(self.scale.to_counts(x) for x in limits_mm)
        self.write(p.SOFTWARE_LIMITS, 1, lo)
        self.write(p.SOFTWARE_LIMITS, 2, hi)
        map_pdos(
            self.network,
            self.node,
            f"drive {self.name}",
            (self.rpdo_cob, p.RPDO_ENTRIES),
            (self.tpdo_cob, p.TPDO_ENTRIES),
        )
        node.nmt.state = "OPERATIONAL"

    def _watch_host(self) -> None:
        """The drive watches the host's heartbeat (0x1016) and stops per 0x6007 when it
        ends; both written and read back. A drive without them is refused unless the
        config says it does not watch (consumer_heartbeat_ms = 0)."""
        ms = self.section.consumer_heartbeat_ms
        od = self.node.object_dictionary
        if ms == 0:
            if p.HEARTBEAT_CONSUMER in od:
                self.write(p.HEARTBEAT_CONSUMER, 1, 0)
            return
        for index in (p.HEARTBEAT_CONSUMER, p.ABORT_CONNECTION):
            if index not in od:
                raise DriverError(
                    f"drive {self.name} (node {self.node.id}): its EDS has no 0x{index:04X},"
                    f" so it cannot watch the host; set can.{self.name}.consumer_heartbeat_ms"
                    " = 0 to run without"
                )
        self.write(p.ABORT_CONNECTION, None, p.ABORT_CODES[self.section.abort_connection])
        self.write(p.HEARTBEAT_CONSUMER, 1, (self.host_node_id << 16) | ms)

    def unwatch_host(self) -> None:
        """Stop watching the host's heartbeat (0x1016 sub1 = 0), before it ends on purpose."""
        if (
            self.section.consumer_heartbeat_ms
            and p.HEARTBEAT_CONSUMER in self.node.object_dictionary
        ):
            self.write(p.HEARTBEAT_CONSUMER, 1, 0, check=False)

    def _wait_heartbeat(self) -> None:
        timeout_s = max(self.bringup_timeout_s, 3 * self.heartbeat_lost_ns / 1e9)
        try:
            self.node.nmt.wait_for_heartbeat(timeout_s)
        except canopen.nmt.NmtError:
            raise DriverError(
                f"drive {self.name} (node {self.node.id}): no heartbeat after setting 0x1017"
                f" to {self.section.heartbeat_ms} ms"
            ) from None

    def _wait_state(self, want: str, step: str) -> None:
        deadline = time.monotonic() + self.bringup_timeout_s
        while True:
            sw = self.read(p.STATUSWORD)
            if p.state_name(sw) == want:
                return
            if time.monotonic() > deadline:
                raise DriverError(
                    f"drive {self.name} (node {self.node.id}) refused {step}: still"
                    f" {p.state_name(sw)} (statusword 0x{sw:04X}) after"
                    f" {self.bringup_timeout_s:g} s"
                )
            time.sleep(POLL_S)

    def enable(self) -> None:
        """Fault reset if needed, target := actual, then up to OPERATION ENABLED in CSP."""
        state = p.state_name(self.read(p.STATUSWORD))
        if state == "FAULT":
            self.reset_fault()
        elif state not in ("SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON"):
            # e.g. QUICK STOP ACTIVE after a safe stop: only "disable voltage" leaves it
            # toward the start of the enable sequence (CiA 402 transition 12).
            self.write(p.CONTROLWORD, None, p.CW_DISABLE_VOLTAGE, check=False)
            self._wait_state("SWITCH ON DISABLED", "DISABLE VOLTAGE → SWITCH ON DISABLED")
        actual = self.read(p.POSITION_ACTUAL)
        self.write(p.TARGET_POSITION, None, actual)
        self.position_counts = self.target_counts = actual
        mode = self.read(p.MODES_DISPLAY)
        if mode != p.MODE_CSP:  # a homing that was stopped leaves the drive in mode 6
            self.write(p.MODES_OF_OPERATION, None, p.MODE_CSP, check=False)
            mode = self.read(p.MODES_DISPLAY)
        if mode != p.MODE_CSP:
            raise DriverError(
                f"drive {self.name}: 0x6061 reports mode {mode}, not {p.MODE_CSP} (CSP)"
            )
        self.emcy_code = 0
        for cw, want, step in (
            (p.CW_SHUTDOWN, "READY TO SWITCH ON", "SHUTDOWN → READY TO SWITCH ON"),
            (p.CW_SWITCH_ON, "SWITCHED ON", "SWITCH ON → SWITCHED ON"),
            (p.CW_ENABLE, "OPERATION ENABLED", "ENABLE OPERATION → OPERATION ENABLED"),
        ):
            self.write(p.CONTROLWORD, None, cw, check=False)
            self._wait_state(want, step)
        self.controlword = p.CW_ENABLE
        self.statusword = self.read(p.STATUSWORD)

    def reset_fault(self) -> None:
        self.write(p.CONTROLWORD, None, 0, check=False)
        self.write(p.CONTROLWORD, None, p.CW_FAULT_RESET, check=False)
        self._wait_state("SWITCH ON DISABLED", "FAULT RESET → SWITCH ON DISABLED")
        self.emcy_code = 0

    def disable(self) -> None:
        """Best effort on the way down: disable voltage by SDO, NMT back to PRE-OPERATIONAL."""
        self.controlword = p.CW_DISABLE_VOLTAGE
        self.write(p.CONTROLWORD, None, p.CW_DISABLE_VOLTAGE, check=False)
        self.node.nmt.state = "PRE-OPERATIONAL"

    # -- per tick ----------------------------------------------------------------
    def send(self) -> None:
        """The RPDO for the coming SYNC: controlword and target."""
        self.network.send_message(
            self.rpdo_cob, p.RPDO_LAYOUT.pack(self.controlword, self.target_counts)
        )

    def restart_watchdogs(self) -> None:
        """The TPDO watchdog counts from the first cyclic tick, not from bring-up."""
        self._silent_ticks = 0
        self._tpdos_seen = self.tpdos

    def fault_code(self, now_ns: int) -> int:
        """0 while healthy, else an EMCY-style code naming what is wrong. Once per tick."""
        self._silent_ticks = self._silent_ticks + 1 if self.tpdos == self._tpdos_seen else 0
        self._tpdos_seen = self.tpdos
        if self._silent_ticks >= self.pdo_timeout_ticks:
            return fc.EMCY_PDO_TIMEOUT
        if self.heartbeat_ns and now_ns - self.heartbeat_ns > self.heartbeat_lost_ns:
            return fc.EMCY_HEARTBEAT
        if self.statusword & p.SW_FAULT or self.emcy_code:
            return self.emcy_code or fc.EMCY_DEVICE_GENERIC
        return 0

    @property
    def position_mm(self) -> float:
        return self.scale.to_mm(self.position_counts)


def _interpolation_period(period_us: int) -> tuple[int, int]:
    """0x60C2 as (value, exponent): value·10^exponent s, value an unsigned byte."""
    for exponent in (-3, -4, -5, -6):
        value = period_us / 10 ** (exponent + 6)
        if value == int(value) and 0 < value <= 255:
            return int(value), exponent
    raise DriverError(f"a control period of {period_us} µs cannot be written to 0x60C2")
