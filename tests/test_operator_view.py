"""What an operator sees, in a real Chromium: the layout at two window sizes, charts
that keep drawing under load and keep their window after a fault, faults that
explain themselves, refusals by their control, buttons that follow the state,
and a replay on one clock. Screenshots go to test-artifacts/browser/.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect

from browser_fixtures import (
    TOKEN,
    Served,
    become_operator,
    drawn_pixels,
    next_frames,
    page_at,
    sample_t,
    serving,
    shot,
)
from browser_support import choose_view, field
from conftest import until
from stage_support import live_demo
from stagectl.web.dashboard.app import WORK_PANEL_PX

FORCE_BLUE = (0x1F, 0x77, 0xB4)  # f's colour in the force chart


def _box(locator: Any) -> Any:
    """The element's box; read again if the element was being redrawn (the drawing's
    HTML is replaced five times a second, and between the two it has no box)."""
    for _ in range(30):
        box = locator.bounding_box()
        if box is not None:
            return box
        time.sleep(0.1)  # pacing: a condition's poll
    return None


def _within_window(page: Page, locator: Any) -> bool:
    """Whole inside the window, with no scrolling."""
    box = _box(locator)
    size = page.viewport_size
    assert size is not None
    return bool(
        box
        and box["width"] > 0
        and box["y"] >= 0
        and box["x"] >= 0
        and box["y"] + box["height"] <= size["height"]
        and box["x"] + box["width"] <= size["width"]
    )


@pytest.fixture
def faulting(tmp_path: Path) -> Iterator[Served]:
    """A daemon whose run faults at 6 s: the sensor stops for a second."""
    data = live_demo(tmp_path / "runs", 30.0, autostart=True)
    data["sim"] = {"faults": [{"at_s": 6.0, "kind": "sensor_dropout", "duration_s": 1.0}]}
    with serving(tmp_path, data, wait_for_run=False) as s:
        yield s


def test_after_a_fault_the_chart_keeps_its_window_and_the_banner_explains(
    chromium: Browser, faulting: Served
) -> None:
    page = page_at(chromium, faulting.dashboard)
    faulting.until(lambda st: st["fault"] == "sensor_timeout", timeout=30)
    banner = page.locator("[data-stagectl=fault]")
    expect(banner).to_contain_text("sensor_timeout", timeout=10_000)
    expect(banner).to_contain_text("No fresh force sample arrived")
    expect(banner).to_contain_text("What to do")
    # the retract is over, the run has ended, and the page has shown its last sample
    ended = faulting.until(lambda st: not st["run_active"], timeout=30)
    last_s = float(ended["telemetry"]["t_s"])
    until(lambda: sample_t(page) >= last_s - 1e-6, 15, "the page's last sample of the run")
    next_frames(page)
    chart = page.locator(".uplot canvas").first
    first = chart.screenshot()
    time.sleep(2.0)  # pacing: an observation window, in which the last window stays
    assert chart.screenshot() == first  # the last window stays: no collapse, no scrolling on
    assert drawn_pixels(first, FORCE_BLUE) > 200  # with the seconds before the fault drawn
    assert drawn_pixels(first, (0xC9, 0x2A, 0x2A), tolerance=30) > 30  # and the fault marked
    shot(page, "fault-kept-and-explained")
    status = faulting.status()
    assert status["fault_help"]["action"].startswith("Check the force sensor")
    page.context.close()


def test_a_refusal_shows_by_its_control_and_buttons_follow_the_state(
    chromium: Browser, served: Served
) -> None:
    page = page_at(chromium, served.dashboard)
    become_operator(page)
    served.until(lambda st: st["state"] == "IN_CONTACT")
    start = page.get_by_role("button", name="Start", exact=True)
    pause = page.get_by_role("button", name="Pause", exact=True)
    resume = page.get_by_role("button", name="Resume", exact=True)
    expect(start).to_be_disabled(timeout=10_000)  # a run is under way
    expect(pause).to_be_enabled()
    expect(resume).to_be_disabled()
    page.get_by_label("f_d N (stage 1)").fill("500")
    apply = page.get_by_role("button", name="Apply f_d (stage 1)")
    apply.click()
    note = page.get_by_text(re.compile(r"refused.*safety\.force_max_n"))
    expect(note).to_be_visible(timeout=10_000)
    a, n = apply.bounding_box(), note.bounding_box()
    assert a is not None and n is not None
    assert 0 <= n["y"] - a["y"] <= 120  # right under the button that was refused
    shot(page, "refusal-by-its-control")
    page.get_by_role("button", name="Stop", exact=True).click()
    served.until(lambda st: st["state"] == "DONE", timeout=20)
    expect(start).to_be_enabled(timeout=10_000)
    expect(pause).to_be_disabled()
    page.context.close()


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """`stagectl replay` of a run with a burst of operator actions and an E-stop: its URL."""
    tmp = tmp_path_factory.mktemp("replayed")
    with serving(tmp, live_demo(tmp / "runs", 3.0, autostart=True)) as s:
        s.until(lambda st: float((st["telemetry"] or {}).get("t_s", 0.0)) >= 4.0, timeout=30)
        auth = {"Authorization": f"Bearer {TOKEN}"}
        with httpx.Client(base_url=s.api.base_url, headers=auth) as client:
            for _ in range(4):  # a burst of actions, close together on the timeline
                client.post("/api/stages/1/ilc", json={"enabled": False})
            client.post("/api/estop")
        s.daemon.wait_for(r"run ended \(ESTOP\)")
    [run] = (tmp / "runs").glob("*.mcap")
    log = tmp / "replay.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagectl", "replay", str(run), "--port", "0"],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            m = re.search(r"replay dashboard: (http://\S+/)", log.read_text())
            url = m.group(1) if m else None
            time.sleep(0.1)  # pacing: a condition's poll
        assert url, log.read_text()
        yield url
    finally:
        proc.terminate()
        proc.wait(10)


def _mark_boxes(page: Page) -> list[tuple[str, dict[str, float]]]:
    marks = page.locator("[data-stagectl=timeline] [data-stagectl=mark] text")
    expect(marks.first).to_be_visible(timeout=10_000)
    return [(m.text_content() or "", m.bounding_box()) for m in marks.all()]


def test_replay_shows_the_whole_run_on_one_clock(chromium: Browser, replayed: str) -> None:
    page = page_at(chromium, replayed)
    try:
        assert page.get_by_role("button", name="E-STOP").count() == 0  # nothing to command
        # The timeline's labels never run into each other: every two apart, or in rows
        boxes = _mark_boxes(page)
        for (a, p), (b, q) in itertools.combinations(boxes, 2):
            apart = p["x"] + p["width"] <= q["x"] or q["x"] + q["width"] <= p["x"]
            assert apart or abs(p["y"] - q["y"]) >= p["height"], (a, b, p, q)
        # the burst is one mark that counts its clicks and names them on hover
        groups = page.locator("[data-stagectl=timeline] [data-stagectl=mark]")
        titles = [g.locator("title").text_content() or "" for g in groups.all()]
        labels = [label for label, _ in boxes]
        burst = [i for i, t in enumerate(titles) if t.count("operator set_ilc") >= 2]
        assert burst, titles
        assert re.search(r"\d× ILC off|\+\d", labels[burst[0]]), labels
        assert sum(t.count("operator set_ilc · stage 2 · ilc off") for t in titles) == 4
        assert any("E-STOP" in label for label in labels), labels  # the E-stop by name
        page.get_by_role("slider").first.focus()
        page.keyboard.press("End")
        expect(page.get_by_text("ESTOP", exact=True).first).to_be_visible(timeout=10_000)
        banner = page.locator("[data-stagectl=fault]")
        expect(banner).to_contain_text("E-STOP: the stage is stopped")  # not a "fault"
        # every event of the recording is in the list, with its stage and values
        page.get_by_text("Events", exact=True).first.scroll_into_view_if_needed()
        events = page.locator("[data-stagectl=event]")
        expect(events.filter(has_text=re.compile(r"operator estop"))).to_have_count(1)
        ilc = events.filter(has_text="operator set_ilc · stage 2 · ilc off · api")
        expect(ilc).to_have_count(4)
        shot(page, "replay-one-clock")
    finally:
        page.context.close()


def test_each_browser_replays_with_a_cursor_of_its_own(chromium: Browser, replayed: str) -> None:
    """Two people on one replay: each slider, Play and event filter is that browser's."""
    first = page_at(chromium, replayed, (1280, 720))
    second = page_at(chromium, replayed, (1600, 1000))
    try:
        end = sample_t(second)
        first.get_by_role("slider").first.focus()
        first.keyboard.press("Home")
        until(lambda: sample_t(first) <= 1.0, 20, "the first browser's cursor at the start")
        time.sleep(1.0)  # pacing: an observation window, in which the other cursor stays
        assert sample_t(second) == pytest.approx(end, abs=0.05)  # the other stayed
        first.get_by_role("button", name="Play").click()
        expect(first.get_by_role("button", name="Pause")).to_be_visible(timeout=10_000)
        until(lambda: sample_t(first) > 0.5, 20, "the first browser playing")
        expect(second.get_by_role("button", name="Play")).to_be_visible()  # not playing
        assert sample_t(second) == pytest.approx(end, abs=0.05)
        first.get_by_role("button", name="Pause").click()
        cursor = first.locator("[data-stagectl=timeline] [data-stagectl=cursor]")
        mine = float(cursor.get_attribute("data-t-s") or "nan")
        assert mine == pytest.approx(sample_t(first), abs=0.3)  # the timeline shows mine
        theirs = second.locator("[data-stagectl=timeline] [data-stagectl=cursor]")
        assert float(theirs.get_attribute("data-t-s") or "nan") == pytest.approx(end, abs=0.1)
        # the event list: each browser filters its own
        first.get_by_text("Events", exact=True).first.scroll_into_view_if_needed()
        every = second.locator("[data-stagectl=event]").count()
        field(first, "filter").fill("operator estop")
        expect(first.locator("[data-stagectl=event]")).to_have_count(1, timeout=10_000)
        # replay: in time order, what lies after the cursor greyed
        expect(first.locator("[data-stagectl=event][data-later]")).to_have_count(1)
        assert second.locator("[data-stagectl=event]").count() == every > 10
        shot(first, "replay-own-cursor-1280x720")
        shot(second, "replay-own-cursor-1600x1000")
    finally:
        first.context.close()
        second.context.close()


