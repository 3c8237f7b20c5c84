"""The dashboard's read-only parts, shared by every browser: charts and panels.

They are built once on the server's GUI, so one refresh is serialised once
whatever the number of viewers. Each refresh assigns only what changed:
viser sends every assignment to every client.
"""

from __future__ import annotations

import contextlib
import html
import math
from typing import Any

import numpy as np
import viser
import viser.uplot

from stagectl.daemon.bridge import fault_help
from stagectl.web.dashboard.frame import FORCE_SERIES, POSITION_SERIES, Frame

# Orders: the per-client controls (controls.py) slot in between these.
ORDER_STATUS = 0.0
ORDER_BANNER = 1.0
ORDER_STAGE_TABLE = 5.0  # compact, so it and the force chart both fit a 720 px window
ORDER_CHARTS = 10.0
ORDER_STAGES = 20.0
ORDER_PANELS = 30.0

_SERIES_STYLE: dict[str, tuple[str, str]] = {
    "force_n": ("f (N)", "#1f77b4"),
    "force_desired_n": ("f_d (N)", "#d62728"),
    "position_mm": ("x (mm)", "#1f77b4"),
    "position_command_mm": ("x_c (mm)", "#ff7f0e"),
    "position_reference_mm": ("x_r (mm)", "#2ca02c"),
    "location_estimate_mm": ("x̂_e (mm)", "#9467bd"),
}


def _series(names: tuple[str, ...]) -> tuple[viser.uplot.Series, ...]:
    return (
        viser.uplot.Series(label="t (s)"),
        *(
            viser.uplot.Series(label=_SERIES_STYLE[n][0], stroke=_SERIES_STYLE[n][1], width=1.5)
            for n in names
        ),
    )


#: Faults and E-stops on the force chart: a red point on the force where they happened.
MARK_SERIES = viser.uplot.Series(
    label="fault / E-stop",
    stroke="#c92a2a",
    width=0,
    auto=False,  # a series of gaps must not take part in the y range: it blanked the chart
    points={"show": True, "size": 12, "fill": "#c92a2a", "space": 0},
)
MARKED = frozenset({("fault", None), ("operator", "estop")})


def _chart_data(frame: Frame, names: tuple[str, ...]) -> tuple[np.ndarray, ...]:
    t = frame.chart.get("t_s", np.zeros(0))
    return (t, *(frame.chart.get(n, np.full(t.shape, np.nan)) for n in names))


def drawable(columns: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """``columns`` as a chart may be sent them: at least two distinct times.

    viser's client keeps a chart's x window relative to the data's time span, and a
    chart that once receives fewer than two distinct times (no sample yet, one sample)
    computes that window from an empty or zero span: it becomes NaN and stays NaN, and
    the chart draws nothing for the rest of the page's life, whatever data follows.
    A browser that renders the chart's creation (sent with its first data) before the
    next update is in that case; so empty data becomes a second of gaps instead.
    """
    t = columns[0]
    if t.size >= 2 and t[-1] > t[0]:
        return columns
    start = float(t[0]) if t.size else 0.0
    gaps = np.full(2, np.nan)
    return (np.array([start, start + 1.0]), *(gaps for _ in columns[1:]))


def fault_marks(frame: Frame) -> np.ndarray:
    """The force at each fault or E-stop within the chart's window (NaN elsewhere)."""
    t = frame.chart.get("t_s", np.zeros(0))
    force = frame.chart.get("force_n", np.full(t.shape, np.nan))
    marks = np.full(t.shape, np.nan)
    if t.size == 0:
        return marks
    for e in frame.events:
        when = e.get("t_s")
        marked = (e.get("kind"), None) in MARKED or (e.get("kind"), e.get("name")) in MARKED
        if when is None or not marked or not t[0] <= when <= t[-1] + 0.5:
            continue
        i = min(int(np.searchsorted(t, when)), t.size - 1)
        marks[i] = force[i] if np.isfinite(force[i]) else 0.0
    return marks


def fmt(value: float | None, digits: int = 3, unit: str = "") -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.{digits}f}{unit}"


class ChangedOnly:
    """Assign a handle's property only when it differs from what was last sent.

    viser sends every assignment to every browser, and each one re-renders there.
    """

    _UNSET = object()

    def __init__(self) -> None:
        self._last: dict[tuple[int, str], Any] = {}

    def __call__(self, handle: Any, attr: str, value: Any) -> None:
        key = (id(handle), attr)
        if self._last.get(key, self._UNSET) != value:
            self._last[key] = value
            setattr(handle, attr, value)

    def forget(self) -> None:
        """Send everything afresh at the next assignment."""
        self._last.clear()


