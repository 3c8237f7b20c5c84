"""Fixtures and helpers of the browser tests: one Chromium per module, a fresh
context per test, `stagectl serve` as a user starts it, and page helpers.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, BrowserContext, Page, expect, sync_playwright

from browser_support import field, launch_chromium
from conftest import write_toml
from daemon_process import Daemon
from stage_support import live_demo, on_the_plate

TOKEN = "browser-test-token-0123456789"
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "browser"


@pytest.fixture(scope="module")
def chromium() -> Iterator[Browser]:
    with sync_playwright() as p:
        b = launch_chromium(p)
        yield b
        b.close()


@pytest.fixture
def browser(chromium: Browser) -> Iterator[BrowserContext]:
    """A fresh context per test, closed whatever the test did: no page outlives its test."""
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    yield context
    context.close()


class Served:
    def __init__(self, daemon: Daemon, dashboard: str, api: str, runs: Path) -> None:
        self.daemon = daemon
        self.dashboard = dashboard
        self.api = httpx.Client(base_url=api, timeout=10.0)
        self.runs = runs

    def status(self) -> dict[str, Any]:
        return dict(self.api.get("/api/status").json())

    def until(self, check: Any, timeout: float = 15.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.status()
            if check(st):
                return st
            time.sleep(0.05)  # pacing: a condition's poll
        raise AssertionError(f"not reached; last status {self.status()}")


@contextlib.contextmanager
def serving(
    tmp_path: Path, data: dict[str, Any], wait_for_run: bool = True, python: str = sys.executable
) -> Iterator[Served]:
    """`stagectl serve` on ``data`` (with the test token), as a user starts it."""
    data["web"].update(token=TOKEN)
    config = str(write_toml(tmp_path / "serve.toml", data))
    d = Daemon(tmp_path, "--config", config, python=python)
    try:
        dash = d.wait_for(r"dashboard: (http://127\.0\.0\.1:\d+/)").group(1)
        api = d.wait_for(r"(http://127\.0\.0\.1:\d+)/api/status").group(1)
        if wait_for_run:
            d.wait_for("run started")
        s = Served(d, dash, api, tmp_path / "runs")
        yield s
        s.api.close()
    finally:
        if d.proc.poll() is None:
            d.stop()


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    """A daemon of the test's own, in a run: for a test that acts on the stage."""
    with serving(tmp_path, live_demo(tmp_path / "runs", 30.0, autostart=True)) as s:
        yield s


@pytest.fixture(scope="module")
def watched(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """A daemon in a run that outlasts its module (150 s a stage, kept on its plate),
    which the module's tests that only look share: each opens pages and reads, none
    acts on the stage. (A `stagectl serve` costs a test some 4 s of its three
    processes' start; the page's own viewing choices are the browser's, not the
    daemon's.)"""
    tmp: Path = tmp_path_factory.mktemp("watched")
    with serving(tmp, on_the_plate(live_demo(tmp / "runs", 150.0, autostart=True))) as s:
        yield s


def page_at(chromium: Browser, url: str, size: tuple[int, int] = (1600, 1000)) -> Page:
    """A page in a context of its own, ``size`` wide and high (closed with the context)."""
    context = chromium.new_context(viewport={"width": size[0], "height": size[1]})
    return open_page(context, url)


def open_page(browser: BrowserContext, url: str) -> Page:
    page = browser.new_page()
    page.set_default_timeout(60_000)  # this VM draws WebGL in software: pages are slow
    page.goto(url)
    page.wait_for_selector("[data-stagectl=sample]", state="attached", timeout=60_000)
    return page


def shot(page: Page, name: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"))


def next_frames(page: Page, frames: int = 2) -> None:
    """Wait for the page's next ``frames`` animation frames: what a click or a script
    changed has been rendered and laid out by then (a condition, not a time)."""
    page.evaluate(
        """(n) => new Promise(done => {
             const step = () => (--n <= 0 ? done() : requestAnimationFrame(step));
             requestAnimationFrame(step);
           })""",
        frames,
    )


def sample_t(page: Page) -> float:
    probe = page.locator("[data-stagectl=sample]")
    expect(probe).to_have_count(1, timeout=10_000)
    return float(probe.get_attribute("data-t-s") or "nan")


def unlock(page: Page, token: str = TOKEN) -> None:
    """Enter ``token`` and press Unlock, as a person does (right or wrong)."""
    field(page, "token").fill(token)
    page.get_by_role("button", name="Unlock controls").click()


def become_operator(page: Page) -> None:
    """Unlock with the daemon's token, and see the page say the controls are enabled."""
    unlock(page)
    expect(page.get_by_text("controls enabled")).to_be_visible(timeout=10_000)


def drawn_pixels(png: bytes, rgb: tuple[int, int, int], tolerance: int = 40) -> int:
    """How many pixels of a screenshot are near ``rgb``: is a series drawn at all?"""
    import io

    import numpy as np
    from PIL import Image

    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    near = np.abs(pixels - np.array(rgb, dtype=np.int16)) < tolerance
    return int(np.count_nonzero(near.all(axis=2)))