@pytest.fixture
def idle(tmp_path: Path) -> Iterator[Served]:
    with serving(tmp_path, live_demo(tmp_path / "runs", 30.0, autostart=False), False) as s:
        yield s


def test_a_page_opened_before_the_run_draws_the_run(chromium: Browser, idle: Served) -> None:
    """The operator's order of things: open the dashboard, then Start. The charts are
    created while there is no data yet, and must draw the run's data when it comes."""
    page = page_at(chromium, idle.dashboard)
    chart = page.locator(".uplot canvas").first
    expect(chart).to_be_visible(timeout=20_000)
    next_frames(page)  # the page has drawn its empty charts
    assert idle.api.post("/api/start", headers={"Authorization": f"Bearer {TOKEN}"}).is_success
    idle.until(lambda st: st["state"] == "IN_CONTACT", timeout=30)
    until(lambda: drawn_pixels(chart.screenshot(), FORCE_BLUE) > 200, 20, "the force line")
    shot(page, "opened-before-the-run")
    page.context.close()


def test_an_unhomed_stage_says_so_and_homes_from_its_button(
    chromium: Browser, tmp_path: Path
) -> None:
    data = live_demo(tmp_path / "runs", 3.0, autostart=False)
    data["sim"] = {"zero_unknown": True, "homing_speed_mm_per_s": 0.5}
    with serving(tmp_path, data, False) as s:
        page = page_at(chromium, s.dashboard)
        try:
            expect(page.get_by_text("not homed").first).to_be_visible(timeout=20_000)
            become_operator(page)
            start = page.get_by_role("button", name="Start", exact=True)
            home = page.get_by_role("button", name="Home", exact=True)
            expect(home).to_be_enabled(timeout=10_000)
            expect(start).to_be_disabled()  # nothing runs on axes that do not know their zero
            shot(page, "unhomed")
            home.click()
            s.until(lambda st: st["homed"] and st["state"] == "IDLE", timeout=20)
            expect(page.get_by_text("not homed")).to_have_count(0, timeout=10_000)
            expect(start).to_be_enabled()
        finally:
            page.context.close()


