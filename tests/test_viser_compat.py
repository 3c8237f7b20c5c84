"""viser's internals that stagectl borrows are all in one module, and all still there."""

from __future__ import annotations

import re

from conftest import ROOT
from stagectl.web.dashboard import viser_compat

#: What reaching past viser's public API looks like in our code.
PRIVATE = re.compile(r"viser\._|from viser import _|\._impl\b|_websock_interface|__viserTestpoints")


def test_the_installed_viser_still_has_what_the_dashboard_borrows() -> None:
    assert viser_compat.problems() == []


def test_the_compat_module_is_the_only_python_that_reaches_into_viser() -> None:
    src = ROOT / "src" / "stagectl"
    found = [
        f"{path.relative_to(ROOT)}:{n}"
        for path in src.rglob("*.py")
        if path.name != "viser_compat.py"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if PRIVATE.search(line)
    ]
    assert found == []


def test_the_browser_scripts_use_only_the_testpoints_the_compat_module_names() -> None:
    for script in (ROOT / "web").glob("*.js"):
        text = script.read_text()
        for var in re.findall(r"const (\w+) = window\.__viserTestpoints", text):
            parts = set(re.findall(rf"\b{var}\.(\w+)", text))
            assert parts and parts <= set(viser_compat.TESTPOINT_PARTS), (script.name, parts)
