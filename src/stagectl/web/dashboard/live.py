"""The live feed: the bridge's telemetry ring and status, turned into frames."""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np

from stagectl.daemon.bridge import StageBridge
from stagectl.daemon.status import Status
from stagectl.daemon.telemetry import ROW, ROW_FIELDS
from stagectl.recording.index import run_state_name
from stagectl.web.dashboard.frame import (
    CHART_COLUMNS,
    Frame,
    RollingWindow,
    StageRow,
    SurfaceTrace,
    decimate,
    surface_location,
)

#: The session's events, for the event list (the journal keeps every one of them).
EVENTS_KEPT = 2000
SURFACE_STRIDE = 10  # every 10th row feeds the surface trace: plenty at 0.5 mm bins
#: The states in which the stage moves outside a run: a jog, a lift, a reset's lift, homing.
MOVING_STATES = ("MOVING", "HOMING")

#: the states' numbers, as the rows carry them (the web layer may not import the core)
_MOVING_CODES = [c for c in range(64) if run_state_name(c) in MOVING_STATES]


class LiveFeed:
    """Reads only what is new each refresh; keeps the chart window itself."""

    live = True

    def __init__(self, bridge: StageBridge) -> None:
        self.bridge = bridge
        self.cfg = bridge.cfg
        self.window = RollingWindow(self.cfg.run.rate_hz)
        self.surface = SurfaceTrace()
        self._cols = [ROW[name] for name in CHART_COLUMNS]
        self._seen = max(0, bridge.ring.written - self.window.capacity)
        self._events: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self._event_seen = 0
        self._last_t = -np.inf
        self._origin_ns: float | None = None
        self._charted_from_ns: float | None = None
        #: (time_ns, t_s, run_id) of the ticks read last refresh, and the one before them
        self._clock = np.zeros((0, 3))
        self._tick_times: deque[tuple[float, int]] = deque(maxlen=64)

    def _take(self, rows: np.ndarray) -> None:
        # The charts follow the stage while it does something: a run, and every move
        # between runs. While it rests (done, stopped, a fault, the E-stop) the last
        # window stays on screen, the seconds before a fault included, until it moves.
        rows = rows[(rows[:, ROW["run_active"]] > 0.5) | self._moving(rows[:, ROW["run_state"]])]
        if rows.shape[0] == 0:
            return
        rows = rows.copy()
        rows[:, ROW["t_s"]] = self._chart_time(rows)
        t = rows[:, ROW["t_s"]]
        # run time restarts with each run: a chart's x must not go backwards
        back = np.flatnonzero(np.diff(np.concatenate(([self._last_t], t))) < 0)
        if back.size:
            rows = rows[back[-1] :]
            self.window.clear()
            self.surface.clear()
        if back.size or self._charted_from_ns is None:
            self._charted_from_ns = float(rows[0, ROW["time_ns"]])
        self._last_t = float(rows[-1, ROW["t_s"]])
        self.window.extend(rows[:, self._cols])
        sub = rows[::SURFACE_STRIDE]
        location = surface_location(
            sub[:, ROW["location_true_mm"]],
            sub[:, ROW["location_estimate_mm"]],
            sub[:, ROW["in_contact"]],
        )
        self.surface.add(sub[:, ROW["feed_position_mm"]], location)

    def _run_time(self, time_ns: float) -> tuple[float, float]:
        """The run time of a moment, from the tick at or before it this refresh read (the
        newest tick may already belong to the next run, whose clock starts again at 0),
        and where the charts put that moment (before the first run: on the loop's clock)."""
        ns, t, run = self._clock[:, 0], self._clock[:, 1], self._clock[:, 2]
        i = max(0, int(np.searchsorted(ns, time_ns, side="right")) - 1)
        run_time = float(t[i] + (time_ns - ns[i]) / 1e9)
        if run[i] >= 0.5 or self._origin_ns is None:
            return run_time, run_time
        return run_time, (time_ns - self._origin_ns) / 1e9

    @staticmethod
    def _moving(codes: np.ndarray) -> np.ndarray:
        return np.isin(codes, _MOVING_CODES)

    def _chart_time(self, rows: np.ndarray) -> np.ndarray:
        """Run time, which keeps counting after a run ends; before the first run, when
        the run clock stands at 0, the loop's clock since this feed began."""
        t = rows[:, ROW["t_s"]]
        before_any_run = rows[:, ROW["run_id"]] < 0.5
        if not before_any_run.any():
            return t
        if self._origin_ns is None:
            self._origin_ns = float(rows[before_any_run][0, ROW["time_ns"]])
        since = (rows[:, ROW["time_ns"]] - self._origin_ns) / 1e9
        return np.where(before_any_run, since, t)

    def frame(self) -> Frame:
        block = self.bridge.telemetry(self._seen)
        self._seen = block.first + block.rows.shape[0]
        if block.rows.shape[0]:
            self._take(block.rows)
            clock = block.rows[:, [ROW["time_ns"], ROW["t_s"], ROW["run_id"]]]
            self._clock = np.concatenate((self._clock[-1:], clock))
        latest_row = self.bridge.ring.latest()
        latest = (
            {}
            if latest_row is None
            else {name: float(latest_row[i]) for i, name in enumerate(ROW_FIELDS)}
        )
        for event in self.bridge.events(self._event_seen):
            self._event_seen = event.seq + 1
            shown = event.as_json()
            if self._clock.shape[0]:
                shown["t_s"], shown["chart_t_s"] = self._run_time(float(event.event.time_ns))
            self._events.append(shown)
        status = self.bridge.status()
        wall_ms = None
        if latest_row is not None:
            offset_ns = time.time_ns() - time.monotonic_ns()
            wall_ms = (latest["time_ns"] + offset_ns) / 1e6
        loop = status.loop.model_dump()
        loop["rate_hz"] = self._rate(latest, status)
        return Frame(
            state=status.state,
            homed=status.homed,
            fault=status.fault,
            stage=status.stage_index,
            stages=[
                StageRow(s.index, s.name, s.duration_s, s.force_desired_n, s.generator, s.ilc)
                for s in status.stages
            ],
            chart=decimate(self.window.columns()),
            latest=latest,
            loop=loop,
            health=status.backend_health,
            events=list(self._events),
            surface=self.surface.points(),
            sample_wall_ms=wall_ms,
            charted_from_ns=self._charted_from_ns,
            startup_lines=status.startup_lines,
        )

    def _rate(self, latest: dict[str, float], status: Status) -> float:
        """Ticks per second over the last ~2.5 s of refreshes (the loop's real rate)."""
        if not latest:
            return 0.0
        now = (latest["time_ns"] / 1e9, status.ticks)
        self._tick_times.append(now)
        t0, n0 = self._tick_times[0]
        return (now[1] - n0) / (now[0] - t0) if now[0] > t0 else 0.0