# The tests that only look, last: they share one daemon (watched), which then runs
# beside no other test's.
@pytest.mark.parametrize("size", [(1600, 1000), (1280, 720)], ids=["1600x1000", "1280x720"])
def test_the_essentials_are_on_screen_without_scrolling(
    chromium: Browser, watched: Served, size: tuple[int, int]
) -> None:
    page = page_at(chromium, watched.dashboard, size)
    try:
        state = page.get_by_text(re.compile(r"^(IN_CONTACT|APPROACH|ARMED)$")).first
        estop = page.get_by_role("button", name="E-STOP")
        table = page.get_by_text("1-fixed-still", exact=True).first
        force = page.locator(".uplot").first
        for shown in (state, estop, force):
            expect(shown).to_be_visible(timeout=20_000)
        next_frames(page)
        for what, locator in (("state", state), ("E-STOP", estop), ("force chart", force)):
            assert _within_window(page, locator), what
        drawing = page.locator("[data-stagectl=drawing]:visible").first
        if size == (1600, 1000):
            # the drawing moves once the browser has reported its renderer and canvas
            expect(page.get_by_role("tab", name="Stage")).to_be_visible(timeout=15_000)
            expect(drawing).to_be_visible(timeout=5_000)
            assert _within_window(page, table), "stage table"
            assert _within_window(page, drawing), _box(drawing)
            # no GPU here: the drawing fills the canvas between the panels, which
            # WebGL cannot use, instead of a corner of the side panel
            box = _box(drawing)
            assert box is not None and box["x"] > WORK_PANEL_PX and box["width"] > 400, box
        assert page.get_by_text("Software WebGL rendering").count() == 0  # closed
        shot(page, f"layout-{size[0]}x{size[1]}")
        if size == (1600, 1000):
            choose_view(page, "3D (WebGL)")  # the user's choice: the canvas is the scene's
            try:
                expect(page.get_by_role("tab", name="Stage")).to_be_hidden(timeout=20_000)
            except AssertionError as exc:
                log = watched.daemon.output()[-3000:]  # reconnections, a callback's error
                raise AssertionError(f"{exc}\ndaemon log:\n{log}") from None
    finally:
        page.context.close()


