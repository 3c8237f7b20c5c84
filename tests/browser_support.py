"""Debian's Chromium under Playwright, the one way tests and benchmarks start a browser.

The README's test command apt-installs /usr/bin/chromium; nothing here ever
downloads a browser. The flags keep it off this machine's closed network
(MEASURED.md: without them Chromium's background connections fail at start).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from playwright.sync_api import Browser, Page, Playwright, expect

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


def field(page: Page, label: str) -> Any:
    """A viser input by its label (viser's <label for> does not point at the input)."""
    row = page.locator("div.mantine-Flex-root", has=page.locator(f"label:text-is('{label}')"))
    return row.locator("input").first


def choose_view(page: Page, view: str) -> None:
    """Pick a stage view in the page's own drop-down, as a user would."""
    field(page, "stage view").click()
    page.get_by_role("option", name=view, exact=True).click()
    expect(field(page, "stage view")).to_have_value(view)
