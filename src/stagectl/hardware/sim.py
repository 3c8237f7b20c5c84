"""The simulated backend: the stage physics, advanced in real time.

``read(t)`` first advances the physics to time t with the last target held
(one control period per elapsed tick, so a stalled loop finds the stage has
moved on, as a real one would), then samples the sensors. ``write`` only
stores the target. The tick sequence is therefore the headless kernel's, and
a run without disturbances gives the same numbers as ``stagectl sim``.

Fault injection (config ``[[sim.faults]]`` or :meth:`inject`): sensor
dropout (the sample number stops advancing), sensor NaN, a force spike, a
latched drive fault, a stiffness step, a loop stall (read blocks), and an
axis stall (the Z drive stops following its target).
Contact loss comes from the environment's plate edges.

With ``sim.zero_unknown`` the axes read from an unknown zero until homed, as
incremental encoders do; homing (``home``) runs the drives' own search
(sim/homing.py), Z first so that X travels with the tool up.
"""

from __future__ import annotations

import math
import time

import numpy as np

from stagectl.config.build import sensor_noise, stage_params
from stagectl.config.schema import INJECTION_KINDS, FaultInjection, RunConfig
from stagectl.hardware import sim_plant as sp
from stagectl.hardware.fault_codes import EMCY_POSITION_FEEDBACK
from stagectl.hardware.interface import (
    Driver,
    DriverError,
    Homing,
    Lifecycle,
    StageCommand,
    StageReading,
)
from stagectl.jit import HAVE_NUMBA, JIT_DISABLED
from stagectl.sim.homing import HomingRun
from stagectl.sim.rig import SimRig
from stagectl.sim.stage import StageParams

#: the plant is stepped by compiled code only: interpreted, the driver reads and writes
_COMPILED = HAVE_NUMBA and not JIT_DISABLED
DRIVE_FAULT_INJECTED = EMCY_POSITION_FEEDBACK  # as a drive would report its encoder
#: the health field of each injection kind: whether one of that kind acts now
_ACTIVE_FIELDS = tuple((f"active_{kind}", kind) for kind in INJECTION_KINDS)


class _Slot:
    """A SimDriver attribute kept in its plant's arrays (hardware/sim_plant.py), which
    the daemon's compiled tick reads and writes as well: a float of ``values``."""

    array = "_values"

    def __init__(self, index: int) -> None:
        self.index = index

    def __get__(self, driver: SimDriver, owner: type | None = None) -> float:
        return float(getattr(driver, self.array)[self.index])

    def __set__(self, driver: SimDriver, value: float) -> None:
        getattr(driver, self.array)[self.index] = value


class _CountSlot(_Slot):
    """An integer of the plant's ``counts``."""

    array = "_counts"

    def __get__(self, driver: SimDriver, owner: type | None = None) -> int:
        return int(getattr(driver, self.array)[self.index])


def _plain_until(t0_ns: int, first_fault_s: float) -> int:
    """The time before which a read is the physics alone: a millisecond before the
    first fault's time (the read's own test, ``(t - t0) / 1e9 >= at_s``, in floats:
    stopping short of it never steps the plant on a tick the fault acts on)."""
    if math.isinf(first_fault_s):
        return 1 << 62
    return t0_ns + int(first_fault_s * 1e9) - 1_000_000


def _with_stiffness_steps(p: StageParams, faults: list[FaultInjection]) -> StageParams:
    """Fold injected stiffness steps into the environment's time steps."""
    steps = [f for f in faults if f.kind == "stiffness_step"]
    if not steps:
        return p
    env = p.environment
    times = list(env.step_times_s)
    stiff = list(env.step_stiffness_n_per_mm)
    loc = list(env.step_location_mm)
    for f in sorted(steps, key=lambda f: f.at_s):
        i = int(np.searchsorted(times, f.at_s, side="right"))
        times.insert(i, f.at_s)
        stiff.insert(i, stiff[i - 1] * f.value)
        loc.insert(i, loc[i - 1])
        for j in range(i + 1, len(stiff)):
            stiff[j] *= f.value
    env = env._replace(
        step_times_s=np.array(times),
        step_stiffness_n_per_mm=np.array(stiff),
        step_location_mm=np.array(loc),
    )
    return p._replace(environment=env)