def _grab(page: Page, locator: Any) -> bytes:
    """A screenshot of the element's box, from the page: Playwright's element
    screenshot first waits for two animation frames with the same box, and with
    both CPUs busy a page's frames come so seldom that it timed out (40 s)."""
    box = _box(locator)
    assert box is not None, "the element has no box"
    return page.screenshot(clip=box)


def _drawn_then_moving(page: Page, chart: Any) -> bytes:
    """The chart once it draws a force line, after which it moves on (within 10 s)."""
    until(lambda: drawn_pixels(_grab(page, chart), FORCE_BLUE) > 200, 20, "a force line")
    before = _grab(page, chart)
    until(lambda: _grab(page, chart) != before, 10, "the chart moving on")
    return before


def _burn() -> None:
    while True:
        pass


def test_charts_draw_on_fresh_pages_with_both_cpus_busy(chromium: Browser, watched: Served) -> None:
    # watched's run outlasts two page loads with both CPUs busy (each can take 40 s
    # there): a chart that stops because the run ended proves nothing
    burners = [mp.get_context("fork").Process(target=_burn, daemon=True) for _ in range(2)]
    for b in burners:
        b.start()
    try:
        # Two loads: each costs both CPUs up to a minute in CI. That a window lost on
        # a busy page comes back is tested on purpose, deterministically, below.
        for load in range(2):
            page = page_at(chromium, watched.dashboard)
            chart = page.locator(".uplot canvas").first
            expect(chart).to_be_visible(timeout=20_000)
            before = _drawn_then_moving(page, chart)
            after = _grab(page, chart)
            shot(page, f"charts-under-load-{load + 1}")
            assert watched.status()["run_active"], f"load {load + 1}: the run ended first"
            assert before != after, f"load {load + 1}: the force chart stood still"
            assert drawn_pixels(after, FORCE_BLUE) > 200, f"load {load + 1}: no force line"
            page.context.close()
    finally:
        for b in burners:
            b.terminate()


WINDOWS = """() => Object.values(window.__viserTestpoints.uplots).map(e => {
  const c = e.chart; const xs = c.data[0];
  return {min: c.scales.x.min, max: c.scales.x.max, lo: xs[0], hi: xs[xs.length - 1],
          force: c.series.some(s => s.label === 'f (N)')};
})"""


