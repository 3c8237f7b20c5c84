"""The dashboard in a real browser: Debian's Chromium driven by Playwright.

Each test runs `stagectl serve` (or `stagectl replay`) as a user would, opens
the page, and checks through the HTTP API and the MCAP file what the clicks
did. Screenshots go to test-artifacts/browser/.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, BrowserContext, Page, expect

from browser_fixtures import (
    Served,
    become_operator,
    drawn_pixels,
    open_page,
    sample_t,
    shot,
    unlock,
)
from browser_support import choose_view, field
from conftest import run_cli, until, write_toml
from stage_support import live_demo
from stagectl.recording.reader import read_run


def test_an_operator_toggles_ilc_on_stage_2_and_the_mcap_records_it(
    browser: BrowserContext, served: Served
) -> None:
    assert served.status()["stages"][1]["ilc"] is True  # stage 2 of the demo learns
    page = open_page(browser, served.dashboard)
    become_operator(page)
    expect(page.get_by_role("button", name="Stop", exact=True)).to_be_enabled()
    checkbox = page.get_by_label("ILC (stage 2)")
    expect(checkbox).to_be_enabled()
    expect(checkbox).to_be_checked()
    checkbox.click()
    served.until(lambda st: st["stages"][1]["ilc"] is False)
    expect(checkbox).not_to_be_checked()
    shot(page, "operator-ilc-off")
    page.close()
    # The recorder writes each event with the tick after it; the file grows as the run goes.
    found: list[dict[str, Any]] = []

    def recorded() -> bool:
        files = sorted(served.runs.glob("*.mcap"))
        events = read_run(files[-1]).events if files else []
        found[:] = [e for e in events if e["kind"] == "operator" and e["name"] == "set_ilc"]
        return bool(found)

    until(recorded, 10, "a set_ilc event in the recording")
    assert found[-1]["source"] == "dashboard"
    assert found[-1]["detail"] == {"stage": 2, "ilc": False}  # stages by number, from 1


def test_an_operator_picks_a_baseline_then_jogs_between_runs(
    browser: BrowserContext, served: Served
) -> None:
    page = open_page(browser, served.dashboard)
    become_operator(page)
    served.until(lambda st: st["state"] == "IN_CONTACT")
    field(page, "generator (stage 1)").click()
    page.get_by_role("option", name="seraji", exact=True).click()
    st = served.until(lambda st: st["stages"][0]["generator"] == "seraji")
    assert st["state"] == "IN_CONTACT" and st["fault"] is None
    switched_s = float(st["telemetry"]["t_s"])
    served.until(lambda st: float(st["telemetry"]["t_s"]) > switched_s + 1.0)  # a second on
    assert served.status()["fault"] is None  # the switch was bumpless: no limit tripped
    page.get_by_role("button", name="Stop", exact=True).click()
    served.until(lambda st: st["state"] == "DONE", timeout=20)
    page.get_by_text("Jog (between runs)").click()  # the folder opens
    x_plus = page.get_by_role("button", name="X +", exact=True)
    expect(x_plus).to_be_enabled(timeout=10_000)
    x_plus.click()
    served.until(lambda st: st["state"] == "IDLE" and st["telemetry"]["feed_position_mm"] > 0.99)
    page.get_by_role("button", name="Z down (guarded)", exact=True).click()
    served.until(lambda st: st["state"] == "IDLE" and st["telemetry"]["position_mm"] > 0.005)
    shot(page, "operator-jog")
    page.close()
    [journal] = served.runs.glob("*.events.jsonl")
    lines = [json.loads(line) for line in journal.read_text().splitlines()]
    ops = [(e["name"], e["source"]) for e in lines if e["kind"] == "operator"]
    assert ("set_generator", "dashboard") in ops and ("jog_x", "dashboard") in ops
    assert ("jog_z", "dashboard") in ops


def test_e_stop_in_the_browser_reaches_estop(browser: BrowserContext, served: Served) -> None:
    viewer = open_page(browser, served.dashboard)  # a second browser watches
    page = open_page(browser, served.dashboard)
    unlock(page)
    expect(page.get_by_role("button", name="E-STOP")).to_be_enabled(timeout=10_000)
    page.get_by_role("button", name="E-STOP").click()
    served.until(lambda st: st["state"] == "ESTOP", timeout=10)
    for p in (page, viewer):
        expect(p.get_by_text("E-STOP: the stage is stopped")).to_be_visible(timeout=10_000)
    # the button says what it clears, to the operator and to the viewer alike
    expect(page.get_by_role("button", name="Reset E-stop")).to_be_enabled()
    expect(viewer.get_by_role("button", name="Reset E-stop")).to_be_disabled()
    shot(page, "estop")
    viewer.close()
    page.close()
    # the daemon's output says who watched: both browsers came and went
    served.daemon.wait_for(r"browser 1 connected \(1 watching\)")
    served.daemon.wait_for(r"browser 2 connected \(2 watching\)")
    served.daemon.wait_for(r"browser \d left \(0 watching\)")


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    data = live_demo(tmp_path / "runs", 4.0, autostart=False)
    cfg = write_toml(tmp_path / "short.toml", data)
    out = tmp_path / "run.mcap"
    assert run_cli("sim", str(cfg), "--out", str(out), "--quiet").returncode == 0
    return out


def move_slider(page: Page, key: str, arrived: Any, timeout_s: float = 20.0) -> None:
    """Press a key on the timeline's thumb and wait until the page shows the new time."""
    page.get_by_role("slider").first.focus()
    page.keyboard.press(key)
    until(lambda: arrived(sample_t(page)), timeout_s, f"the page's time after {key}")


