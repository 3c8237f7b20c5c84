"""Debian's Chromium under Playwright, the one way tests and benchmarks start a browser.

The README's test command apt-installs /usr/bin/chromium; nothing here ever
downloads a browser. The flags keep it off this machine's closed network
(MEASURED.md: without them Chromium's background connections fail at start).
"""

from __future__ import annotations

from pathlib import Path

from playwright.sync_api import Browser, Playwright

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def launch_chromium(p: Playwright) -> Browser:
    assert Path(CHROMIUM).exists(), "Debian's chromium is installed by the README's test command"
    return p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