def _windows(page: Page) -> list[dict[str, float]]:
    """Each chart's time window and its data's time span."""
    found: list[dict[str, float]] = page.evaluate(WINDOWS)
    return found


def _force_window(page: Page) -> dict[str, float]:
    (found,) = [w for w in _windows(page) if w["force"]]
    return found


def _whole(w: dict[str, float]) -> bool:
    tol = 1e-6 * (w["hi"] - w["lo"])  # viser's proportional window drifts by an ulp or so
    return abs(w["min"] - w["lo"]) <= tol and abs(w["max"] - w["hi"]) <= tol


def _guard_looks(page: Page, looks: int) -> None:
    """Wait until the chart guard has looked at the charts ``looks`` more times."""
    start = page.evaluate("() => window.__stagectlChartGuardLooks")
    until(
        lambda: page.evaluate("() => window.__stagectlChartGuardLooks") >= start + looks,
        10,
        f"{looks} looks of the chart guard",
    )


def test_a_chart_whose_window_was_lost_or_fell_behind_finds_its_data_again(
    chromium: Browser, watched: Served
) -> None:
    """What a busy browser does to a chart now and then (viser's client computes its
    time window from a scale uPlot has not set yet), done on purpose: a window off the
    data, and one that ends short of the newest samples, come back to the data's whole
    span, and the line is drawn. A window the user zoomed to stays theirs; a double
    click gives the whole span back, and the guard keeps it whole from then on."""
    page = page_at(chromium, watched.dashboard)
    chart = page.locator(".uplot canvas").first
    expect(chart).to_be_visible(timeout=20_000)
    until(lambda: drawn_pixels(chart.screenshot(), FORCE_BLUE) > 200, 20, "the force line")
    page.evaluate(
        "() => { for (const e of Object.values(window.__viserTestpoints.uplots))"
        " e.chart.setScale('x', {min: -30, max: -29}); }"
    )
    # within a couple of seconds the window is back on the data (the run's time)
    until(lambda: all(w["min"] > -1.0 for w in _windows(page)), 3, "the window back on the data")
    until(lambda: drawn_pixels(chart.screenshot(), FORCE_BLUE) > 200, 10, "the line drawn")

    # the window a busy browser can keep: short of the newest samples (the guard may
    # look at any moment, so the window set is read back in the same script)
    behind = """async (share) => {
      const charts = Object.values(window.__viserTestpoints.uplots).map(e => e.chart);
      for (const c of charts) {
        const xs = c.data[0]; const lo = xs[0], hi = xs[xs.length - 1];
        c.setScale('x', {min: lo, max: lo + share * (hi - lo)});
      }
      await new Promise(done => queueMicrotask(done));  // uPlot applies it in a microtask
      return charts.map(c => (c.scales.x.max - c.data[0][0]) /
                             (c.data[0][c.data[0].length - 1] - c.data[0][0]));
    }"""
    assert page.evaluate(behind, 0.8) == pytest.approx([0.8, 0.8]), "nothing was put behind"
    until(lambda: all(_whole(w) for w in _windows(page)), 3, "the windows on the newest samples")

    # a zoom the user drags on the force chart is the user's: the guard leaves it
    over = page.locator(".uplot", has=page.get_by_text("Force", exact=True)).locator(".u-over")
    box = over.bounding_box()
    assert box is not None
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + 0.3 * box["width"], y)
    page.mouse.down()
    page.mouse.move(box["x"] + 0.6 * box["width"], y, steps=8)
    page.mouse.up()
    zoomed = _force_window(page)
    assert not _whole(zoomed) and zoomed["lo"] < zoomed["min"] < zoomed["max"] < zoomed["hi"]
    _guard_looks(page, 3)
    kept = _force_window(page)
    assert not _whole(kept), "the guard undid the user's zoom"
    shot(page, "chart-zoomed-by-the-user")

    # a double click is the whole span again, and a window that falls behind is mended
    over.dblclick(position={"x": box["width"] / 2, "y": box["height"] / 2})
    until(lambda: _whole(_force_window(page)), 3, "the double click's whole span")
    _guard_looks(page, 2)  # the guard has seen the double click's window
    assert page.evaluate(behind, 0.7) == pytest.approx([0.7, 0.7])
    until(lambda: all(_whole(w) for w in _windows(page)), 3, "behind again, and mended")
    page.context.close()
