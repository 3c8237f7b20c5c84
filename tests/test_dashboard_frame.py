"""The dashboard's data shaping: chart decimation, the rolling window, the surface trace."""

from __future__ import annotations

import numpy as np

from stagectl.web.dashboard.frame import (
    CHART_BUCKETS,
    CHART_COLUMNS,
    RollingWindow,
    decimate,
    surface_points,
)
from stagectl.web.dashboard.geometry import error_colour


def _rows(n: int) -> np.ndarray:
    rows = np.zeros((n, len(CHART_COLUMNS)))
    rows[:, 0] = np.arange(n) / 1000.0
    rows[:, 1] = 20.0
    return rows


def test_decimation_keeps_a_one_tick_spike_and_sorted_time() -> None:
    rows = _rows(10_000)
    rows[4321, 1] = 95.0  # a force spike lasting one tick
    rows[:, CHART_COLUMNS.index("location_estimate_mm")] = np.nan  # before contact
    out = decimate(rows)
    assert out["t_s"].size == 2 * CHART_BUCKETS
    assert np.all(np.diff(out["t_s"]) >= 0)
    assert out["force_n"].max() == 95.0 and out["force_n"].min() == 20.0
    assert np.isnan(out["location_estimate_mm"]).all()


def test_short_windows_are_sent_whole() -> None:
    rows = _rows(100)
    out = decimate(rows)
    np.testing.assert_array_equal(out["t_s"], rows[:, 0])


def test_rolling_window_keeps_the_newest_in_order() -> None:
    w = RollingWindow(rate_hz=100.0, window_s=1.0)
    for start in range(0, 350, 50):
        w.extend(_rows(350)[start : start + 50])
    cols = w.columns()
    assert cols.shape[0] == 100
    np.testing.assert_allclose(cols[:, 0], np.arange(250, 350) / 1000.0)
    w.extend(_rows(1000))  # more than it holds at once
    assert w.columns()[-1, 0] == 0.999


def test_surface_trace_bins_feed_and_the_newest_value_wins() -> None:
    feed = np.array([0.1, 0.2, 0.7, 0.3, np.nan])
    loc = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    pts = surface_points(feed, loc)
    np.testing.assert_allclose(pts, [[0.25, 4.0], [0.75, 3.0]])
    assert surface_points(np.array([np.nan]), np.array([1.0])).shape == (0, 2)


def test_force_arrow_colour_goes_from_green_to_red_with_the_error() -> None:
    ok, bad = error_colour(20.0, 20.0), error_colour(30.0, 20.0)
    assert ok[1] > ok[0] and bad[0] > bad[1]
    assert error_colour(float("nan"), 20.0) == (128, 128, 128)


def test_backend_counters_read_as_an_operator_reads_them() -> None:
    from stagectl.web.dashboard.displays import health_text

    assert health_text("last_emcy_code", 0x2310) == "0x2310"
    assert health_text("drive_fault_code", 0) == "none"
    assert health_text("z_statusword", 0x1237) == "0x1237"
    assert health_text("bus_state", 3) == "BUS-OFF"
    assert health_text("bus_load_pct", 41.63) == "41.6 %"
    assert health_text("error_frames", 2) == "2"  # a counter reads as an integer
    assert health_text("sim_time_s", 2.0) == "2.00"  # a time is not a counter
