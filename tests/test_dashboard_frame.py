"""The dashboard's data shaping: chart decimation, the rolling window, the surface trace."""

from __future__ import annotations

import re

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


def test_the_backend_panel_says_what_the_daemon_said_at_start_up() -> None:
    """An operator who sees only the browser reads the terminal's start-up lines in the
    Backend folder, as text: a line is never taken for markup."""
    from stagectl.web.dashboard.displays import backend_panel
    from stagectl.web.dashboard.frame import Frame

    lines = [
        "emulated rig at 500 Hz: 125 cycles, quiet: sensor 0 (0 in a row)",
        "warning: SCHED_FIFO 80 not permitted (<no CAP_SYS_NICE>); running SCHED_OTHER",
    ]
    panel = backend_panel(Frame(startup_lines=lines), "can")
    assert "**at start-up**" in panel and f"- {lines[0]}" in panel
    assert "&lt;no CAP_SYS_NICE&gt;" in panel and "<no CAP" not in panel
    assert "start-up" not in backend_panel(Frame(), "sim")  # nothing said, nothing shown


def test_a_chart_window_is_the_newest_samples_last_seconds_not_a_count() -> None:
    """The charts skip the stretches where the stage rests: a jog long after a run is
    not drawn beside that run's last seconds."""
    w = RollingWindow(rate_hz=100.0, window_s=1.0)
    w.extend(_rows(50))  # a run's last half second, t 0 … 0.049
    later = _rows(20)
    later[:, 0] += 100.0  # a jog 100 s later
    w.extend(later)
    t = w.columns()[:, 0]
    assert t.min() >= 99.0 and t.size == 20


def test_every_series_may_be_nan_and_the_y_range_is_still_numbers() -> None:
    """uPlot seeds a y range with each series' first value in view; x̂_e is NaN before
    contact. The charts range on an envelope that is a number at every time."""
    from stagectl.web.dashboard.displays import RANGE_SERIES, _series, with_range

    nan = np.nan
    t = np.arange(6.0)
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    estimate = np.array([nan, nan, nan, 0.5, 0.6, nan])  # before contact, then a gap
    *_, low, high = with_range((t, x, estimate))
    np.testing.assert_array_equal(low, [1.0, 2.0, 3.0, 0.5, 0.6, 6.0])
    np.testing.assert_array_equal(high, x)
    # a time at which no series has a number holds its neighbour's envelope
    *_, low, _ = with_range((t, np.array([nan, 1.0, nan, nan, 2.0, nan])))
    np.testing.assert_array_equal(low, [1.0, 1.0, 1.0, 1.0, 2.0, 2.0])
    *_, low, _ = with_range((t, np.full(6, nan)))  # no number at all: no range to make up
    assert np.isnan(low).all()
    # the charts' own series leave the range to the envelope
    assert all(s.get("auto") is False for s in _series(("position_mm",))[1:])
    assert all(s.get("auto") is True for s in RANGE_SERIES)


def test_numbers_never_read_minus_zero() -> None:
    from stagectl.web.dashboard.displays import fmt

    assert fmt(-0.04, 1) == "0.0" and fmt(-0.0004, 3, " mm") == "0.000 mm"
    assert fmt(-0.06, 1) == "-0.1" and fmt(float("nan")) == "—"


def test_the_docs_say_how_often_the_dashboard_refreshes() -> None:
    from conftest import ROOT
    from stagectl.web.dashboard.app import REFRESH_HZ

    docs = (ROOT / "docs" / "dashboard.md").read_text()
    rates = set(re.findall(r"(\d+) refreshes/s", docs))
    assert rates == {f"{REFRESH_HZ:g}"}, rates


def test_decimation_starts_at_the_windows_first_sample() -> None:
    """A run's first second: 599 rows, three per bucket or so. None is left out, so the
    chart begins at the run's first tick."""
    for n in (401, 599, 1550, 10_000):
        rows = _rows(n)
        rows[0, 1] = -5.0  # the first tick's force
        out = decimate(rows)
        assert out["t_s"][0] == 0.0 and out["force_n"].min() == -5.0, n
        assert out["t_s"].size == 2 * CHART_BUCKETS and np.all(np.diff(out["t_s"]) > 0), n


def test_the_status_line_shows_the_run_clock_only_while_a_run_is_under_way() -> None:
    from stagectl.web.dashboard.displays import status_line
    from stagectl.web.dashboard.frame import Frame, StageRow

    stages = [StageRow(0, "press", 20.0, 20.0, "adaptive", False)]
    running = Frame(state="IN_CONTACT", stages=stages, latest={"t_s": 12.4, "run_active": 1.0})
    assert "t = 12 s" in status_line(running)
    after = Frame(state="IDLE", stages=stages, latest={"t_s": 216.0, "run_active": 0.0})
    assert "t =" not in status_line(after)  # the last run's clock, still counting, is not shown
