"""What one dashboard refresh shows, whatever it comes from (the live stage or a file).

A feed (:mod:`.live`, :mod:`.replay`) turns its source into a :class:`Frame`;
the views only ever read frames, which is why the live dashboard and replay
look and behave the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: The chart series, by the State field they plot.
FORCE_SERIES = ("force_n", "force_desired_n")
POSITION_SERIES = (
    "position_mm",
    "position_command_mm",
    "position_reference_mm",
    "location_estimate_mm",
)
CHART_COLUMNS = ("t_s", *FORCE_SERIES, *POSITION_SERIES)
WINDOW_S = 10.0
#: Buckets per chart: each contributes its min and max, so a one-tick force
#: spike still shows at any zoom, and a frame stays a few kB per series.
CHART_BUCKETS = 200


@dataclass
class StageRow:
    index: int
    name: str
    duration_s: float
    force_desired_n: float
    generator: str
    ilc: bool


@dataclass
class Frame:
    state: str = "IDLE"
    homed: bool = True  # the axes' positions mean something (absolute, or homed)
    fault: str | None = None
    stage: int = 0
    stages: list[StageRow] = field(default_factory=list)
    chart: dict[str, np.ndarray] = field(default_factory=dict)  # CHART_COLUMNS, decimated
    latest: dict[str, float] = field(default_factory=dict)  # newest row, every column
    loop: dict[str, Any] = field(default_factory=dict)
    health: dict[str, float | None] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)  # newest last
    #: replay: the recording's events after the cursor (the list shows them, dimmed)
    later_events: list[dict[str, Any]] = field(default_factory=list)
    #: live: the loop time (ns) of the charts' first tick since their run clock started;
    #: an event before it happened on another run's clock and is not marked on them
    charted_from_ns: float | None = None
    surface: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (feed, x_e) mm
    sample_wall_ms: float | None = None  # wall time of the newest sample (latency probe)
    startup_lines: list[str] = field(default_factory=list)  # what the daemon said at start


class RollingWindow:
    """The last ``WINDOW_S`` of the chart columns at full rate, in a numpy ring.

    The window is the newest sample's last ``window_s`` of time, not a count of
    rows: the charts skip the stretches in which the stage rests, and a move long
    after a run must not be drawn beside that run's last seconds.
    """

    def __init__(self, rate_hz: float, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self.capacity = max(2, int(window_s * rate_hz))
        self._rows = np.full((self.capacity, len(CHART_COLUMNS)), np.nan)
        self._count = 0

    def clear(self) -> None:
        self._count = 0

    def extend(self, rows: np.ndarray) -> None:
        """Append rows of CHART_COLUMNS."""
        n = rows.shape[0]
        if n == 0:
            return
        if n >= self.capacity:
            rows = rows[-self.capacity :]
            n = self.capacity
        idx = (self._count + np.arange(n)) % self.capacity
        self._rows[idx] = rows
        self._count += n

    def columns(self) -> np.ndarray:
        n = min(self._count, self.capacity)
        start = self._count - n
        rows = self._rows[(start + np.arange(n)) % self.capacity]
        if n == 0:
            return rows
        t = rows[:, 0]
        return rows[int(np.searchsorted(t, t[-1] - self.window_s)) :]


def decimate(rows: np.ndarray, buckets: int = CHART_BUCKETS) -> dict[str, np.ndarray]:
    """Min/max per bucket for every series, at the bucket's first and middle time.

    Every row is in a bucket (their sizes differ by one at most): the chart starts at
    the window's first sample, the first tick of a run included.
    """
    n = rows.shape[0]
    if n <= 2 * buckets:
        return {name: rows[:, i].copy() for i, name in enumerate(CHART_COLUMNS)}
    starts = np.linspace(0, n, buckets + 1).astype(np.int64)
    mids = (starts[:-1] + starts[1:]) // 2
    starts = starts[:-1]
    t = rows[:, 0]
    out = {"t_s": np.stack([t[starts], t[mids]], axis=1).reshape(-1)}
    for i, name in enumerate(CHART_COLUMNS[1:], start=1):
        # fmin/fmax skip NaN, and give NaN for an all-NaN bucket (x̂_e before contact)
        # without the warning nanmin gives, which another thread could not silence
        lo = np.fmin.reduceat(rows[:, i], starts)
        hi = np.fmax.reduceat(rows[:, i], starts)
        out[name] = np.stack([lo, hi], axis=1).reshape(-1)
    return out


SURFACE_BIN_MM = 0.5
SURFACE_POINTS_KEPT = 200_000


def surface_location(
    true_mm: np.ndarray, estimate_mm: np.ndarray, contact: np.ndarray
) -> np.ndarray:
    """The surface under the tool: the simulator's truth where known, else x̂_e in contact."""
    return np.where(np.isfinite(true_mm), true_mm, np.where(contact > 0.5, estimate_mm, np.nan))


def surface_points(feed_mm: np.ndarray, location_mm: np.ndarray) -> np.ndarray:
    """(feed, x_e) binned at SURFACE_BIN_MM of feed, the newest value of a bin winning."""
    ok = np.isfinite(feed_mm) & np.isfinite(location_mm)
    if not ok.any():
        return np.zeros((0, 2))
    bins = np.floor(feed_mm[ok] / SURFACE_BIN_MM).astype(np.int64)
    # np.unique keeps each value's first occurrence: reverse, so that is the newest
    uniq, idx = np.unique(bins[::-1], return_index=True)
    return np.stack([(uniq + 0.5) * SURFACE_BIN_MM, location_mm[ok][::-1][idx]], axis=1)


class SurfaceTrace:
    """The plate surface the tool has felt so far, in plate coordinates."""

    def __init__(self) -> None:
        self._feed = np.zeros(0)
        self._location = np.zeros(0)

    def clear(self) -> None:
        self._feed = np.zeros(0)
        self._location = np.zeros(0)

    def add(self, feed_mm: np.ndarray, location_mm: np.ndarray) -> None:
        self._feed = np.concatenate((self._feed, feed_mm))[-SURFACE_POINTS_KEPT:]
        self._location = np.concatenate((self._location, location_mm))[-SURFACE_POINTS_KEPT:]

    def points(self) -> np.ndarray:
        return surface_points(self._feed, self._location)