def _standing_t(page: Page, timeout_s: float = 10.0) -> float:
    """The page's sample time once two reads a panel refresh apart (0.5 s) agree."""
    seen = [sample_t(page)]

    def standing() -> bool:
        time.sleep(0.5)  # pacing: reads a refresh apart
        seen.append(sample_t(page))
        return seen[-1] == seen[-2]

    until(standing, timeout_s, "the page's sample time standing")
    return seen[-1]


def test_replay_follows_the_slider(
    browser: BrowserContext, recording: Path, tmp_path: Path
) -> None:
    log = open(tmp_path / "replay.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stagectl",
            "replay",
            str(recording),
            "--port",
            "0",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60
        url = None
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            m = re.search(r"replay dashboard: (http://\S+/)", (tmp_path / "replay.log").read_text())
            url = m.group(1) if m else None
            time.sleep(0.1)  # pacing: a condition's poll
        assert url, (tmp_path / "replay.log").read_text()
        page = open_page(browser, url)
        start = sample_t(page)
        chart = page.locator(".uplot canvas").first  # the force chart
        before = chart.screenshot()
        move_slider(page, "End", lambda t: t > 15.0)
        end = sample_t(page)
        assert start < 11.0 and end > 15.0, (start, end)  # 4 stages of 4 s: the end is 16 s
        until(lambda: chart.screenshot() != before, 10, "the chart drawing the new window")
        expect(page.get_by_text("stage 4/4").first).to_be_visible()
        for mark in ("S1", "S2", "S3", "S4"):  # stage switches marked on the timeline
            expect(page.get_by_text(mark, exact=True).first).to_be_visible()
        shot(page, "replay-end")
        move_slider(page, "Home", lambda t: t <= 1.0)
        assert sample_t(page) <= 1.0
        # Play runs the cursor at 1×; Pause holds it
        page.get_by_role("button", name="Play").click()
        t0, played = sample_t(page), time.monotonic()
        until(lambda: sample_t(page) >= t0 + 2.0, 20, "two seconds played")
        assert time.monotonic() - played > 1.0  # at 1×: not faster than the wall
        page.get_by_role("button", name="Pause").click()
        expect(page.get_by_role("button", name="Play")).to_be_visible(timeout=10_000)
        held = _standing_t(page)  # the last sample before the pause may still be on its way
        time.sleep(1.0)  # pacing: an observation window, in which a held cursor stays
        assert sample_t(page) == pytest.approx(held, abs=0.05)
        # the stage toggles show the recipe's settings and are read-only
        expect(page.get_by_label("ILC (stage 2)")).to_be_checked()
        expect(page.get_by_label("ILC (stage 2)")).to_be_disabled()
        shot(page, "replay-start")
        page.close()
    finally:
        proc.terminate()
        assert proc.wait(10) == 0
        log.close()


# The tests that only look, last: they share one daemon (watched), which then runs
# beside no other test's.
def test_the_dashboard_shows_live_values_changing(browser: BrowserContext, watched: Served) -> None:
    page = open_page(browser, watched.dashboard)
    first = sample_t(page)
    until(lambda: sample_t(page) > first + 0.5, 10, "the page following the stage")
    expect(page.get_by_text("IN_CONTACT").first).to_be_visible(timeout=10_000)
    expect(page.get_by_text("Force", exact=True)).to_be_visible()
    expect(page.get_by_text("Z position", exact=True)).to_be_visible()
    assert page.locator("canvas").count() >= 3  # viser's WebGL canvas and two uPlot charts
    # This VM's Chromium draws WebGL in software: the page says so and shows the drawing.
    expect(page.get_by_text(re.compile(r"WebGL renderer: .*SwiftShader.*no GPU"))).to_be_visible(
        timeout=15_000
    )
    expect(field(page, "stage view")).to_have_value("drawing")
    # and its WebGL canvas at half resolution, in viser's own setting
    dpr = "window.__viserTestpoints.devSettings.get().fixedDpr"
    page.wait_for_function(f"{dpr} === 0.5", timeout=10_000)
    drawing = page.locator("[data-stagectl=drawing]")
    expect(drawing).to_be_visible()
    expect(drawing.locator("[data-stagectl=contact]")).to_have_count(1)  # in contact
    force = drawing.locator("[data-stagectl=force] text")
    expect(force).to_have_text(re.compile(r"f = 1\d\.\d N|f = 2\d\.\d N"))
    shot(page, "live")
    page.close()


#: What a browser with a GPU answers for WEBGL_debug_renderer_info's renderer.
#: The one thing this machine cannot have is the GPU, so the page is given its name.
GPU_RENDERER_JS = """
const getParameter = WebGLRenderingContext.prototype.getParameter;
WebGLRenderingContext.prototype.getParameter = function (p) {
  if (p === 0x9246) return "ANGLE (NVIDIA, NVIDIA GeForce RTX 3060 Direct3D11 vs_5_0 ps_5_0)";
  return getParameter.call(this, p);
};
"""


def test_a_browser_with_a_gpu_is_given_the_webgl_view_and_keeps_its_users_choice(
    chromium: Browser, watched: Served
) -> None:
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    context.add_init_script(GPU_RENDERER_JS)
    try:
        page = open_page(context, watched.dashboard)
        # the server's probe ran in the page, read the renderer, and the server chose 3D
        # (a fresh page on a loaded VM drew its first data after 15 s once, the probe's
        # answer with it: the wait is for the page, not a measure of it)
        expect(page.get_by_text(re.compile(r"WebGL renderer: .*NVIDIA.*\(GPU\)"))).to_be_visible(
            timeout=30_000
        )
        expect(field(page, "stage view")).to_have_value("3D (WebGL)")
        expect(page.locator("[data-stagectl=drawing]")).to_be_hidden()
        # a GPU keeps viser's adaptive resolution
        assert page.evaluate("window.__viserTestpoints.devSettings.get().fixedDpr") is None
        choose_view(page, "drawing")  # the user's choice stands
        expect(page.locator("[data-stagectl=drawing]")).to_be_visible()
        time.sleep(1.0)  # pacing: an observation window, in which the choice stands
        expect(field(page, "stage view")).to_have_value("drawing")
        page.close()
    finally:
        context.close()


def test_a_viewer_without_the_token_cannot_act(browser: BrowserContext, watched: Served) -> None:
    page = open_page(browser, watched.dashboard)
    # a daemon only this machine reaches: the E-STOP is every viewer's (its click is
    # tested in test_dashboard_auth, on a daemon of its own); nothing else is
    expect(page.get_by_text("the E-STOP works; the other controls need the token")).to_be_visible()
    expect(field(page, "token")).to_have_attribute("type", "password")  # not shown as typed
    estop = page.get_by_role("button", name="E-STOP")
    expect(estop).to_be_visible()
    expect(estop).to_be_enabled()
    expect(page.get_by_label("ILC (stage 2)")).to_be_disabled()
    stop = page.get_by_role("button", name="Stop", exact=True)
    expect(stop).to_be_disabled()
    stop.click(force=True)  # a click on a disabled control does nothing
    page.get_by_label("ILC (stage 2)").click(force=True)
    # The stage view is display only: a viewer may choose the WebGL scene
    view = page.locator("canvas").first
    before = view.screenshot()
    choose_view(page, "3D (WebGL)")
    # the server answers the choice; a loaded machine took longer than 5 s once
    expect(page.locator("[data-stagectl=drawing]")).to_be_hidden(timeout=20_000)
    until(lambda: view.screenshot() != before, 20, "the scene (tool, plate, arrow) drawn")
    # lit without viser's environment map: a face no light reached would be black
    assert drawn_pixels(view.screenshot(), (0, 0, 0), tolerance=20) < 200, "a face drawn unlit"
    choose_view(page, "off")
    unlock(page, "not-the-token-at-all")
    expect(page.get_by_text("wrong token")).to_be_visible(timeout=10_000)
    expect(stop).to_be_disabled()
    ticks = watched.status()["ticks"]  # 200 ticks on, what a click had sent would have run
    st = watched.until(lambda st: st["ticks"] >= ticks + 200)
    assert st["state"] not in ("ESTOP", "FAULT") and st["stages"][1]["ilc"] is True
    shot(page, "viewer")
    page.close()
