"""The emulated rig: drives, sensor and physics on one python-can bus, run by SYNC.

On every SYNC, in this order, as a real rig does within one cycle:
1. each drive takes over the RPDOs received since the last SYNC;
2. the drives send their TPDOs (statusword, position actual) and the sensor
   latches the force, both sampled now;
3. the physics advances to the next SYNC with the new targets.
So a value the host reads at tick k+1 was sampled at tick k: the one cycle of
transport delay every synchronous CANopen rig has (the sim backend has none).

The physics advances by the periods that really elapsed since the last SYNC
(at least one), so a stalled host finds the stage has moved on, as in the sim.
Injected faults ([[can.emulator.faults]] or :meth:`inject`) are timed from the
first SYNC.
"""

from __future__ import annotations

import random
import threading
import time
from typing import Any

import can
import canopen

from stagectl.config.build import sensor_noise, stage_params
from stagectl.config.can_schema import FORCE_AXES, CanAxisSection, CanFaultInjection
from stagectl.config.schema import RunConfig
from stagectl.hardware import fault_codes as fc
from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.scaling import AxisScale
from stagectl.hardware.can_emulator.ati import EmulatedAtiSensor
from stagectl.hardware.can_emulator.drive402 import EmulatedDrive
from stagectl.hardware.can_emulator.force404 import EmulatedForceNode
from stagectl.hardware.can_emulator.node import EmulatedNode
from stagectl.hardware.can_emulator.wire import open_wire
from stagectl.sim.homing import HomingRun
from stagectl.sim.rig import RigReading, SimRig

BRINGUP_KINDS = frozenset({"refuse_enable", "sdo_abort"})
HERE_METHODS = frozenset({35, 37})  # homing methods that take the present position as home
ZERO_REACH_MM = 50.0  # an unhomed axis's unknown zero is up to this far from the true one
WATCH_PERIOD_S = 0.005  # how often the drives' consumer heartbeats are checked


def _scale(axis: CanAxisSection) -> AxisScale:
    return AxisScale.of(
        axis.encoder_counts_per_rev, axis.gear_ratio, axis.lead_mm_per_rev, axis.direction
    )


