"""The live feed: the bridge's telemetry ring and status, turned into frames."""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np

from stagectl.daemon.bridge import StageBridge
from stagectl.daemon.telemetry import ROW, ROW_FIELDS
from stagectl.web.dashboard.frame import (
    CHART_COLUMNS,
    Frame,
    RollingWindow,
    StageRow,
    SurfaceTrace,
    decimate,
    surface_location,
)

EVENTS_KEPT = 50
SURFACE_STRIDE = 10  # every 10th row feeds the surface trace: plenty at 0.5 mm bins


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
        self._tick_times: deque[tuple[float, int]] = deque(maxlen=64)

    def _take(self, rows: np.ndarray) -> None:
        # The charts show runs: once a run ends (done, stopped, a fault, the E-stop) its
        # last window stays on screen, the seconds before a fault included, until the
        # next run starts.
        rows = rows[rows[:, ROW["run_active"]] > 0.5]
        if rows.shape[0] == 0:
            return
        t = rows[:, ROW["t_s"]]
        # run time restarts with each run: a chart's x must not go backwards
        back = np.flatnonzero(np.diff(np.concatenate(([self._last_t], t))) < 0)
        if back.size:
            rows = rows[back[-1] :]
            self.window.clear()
            self.surface.clear()
        self._last_t = float(rows[-1, ROW["t_s"]])
        self.window.extend(rows[:, self._cols])
        sub = rows[::SURFACE_STRIDE]
        location = surface_location(
            sub[:, ROW["location_true_mm"]],
            sub[:, ROW["location_estimate_mm"]],
            sub[:, ROW["in_contact"]],
        )
        self.surface.add(sub[:, ROW["feed_position_mm"]], location)

    def frame(self) -> Frame:
        block = self.bridge.telemetry(self._seen)
        self._seen = block.first + block.rows.shape[0]
        if block.rows.shape[0]:
            self._take(block.rows)
        latest_row = self.bridge.ring.latest()
        latest = (
            {}
            if latest_row is None
            else {name: float(latest_row[i]) for i, name in enumerate(ROW_FIELDS)}
        )
        for event in self.bridge.events(self._event_seen):
            self._event_seen = event["seq"] + 1
            if latest:  # run time of the event, from the tick clock
                event["t_s"] = latest["t_s"] - (latest["time_ns"] - event["time_ns"]) / 1e9
            self._events.append(event)
        status = self.bridge.status()
        wall_ms = None
        if latest_row is not None:
            offset_ns = time.time_ns() - time.monotonic_ns()
            wall_ms = (latest["time_ns"] + offset_ns) / 1e6
        loop = dict(status["loop"])
        loop["rate_hz"] = self._rate(latest, status)
        return Frame(
            state=status["state"],
            homed=status["homed"],
            fault=status["fault"],
            stage=status["stage"],
            stages=[
                StageRow(
                    s["index"],
                    s["name"],
                    s["duration_s"],
                    s["force_desired_n"],
                    s["generator"],
                    s["ilc"],
                )
                for s in status["stages"]
            ],
            chart=decimate(self.window.columns()),
            latest=latest,
            loop=loop,
            health=status["backend_health"],
            events=list(self._events),
            surface=self.surface.points(),
            sample_wall_ms=wall_ms,
        )

    def _rate(self, latest: dict[str, float], status: dict[str, Any]) -> float:
        """Ticks per second over the last ~2.5 s of refreshes (the loop's real rate)."""
        if not latest:
            return 0.0
        now = (latest["time_ns"] / 1e9, int(status["ticks"]))
        self._tick_times.append(now)
        t0, n0 = self._tick_times[0]
        return (now[1] - n0) / (now[0] - t0) if now[0] > t0 else 0.0
