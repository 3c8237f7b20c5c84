"""The CAN backend behind the driver interface: two CiA 402 drives and a force sensor.

Per tick, on the loop's thread (nothing here blocks):
- ``read``: the newest TPDOs and sensor sample the notifier thread decoded,
  the bus state, the heartbeats and EMCYs folded into one drive_fault code;
- ``write``: both RPDOs (controlword + target), then SYNC, then the sensor
  request. SYNC comes from here, once per tick, not from canopen's timer
  thread (about 1.2 ms of jitter, ../shared/CAN.md), so the drives' cycle is
  the control loop's cycle.
The feed axis is commanded as a velocity by the supervisor; in CSP it gets a
position every cycle, integrated here within the feed's acceleration limit.

A ``companion`` is something to start before bring-up and stop after close,
whose bus the backend then opens: the emulated rig in its own process when the
config asks for one. This module never imports it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import canopen

from stagectl.config.schema import RunConfig
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.bus import BusMonitor, open_bus
from stagectl.hardware.can.busload import BusLoad, Frame, bus_load
from stagectl.hardware.can.cia402 import Cia402Axis
from stagectl.hardware.can.eds import EdsError, check_drive_od, load_od
from stagectl.hardware.can.homing import HomingJob, write_homing
from stagectl.hardware.can.host_heartbeat import HostHeartbeat
from stagectl.hardware.can.pace import Pace, check_pace
from stagectl.hardware.can.sensors import ForceSensor, load_dbc, make_sensor
from stagectl.hardware.interface import (
    Driver,
    DriverError,
    Homing,
    StageCommand,
    StageReading,
)

#: How long the host's heartbeat goes on from bring-up without a tick: the control
#: process's start (its supervisor built, real-time set up, the parent told) takes
#: well under a second; a start that hangs longer lets the drives stop.
FIRST_TICK_BOUND_S = 10.0


class Companion(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def inject(self, kind: str, **params: float) -> None: ...
    def start_run_clock(self, after_syncs: int) -> None: ...
    def endpoint(self) -> tuple[str, str]:
        """The python-can interface and channel its bus is reached by, once started."""
        ...


def cycle_frames(cfg: RunConfig) -> list[Frame]:
    """The frames one control cycle puts on the bus (heartbeats as fractions)."""
    assert cfg.can is not None
    c = cfg.can
    period_ms = 1000.0 / cfg.run.rate_hz
    frames = [
        Frame("SYNC", 0),
        Frame("RPDO z", 6),
        Frame("RPDO x", 6),
        Frame("TPDO z", 6),
        Frame("TPDO x", 6),
    ]
    if c.sensor.kind == "ati_canoem":
        frames += [Frame("ATI request", 1), Frame("ATI gauges A", 8), Frame("ATI gauges B", 6)]
    else:
        frames.append(Frame("sensor TPDO", 4))
    for name, axis in (("z", c.z), ("x", c.x)):
        frames.append(Frame(f"heartbeat {name}", 1, period_ms / axis.heartbeat_ms))
    frames.append(Frame("host heartbeat", 1, min(1.0, period_ms / c.host_heartbeat_ms)))
    return frames


def check_bus_load(cfg: RunConfig) -> BusLoad:
    assert cfg.can is not None
    load = bus_load(cycle_frames(cfg), cfg.run.rate_hz, cfg.can.bitrate)
    if load.fraction > 1.0:
        raise DriverError(
            f"can: refusing to start: {load.describe()}; at most {load.max_rate_hz:.0f} Hz fits"
            " this bus: lower run.rate_hz or raise can.bitrate"
        )
    return load


def drive_od(field: str, eds: str, node_id: int) -> canopen.ObjectDictionary:
    """A drive's object dictionary, refused (naming the object) if the backend cannot use it."""
    try:
        od = load_od(eds, node_id)
    except EdsError as exc:
        raise DriverError(f"{field}: {exc}") from None
    errors = [f for f in check_drive_od(od) if f.severity == "error"]
    if errors:
        raise DriverError(f"{field}: {Path(eds).name}: {errors[0]}")
    return od


