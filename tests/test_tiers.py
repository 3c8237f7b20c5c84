"""The two tiers of tests that README names: `-m "not realtime"` and `-m realtime`."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from conftest import ROOT

#: A plugin that names each collected test's tier, after the suite's conftest marked it.
TIER_REPORT = """
def pytest_collection_finish(session):
    for item in session.items:
        tier = "realtime" if item.get_closest_marker("realtime") else "logic"
        print("TIER", tier, item.nodeid)
"""


def _tiers(tmp: Path) -> tuple[list[str], list[str]]:
    """The tests ``-m "not realtime"`` and ``-m realtime`` select, from one collection
    (the selection is pytest's own, by the marker named here)."""
    (tmp / "tier_report.py").write_text(TIER_REPORT)
    args = ["--collect-only", "-q", "-n", "0", "-p", "no:cacheprovider", "-p", "tier_report"]
    path = os.pathsep.join([str(tmp), os.environ.get("PYTHONPATH", "")])
    r = subprocess.run(
        [sys.executable, "-m", "pytest", *args, "tests"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env={**os.environ, "PYTHONPATH": path},
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    tiers: dict[str, list[str]] = {"logic": [], "realtime": []}
    for line in r.stdout.splitlines():
        if line.startswith("TIER "):
            _, tier, nodeid = line.split(" ", 2)
            tiers[tier].append(nodeid)
    return tiers["logic"], tiers["realtime"]


def test_the_logic_tier_runs_nothing_on_the_machines_clock_and_the_real_time_tier_the_rest(
    tmp_path: Path,
) -> None:
    logic, real = _tiers(tmp_path)
    assert len(logic) > 500 and len(real) > 50
    assert not set(logic) & set(real)
    # what must run in real time is there, named by what it starts
    must = {
        "tests/test_daemon.py::test_kill_9_loses_at_most_250_ms_and_recover_repairs_the_file",
        "tests/test_loop.py::test_the_loop_holds_its_rate_and_publishes_every_tick",
        "tests/test_host_watch.py::test_killing_the_host_quick_stops_the_drive_within_its_consumer_time",
        "tests/test_stops.py::test_a_stop_the_drives_do_not_take_exits_1_and_is_recorded",
    }
    assert must <= set(real)
    for module in ("test_browser", "test_can_backend", "test_every_control", "test_stock_master"):
        assert not [n for n in logic if n.startswith(f"tests/{module}.py::")], module
    # a daemon on simulated time, and the loop on simulated time, are the logic tier's
    assert (
        "tests/test_sim_daemon.py::test_the_daemon_records_what_stagectl_sim_records_bit_for_bit"
        in logic
    )
    assert "tests/test_api.py::test_a_reply_says_what_happened_to_the_command" in logic
    assert "tests/test_loop.py::test_one_driver_error_is_one_fault" in logic