class SimDriver(Driver):
    backend = "sim"

    # What a read and a write change, in the plant's arrays (both paths use them).
    _target_mm = _Slot(sp.TARGET_MM)
    _feed_mm_per_s = _Slot(sp.FEED_MM_PER_S)
    _zero_z_mm = _Slot(sp.ZERO_Z_MM)  # what each axis reads minus where it is: 0 once homed
    _zero_x_mm = _Slot(sp.ZERO_X_MM)  # (or with absolute encoders)
    _now_s = _Slot(sp.NOW_S)  # the stage's time at the last read
    _last_force = _Slot(sp.FORCE_N)
    _last_sample = _CountSlot(sp.FORCE_SAMPLE)
    _last_ns = _CountSlot(sp.LAST_NS)

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__()
        self._cfg = cfg
        self._values, self._counts = sp.plant_arrays()
        # The config's faults fire once, at at_s of the stage's clock (from the first
        # read: the first run's time when it starts at once, as in `stagectl sim`);
        # those injected while it runs (the dashboard's, the API's) last for their run.
        self._faults: list[FaultInjection] = list(cfg.sim.faults)
        # when the first of them acts on a read (a stiffness step acts in the physics)
        self._first_fault_s = min(
            (f.at_s for f in self._faults if f.kind != "stiffness_step"), default=math.inf
        )
        self._plain_until_ns = -1  # the plant may be stepped before this time: not yet
        self._injected: list[FaultInjection] = []
        self._stalled: set[int] = set()  # the loop stalls that have blocked, by id
        self._acted: set[int] = set()  # the injections a tick has seen act, by id
        self._t0_ns: int | None = None
        self._target_mm = cfg.run.start_position_mm
        self._drive_fault = 0
        self._z_stalled = False
        self._homing = Homing.HOMED
        self._homing_runs: list[HomingRun] = []
        self._homing_problem: str | None = None
        if cfg.sim.zero_unknown:
            rng = np.random.default_rng([cfg.run.seed, 0x40E])  # a zero of its own, repeatable
            reach = cfg.sim.zero_offset_max_mm
            self._zero_z_mm, self._zero_x_mm = (float(v) for v in rng.uniform(-reach, reach, 2))
            self._homing = Homing.UNHOMED

    # -- lifecycle -------------------------------------------------------
    def _configure(self) -> None:
        cfg = self._cfg
        params = _with_stiffness_steps(stage_params(cfg), self._faults)
        self._configured_params = params  # what an injected stiffness step returns to
        self._rig = SimRig(params, cfg.run.start_position_mm, sensor_noise(cfg))
        self._period_ns = round(1e9 / cfg.run.rate_hz)
        self._plant: sp.SimPlant = sp.make_plant(
            self._rig, self._period_ns, self._values, self._counts
        )
        self._read_plant = sp.compile_read(self._plant)  # not on a tick

    def _activate(self) -> None:
        # The clock runs on from the first read: a Reset enables the drives again, it does
        # not rewind the stage's time, so an injected fault that has passed stays passed.
        self._target_mm = float(self._rig.state.z.position_mm)
        self._feed_mm_per_s = 0.0

    def _deactivate(self) -> None:
        self._feed_mm_per_s = 0.0

    def _close(self) -> None:
        pass

    def _safe_stop(self) -> None:
        if self._active("stop_ignored", self._now_s) is not None:
            # as a dead bus or a drive that ignores its controlword: it goes on as it was
            raise DriverError("the simulated drives did not take the stop (stop_ignored)")
        # The drive holds where it is; the feed stops. Physics keeps running.
        self._target_mm = float(self._rig.state.z.position_mm)
        self._feed_mm_per_s = 0.0
        if self._homing is Homing.HOMING:
            self._homing_runs = []
            self._homing = Homing.FAILED
            self._homing_problem = "homing was stopped before the axes reached their switches"

    # -- homing ------------------------------------------------------------
    def _home(self) -> None:
        if not self._cfg.sim.zero_unknown:
            return  # absolute: nothing to find
        st, sim = self._rig.state, self._cfg.sim
        self._homing_runs = [
            HomingRun(float(st.z.position_mm), sim.home_z_mm, sim.homing_speed_mm_per_s),
            HomingRun(float(st.feed_mm), sim.home_x_mm, sim.homing_speed_mm_per_s),
        ]
        self._homing, self._homing_problem = Homing.HOMING, None

    def homing_problem(self) -> str | None:
        return self._homing_problem

    def _homing_step(self, periods: int) -> None:
        """The drives' own motion for the coming periods: Z to its switch, then X."""
        st, dt = self._rig.state, periods * self._period_ns / 1e9
        z_run, x_run = self._homing_runs
        if not z_run.done:
            self._target_mm = z_run.step(dt, float(st.z.position_mm))
            if not z_run.done:
                return
        self._zero_z_mm = 0.0  # at the switch (or on it from the start): Z reads the truth
        self._target_mm = z_run.target
        before = x_run.target
        x_run.step(dt, float(st.feed_mm))
        self._feed_mm_per_s = 0.0 if x_run.done else (x_run.target - before) / dt
        if x_run.done:
            self._zero_x_mm = 0.0
            self._homing_runs = []
            self._homing = Homing.HOMED

    # -- per tick --------------------------------------------------------
    def _active(self, kind: str, now_s: float, tick: bool = True) -> FaultInjection | None:
        """The injection of ``kind`` acting at ``now_s``: from the first tick at or
        after its ``at_s`` to the end of its window, and on that first tick even when
        the window is shorter than a tick or the loop's missed periods jumped past it."""
        for f in (*self._faults, *self._injected):
            if f.kind != kind or now_s < f.at_s:
                continue
            if now_s <= f.at_s + max(f.duration_s, 0.0) or id(f) not in self._acted:
                if tick:
                    self._acted.add(id(f))
                return f
        return None

    def read(self, time_ns: int) -> StageReading:
        # in one function: each call on the tick costs µs after the loop's sleep
        if self._t0_ns is None:  # the first read starts the stage's clock
            self._t0_ns = self._last_ns = self._counts[sp.T0_NS] = time_ns
            if _COMPILED:
                self._plain_until_ns = _plain_until(time_ns, self._first_fault_s)
        injecting = bool(self._faults or self._injected)  # the common case: nothing is
        if injecting:
            # the last reading, as sensed: the plant's read below replaces it in the arrays
            last = self._last_force, self._last_sample
            self._before_step((time_ns - self._t0_ns) / 1e9)  # the read's own clock
        if self._homing_runs:
            self._homing_step(max(1, round((time_ns - self._last_ns) / self._period_ns)))
        # the physics to time_ns with the last target held, and the sensors: the plant's
        # read, the compiled tick's own (its clock, its reading kept in the arrays)
        force, sample, position_mm, feed_position_mm, contact_n, stiffness_n_per_mm, location_mm = (
            self._read_plant(self._plant, time_ns)
        )
        if injecting:
            force, sample = self._sensed(self._now_s, force, sample, last)
            self._last_force, self._last_sample = force, sample  # as sensed
        # StageReading's fields in order, by tuple.__new__: its Python __new__ is a call
        return tuple.__new__(
            StageReading,
            (
                time_ns,
                force,
                sample,
                position_mm,
                feed_position_mm,
                self._drive_fault,
                contact_n,
                stiffness_n_per_mm,
                location_mm,
                self._homing,
            ),
        )

    def compiled_plant(self) -> sp.SimPlant | None:
        return self._plant if _COMPILED else None

    def plant(self, time_ns: int) -> sp.SimPlant | None:
        # Its read and write are the physics alone: the stage's clock started, before
        # the config's first fault (a stiffness step is the physics'), nothing injected
        # in this run, no homing, no drive fault, no stalled axis, active and not
        # stopped (write's own condition).
        plain = (
            time_ns < self._plain_until_ns
            and not self._injected
            and not self._homing_runs
            and not self._drive_fault
            and not self._z_stalled
            and self._homing is Homing.HOMED
            and self._lifecycle is Lifecycle.ACTIVE
            and not self._stopped
        )
        return self._plant if plain else None

    def plant_reading(self) -> StageReading:
        v, c = self._values, self._counts
        return StageReading(
            int(c[sp.TIME_NS]),
            float(v[sp.FORCE_N]),
            int(c[sp.FORCE_SAMPLE]),
            float(v[sp.POSITION_MM]),
            float(v[sp.FEED_POSITION_MM]),
            self._drive_fault,
            float(v[sp.FORCE_TRUE_N]),
            float(v[sp.STIFFNESS_N_PER_MM]),
            float(v[sp.LOCATION_MM]),
            self._homing,
        )

    def _before_step(self, now_s: float) -> None:
        """The injections that act on the stage before it moves this tick."""
        for f in (*self._faults, *self._injected):
            if f.kind == "loop_stall" and id(f) not in self._stalled and now_s >= f.at_s:
                self._stalled.add(id(f))
                time.sleep(f.duration_s)  # the read blocks, as a hung bus would
        if self._active("drive_fault", now_s) is not None:
            self._drive_fault = DRIVE_FAULT_INJECTED  # latched, as drives do
            self.safe_stop()
        stalled = self._active("axis_stall", now_s) is not None
        if stalled:
            self._target_mm = float(self._rig.state.z.position_mm)  # it holds where it is
        self._z_stalled = stalled

    def _sensed(
        self, now_s: float, force: float, sample: int, last: tuple[float, int]
    ) -> tuple[float, int]:
        """The sensor's reading as the injections acting now leave it; ``last``: the
        last tick's, as sensed."""
        if self._active("sensor_dropout", now_s) is not None:
            force, sample = last  # no fresh sample arrives
        spike = self._active("force_spike", now_s)
        if spike is not None:
            force = spike.value
        if self._active("sensor_nan", now_s) is not None:
            force = math.nan
        return force, sample

    def _write(self, time_ns: int, command: StageCommand) -> None:
        if self._drive_fault or self._homing_runs:
            return  # a faulted drive holds; a homing one runs its own search
        if not self._z_stalled:
            self._target_mm = float(command.z_target_mm) - self._zero_z_mm
        self._feed_mm_per_s = float(command.feed_velocity_mm_per_s)

    # -- status and injection ---------------------------------------------
    def _sim_time_s(self) -> float:
        """Run time the physics has reached (0 before the first read)."""
        return (self._last_ns - self._t0_ns) / 1e9 if self._t0_ns is not None else 0.0

    HEALTH_FIELDS = (
        "sim_time_s",
        "drive_fault_code",
        "injections",
        *(name for name, _ in _ACTIVE_FIELDS),
    )

    def health(self) -> dict[str, float]:
        """The loop copies these every 50 ticks: with no injection (a run's common case)
        none is looked for, which cost that tick tens of µs."""
        now_s = self._sim_time_s()
        injecting = bool(self._faults or self._injected)
        return {
            "sim_time_s": now_s,
            "drive_fault_code": float(self._drive_fault),
            "injections": float(len(self._faults) + len(self._injected)),
            **{
                name: 1.0
                if injecting and self._active(kind, now_s, tick=False) is not None
                else 0.0
                for name, kind in _ACTIVE_FIELDS
            },
        }

    def inject(self, kind: str, **params: float) -> None:
        now_s = self._sim_time_s()
        fault = FaultInjection.model_validate({"at_s": now_s, "kind": kind, **params})
        if kind == "stiffness_step":
            self._rig.params = _with_stiffness_steps(self._rig.params, [fault])
        self._injected.append(fault)

    def _end_run(self) -> None:
        self._forget_injected()

    def _forget_injected(self) -> None:
        """What was injected during a run ends with it (a stiffness step too)."""
        if any(f.kind == "stiffness_step" for f in self._injected):
            self._rig.params = self._configured_params
        self._acted -= {id(f) for f in self._injected}  # an id outlives its object
        self._injected = []
        # an injected stall ends too (a configured one acting now stalls it again at the
        # next read; nothing else would, once nothing is injected)
        self._z_stalled = False

    def _reset_fault(self) -> None:
        self._forget_injected()
        self._faults = [f for f in self._faults if f.kind != "drive_fault"]
        self._drive_fault = 0
