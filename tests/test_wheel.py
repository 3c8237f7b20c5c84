"""A wheel carries what the daemon needs beyond Python: the browser scripts.

The wheel is built from this checkout and installed, without its
dependencies, into a fresh venv that borrows this environment's packages
(no download), with uv, which the test environment has (a third of the
time pip and venv took); the daemon then runs from that venv in a folder with no
repository in sight, and the dashboard's renderer probe answers in Chromium.
"""

from __future__ import annotations

import re
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

from playwright.sync_api import Browser, expect

from browser_fixtures import page_at, serving
from conftest import ROOT
from stage_support import live_demo

ASSETS = sorted(p.name for p in (ROOT / "web").glob("*.js"))
UV = str(Path(sys.executable).parent / "uv")


def test_a_wheel_install_serves_the_dashboard_with_its_browser_scripts(
    chromium: Browser, tmp_path: Path
) -> None:
    built = tmp_path / "wheel"
    subprocess.run(
        [UV, "build", "-q", "--wheel", str(ROOT), "-o", str(built)], check=True, capture_output=True
    )
    [wheel] = built.glob("stagectl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert ASSETS and {f"stagectl/web/dashboard/assets/{n}" for n in ASSETS} <= names
    venv = tmp_path / "venv"
    subprocess.run([UV, "venv", "-q", "--python", sys.executable, str(venv)], check=True)
    python = str(venv / "bin" / "python")
    site = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    # the dependencies from here, after the venv's own packages: stagectl is the wheel's
    (Path(site) / "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = [UV, "pip", "install", "-q", "--python", python, "--no-deps", "--offline", str(wheel)]
    subprocess.run(install, check=True, capture_output=True)
    home = tmp_path / "elsewhere"
    home.mkdir()
    found = subprocess.run(
        [python, "-c", "import stagectl; print(stagectl.__file__)"],
        cwd=home,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    assert found.startswith(site), found  # not this checkout's source
    data = live_demo(home / "runs", 3.0, autostart=False)
    with serving(home, data, False, python=python) as s:
        page = page_at(chromium, s.dashboard)
        try:
            # the probe, from the wheel's assets, ran in the page and reported the renderer
            probe_answer = page.get_by_text(re.compile(r"WebGL renderer: .*no GPU"))
            expect(probe_answer).to_be_visible(timeout=30_000)
        finally:
            page.context.close()
        assert "is missing" not in s.daemon.output()