class Displays:
    """``work`` (the left panel's tab) holds what an operator watches: the state, the
    fault banner, the charts and the stage table; the rest goes in the main panel."""

    def __init__(self, gui: viser.GuiApi, title: str, live: bool, work: Any = None) -> None:
        self._set = ChangedOnly()
        with work if work is not None else contextlib.nullcontext():
            self._work(gui, title)
        self._details(gui, live)

    def _work(self, gui: viser.GuiApi, title: str) -> None:
        self.status = gui.add_markdown(f"**{title}**", order=ORDER_STATUS)
        self.banner = gui.add_html("", order=ORDER_BANNER, visible=False)
        x_linear = {"x": viser.uplot.Scale(time=False, auto=True)}
        self.force = gui.add_uplot(
            data=drawable((np.zeros(0),) * 4),
            series=(*_series(FORCE_SERIES), MARK_SERIES),
            title="Force",
            scales=x_linear,
            aspect=2.2,
            order=ORDER_CHARTS,
        )
        self.position = gui.add_uplot(
            data=drawable((np.zeros(0),) * 5),
            series=_series(POSITION_SERIES),
            title="Z position",
            scales=x_linear,
            aspect=2.2,
            order=ORDER_CHARTS + 0.1,
        )
        self.stages = gui.add_markdown("", order=ORDER_STAGE_TABLE)

    def _details(self, gui: viser.GuiApi, live: bool) -> None:
        with gui.add_folder("Estimator", order=ORDER_PANELS):
            self.estimator = gui.add_markdown("")
        with gui.add_folder("ILC", order=ORDER_PANELS + 0.1):
            self.ilc = gui.add_markdown("")
        with gui.add_folder("Loop health", order=ORDER_PANELS + 0.2):
            self.loop = gui.add_markdown("")
        with gui.add_folder("Backend", order=ORDER_PANELS + 0.3):
            self.backend = gui.add_markdown("")
        with gui.add_folder("Events", order=ORDER_PANELS + 0.4, expand_by_default=not live):
            self.events = gui.add_markdown("")
        # The latency probe: the newest sample's wall time, for the in-page benchmark.
        self.probe = gui.add_html("", order=ORDER_PANELS + 1.0)

    def update(self, frame: Frame, backend: str, *, panels: bool = True) -> None:
        """Charts and banner every time; text panels, status and probe when ``panels``.

        A refresh that changes only the charts changes no HTML in the browser (uPlot
        draws on its canvas); one that changes any HTML makes viser's client render
        and lay it out again, ~3 ms more of a GPU-less Chromium's CPU (measured). So
        every HTML change rides the panel refreshes, the latency probe included: it
        samples those refreshes, the heaviest ones.
        """
        t = frame.latest.get("t_s")
        alarm = alarm_text(frame)
        banner = (
            ""
            if alarm is None
            else (
                '<div data-stagectl="fault" style="background:#c92a2a;color:white;'
                f'padding:8px 12px;border-radius:4px;font-weight:600">{alarm}</div>'
            )
        )
        self._set(self.banner, "content", banner)
        self._set(self.banner, "visible", alarm is not None)
        self.force.data = drawable((*_chart_data(frame, FORCE_SERIES), fault_marks(frame)))
        self.position.data = drawable(_chart_data(frame, POSITION_SERIES))
        if not panels:
            return
        if t is not None:
            wall = (
                ""
                if frame.sample_wall_ms is None
                else f'data-wall-ms="{frame.sample_wall_ms:.3f}" '
            )
            self.probe.content = (
                f'<span data-stagectl="sample" data-t-s="{t:.3f}" {wall}'
                f'style="font-size:10px;color:#888">sample t = {fmt(t, 3, " s")}</span>'
            )
        self._set(self.status, "content", status_line(frame))
        self._set(self.stages, "content", stage_list(frame))
        self._set(self.estimator, "content", estimator_panel(frame))
        self._set(self.ilc, "content", ilc_panel(frame))
        self._set(self.loop, "content", loop_panel(frame))
        self._set(self.backend, "content", backend_panel(frame, backend))
        self._set(self.events, "content", event_list(frame))


def status_line(frame: Frame) -> str:
    """State and stage; the run time in whole seconds (it changes once a second)."""
    t = frame.latest.get("t_s")
    name = frame.stages[frame.stage].name if frame.stages else "—"
    homing = "" if frame.homed else " · **not homed**: Home before a run"
    return (
        f"**{frame.state}** · stage {frame.stage + 1}/{len(frame.stages)} `{name}`"
        f" · t = {fmt(t, 0, ' s')}{homing}"
    )


