"""The dashboard's read-only parts, shared by every browser: charts and panels.

They are built once on the server's GUI, so one refresh is serialised once
whatever the number of viewers. Each refresh assigns only what changed:
viser sends every assignment to every client.
"""

from __future__ import annotations

import contextlib
import html
import math
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import viser
import viser.uplot

from stagectl.daemon.bridge import fault_help
from stagectl.web.dashboard.frame import FORCE_SERIES, POSITION_SERIES, Frame

# Orders: the per-client controls (controls.py) slot in between these.
ORDER_STATUS = 0.0
ORDER_BANNER = 1.0
ORDER_CHARTS = 10.0
#: Below the charts: the state line names the stage, and both charts fit a 720 px
#: window above the table, a fault's banner included.
ORDER_STAGE_TABLE = 15.0
ORDER_STAGES = 20.0
ORDER_PANELS = 30.0
#: Chart proportions: two charts, their titles and legends and the state line fit a
#: 1280×720 window in the 640 px work panel (uPlot adds title and legend outside it).
CHART_ASPECT = 3.3

_SERIES_STYLE: dict[str, tuple[str, str]] = {
    "force_n": ("f (N)", "#1f77b4"),
    "force_desired_n": ("f_d (N)", "#d62728"),
    "position_mm": ("x (mm)", "#1f77b4"),
    "position_command_mm": ("x_c (mm)", "#ff7f0e"),
    "position_reference_mm": ("x_r (mm)", "#2ca02c"),
    "location_estimate_mm": ("x̂_e (mm)", "#9467bd"),
}


def _series(names: tuple[str, ...]) -> tuple[viser.uplot.Series, ...]:
    # auto=False: uPlot seeds a scale's range with a series' first value in view, and a
    # NaN there (x̂_e before contact, f from a failed sensor) makes the whole range NaN:
    # no line, no label. The envelope series below set the range instead.
    return (
        viser.uplot.Series(label="t (s)"),
        *(
            viser.uplot.Series(
                label=_SERIES_STYLE[n][0], stroke=_SERIES_STYLE[n][1], width=1.5, auto=False
            )
            for n in names
        ),
    )


#: The class of the envelope series: hidden from the legend and the cursor (RANGE_CSS).
RANGE_CLASS = "stagectl-range"
RANGE_CSS = f"<style>.{RANGE_CLASS} {{ display: none !important; }}</style>"


def _range_series(label: str) -> viser.uplot.Series:
    series: viser.uplot.Series = {
        "label": label,
        "class": RANGE_CLASS,
        "stroke": "rgba(0,0,0,0)",
        "width": 0,
        "points": {"show": False},
        "auto": True,
    }
    return series


#: The low and high envelope of a chart's series: what sets its y range, never drawn.
RANGE_SERIES = (_range_series("low"), _range_series("high"))


def _held(values: np.ndarray) -> np.ndarray:
    """NaN replaced by the nearest number before it (after it, at the start)."""
    ok = np.isfinite(values)
    if ok.all() or not ok.any():
        return values  # nothing at all: no range, as no data has none
    index = np.where(ok, np.arange(values.size), 0)
    np.maximum.accumulate(index, out=index)
    first = int(np.argmax(ok))
    index[:first] = first
    return values[index]


