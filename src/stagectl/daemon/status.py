"""What the daemon says about itself: the model of ``/api/status``.

The bridge builds it from shared memory; the API serves it (its OpenAPI schema is
this model's); `stagectl ctl` and the dashboard read it by name. Stages count from
1 where a person reads them (``stage``, each stage's ``number``) and from 0 where a
path takes them (``stage_index``, each stage's ``index``: ``/api/stages/{index}/…``).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, field_validator

from stagectl.core.run_state import RunState
from stagectl.daemon.events import Fault

_STATES = frozenset(s.name for s in RunState)
_FAULTS = frozenset(f.label for f in Fault if f is not Fault.NONE)


class _Model(BaseModel):
    # frozen: a status is a snapshot; a reader that changes it changes nothing
    model_config = ConfigDict(frozen=True)


class StageStatus(_Model):
    index: int  # from 0, as /api/stages/{index}/… takes it
    number: int  # from 1, as a person counts
    name: str
    duration_s: float
    force_desired_n: float
    generator: str
    ilc: bool
    feed_velocity_mm_per_s: float


class FaultHelpStatus(_Model):
    meaning: str
    action: str


class LoopStatus(_Model):
    """The loop's timing over its last second of ticks (none yet: only ``ticks`` = 0)."""

    ticks: int
    lateness_p50_us: float | None = None
    lateness_p99_us: float | None = None
    lateness_max_us: float | None = None
    histogram_bins_us: list[float] = []
    histogram: list[int] = []
    overruns: int
    overrun_streak_max: int
    rate_hz_configured: float


class RecordingStatus(_Model):
    current: str | None  # the run being recorded now
    runs: list[str]  # every run this daemon recorded, oldest first
    error: str | None
    lost_rows: int


class Status(_Model):
    recipe: str
    backend: str
    state: str  # a RunState's name
    fault: str | None  # the latched fault's name, None when there is none
    fault_help: FaultHelpStatus | None
    stage: int  # the running stage's number, from 1
    stage_index: int  # the same stage from 0
    run_active: bool
    homed: bool
    ticks: int
    stages: list[StageStatus]
    loop: LoopStatus
    backend_health: dict[str, float | None]  # the backend's own counters, by name
    telemetry: dict[str, float | None] | None  # the newest tick's row by column name
    recording: RecordingStatus | None = None
    #: what the daemon said as it started, as `stagectl serve` printed it: the backend's
    #: lines (bus load, the emulated rig's pace) and the real-time set-up's warnings
    startup_lines: list[str] = []

    @field_validator("state")
    @classmethod
    def _a_state(cls, value: str) -> str:
        if value not in _STATES:
            raise ValueError(f"not a run state: {value!r}")
        return value

    @field_validator("fault")
    @classmethod
    def _a_fault(cls, value: str | None) -> str | None:
        if value is not None and value not in _FAULTS:
            raise ValueError(f"not a fault: {value!r}")
        return value

    @property
    def run_state(self) -> RunState:
        return RunState[self.state]

    @property
    def latched(self) -> Fault:
        """The latched fault as the enum (Fault.NONE when there is none)."""
        return Fault.NONE if self.fault is None else Fault[self.fault.upper()]