def alarm_text(frame: Frame) -> str | None:
    """The banner: a latched fault by name, what it means and what to do; or an e-stop;
    None when all is well (HTML: the explanation on a line of its own)."""
    if frame.fault is not None:
        found = fault_help(frame.fault)
        if found is None:
            return f"FAULT: {html.escape(frame.fault)}"
        return (
            f"FAULT: {html.escape(frame.fault)}<br><span style='font-weight:400'>"
            f"{html.escape(found.meaning)}<br><b>What to do:</b> {html.escape(found.action)}"
            "</span>"
        )
    if frame.state == "ESTOP":
        return "E-STOP: the stage is stopped. Reset clears it (the tool lifts clear first)."
    return None


def stage_list(frame: Frame) -> str:
    lines = ["| | stage | s | f_d (N) | generator | ILC |", "|---|---|---|---|---|---|"]
    for s in frame.stages:
        mark = "▶" if s.index == frame.stage else ""
        lines.append(
            f"| {mark} | {s.index + 1} `{s.name}` | {s.duration_s:g} | "
            f"{s.force_desired_n:g} | {s.generator} | {'on' if s.ilc else 'off'} |"
        )
    return "\n".join(lines)


def estimator_panel(frame: Frame) -> str:
    latest = frame.latest
    return "\n".join(
        [
            "| | estimate | true (sim) |",
            "|---|---|---|",
            f"| k̂_e (N/mm) | {fmt(latest.get('stiffness_estimate_n_per_mm'), 1)} "
            f"| {fmt(latest.get('stiffness_true_n_per_mm'), 1)} |",
            f"| x̂_e (mm) | {fmt(latest.get('location_estimate_mm'), 5)} "
            f"| {fmt(latest.get('location_true_mm'), 5)} |",
        ]
    )


def ilc_panel(frame: Frame) -> str:
    on = bool(frame.stages and frame.stages[frame.stage].ilc)
    correction = frame.latest.get("ilc_correction_mm")
    cycles = frame.latest.get("ilc_cycles")
    um = None if correction is None else correction * 1e3
    return (
        f"ILC **{'on' if on else 'off'}** in this stage · cycles "
        f"{fmt(cycles, 0)} · correction u_f = {fmt(um, 2, ' µm')}"
    )


def loop_panel(frame: Frame) -> str:
    lp = frame.loop
    rate = lp.get("rate_hz")
    return "\n".join(
        [
            f"rate {fmt(rate, 1, ' Hz')} (set {lp.get('rate_hz_configured', '—')} Hz)",
            f"· lateness p50 {fmt(lp.get('lateness_p50_us'), 1, ' µs')}"
            f" · p99 {fmt(lp.get('lateness_p99_us'), 1, ' µs')}"
            f" · max {fmt(lp.get('lateness_max_us'), 0, ' µs')}",
            f"· overruns {lp.get('overruns', '—')}"
            f" · longest streak {lp.get('overrun_streak_max', '—')}",
        ]
    )


#: CAN controller states as the CAN backend numbers them (stagectl.hardware.can.bus;
#: the web layer sees only the numbers, and may not import the hardware layer).
BUS_STATES = ("error-active", "error-warning", "error-passive", "BUS-OFF")


def health_text(key: str, value: float | None) -> str:
    """A backend counter as an operator reads it: codes in hex, the bus state by name."""
    if value is None:
        return "—"
    if key.endswith("_code"):
        return "none" if not value else f"0x{int(value):04X}"
    if key.endswith("_statusword"):
        return f"0x{int(value):04X}"
    if key == "bus_state" and 0 <= int(value) < len(BUS_STATES):
        return BUS_STATES[int(value)]
    if key.endswith("_pct"):
        return f"{value:.1f} %"
    if float(value).is_integer() and not key.endswith(("_s", "_ms", "_mm", "_n")):
        return str(int(value))  # a counter: 0, not 0.00
    return fmt(value, 2)


def backend_panel(frame: Frame, backend: str) -> str:
    lines = [f"backend **{backend}**", "", "| | |", "|---|---|"]
    active = [
        k.removeprefix("active_") for k, v in frame.health.items() if k.startswith("active_") and v
    ]
    for key, value in frame.health.items():
        if key.startswith("active_"):
            continue
        lines.append(f"| {key} | {health_text(key, value)} |")
    if any(k.startswith("active_") for k in frame.health):
        lines.append(f"| injected now | {', '.join(active) or 'none'} |")
    return "\n".join(lines)


def event_list(frame: Frame, count: int = 12) -> str:
    if not frame.events:
        return "no events yet"
    lines = []
    for e in frame.events[-count:][::-1]:
        when = e.get("t_s")
        lines.append(
            f"- {fmt(when, 2, ' s') if when is not None else ''} **{e['kind']}** {e['name']}"
            f" ({e['source']})"
        )
    return "\n".join(lines)