def with_range(columns: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """``columns`` and, after them, the envelope of their series at every time.

    Finite at every time (held across a time where no series has a number), so the
    y range is right at any zoom, whatever is NaN where.
    """
    t, *series = columns
    stack = np.vstack(series) if series else np.full((1, t.size), np.nan)
    # fmin/fmax skip NaN (an all-NaN time gives NaN, held below) and warn of nothing
    low, high = np.fmin.reduce(stack, axis=0), np.fmax.reduce(stack, axis=0)
    return (*columns, _held(low), _held(high))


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
    since = frame.charted_from_ns
    for e in frame.events:
        when = e.get("chart_t_s", e.get("t_s"))  # live: on the charts' clock
        marked = (e.get("kind"), None) in MARKED or (e.get("kind"), e.get("name")) in MARKED
        if when is None or not marked or not t[0] <= when <= t[-1] + 0.5:
            continue
        if since is not None and float(e.get("time_ns", since)) < since:
            continue  # an E-stop between runs is at its run time, not this chart's
        i = min(int(np.searchsorted(t, when)), t.size - 1)
        marks[i] = force[i] if np.isfinite(force[i]) else 0.0
    return marks


def fmt(value: float | None, digits: int = 3, unit: str = "") -> str:
    """A number as people read it: "—" for none or NaN, and never "-0.0"."""
    if value is None or not math.isfinite(value):
        return "—"
    return f"{round(value, digits) + 0.0:.{digits}f}{unit}"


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
        gui.add_html(RANGE_CSS, order=ORDER_CHARTS - 0.2)
        self.force = gui.add_uplot(
            data=with_range(drawable((np.zeros(0),) * 4)),
            series=(*_series(FORCE_SERIES), MARK_SERIES, *RANGE_SERIES),
            title="Force",
            scales=x_linear,
            aspect=CHART_ASPECT,
            order=ORDER_CHARTS,
        )
        self.position = gui.add_uplot(
            data=with_range(drawable((np.zeros(0),) * 5)),
            series=(*_series(POSITION_SERIES), *RANGE_SERIES),
            title="Z position",
            scales=x_linear,
            aspect=CHART_ASPECT,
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
        force = drawable((*_chart_data(frame, FORCE_SERIES), fault_marks(frame)))
        self.force.data = with_range(force)
        self.position.data = with_range(drawable(_chart_data(frame, POSITION_SERIES)))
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


def status_line(frame: Frame) -> str:
    """State and stage; the run time in whole seconds (it changes once a second), while a
    run is under way: between runs the run clock means nothing, and is not shown."""
    t = frame.latest.get("t_s")
    name = frame.stages[frame.stage].name if frame.stages else "—"
    homing = "" if frame.homed else " · **not homed**: Home before a run"
    running = bool(frame.latest.get("run_active", 0.0))
    clock = f" · t = {fmt(t, 0, ' s')}" if running else ""
    return (
        f"**{frame.state}** · stage {frame.stage + 1}/{len(frame.stages)} `{name}`{clock}{homing}"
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
    """The estimates beside the simulated plant's truth (— on a real stage). The force's
    row is the sensor's reading beside the contact force at the tool's tip: a
    compliant tool, a drifting zero or latency part them."""
    latest = frame.latest
    return "\n".join(
        [
            "| | estimate | true (sim) |",
            "|---|---|---|",
            f"| f (N) | {fmt(latest.get('force_n'), 2)} | {fmt(latest.get('force_true_n'), 2)} |",
            # what the drift observer takes out of f ([drift]; 0 with it off)
            f"| sensor zero drift (N) | {fmt(latest.get('force_zero_drift_n'), 3)} | — |",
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
    if frame.startup_lines:
        # what the terminal said at start (the rig's pace, a real-time fallback), for an
        # operator who sees only the browser
        lines += ["", "**at start-up**", ""]
        lines += [f"- {html.escape(line)}" for line in frame.startup_lines]
    return "\n".join(lines)


#: How an event's values are named in the list; others by their key, the unit apart.
_VALUE_NAMES = {"force_desired_n": "f_d", "force_n": "f", "backend_code": "code"}
_UNITS = (("_n", "N"), ("_mm", "mm"), ("_s", "s"))


def _value_text(key: str, value: Any) -> str:
    name, unit = _VALUE_NAMES.get(key, key), ""
    for suffix, symbol in _UNITS:
        if key.endswith(suffix):
            name, unit = _VALUE_NAMES.get(key, key.removesuffix(suffix)), f" {symbol}"
    if isinstance(value, bool):
        return f"{name} {'on' if value else 'off'}"
    if isinstance(value, int | float):
        return f"{name} {fmt(float(value), 6).rstrip('0').rstrip('.')}{unit}"
    return f"{name} {value}"


def event_stage(event: dict[str, Any]) -> int | None:
    """The stage an event concerns, by its number from 1 (as the records give it; a
    stage event's index, from 0, where its number is missing)."""
    detail = event.get("detail")
    if not isinstance(detail, dict):
        return None
    number = detail.get("stage")
    if isinstance(number, int) and not isinstance(number, bool):
        return number
    index = detail.get("index") if event.get("kind") == "stage" else None
    return index + 1 if isinstance(index, int) and not isinstance(index, bool) else None


def event_values(event: dict[str, Any]) -> list[str]:
    """An event's values as people read them: ``ilc off``, ``f_d 22 N``, ``axis z``."""
    detail = event.get("detail")
    if not isinstance(detail, dict):
        return []
    return [
        _value_text(str(k), v)
        for k, v in detail.items()
        if k not in ("stage", "index") and v is not None
    ]


def event_text(event: dict[str, Any]) -> str:
    """One event on one line: time, kind and name, stage, values, source."""
    when = event.get("t_s")
    kind, name = str(event.get("kind", "?")), str(event.get("name", "?"))
    parts = [
        fmt(when, 2, " s") if isinstance(when, int | float) else "—",
        name if name == kind else f"{kind} {name}",  # "contact", not "contact contact"
    ]
    stage = event_stage(event)
    if stage is not None:
        parts.append(f"stage {stage}")
    parts += event_values(event)
    parts.append(str(event.get("source", "?")))
    return " · ".join(parts)


#: Long lists scroll inside their own box; the panel around them stays put.
EVENT_LIST_STYLE = "max-height:22em;overflow-y:auto;font-size:12px;line-height:1.5"


def event_list(
    events: Sequence[dict[str, Any]],
    later: Sequence[dict[str, Any]] = (),
    words: str = "",
    *,
    newest_first: bool = True,
) -> str:
    """Every event as HTML, the ones ``words`` selects (each word, in any order,
    case aside); ``later`` ones (after a replay's cursor) greyed."""
    wanted = words.lower().split()
    rows = [(e, False) for e in events] + [(e, True) for e in later]
    if newest_first:
        rows.reverse()
    lines = []
    for event, after in rows:
        text = event_text(event)
        if not all(w in text.lower() for w in wanted):
            continue
        kind = html.escape(str(event.get("kind", "")), quote=True)
        style = ' style="color:#999"' if after else ""
        tag = ' data-later="1"' if after else ""
        alarm = event.get("kind") == "fault" or event.get("name") == "estop"
        body = f"<b>{html.escape(text)}</b>" if alarm else html.escape(text)
        lines.append(f'<div data-stagectl="event" data-kind="{kind}"{tag}{style}>{body}</div>')
    total = len(rows)
    if total == 0:
        head = "no events yet"
    elif wanted:
        head = f"{len(lines)} of {total} events match"
    else:
        head = f"{total} events" + (", newest first" if newest_first else "")
    return (
        f'<div data-stagectl="events" style="font-size:12px;color:#666">{head}</div>'
        f'<div style="{EVENT_LIST_STYLE}">{"".join(lines)}</div>'
    )


class EventList:
    """One browser's event list: every event, with its stage and values, and a text
    filter of that browser's own (so it is per browser, not shared)."""

    def __init__(self, gui: viser.GuiApi, *, live: bool, order: float = ORDER_PANELS + 0.4) -> None:
        self.newest_first = live
        self._lock = threading.Lock()
        self._events: tuple[list[dict[str, Any]], list[dict[str, Any]]] = ([], [])
        self._shown: str | None = None
        with gui.add_folder("Events", order=order, expand_by_default=not live):
            self.filter = gui.add_text(
                "filter", "", hint="show the events with all these words (a name, stage 2, api)"
            )
            self.list = gui.add_html("")
        self.filter.on_update(self._refilter())

    def _refilter(self) -> Callable[[Any], None]:
        def cb(_event: viser.GuiEvent[Any]) -> None:
            self._show()

        return cb

    def update(self, frame: Frame) -> None:
        with self._lock:
            self._events = (frame.events, frame.later_events)
        self._show()

    def _show(self) -> None:
        with self._lock:
            events, later = self._events
            content = event_list(
                events, later, str(self.filter.value), newest_first=self.newest_first
            )
            if content != self._shown:
                self._shown = content
                self.list.content = content