def sensor_od(cfg: RunConfig) -> canopen.ObjectDictionary | None:
    assert cfg.can is not None
    se = cfg.can.sensor
    if se.kind != "canopen":
        return None
    try:
        od = load_od(se.eds, se.node_id)
    except EdsError as exc:
        raise DriverError(f"can.sensor.eds: {exc}") from None
    if p.AI_INPUT_PV not in od:
        raise DriverError(f"can.sensor.eds: {Path(se.eds).name}: 0x6130 AI input PV: missing")
    return od


def preflight(cfg: RunConfig) -> None:
    assert cfg.can is not None
    c = cfg.can
    drive_od("can.z.eds", c.z.eds, c.z.node_id)
    drive_od("can.x.eds", c.x.eds, c.x.node_id)
    sensor_od(cfg)
    if c.sensor.kind == "ati_canoem":
        load_dbc(Path(c.sensor.dbc))
    check_bus_load(cfg)


class CanDriver(Driver):
    backend = "can"

    HEALTH_FIELDS = (
        "bus_load_pct",
        "bus_state",  # 0 error-active, 1 warning, 2 passive, 3 bus-off
        "tx_errors",
        "rx_errors",
        "error_frames",
        "unknown_frames",
        "sensor_missing",
        "z_statusword",
        "x_statusword",
        "emcy_count",
        "last_emcy_code",
        "heartbeat_age_ms",
        "sensor_samples",
        "sensor_stale",
        "sensor_malformed",
        "pdo_malformed",
    )

    def __init__(self, cfg: RunConfig, companion: Companion | None = None) -> None:
        super().__init__()
        if cfg.can is None:
            raise DriverError('driver.backend = "can" needs a [can] section')
        self._cfg = cfg
        self._can = cfg.can
        self._companion = companion
        self._period_s = 1.0 / cfg.run.rate_hz
        self.load = check_bus_load(cfg)
        self._network: canopen.Network | None = None
        self._axes: list[Cia402Axis] = []
        self._feed_target_mm = 0.0
        self._feed_velocity = 0.0
        self._fault_code = 0
        self._heartbeat: HostHeartbeat | None = None
        self._homing: HomingJob | None = None
        self.pace: Pace | None = None  # the emulated rig's, measured at activation
        self._behind: str | None = None

    def startup_report(self) -> list[str]:
        c = self._can
        lines = [self.load.describe()]
        if self.pace is not None:
            lines.append(self.pace.describe())
        if self.load.fraction > c.bus_load_warn:
            lines.append(
                f"warning: bus load above {100 * c.bus_load_warn:.0f} %: frames may be late"
                f" (this cycle fits {self.load.max_rate_hz * c.bus_load_warn:.0f} Hz at that load)"
            )
        return lines

    # -- lifecycle ------------------------------------------------------------
    def _configure(self) -> None:
        c = self._can
        ods = [drive_od(f"can.{n}.eds", a.eds, a.node_id) for n, a in (("z", c.z), ("x", c.x))]
        where = (c.interface, c.channel)
        if self._companion is not None:
            self._companion.start()
            where = self._companion.endpoint()
        bus = open_bus(c, *where)
        network = canopen.Network(bus)
        self._monitor = BusMonitor(network.subscribers)  # known ids: whatever is subscribed
        network.listeners.append(self._monitor)  # type: ignore[arg-type]
        network.connect()
        self._network = network
        self._heartbeat = HostHeartbeat(network, c.host_node_id, c.host_heartbeat_ms)
        self._heartbeat.start()
        self._heartbeat.starting(FIRST_TICK_BOUND_S)
        with self._heartbeat.holding():  # bring-up blocks: the loop is not ticking yet
            self._bring_up(network, ods)

    def _bring_up(self, network: canopen.Network, ods: list[canopen.ObjectDictionary]) -> None:
        c = self._can
        timing = (
            self._period_s,
            c.sdo_timeout_s,
            c.bringup_timeout_s,
            c.heartbeat_tolerance,
            c.pdo_timeout_ticks,
            c.host_node_id,
        )
        self._z = Cia402Axis(network, "z", c.z, ods[0], *timing)
        self._x = Cia402Axis(network, "x", c.x, ods[1], *timing)
        self._axes = [self._z, self._x]
        self._sensor: ForceSensor = make_sensor(network, c.sensor, sensor_od(self._cfg))
        sf = self._cfg.safety
        self._z.configure((sf.position_min_mm, sf.position_max_mm))
        self._x.configure((sf.feed_position_min_mm, sf.feed_position_max_mm))
        for axis in self._axes:
            if axis.section.homing.mode == "cia402":
                write_homing(axis)
        self._sensor.configure()

    def _blocking(self) -> contextlib.AbstractContextManager[None]:
        """A step that blocks the loop's thread: the host's heartbeat goes on meanwhile."""
        if self._heartbeat is None:
            return contextlib.nullcontext()
        return self._heartbeat.holding()

    def _activate(self) -> None:
        with self._blocking():
            for axis in self._axes:
                axis.enable()
            if self._companion is not None and self.pace is None:
                # once, before the loop's first tick: a Reset's enable comes from a tick
                pace = self._check_pace()
                self._companion.start_run_clock(pace.cycles)  # its only SYNCs so far
            for axis in self._axes:
                axis.restart_watchdogs()
        self._feed_target_mm = self._x.position_mm
        self._feed_velocity = 0.0
        self._fault_code = 0

    def _check_pace(self) -> Pace:
        """The emulated rig's answers at the loop's rate, the axes held where they are."""
        assert self._network is not None
        network, sensor = self._network, self._sensor

        def hold() -> None:
            # the targets enable() set, where the axes stood: a target that followed the
            # measured position would let the plate push the tool back, cycle by cycle
            for axis in self._axes:
                axis.send()
            network.sync.transmit()
            sensor.request()

        def tpdos_of(axis: Cia402Axis) -> Callable[[], int]:
            return lambda: axis.tpdos

        answers = [(f"drive {a.name}", tpdos_of(a)) for a in self._axes]
        answers.append(("sensor", lambda: sensor.samples))
        self.pace = pace = check_pace(self._cfg.run.rate_hz, hold, answers)
        tolerated = min(self._can.pdo_timeout_ticks, self._cfg.safety.sensor_timeout_ticks)
        self._behind = pace.behind(tolerated)
        return pace

    def falls_behind(self) -> str | None:
        return self._behind

    def _deactivate(self) -> None:
        """Disable voltage: from any state but FAULT, back to SWITCH ON DISABLED."""
        with self._blocking():
            self._end_homing()
            for axis in self._axes:
                axis.controlword = p.CW_DISABLE_VOLTAGE
                axis.write(p.CONTROLWORD, None, p.CW_DISABLE_VOLTAGE, check=False)

    def _stop_homing(self) -> None:
        if self._homing is not None:
            self._homing.stop()

    def _end_homing(self) -> None:
        """Stop the homing thread and wait for it: its SDOs and ours must not interleave."""
        if self._homing is not None:
            self._homing.stop()
            self._homing.join(2 * self._can.sdo_timeout_s + 0.1)

    def _close(self) -> None:
        try:
            with self._blocking():
                with contextlib.suppress(DriverError):
                    self._end_homing()
                for axis in self._axes:
                    # a drive that cannot be reached on the way down stays where it is
                    with contextlib.suppress(DriverError):
                        axis.disable()
                        axis.unwatch_host()  # a deliberate goodbye is no lost host
            if self._heartbeat is not None:
                self._heartbeat.stop()
            if self._network is not None:
                self._network.disconnect()
        finally:
            if self._companion is not None:
                self._companion.stop()  # stops its bus even if it never started

    def _safe_stop(self) -> None:
        """Quick stop on both drives now: controlword 0x02 in the RPDO, applied at a SYNC."""
        self._stop_homing()  # before the quick stop: no homing step may follow it
        if self._network is None:
            return
        for axis in self._axes:
            axis.controlword = p.CW_QUICK_STOP
            axis.target_counts = axis.position_counts
            axis.send()
        self._network.sync.transmit()

    def _reset_fault(self) -> None:
        with self._blocking():
            self._end_homing()
            for axis in self._axes:
                if p.state_name(axis.read(p.STATUSWORD)) == "FAULT":
                    axis.reset_fault()
        self._fault_code = 0

    # -- homing -----------------------------------------------------------------
    def _home(self) -> None:
        """The cia402 axes home, Z first (so X travels with the tool up), on a thread."""
        if self._homing is not None and self._homing.running:
            return
        axes = [a for a in self._axes if a.section.homing.mode == "cia402"]
        if axes:
            self._homing = HomingJob(axes)
            self._homing.start()

    def _homing_state(self) -> Homing:
        job = self._homing
        if job is not None and job.running:
            return Homing.HOMING
        if job is not None and job.problem is not None:
            return Homing.FAILED
        return Homing.HOMED if all(a.homed for a in self._axes) else Homing.UNHOMED

    def homing_problem(self) -> str | None:
        return None if self._homing is None else self._homing.problem

    # -- per tick -------------------------------------------------------------
    def read(self, time_ns: int) -> StageReading:
        now = time.monotonic_ns()
        if self._heartbeat is not None:
            self._heartbeat.kick()  # the loop ticks: the host is alive
        # Both axes every tick: fault_code also keeps each one's TPDO watchdog counting.
        z, x = self._z.fault_code(now), self._x.fault_code(now)
        code = self._monitor.fault_code or z or x
        if code and not self._fault_code:
            self._fault_code = code  # latched: a fault that clears itself still stopped us
        force, sample = self._sensor.latest(now)
        return StageReading(
            time_ns,
            force,
            sample,
            self._z.position_mm,
            self._x.position_mm,
            self._fault_code,
            homing=self._homing_state(),
        )

    def _write(self, time_ns: int, command: StageCommand) -> None:
        assert self._network is not None
        if self._homing is not None and self._homing.running:
            self._send_holding()
            return
        self._z.target_counts = self._z.scale.to_counts(command.z_target_mm)
        dv = self._cfg.feed.acceleration_mm_per_s2 * self._period_s
        v = min(
            max(command.feed_velocity_mm_per_s, self._feed_velocity - dv), self._feed_velocity + dv
        )
        self._feed_target_mm += 0.5 * (v + self._feed_velocity) * self._period_s
        self._feed_velocity = v
        self._x.target_counts = self._x.scale.to_counts(self._feed_target_mm)
        self._z.send()
        self._x.send()
        self._network.sync.transmit()
        self._sensor.request()

    def _send_holding(self) -> None:
        """While the drives home: the homing axis's target follows it (the drive ignores it
        in mode 6, and CSP resumes from it); the other keeps its last target and holds.
        The feed's integration restarts from X's target afterwards."""
        assert self._network is not None and self._homing is not None
        homing = self._homing.current
        for axis in self._axes:
            if axis is homing:
                axis.target_counts = axis.position_counts
            axis.send()
        self._feed_target_mm = self._x.scale.to_mm(self._x.target_counts)
        self._feed_velocity = 0.0
        self._network.sync.transmit()
        self._sensor.request()

    # -- status -----------------------------------------------------------------
    def health(self) -> dict[str, float]:
        if self._network is None:
            return {}
        m, s, now = self._monitor, self._sensor, time.monotonic_ns()
        last_hb = min(a.heartbeat_ns for a in self._axes)
        return {
            "bus_load_pct": 100.0 * self.load.fraction,
            "bus_state": float(m.state),
            "tx_errors": float(m.tx_errors),
            "rx_errors": float(m.rx_errors),
            "error_frames": float(m.error_frames),
            "unknown_frames": float(m.unknown_frames),
            "sensor_missing": float(s.missing),
            "z_statusword": float(self._z.statusword),
            "x_statusword": float(self._x.statusword),
            "emcy_count": float(sum(a.emcy_count for a in self._axes)),
            "last_emcy_code": float(max(a.emcy_code for a in self._axes)),
            "heartbeat_age_ms": (now - last_hb) / 1e6 if last_hb else -1.0,
            "sensor_samples": float(s.samples),
            "sensor_stale": float(s.stale),
            "sensor_malformed": float(s.malformed),
            "pdo_malformed": float(sum(a.malformed for a in self._axes)),
        }

    def inject(self, kind: str, **params: float) -> None:
        if self._companion is None:
            raise DriverError("fault injection needs the emulated rig (can.emulator.enabled)")
        self._companion.inject(kind, **params)
