"""The driver interface: the only way control touches hardware.

Lifecycle (as ros2_control's hardware components): configure → activate →
per tick read(t) then write(t, command) → deactivate → close. ``safe_stop()``
can be called at any time, any number of times, from any state: it brings the
axes to rest by the backend's own means (a CiA 402 quick stop on a drive,
freezing the target in the simulator) and never raises; it returns why the stop
failed, if it did, so that a stop that did not happen is reported, not lost.

Backends subclass :class:`Driver` and implement the underscore hooks; the
public methods add the state checks and idempotence once, for all of them.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from enum import Enum, IntEnum
from typing import NamedTuple


class DriverError(Exception):
    """A backend could not do what was asked (bring-up, a bus, a device)."""


class Lifecycle(Enum):
    NEW = "new"
    CONFIGURED = "configured"
    ACTIVE = "active"
    INACTIVE = "inactive"
    CLOSED = "closed"


class Homing(IntEnum):
    """Whether the axes' positions mean anything yet (StageReading.homing)."""

    HOMED = 0  # absolute, or homed since bring-up: positions are the stage's
    UNHOMED = 1  # an incremental axis that has not been homed: its zero is unknown
    HOMING = 2  # the drives are running their homing procedure
    FAILED = 3  # the last homing did not finish; the reason is homing_problem()


class StageReading(NamedTuple):
    """What the stage's sensors said at one tick. Units in the names."""

    time_ns: int  # monotonic time the tick was scheduled for
    force_n: float  # contact force, positive pressing; NaN if the sensor gave garbage
    force_sample: int  # sequence number of the sensor sample; must advance
    position_mm: float  # Z, measured
    feed_position_mm: float  # X, measured
    drive_fault: int  # 0 = healthy; otherwise a CiA 301 EMCY code (hardware/fault_codes.py)
    # Truth the simulator knows and hardware does not (NaN on hardware).
    force_true_n: float = math.nan
    stiffness_true_n_per_mm: float = math.nan
    location_true_mm: float = math.nan
    homing: int = Homing.HOMED


class StageCommand(NamedTuple):
    z_target_mm: float
    feed_velocity_mm_per_s: float


MAX_HEALTH_FIELDS = 16

#: A backend's stage as its compiled code holds it (Driver.plant): opaque to control.
Plant = object
#: What plant_read gives: force_n, force_sample, position_mm, feed_position_mm,
#: force_true_n, stiffness_true_n_per_mm, location_true_mm (StageReading's, in order)
PlantTuple = tuple[float, int, float, float, float, float, float]


def plant_read(plant: Plant, time_ns: int) -> PlantTuple:
    """Compiled code's :meth:`Driver.read` of a plant (Driver.plant): the stage at
    ``time_ns``, its drive healthy and its axes homed. The backend that gives the plant
    gives this function's compiled body, for its plant's type (a numba overload):
    control code calls it without importing the backend. Not callable interpreted."""
    raise NotImplementedError("plant_read is compiled code's: see Driver.plant")


def plant_write(plant: Plant, z_target_mm: float, feed_velocity_mm_per_s: float) -> None:
    """Compiled code's :meth:`Driver.write` of a plant (Driver.plant)."""
    raise NotImplementedError("plant_write is compiled code's: see Driver.plant")


