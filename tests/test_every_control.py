"""Every control of the dashboard takes its own click, at the window sizes operators
use, with every folder open: no floating window (the stage drawing), no banner and no
panel lies over one. A control another element covers takes a click meant for it
elsewhere, or none (the stage drawing once lay over "Unlock controls" at 1280×900).

Each control is scrolled into view as a person would and hit-tested at its centre,
enabled or not: a disabled button still must not sit under a window, because it is
enabled a moment later. The enabled ones also pass Playwright's own check for a
click (visible, stable, enabled, receiving the pointer) without the click itself, so
the E-STOP is checked, not pressed.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Locator, Page
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from browser_fixtures import Served, become_operator, next_frames, page_at, serving, shot
from stage_support import live_demo

SIZES = [(1280, 720), (1280, 900), (1600, 1000), (1920, 1080)]
#: the folders that start closed (the rest start open)
CLOSED_FOLDERS = ("Jog (between runs)", "Fault injection", "Events")
CONTROLS = (
    "button:visible, input:visible, textarea:visible, select:visible,"
    " [role=checkbox]:visible, [role=switch]:visible, [role=tab]:visible"
)

#: What lies at the control's centre, or null if the control itself (or a part of it,
#: or the box that draws it: Mantine draws a checkbox's box over its hidden input).
HIT_TEST = """(el) => {
  const r = el.getBoundingClientRect();
  const x = r.left + r.width / 2, y = r.top + r.height / 2;
  if (r.width <= 0 || r.height <= 0) return null;  // not drawn: nothing to cover
  if (x < 0 || y < 0 || x >= innerWidth || y >= innerHeight) return "outside the window";
  const hit = document.elementFromPoint(x, y);
  if (hit === null) return "nothing at its centre";
  if (hit === el || el.contains(hit)) return null;
  const own = el.closest(
    "label, .mantine-Checkbox-root, .mantine-Switch-root, .mantine-Input-wrapper");
  if (own !== null && own.contains(hit)) return null;
  const what = (n) => n.tagName.toLowerCase() + (n.id ? "#" + n.id : "")
    + (typeof n.className === "string" && n.className
       ? "." + n.className.split(" ").slice(0, 2).join(".") : "")
    + (n.dataset && n.dataset.stagectl ? "[data-stagectl=" + n.dataset.stagectl + "]" : "");
  return "covered by " + what(hit) + (hit.parentElement ? " in " + what(hit.parentElement) : "");
}"""

#: Each control in turn scrolled into view as a person would (and Playwright does), the
#: page's next two frames drawn, then hit-tested: what lies at its centre (HIT_TEST), or
#: "hidden" for one no longer drawn (a folder's content re-laid out since it was found).
#: In the page, in one call: a round trip per control per step took 14 s a size.
SCROLL_AND_HIT_TEST = (
    """async (els) => {
  const hitTest = """
    + HIT_TEST
    + """;
  const frame = () => new Promise(done => requestAnimationFrame(() => done()));
  const out = [];
  for (const el of els) {
    if (!el.isConnected || !el.checkVisibility()) { out.push("hidden"); continue; }
    el.scrollIntoViewIfNeeded(true);
    await frame(); await frame();
    out.push(hitTest(el));
  }
  return out;
}"""
)


@pytest.fixture(scope="module")
def idle(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """A daemon between runs: every control of the Run and Jog folders is live."""
    tmp: Path = tmp_path_factory.mktemp("every-control")
    with serving(tmp, live_demo(tmp / "runs", 5.0, autostart=False), wait_for_run=False) as s:
        s.until(lambda st: st["state"] == "IDLE", timeout=30)
        yield s


def _name(control: Locator) -> str:
    label = control.evaluate(
        """(el) => el.getAttribute("aria-label") || el.innerText || el.value
                   || (el.closest("div.mantine-Flex-root")?.querySelector("label")?.innerText)
                   || el.outerHTML.slice(0, 60)"""
    )
    return " ".join(str(label).split())[:60]


def _open_folders(page: Page) -> None:
    for title in CLOSED_FOLDERS:
        folder = page.get_by_text(title, exact=True)
        if folder.count():
            folder.first.click()
    next_frames(page, 3)


def _the_hit_test_sees_a_cover(page: Page) -> None:
    """A window laid over Unlock controls is found, and gone again once removed."""
    unlock = page.get_by_role("button", name="Lock controls")  # Unlock's place, once unlocked
    unlock.scroll_into_view_if_needed()
    page.evaluate(
        """(box) => { const d = document.createElement("div"); d.id = "cover";
             Object.assign(d.style, {position: "fixed", left: box.x + "px", top: box.y + "px",
               width: box.width + "px", height: box.height + "px", zIndex: 9999});
             document.body.appendChild(d); }""",
        unlock.bounding_box(),
    )
    assert "covered by div#cover" in str(unlock.evaluate(HIT_TEST))
    page.evaluate("document.getElementById('cover').remove()")
    assert unlock.evaluate(HIT_TEST) is None


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_every_control_takes_its_own_click(
    chromium: Browser, idle: Served, size: tuple[int, int]
) -> None:
    page = page_at(chromium, idle.dashboard, size)
    try:
        become_operator(page)
        _open_folders(page)
        _the_hit_test_sees_a_cover(page)
        controls = page.locator(CONTROLS)
        found = controls.evaluate_all(SCROLL_AND_HIT_TEST)
        count = len(found)
        assert count >= 25, f"only {count} controls found: is the panel drawn?"
        covered: list[str] = []
        clickable = 0
        for i, seen in enumerate(found):
            if seen == "hidden":
                continue  # hidden since it was found (a folder's content re-laid out)
            control, problem = controls.nth(i), seen
            if problem is None and control.is_enabled():
                try:
                    control.click(trial=True, timeout=5_000)
                    clickable += 1
                except PlaywrightTimeout as exc:
                    problem = str(exc).splitlines()[0]
            if problem is not None:
                covered.append(f"{_name(control)}: {problem}")
        shot(page, f"every-control-{size[0]}x{size[1]}")
        assert not covered, f"{size[0]}x{size[1]}: " + "; ".join(covered)
        assert clickable >= 15, f"only {clickable} enabled controls took a trial click"
    finally:
        page.context.close()