class EmulatedRig:
    def __init__(self, cfg: RunConfig, port: int = 0) -> None:
        """The rig on the wire at ``port`` (0: a new wire on a free port, :attr:`port`)."""
        assert cfg.can is not None
        self.cfg = cfg
        c = cfg.can
        self.bus = open_wire(port)
        self.port = self.bus.port
        self.network = canopen.Network(self.bus)
        self.period_s = 1.0 / cfg.run.rate_hz
        self.physics = SimRig(stage_params(cfg), cfg.run.start_position_mm, sensor_noise(cfg))
        # the stage and its sensor as the last SYNC's step left them (none yet: at rest)
        self._reading: RigReading = self.physics.step_and_sense(0.0, 0.0, 0)
        self.scale_z, self.scale_x = _scale(c.z), _scale(c.x)
        self.z = EmulatedDrive(self.network, c.z.node_id, c.z.eds)
        self.x = EmulatedDrive(self.network, c.x.node_id, c.x.eds)
        se = c.sensor
        self.base_id = se.base_id
        self.sensor: EmulatedAtiSensor | EmulatedForceNode
        if se.kind == "ati_canoem":
            self.sensor = EmulatedAtiSensor(
                self.network,
                se.base_id,
                FORCE_AXES.index(se.force_axis),
                se.sign,
                list(c.emulator.gauge_offset_counts),
            )
        else:
            self.sensor = EmulatedForceNode(
                self.network,
                se.node_id,
                se.eds,
                se.newton_per_count,
                se.sign,
                c.emulator.gauge_offset_counts[0],
            )
        self.faults: list[CanFaultInjection] = []
        self._fired: set[int] = set()
        self._syncs = 0  # SYNCs heard
        self._run_clock_after: int | None = None  # the faults' clock starts after this SYNC
        self._t0_ns: int | None = None
        self._x_last_counts = 0  # the feed's last goal, in true counts
        self._homing_runs: dict[int, HomingRun] = {}  # by node-ID, while one runs
        self._home_mm = (c.z.homing.position_mm, c.x.homing.position_mm)
        # An axis whose config homes has an incremental encoder: it reads from a zero of
        # its own until homed (repeatable: drawn from run.seed).
        zero = random.Random(cfg.run.seed)
        for drive, axis, scale in ((self.z, c.z, self.scale_z), (self.x, c.x, self.scale_x)):
            if axis.homing.mode == "cia402":
                drive.zero_counts = scale.to_counts(zero.uniform(-ZERO_REACH_MM, ZERO_REACH_MM))
        self._lock = threading.Lock()
        self.network.subscribe(p.SYNC_ID, self._on_sync)
        # Every node's heartbeat, as each drive's consumer heartbeat (0x1016) may watch
        # any producer; a thread of its own checks them, since a dead host sends no SYNC.
        self.heard: dict[int, int] = {}
        for node_id in range(1, 128):
            self.network.subscribe(p.HEARTBEAT_BASE + node_id, self._on_heartbeat)
        self._watching = threading.Event()
        self._watchdog = threading.Thread(
            target=self._watch, name="heartbeat-consumer", daemon=True
        )
        for f in c.emulator.faults:
            self.add_fault(f)

    # -- lifecycle ----------------------------------------------------------
    def start(self) -> None:
        self.network.connect()
        r = self._reading
        self.z.boot(self.scale_z.to_counts(r.position_mm) + self.z.zero_counts)
        self._x_last_counts = self.scale_x.to_counts(r.feed_position_mm)
        self.x.boot(self._x_last_counts + self.x.zero_counts)
        if isinstance(self.sensor, EmulatedForceNode):
            self.sensor.boot()
        self.sensor.sample(r.force_n)
        self._watching.set()
        self._watchdog.start()

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Heard when the frame reached this rig's bus, not when a thread got to it.

        A drive's CAN controller takes a heartbeat in hardware the moment it is on
        the wire; here the frame may wait in the socket behind others while the
        process is busy (a loaded machine), and counting it from then would make a
        host look silent that was not (and a dead host's loss come late). The wire
        stamps each frame with the wall clock as it is sent; only its age, a few
        milliseconds, is taken from that clock.
        """
        if len(data) == 1:
            age_ns = max(0, round((time.time() - timestamp) * 1e9))
            self.heard[can_id - p.HEARTBEAT_BASE] = time.monotonic_ns() - age_ns

    def _watch(self) -> None:
        while self._watching.is_set():
            time.sleep(WATCH_PERIOD_S)
            if self.bus.pending():
                continue  # a heartbeat may be among the frames still waiting: judge after
            now = time.monotonic_ns()
            with self._lock:
                for drive in (self.z, self.x):
                    drive.watch_heartbeats(self.heard, now)

    def stop(self) -> None:
        """Idempotent, and safe before start(): the bus is released either way."""
        self._watching.clear()
        for d in (self.z, self.x, self.sensor):
            if isinstance(d, EmulatedNode):  # the ATI board is no CANopen node
                d.stop_heartbeat()
        if self.network.bus is not None:
            self.network.disconnect()

    # -- introspection (the emulator's own window, for tests and probes) ----------
    #: Objects whose stored values a snapshot reports, as "IIII:S".
    SNAPSHOT_OBJECTS = (
        (0x60C2, 1), (0x60C2, 2), (0x1006, 0), (0x1017, 0), (0x6065, 0), (0x6066, 0),
        (0x6098, 0), (0x605A, 0), (0x605E, 0),
    )  # fmt: skip

    def snapshot(self) -> dict[str, Any]:
        """What the rig is, as plain data: drive states and what the master wrote,
        the physics' true contact force, the sensor's raw gauges."""
        with self._lock:
            drives = {
                name: {
                    "state": d.state,
                    "mode": d.mode,
                    "rpdos": len(d.rpdos),
                    "tpdos": len(d.tpdos),
                    "stored": {
                        f"{i:04X}:{s}": d.stored_or_none(i, s) for i, s in self.SNAPSHOT_OBJECTS
                    },
                }
                for name, d in (("z", self.z), ("x", self.x))
            }
            gauges = self.sensor.gauges() if isinstance(self.sensor, EmulatedAtiSensor) else None
            return {
                **drives,
                "contact_force_n": float(self.physics.state.contact_force_n),
                "sensor_gauges": gauges,
            }

    # -- faults ---------------------------------------------------------------
    def inject(self, kind: str, **params: float) -> None:
        """A fault from now on (the dashboard's and the API's injection requests)."""
        fault = CanFaultInjection.model_validate({"kind": kind, **params})
        self.add_fault(fault.model_copy(update={"at_s": self.time_s + fault.at_s}))

    def add_fault(self, fault: CanFaultInjection) -> None:
        with self._lock:
            if fault.kind in BRINGUP_KINDS:
                drive = self.z if fault.axis == "z" else self.x
                if fault.kind == "refuse_enable":
                    drive.refuse_enable = True
                else:
                    drive.sdo_abort_index = int(fault.value)
                return
            self.faults.append(fault)

    def start_run_clock(self, after_syncs: int) -> None:
        """The host's check sent ``after_syncs`` SYNCs: the faults that have not fired
        yet count their ``at_s`` from the one after them (the loop's first tick). Counted,
        not timed: the check's last SYNCs may still be on their way to this rig."""
        with self._lock:
            self._run_clock_after = after_syncs

    def _start_run_clock(self, now_s: float) -> None:
        self._run_clock_after = None
        self.faults = [
            f if i in self._fired else f.model_copy(update={"at_s": f.at_s + now_s})
            for i, f in enumerate(self.faults)
        ]

    @property
    def time_s(self) -> float:
        return self.physics.time_s

    def _apply_faults(self, now_s: float) -> None:
        sensor = self.sensor
        sensor.silent = sensor.malformed = False  # both kinds have these three flags
        sensor.late_s = 0.0
        for i, f in enumerate(self.faults):
            # at the first tick at or after at_s, whatever the rate: a window
            # shorter than the tick still acts once
            due = f.at_s <= now_s
            first = due and i not in self._fired
            active = first or (due and now_s <= f.at_s + f.duration_s)
            if first:
                self._fired.add(i)
            drive = self.z if f.axis == "z" else self.x
            if f.kind == "heartbeat_loss" and first:
                drive.stop_heartbeat()
            elif f.kind == "drive_silent" and first:
                drive.stop_heartbeat()
                drive.silent = True
            elif f.kind == "drive_fault" and first:
                drive.fault(int(f.value) or fc.EMCY_POSITION_FEEDBACK)
            elif f.kind in ("bus_off", "bus_error_passive") and first:
                self._error_frame(f.kind == "bus_off")
            elif active and f.kind == "sensor_silent":
                sensor.silent = True
            elif active and f.kind == "sensor_late":
                sensor.late_s = f.value or 0.01
            elif active and f.kind == "sensor_malformed":
                sensor.malformed = True
            elif active and f.kind == "random_frames":
                self._random_frames(int(f.value) or 5)

    def _error_frame(self, bus_off: bool) -> None:
        """What SocketCAN delivers when the controller's error state changes."""
        if bus_off:
            can_id, data = p.CAN_ERR_BUSOFF | p.CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 255, 0])
        else:
            ctrl = p.CAN_ERR_CRTL_TX_PASSIVE | p.CAN_ERR_CRTL_RX_PASSIVE
            can_id = p.CAN_ERR_CRTL | p.CAN_ERR_CNT
            data = bytes([0, ctrl, 0, 0, 0, 0, 136, 130])
        msg = can.Message(arbitration_id=can_id, data=data, is_error_frame=True)
        self.bus.send(msg)

    def _own_ids(self) -> set[int]:
        """Every 11-bit ID this rig's devices or the host use: other traffic avoids them."""
        ati = p.ati_id(self.base_id, 0)
        ids = {0, p.SYNC_ID, *range(ati, ati + 16)}
        for node in (self.z.id, self.x.id, getattr(self.sensor, "id", 0)):
            ids |= {
                base + node
                for base in (
                    0x080,
                    0x180,
                    0x200,
                    0x280,
                    0x300,
                    0x380,
                    0x400,
                    0x480,
                    0x500,
                    0x580,
                    0x600,
                    0x700,
                )
            }
        return ids

    def _random_frames(self, count: int) -> None:
        """Other nodes' traffic (random IDs, never ours), plus malformed frames on ours.

        A well-formed frame on a device's own ID cannot be told from the device, so
        "random" traffic keeps off them; what arrives on them here is the wrong size
        for its protocol (a TPDO, a heartbeat), which the host must drop and count.
        """
        own = self._own_ids()
        for _ in range(count):
            extended = random.random() < 0.3
            can_id = random.getrandbits(29 if extended else 11)
            while not extended and can_id in own:
                can_id = random.getrandbits(11)
            data = bytes(random.getrandbits(8) for _ in range(random.randint(0, 8)))
            self.bus.send(can.Message(arbitration_id=can_id, is_extended_id=extended, data=data))
        drive = random.choice((self.z, self.x))
        target, size = random.choice(((0x180, random.choice((0, 2, 5, 8))), (0x700, 2)))
        self.bus.send(
            can.Message(arbitration_id=target + drive.id, is_extended_id=False, data=bytes(size))
        )

    # -- per SYNC -------------------------------------------------------------
    def _window(self, drive: EmulatedDrive) -> tuple[int, int]:
        """0x6065 following error window (counts) and 0x6066 timeout (ms)."""
        return drive.setting(p.FOLLOWING_ERROR_WINDOW, 0), drive.setting(0x6066, 0)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now_ns = time.monotonic_ns()
        with self._lock:
            if self._t0_ns is None:
                self._t0_ns = now_ns
            due = round((now_ns - self._t0_ns) / 1e9 / self.period_s) + 1 - self.physics.periods
            steps = max(1, due)
            self._syncs += 1
            if self._run_clock_after is not None and self._syncs > self._run_clock_after:
                # this SYNC's time: the periods it catches up (the host's pause between its
                # check and its loop) lie before it
                self._start_run_clock(self.time_s + (steps - 1) * self.period_s)
            self._apply_faults(self.time_s)
            # the stage as the last SYNC's step left it (nothing else moves it)
            r = self._reading
            z_true, x_true = r.position_mm, r.feed_position_mm
            self.z.actual_counts = self.scale_z.to_counts(z_true) + self.z.zero_counts
            self.x.actual_counts = self.scale_x.to_counts(x_true) + self.x.zero_counts
            z_goal = self.z.on_sync(*self._window(self.z), now_ns)
            x_goal = self.x.on_sync(*self._window(self.x), now_ns)
            z_goal = self._homing(self.z, self._home_mm[0], z_true, steps, z_goal)
            x_goal = self._homing(self.x, self._home_mm[1], x_true, steps, x_goal)
            self.z.transmit()
            self.x.transmit()
            self.sensor.sample(r.force_n)
            if isinstance(self.sensor, EmulatedForceNode):
                self.sensor.on_sync()
            x_goal -= self.x.zero_counts  # the physics' frame
            feed_mm_per_s = self.scale_x.to_mm(x_goal - self._x_last_counts) / (
                steps * self.period_s
            )
            self._x_last_counts = x_goal
            z_goal_mm = self.scale_z.to_mm(z_goal - self.z.zero_counts)
            self._reading = self.physics.step_and_sense(z_goal_mm, feed_mm_per_s, steps)

    def _homing(
        self, drive: EmulatedDrive, switch_mm: float, true_mm: float, steps: int, goal: int
    ) -> int:
        """A drive's homing method, advanced one SYNC: where it drives its axis (counts).

        The home switch is where the config says the axis's home is: the rig is built
        to its drawings. Methods 17/18 search toward the negative/positive limit switch
        at 0x6099 sub1; 35/37 take the present position at once. Where homing ends the
        axis reads 0x607C.
        """
        scale = self.scale_z if drive is self.z else self.scale_x
        if drive.homing_requested:
            drive.homing_requested, drive.homing_active = False, True
            method = drive.stored_signed(p.HOMING_METHOD, 0)
            speed_mm = drive.stored(p.HOMING_SPEEDS, 1) / abs(scale.counts_per_mm)
            # 17 searches toward negative counts, 18 toward positive: in mm that depends
            # on the axis's direction (a drive counting down as Z moves down)
            negative = -1.0 if scale.counts_per_mm > 0 else 1.0
            direction: float | None = negative if method == 17 else -negative
            if method in HERE_METHODS:
                direction = None
            start = true_mm if method in HERE_METHODS else switch_mm
            new = HomingRun(true_mm, start, speed_mm, direction)
            new.done = new.done or method in HERE_METHODS  # on the switch already: found
            self._homing_runs[drive.id] = new
        run = self._homing_runs.get(drive.id)
        if run is None or not drive.homing_active:
            self._homing_runs.pop(drive.id, None)
            return goal
        target_mm = run.step(steps * self.period_s, true_mm)
        if run.done:  # the switch: here the axis reads the home offset, and stops
            home = drive.stored_signed(p.HOME_OFFSET, 0)
            drive.zero_counts = home - scale.to_counts(true_mm)
            drive.actual_counts = drive.hold_counts = home
            drive.homing_active, drive.homing_attained = False, True
            del self._homing_runs[drive.id]
            return home
        return scale.to_counts(target_mm) + drive.zero_counts
