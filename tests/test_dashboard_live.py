"""The live dashboard as an operator meets it, in a real Chromium over a real daemon
(in process, one for the module): the Z chart from a run's first sample and between
runs, an E-STOP that never leaves the screen, buttons that say what they do, the
operator named, the fixed reference's note. Screenshots go to test-artifacts/browser/.
"""

from __future__ import annotations

import re
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import pytest
from playwright.sync_api import Browser, Page, expect, sync_playwright
from playwright.sync_api import Error as PlaywrightError

from browser_fixtures import (
    become_operator,
    drawn_pixels,
    next_frames,
    page_at,
    sample_t,
    shot,
)
from browser_support import field, launch_chromium
from conftest import until
from stage_support import live_demo
from stagectl.config import parse_config
from stagectl.daemon.events import Source
from stagectl.daemon.runtime import DaemonRuntime
from stagectl.web.dashboard.app import Dashboard
from stagectl.web.server import live_dashboard

TOKEN = "browser-test-token-0123456789"  # browser_fixtures' become_operator types it
X_BLUE = (0x1F, 0x77, 0xB4)  # x's colour in the Z chart
X_C_ORANGE = (0xFF, 0x7F, 0x0E)  # x_c's, drawn over x where the two agree (a jog)


class Stage(NamedTuple):
    rt: DaemonRuntime
    url: str
    dashboard: Dashboard


@pytest.fixture(scope="module")
def stage(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stage]:
    """A daemon that waits for Start, with its dashboard (an E-STOP open to viewers, as
    on a daemon only this machine reaches)."""
    tmp: Path = tmp_path_factory.mktemp("live-view")
    cfg = parse_config(live_demo(tmp / "runs", 30.0, autostart=False))
    with DaemonRuntime(cfg, lambda _m: None) as rt:
        dash = live_dashboard(rt.bridge, "127.0.0.1", 0, TOKEN, scene_hz=1.0, open_estop=True)
        dash.start()
        try:
            yield Stage(rt, f"http://127.0.0.1:{dash.port}/", dash)
        finally:
            dash.stop()


@pytest.fixture(scope="module")
def chromium(stage: Stage) -> Iterator[Browser]:
    """The module's Chromium, started after the daemon: the dashboard's guard runs an
    event loop of its own in the thread that starts it, and Playwright's sync API
    keeps one running in the thread that starts it."""
    with sync_playwright() as p:
        browser = launch_chromium(p)
        yield browser
        browser.close()


def _state(rt: DaemonRuntime) -> str:
    return str(rt.bridge.status().state)


