"""`stagectl serve` as users start it: a real process tree, real signals, real files."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest

from conftest import free_ports, run_cli, until, write_toml
from daemon_process import Daemon
from stage_support import demo, live_demo
from stagectl.config import load_config
from stagectl.recording.reader import read_run
from stagectl.recording.schema import STATE_TOPIC, STATS_TOPIC


def _config(tmp_path: Path, seconds: float = 2.5, **sections: dict[str, Any]) -> Path:
    data = live_demo(tmp_path / "runs", seconds, autostart=True)
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return write_toml(tmp_path / "serve.toml", data)


def test_serve_runs_the_recipe_in_real_time_and_accounts_for_every_period(
    tmp_path: Path,
) -> None:
    """The process tree on the real clock. That it runs `stagectl sim`'s tick is
    test_loop's (the same loop on simulated time, bit for bit); here the loop is judged
    by its own recorded clock, not by wall time: every period is a tick or a counted
    overrun, and the run's clock kept pace with the machine's."""
    stage_s = 1.5
    run_s = 4 * stage_s  # the demo's four stages
    cfg = _config(tmp_path, stage_s)
    started = time.monotonic()
    d = Daemon(tmp_path, "--config", str(cfg))
    d.wait_for(r"run ended \(DONE\)", timeout=60)
    assert d.stop() == 0
    wall_s = time.monotonic() - started
    files = sorted((tmp_path / "runs").glob("*.mcap"))
    assert len(files) == 1 and re.match(r"\d{8}T\d{6}\.\d{3}Z-demo\.mcap", files[0].name)
    daemon = json.loads(run_cli("report", str(files[0]), "--json").stdout)
    assert [s["name"] for s in daemon["stages"]] == [s.name for s in load_config(cfg).stages]
    assert all(s["mean_force_n"] > 10 for s in daemon["stages"])  # each stage pressed
    log = read_run(files[0])
    assert log.complete and log.metadata["software"]["name"] == "stagectl"
    assert log.config["daemon"]["autostart"] is True  # the resolved config is in the file
    kinds = {(e["kind"], e["name"]) for e in log.events}
    assert {("run", "start"), ("run", "end"), ("contact", "contact"), ("state", "DONE")} <= kinds
    stats = log.topics[STATS_TOPIC]
    assert 0.8 * run_s * 10 <= len(stats) <= 1.4 * run_s * 10 + 5  # 10 Hz over the run
    period_s = 1.0 / 1000
    for before, window in pairwise(stats):
        missed = window["overruns"] - before["overruns"]
        span_s = window["t_s"] - before["t_s"]
        assert (window["ticks"] + missed) * period_s == pytest.approx(span_s, abs=1e-6), window
    recorded_s = stats[-1]["t_s"] - stats[0]["t_s"]
    assert 0.9 * (run_s - 0.2) < recorded_s < wall_s  # the recipe, on the machine's own time
    assert "lateness_p99_us" in stats[-1] and "histogram" in stats[-1]
    assert "recorded " + str(Path("runs")) in d.output() or str(files[0].name) in d.output()


def test_embedded_default_from_any_folder_and_sigint(tmp_path: Path) -> None:
    d = Daemon(tmp_path, "--port", "0", "--api-port", "0")  # beside a user's demo on 8080
    d.wait_for("run started")
    d.until_run_time(1.5)
    assert d.stop(signal.SIGINT) == 0
    out = d.output()
    assert "SIGINT: retracting" in out and re.search(r"run ended \((STOPPED|FAULT)", out)
    files = list((tmp_path / "runs").glob("*.mcap"))
    assert len(files) == 1 and read_run(files[0]).complete


def test_a_second_daemon_on_the_same_ports_refuses_and_records_nothing(tmp_path: Path) -> None:
    web_port, api_port = free_ports(2)
    cfg = _config(tmp_path, 30.0, web={"port": web_port, "api_port": api_port})
    first = Daemon(tmp_path, "--config", str(cfg))
    first.wait_for("run started")
    other = tmp_path / "other"
    other.mkdir()
    # the same content under another path (the lock is the ports', not the file's)
    copy = other / "copy.toml"
    copy.write_text(cfg.read_text().replace(str(tmp_path / "runs"), str(other / "runs")))

    def second(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "stagectl", "serve", "--config", str(copy), *args],
            cwd=other,
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )

    refused = second()
    assert refused.returncode == 1 and "Traceback" not in refused.stderr + refused.stdout
    [line] = refused.stderr.strip().splitlines()
    assert f"port {web_port} (web.port)" in line and "already running" in line
    assert not (other / "runs").exists() or not list((other / "runs").glob("*.mcap"))
    assert first.proc.poll() is None  # the first one is untouched
    # its own ports: it runs beside the first
    beside = Daemon(other, "--config", str(copy), "--port", "0", "--api-port", "0")
    beside.wait_for("run started")
    assert beside.stop() == 0
    assert first.stop() == 0
    # a port held by a program that is not stagectl: refused too, naming it
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", api_port))
        squatter.listen()
        taken = second()
    assert taken.returncode == 1 and f"port {api_port} (web.api_port)" in taken.stderr
    assert "in use by another program" in taken.stderr


def test_sigint_is_bounded_when_the_retract_cannot_finish(tmp_path: Path) -> None:
    """A retract of 20 s against a 1 s stop timeout: stop in place, say so, exit 1."""
    cfg = _config(
        tmp_path, 30.0, safety={"retract_velocity_mm_per_s": 0.005}, daemon={"stop_timeout_s": 1.0}
    )
    d = Daemon(tmp_path, "--config", str(cfg))
    d.wait_for("run started")
    d.until_run_time(1.0)
    asked = time.monotonic()
    rc = d.stop(signal.SIGINT, timeout=15.0)
    took_s = time.monotonic() - asked
    out = d.output()
    assert rc == 1 and took_s < 6.0, (took_s, out)
    assert "the stage stopped where it is" in out and "Traceback" not in out
    [run] = (tmp_path / "runs").glob("*.mcap")
    log = read_run(run)
    assert log.complete
    assert "stop_timeout" in [e["name"] for e in log.events if e["kind"] == "fault"]
    end = [e for e in log.events if e["kind"] == "run" and e["name"] == "end"]
    assert end and end[-1]["detail"]["fault"] == "stop_timeout"


def test_a_killed_control_process_leaves_a_recording_that_says_so(tmp_path: Path) -> None:
    cfg = _config(tmp_path, 30.0)
    d = Daemon(tmp_path, "--config", str(cfg))
    control_pid = int(d.wait_for(r"control pid (\d+)").group(1))
    d.wait_for("run started")
    d.until_run_time(2.0)
    os.kill(control_pid, signal.SIGKILL)
    rc = d.proc.wait(20)
    d.fh.close()
    out = d.output()
    assert rc == 1 and "the control process exited with status -9" in out, out
    [run] = (tmp_path / "runs").glob("*.mcap")
    log = read_run(run)
    faults = [e for e in log.events if e["kind"] == "fault"]
    assert [f["name"] for f in faults] == ["control_lost"]
    end = [e for e in log.events if e["kind"] == "run" and e["name"] == "end"]
    assert end and end[-1]["detail"]["fault"] == "control_lost" and end[-1]["source"] == "daemon"


def test_kill_9_loses_at_most_250_ms_and_recover_repairs_the_file(tmp_path: Path) -> None:
    cfg = _config(tmp_path, 30.0)
    d = Daemon(tmp_path, "--config", str(cfg))
    control_pid = int(d.wait_for(r"control pid (\d+)").group(1))
    d.wait_for("run started")
    d.until_run_time(3.0)
    assert "run ended" not in d.output()  # still mid-run when killed
    killed_ns = time.monotonic_ns()
    d.proc.kill()
    d.proc.wait(10)
    d.fh.close()

    # the orphaned control process notices, retracts and exits by itself
    def gone() -> bool:
        try:
            os.kill(control_pid, 0)
        except ProcessLookupError:
            return True
        return False

    until(gone, 5.0, "the orphaned control process's exit")
    orphan_said = d.log.read_text()  # the orphan inherited the log: it said nothing broken
    assert "Traceback" not in orphan_said and "BrokenPipeError" not in orphan_said
    cut = next((tmp_path / "runs").glob("*.mcap"))
    assert not read_run(cut).complete
    fixed = tmp_path / "fixed.mcap"
    proc = run_cli("recover", str(cut), "--out", str(fixed))
    assert proc.returncode == 0, proc.stderr
    from mcap.reader import make_reader

    with open(fixed, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        last = max(m.log_time for _, _, m in reader.iter_messages(topics=[STATE_TOPIC]))
    clock = read_run(fixed).metadata["clock"]  # log times are epoch; back to the loop's clock
    last_monotonic = last - int(clock["epoch_at_origin_ns"]) + int(clock["source_origin_ns"])
    assert killed_ns - last_monotonic <= 250_000_000, (killed_ns - last_monotonic) / 1e6
    # a valid file; and honest: nothing recorded how the run ended
    problem = read_run(fixed).problem or ""
    assert problem.startswith(f"recovered from {cut.name}, which had: the file ")  # cut short
    assert problem.endswith("; no run end event")


@pytest.fixture
def small_disk(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A real 256 KiB filesystem (tmpfs; the tests run as root, as CI does)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, f"cannot mount a tmpfs for the full-disk test: {done.stderr}"
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_full_disk_is_a_recording_fault_not_a_crash(tmp_path: Path, small_disk: Path) -> None:
    cfg = _config(tmp_path, 30.0, daemon={"runs_dir": str(small_disk / "runs")})
    d = Daemon(tmp_path, "--config", str(cfg))
    d.wait_for(r"recording failed at .*No space left on device", timeout=60)
    d.wait_for(r"fault: recording")
    d.wait_for(r"run ended \(FAULT: recording\)")
    assert d.proc.poll() is None  # still up, the stage safe, waiting for the operator
    assert d.stop() == 1
    out = d.output()
    assert "Traceback" not in out and "error: recording failed" in out
    assert "stopped: faults recording" in out


def test_bad_config_exits_2_with_one_line(tmp_path: Path) -> None:
    data = demo(1.0)
    data["daemon"]["autostart"] = True
    data["driver"] = {"backend": "can"}
    cfg = write_toml(tmp_path / "bad.toml", data)
    proc = run_cli("serve", "--config", str(cfg))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "daemon.autostart: only allowed on the simulator" in proc.stderr