class Driver(ABC):
    """Base class of every backend."""

    backend: str = "abstract"

    def __init__(self) -> None:
        self._lifecycle = Lifecycle.NEW
        self._stopped = False
        self._stop_problem: str | None = None

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    def configure(self) -> None:
        """Open buses, check devices, load parameters. Nothing moves."""
        self._require(Lifecycle.NEW, Lifecycle.INACTIVE)
        self._configure()
        self._lifecycle = Lifecycle.CONFIGURED

    def activate(self) -> None:
        """Enable the axes, holding their present position."""
        self._require(Lifecycle.CONFIGURED, Lifecycle.INACTIVE)
        self._stopped = False
        self._stop_problem = None
        self._activate()
        self._lifecycle = Lifecycle.ACTIVE

    def write(self, time_ns: int, command: StageCommand) -> None:
        if self._lifecycle is Lifecycle.ACTIVE and not self._stopped:
            self._write(time_ns, command)

    def deactivate(self) -> None:
        if self._lifecycle is Lifecycle.ACTIVE:
            self._deactivate()
            self._lifecycle = Lifecycle.INACTIVE

    def close(self) -> None:
        """Release everything. Safe to call twice and from any state."""
        if self._lifecycle is Lifecycle.CLOSED:
            return
        self.safe_stop()  # a failed stop is the caller's to report (it asked safe_stop first)
        try:
            self.deactivate()
        finally:
            self._close()
            self._lifecycle = Lifecycle.CLOSED

    def safe_stop(self) -> str | None:
        """Bring the axes to rest now. Idempotent; never raises (a stop must not throw
        on the way down). Returns why the backend's stop failed, in which case the axes
        may still move, and says so again at every later call until the next activate;
        None when the stop went out."""
        if self._stopped:
            return self._stop_problem
        self._stopped = True
        try:
            self._safe_stop()
        except Exception as exc:  # noqa: BLE001 - reported by the return value, not raised
            self._stop_problem = f"{type(exc).__name__}: {exc}"
        return self._stop_problem

    @property
    def stopped(self) -> bool:
        return self._stopped

    #: Names of the numbers :meth:`health` gives; fixed per backend, at most
    #: MAX_HEALTH_FIELDS, so the control process can publish them without encoding.
    HEALTH_FIELDS: tuple[str, ...] = ()

    def health(self) -> dict[str, float]:
        """The backend's health counters by name, one per HEALTH_FIELDS (for the
        dashboard). Called from the timed loop a few times a second: reading counters
        only."""
        return {}

    def falls_behind(self) -> str | None:
        """A line saying the stage cannot keep the loop's rate on this machine, found at
        activation, before any run (an emulated rig on a loaded machine), or None. The
        daemon then starts no recipe by itself."""
        return None

    def startup_report(self) -> list[str]:
        """Lines for the daemon to print once the backend is up (bus load, say)."""
        return []

    def reset_fault(self) -> None:
        """Clear a latched drive fault (CiA 402 fault reset), if the cause is gone."""
        self._reset_fault()

    def _reset_fault(self) -> None:  # noqa: B027 - optional hook
        pass

    def home(self) -> None:
        """Start homing the axes that need it; returns at once (StageReading.homing says
        how it goes). The drives move by themselves until it ends: the loop keeps ticking
        and the supervisor watches the force meanwhile."""
        self._require(Lifecycle.ACTIVE)
        self._home()

    def _home(self) -> None:  # noqa: B027 - optional hook: absolute axes are always homed
        pass

    def homing_problem(self) -> str | None:
        """Why the last homing failed, in one line (None if it did not)."""
        return None

    def end_run(self) -> None:
        """The run ended: faults injected during it end with it, never carried into the
        next run or past a Reset (the backends that inject them say so)."""
        self._end_run()

    def _end_run(self) -> None:  # noqa: B027 - optional hook: nothing injected to end
        pass

    def compiled_plant(self) -> Plant | None:
        """The stage as a compiled plant (see :meth:`plant`), to compile a tick against,
        whether or not a tick may step it now; None: the backend has none. After
        :meth:`configure`."""
        return None

    def plant(self, time_ns: int) -> Plant | None:
        """The stage as a compiled plant, if a tick at ``time_ns`` may read and write it
        through :func:`plant_read` and :func:`plant_write` from compiled code, instead
        of :meth:`read` and :meth:`write`; None if not. Only a stage that lives in this
        process has one (the simulated stage: hardware/sim_plant.py), and only while
        its read and write are nothing but the physics: no injection acting, no
        homing, no drive fault, active and not stopped. Asked on every tick."""
        return None

    def plant_reading(self) -> StageReading:
        """The reading the plant's last :func:`plant_read` gave, as :meth:`read` gives
        it (for a tick that reads it from the interpreter after all)."""
        raise DriverError(f"backend {self.backend!r} has no compiled plant")

    def inject(self, kind: str, **params: float) -> None:
        """Fault injection, where a backend supports it (the simulator does)."""
        raise DriverError(f"backend {self.backend!r} does not support fault injection")

    def _require(self, *allowed: Lifecycle) -> None:
        if self._lifecycle not in allowed:
            raise DriverError(f"{self.backend}: cannot do that while {self._lifecycle.value}")

    @abstractmethod
    def _configure(self) -> None: ...

    @abstractmethod
    def _activate(self) -> None: ...

    @abstractmethod
    def read(self, time_ns: int) -> StageReading:
        """The stage at ``time_ns`` (the tick's deadline). A backend's own, not wrapped:
        a call less on the control loop's tick, where each costs µs after its sleep."""

    @abstractmethod
    def _write(self, time_ns: int, command: StageCommand) -> None: ...

    @abstractmethod
    def _deactivate(self) -> None: ...

    @abstractmethod
    def _safe_stop(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...