def _until(rt: DaemonRuntime, states: tuple[str, ...], timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = _state(rt)
        if state in states:
            return state
        time.sleep(0.05)  # pacing: a condition's poll
    raise AssertionError(f"not {states} within {timeout_s} s: {rt.bridge.status()}")


def _at_rest(rt: DaemonRuntime) -> None:
    """IDLE or DONE, whatever the test before left: a run stopped, a fault reset."""
    b = rt.bridge
    with_run = ("ARMED", "APPROACH", "IN_CONTACT", "PAUSED")
    if _state(rt) in with_run:
        b.stop(source=Source.CLI)
    _until(rt, ("IDLE", "DONE", "FAULT", "ESTOP"))
    if _state(rt) in ("FAULT", "ESTOP"):
        b.reset_fault(source=Source.CLI)
    _until(rt, ("IDLE", "DONE"))


def _run_time_s(rt: DaemonRuntime) -> float:
    return float((rt.bridge.status().telemetry or {}).get("t_s", 0.0))


def _run_for(rt: DaemonRuntime, seconds: float) -> None:
    """``seconds`` more of the run's own clock (a loaded machine's wall runs ahead)."""
    start = _run_time_s(rt)
    until(lambda: _run_time_s(rt) >= start + seconds, 30 + 3 * seconds, f"{seconds:g} s run")


def _run_then(rt: DaemonRuntime, seconds: float, end: Callable[..., None], state: str) -> None:
    """A run from rest, ``seconds`` in contact, then ``end`` (a stop, an E-stop) to ``state``."""
    _at_rest(rt)
    rt.bridge.start(source=Source.CLI)
    _until(rt, ("IN_CONTACT",))
    _run_for(rt, seconds)
    end(source=Source.CLI)
    _until(rt, (state,))


def _z_chart(page: Page) -> dict[str, Any]:
    """The Z chart as its uPlot holds it: y range, times, x and x̂_e."""
    found: dict[str, Any] = page.evaluate(
        """() => {
          const e = Object.values(window.__viserTestpoints.uplots)
            .find(u => u.chart.series.some(s => s.label === 'x (mm)'));
          const c = e.chart;
          const num = v => (Number.isFinite(v) ? v : null);
          return {ymin: num(c.scales.y.min), ymax: num(c.scales.y.max),
                  t: Array.from(c.data[0]), x: Array.from(c.data[1]),
                  xe_first: num(c.data[4][0]), ylabels: (c.axes[1]._splits || []).length};
        }"""
    )
    return found


def _fault_marks(page: Page) -> list[float]:
    """The times of the force chart's fault and E-stop marks."""
    marks: list[float] = page.evaluate(
        """() => { const c = Object.values(window.__viserTestpoints.uplots)
            .find(u => u.chart.series.some(s => s.label === 'f (N)')).chart;
          return Array.from(c.data[3]).flatMap((v, i) => isNaN(v) ? [] : [c.data[0][i]]); }"""
    )
    return marks


def _z_chart_now(page: Page) -> dict[str, Any]:
    """:func:`_z_chart`, or an empty one while the page has not made its charts yet."""
    try:
        return _z_chart(page)
    except PlaywrightError:
        return {"t": [], "x": []}


def _z_canvas(page: Page) -> Any:
    return page.locator(".uplot", has=page.get_by_text("Z position", exact=True)).locator("canvas")


def _grab(page: Page, locator: Any) -> bytes:
    box = locator.bounding_box()
    assert box is not None, "no box"
    return page.screenshot(clip=box)


def _events(page: Page) -> list[str]:
    return [t.strip() for t in page.locator("[data-stagectl=event]").all_inner_texts()]


def test_the_event_list_has_every_event_with_its_stage_and_values(
    chromium: Browser, stage: Stage
) -> None:
    """First in the module: on a daemon that has run nothing yet, whose run clock stands
    at 0, an event still has its time, not one before the clock's zero."""
    rt = stage.rt
    _at_rest(rt)
    rt.bridge.lift(source=Source.CLI)
    _until(rt, ("IDLE", "DONE"))
    rt.bridge.set_force(1, 25.0, source=Source.CLI)
    page = page_at(chromium, stage.url, (1600, 1000))
    try:
        page.get_by_text("Events", exact=True).click()  # the folder opens
        line = re.compile(r"^\d+\.\d\d s · operator set_force · stage 2 · f_d 25 N · cli$")
        expect(page.get_by_text(line)).to_be_visible(timeout=10_000)
        lines = _events(page)
        assert any(x.endswith("operator lift · cli") for x in lines), lines
        assert all(re.match(r"\d+\.\d\d s · ", x) for x in lines), lines  # no "-0.05 s"
        field(page, "filter").fill("set_force")
        expect(page.locator("[data-stagectl=event]")).to_have_count(1, timeout=10_000)
        expect(page.get_by_text(f"1 of {len(lines)} events match")).to_be_visible()
        field(page, "filter").fill("STATE idle")  # words in any order, case aside
        expect(page.locator("[data-stagectl=event]").first).to_contain_text("state IDLE")
        assert all("IDLE" in x for x in _events(page))
        shot(page, "event-list-filtered")
    finally:
        page.context.close()
        rt.bridge.set_force(1, 20.0, source=Source.CLI)


def test_the_z_chart_draws_a_run_from_its_approach(chromium: Browser, stage: Stage) -> None:
    """Start with the tool at the safe height: ARMED, the guarded descent, contact. x̂_e
    is NaN until contact; the chart draws from the first sample all the same."""
    rt = stage.rt
    _at_rest(rt)
    rt.bridge.lift(source=Source.CLI)  # to the safe height: the next Start approaches
    _until(rt, ("IDLE", "DONE"))
    page = page_at(chromium, stage.url, (1280, 720))
    try:
        rt.bridge.start(source=Source.CLI)
        _until(rt, ("IN_CONTACT",))
        touched = _run_time_s(rt)
        until(lambda: sample_t(page) >= touched, 15, "the page showing the contact")
        z = _z_chart(page)
        assert z["xe_first"] is None, "x̂_e was a number before contact: nothing was tested"
        assert z["ymin"] is not None and z["ymax"] is not None, z  # a y range, not NaN
        assert z["ylabels"] > 0  # and its labels
        assert max(z["x"]) - min(z["x"]) > 0.05, "the descent is in the chart"
        # the samples are in the chart's data; its canvas paints them on a later frame
        until(
            lambda: drawn_pixels(_grab(page, _z_canvas(page)), X_BLUE) > 200,
            10,
            "the x line drawn",
        )
        assert z["t"][0] < 0.05, "the chart begins with the run's first tick"
        shot(page, "z-chart-from-the-approach")
    finally:
        page.context.close()


def test_jogs_between_runs_are_charted(chromium: Browser, stage: Stage) -> None:
    rt = stage.rt
    _run_then(rt, 1.0, rt.bridge.stop, "DONE")
    page = page_at(chromium, stage.url, (1280, 720))
    try:
        until(lambda: bool(_z_chart_now(page)["t"]), 15, "the Z chart's first samples")
        before = _z_chart(page)
        rt.bridge.jog("z", -1.0, source=Source.CLI)  # up, away from the plate
        _until(rt, ("IDLE", "DONE"))
        rt.bridge.jog("z", 1.0, source=Source.CLI)  # and back down to the safe height
        _until(rt, ("IDLE", "DONE"))

        def charted() -> bool:
            # in the data and in the y range: a busy browser can keep a window short of
            # the newest samples for a moment, until the page's chart guard mends it
            z = _z_chart_now(page)
            xs = [x for x in z["x"] if x is not None]
            in_data = bool(z["t"]) and z["t"][-1] > before["t"][-1] + 0.5 and min(xs) < -0.9
            return in_data and z["ymin"] is not None and z["ymin"] < -0.9

        until(charted, 15, "the jogs charted, in the data and the y range")
        after = _z_chart(page)
        assert after["t"][-1] > before["t"][-1] + 0.5, (before["t"][-1], after["t"][-1])
        shot(page, "z-chart-jogs-between-runs")
        assert min(after["x"]) < -0.9 < max(after["x"]), "the jog up and down is charted"
        assert after["ymin"] is not None and after["ymin"] < -0.9  # and in the y range
        png = _grab(page, _z_canvas(page))
        assert drawn_pixels(png, X_BLUE) + drawn_pixels(png, X_C_ORANGE) > 300, "and drawn"
    finally:
        page.context.close()


def test_a_refresh_that_meets_a_browser_that_left_warns_of_nothing(
    chromium: Browser, stage: Stage
) -> None:
    """viser closes a browser's connection before the dashboard hears that it left, so a
    refresh can update a browser that is gone: those writes are dropped, and no warning
    of a handle nobody cleans up goes to the operator's terminal."""
    dash = stage.dashboard
    before = set(dash.browsers)
    page = page_at(chromium, stage.url, (1280, 720))
    until(lambda: set(dash.browsers) - before, 15, "the browser connected")
    (client_id,) = set(dash.browsers) - before
    gone = dash.browsers[client_id]
    page.context.close()
    until(lambda: client_id not in dash.browsers, 15, "the browser gone")
    dash.browsers[client_id] = gone  # as a refresh's copy of the browsers, taken before
    try:
        with warnings.catch_warnings(record=True) as seen:  # every thread's, the refresh's
            warnings.simplefilter("always")
            # a move between runs: the refreshes update that browser's buttons
            refreshes = dash.refreshes
            stage.rt.bridge.jog("z", -1.0, source=Source.CLI)  # up, away from the plate
            _until(stage.rt, ("MOVING",))
            until(lambda: dash.refreshes > refreshes + 2, 10, "refreshes during the move")
            _until(stage.rt, ("IDLE", "DONE"))
            stage.rt.bridge.jog("z", 1.0, source=Source.CLI)  # and back down
            _until(stage.rt, ("IDLE", "DONE"))
            said = [str(w.message) for w in seen]
            assert not [m for m in said if "closed connection" in m], said
            # the control: a write to that browser outside a refresh is one viser warns of
            gone.client.gui.add_markdown("written after the browser left")
            said = [str(w.message) for w in seen]
            assert [m for m in said if "closed connection" in m], "nothing was written"
    finally:
        dash.browsers.pop(client_id, None)


OPEN_EVERYTHING = """() => {
  for (const el of document.querySelectorAll('summary, [role=button][aria-expanded=false]'))
    el.click();
}"""
SCROLL_EVERYTHING = """() => {
  for (const el of document.querySelectorAll('*')) {
    if (el.scrollHeight > el.clientHeight || el.scrollWidth > el.clientWidth) {
      el.scrollTop = el.scrollHeight;
      el.scrollLeft = el.scrollWidth;
    }
  }
  window.scrollTo(0, document.documentElement.scrollHeight);
}"""


def _open_viser_folders(page: Page) -> int:
    """Click every closed folder's header, as a person opens them one by one."""
    closed = page.locator("div.mantine-Paper-root:has(> svg.tabler-icon-chevron-down)")
    opened = 0
    while closed.count() and opened < 30:
        closed.first.click()
        opened += 1
        next_frames(page)  # React has drawn the folder open before the next is looked for
    return opened


def _labelled(page: Page) -> list[int]:
    """How many y labels each chart draws (0: a chart without a scale draws none)."""
    counts: list[int] = page.evaluate(
        "() => Object.values(window.__viserTestpoints.uplots)"
        ".map(e => (e.chart.axes[1]._splits || []).length)"
    )
    return counts


def _inside(page: Page, locator: Any) -> dict[str, float]:
    box = locator.bounding_box()
    size = page.viewport_size
    assert box is not None and size is not None
    assert box["y"] >= 0 and box["x"] >= 0, box
    assert box["y"] + box["height"] <= size["height"], (box, size)
    assert box["x"] + box["width"] <= size["width"], (box, size)
    return dict(box)


@pytest.mark.parametrize("size", [(1280, 720), (1600, 1000)], ids=["1280x720", "1600x1000"])
def test_the_e_stop_never_leaves_the_screen(
    chromium: Browser, stage: Stage, size: tuple[int, int]
) -> None:
    """Every folder open, every panel scrolled to its end: the E-STOP is in the window.
    Before any of that, at 1280×720 both charts are too."""
    _at_rest(stage.rt)
    page = page_at(chromium, stage.url, size)
    try:
        estop = page.get_by_role("button", name="E-STOP")
        expect(estop).to_be_visible()
        until(lambda: all(n > 0 for n in _labelled(page)), 15, "both charts' labels")
        for chart in ("Force", "Z position"):
            _inside(page, page.locator(".uplot", has=page.get_by_text(chart, exact=True)))
        labelled = _labelled(page)
        assert _open_viser_folders(page) >= 3  # Jog, Fault injection, Events at least
        page.evaluate(OPEN_EVERYTHING)
        expect(page.get_by_role("button", name="Inject")).to_be_attached()  # folders open
        next_frames(page)  # laid out, then scrolled to every end
        page.evaluate(SCROLL_EVERYTHING)
        next_frames(page)
        box = _inside(page, estop)
        assert box["height"] > 20
        # the charts kept their labels, before and after
        assert all(n > 0 for n in labelled + _labelled(page)), (labelled, _labelled(page))
        shot(page, f"e-stop-on-screen-{size[0]}x{size[1]}")
        estop.click()  # and it works where it is: a viewer's E-STOP on this daemon
        _until(stage.rt, ("ESTOP",))
    finally:
        page.context.close()


def test_reset_says_what_it_clears(chromium: Browser, stage: Stage) -> None:
    """After an E-stop "Reset E-stop", after a fault "Reset fault"; with the fault's
    banner on a 1280×720 window, both charts still in it, the fault marked on the force
    chart and the E-stop of the run before not (it was at that run's time)."""
    rt = stage.rt
    _at_rest(rt)
    page = page_at(chromium, stage.url, (1280, 720))
    try:
        become_operator(page)
        _run_then(rt, 0.3, rt.bridge.estop, "ESTOP")
        expect(page.get_by_role("button", name="Reset E-stop")).to_be_enabled(timeout=10_000)
        assert page.get_by_role("button", name="Reset fault").count() == 0
        shot(page, "reset-after-e-stop")
        page.get_by_role("button", name="Reset E-stop").click()
        _until(rt, ("IDLE", "DONE"))
        rt.bridge.start(source=Source.CLI)
        _until(rt, ("IN_CONTACT",))
        _run_for(rt, 1.0)
        rt.bridge.inject("sensor_dropout", source=Source.CLI, duration_s=1.0)
        _until(rt, ("FAULT",))
        expect(page.get_by_role("button", name="Reset fault")).to_be_enabled(timeout=10_000)
        assert page.get_by_role("button", name="Reset E-stop").count() == 0
        expect(page.locator("[data-stagectl=fault]")).to_contain_text("sensor_timeout")
        until(lambda: _fault_marks(page), 15, "the fault marked on the force chart")
        for chart in ("Force", "Z position"):
            _inside(page, page.locator(".uplot", has=page.get_by_text(chart, exact=True)))
        marked = _fault_marks(page)
        assert len(marked) == 1, marked  # the fault, and no E-stop of the run before
        shot(page, "reset-after-a-fault-1280x720")
        page.get_by_role("button", name="Reset fault").click()
        _until(rt, ("IDLE", "DONE"))
    finally:
        page.context.close()


def test_an_operator_is_named_and_the_token_field_goes(chromium: Browser, stage: Stage) -> None:
    _at_rest(stage.rt)
    page = page_at(chromium, stage.url, (1600, 1000))
    try:
        token = field(page, "token")
        expect(token).to_be_visible()
        become_operator(page)
        who = page.get_by_text(re.compile(r"operator: this browser \(browser \d+\), since"))
        expect(who).to_be_visible()
        expect(token).to_have_count(0)  # nothing left to type a token into
        expect(page.get_by_role("button", name="Unlock controls")).to_have_count(0)
        expect(page.get_by_role("button", name="Start", exact=True)).to_be_enabled()
        shot(page, "operator-named")
        page.get_by_role("button", name="Lock controls").click()  # back to watching
        expect(
            page.get_by_text("the E-STOP works; the other controls need the token")
        ).to_be_visible()
        expect(field(page, "token")).to_be_visible()
        expect(page.get_by_role("button", name="Start", exact=True)).to_be_disabled()
        expect(page.get_by_role("button", name="E-STOP")).to_be_enabled()  # still anyone's
    finally:
        page.context.close()


def _note_of(page: Page, stage_no: int) -> Any:
    return page.locator(f"[data-stagectl=fixed-note][data-stage='{stage_no}']")


def _pick(page: Page, label: str, option: str) -> None:
    field(page, label).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_the_fixed_reference_says_where_it_settles(chromium: Browser, stage: Stage) -> None:
    rt = stage.rt
    _at_rest(rt)
    page = page_at(chromium, stage.url, (1600, 1000))
    try:
        become_operator(page)
        expect(_note_of(page, 1)).to_be_visible()  # the recipe's stage 1 is the fixed one
        expect(_note_of(page, 2)).to_have_count(0)  # adaptive: nothing to say
        _pick(page, "generator (stage 2)", "fixed")
        note = _note_of(page, 2)
        expect(note).to_be_visible(timeout=10_000)
        expect(note).to_contain_text("eq 5")
        expect(note).to_contain_text("guess at the plate")
        box, picker = note.bounding_box(), field(page, "generator (stage 2)").bounding_box()
        assert box is not None and picker is not None
        assert 0 < box["y"] - picker["y"] < 60, "right by the generator it is about"
        assert box["height"] < 32, "one short line (a second would add 18 px)"
        shot(page, "fixed-reference-note")
        for other in ("adaptive", "seraji", "integral"):
            _pick(page, "generator (stage 2)", other)
            # the note is gone for each of these alike: wait for the daemon's word first
            until(
                lambda other=other: rt.bridge.status().stages[1].generator == other,
                10,
                f"stage 2's generator {other}",
            )
            expect(_note_of(page, 2)).to_have_count(0, timeout=10_000)
    finally:
        page.context.close()
