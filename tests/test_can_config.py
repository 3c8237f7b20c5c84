"""Bad CAN configs and device files: one line naming the field (and the object), exit 2."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from can_support import DRIVERS, can_demo
from conftest import ROOT, run_cli, write_toml
from stagectl.config import load_config
from stagectl.hardware.registry import preflight

#: the emulated rig's processes run real time: one such module at a time (conftest)
pytestmark = pytest.mark.emulated_rig

EDS = (DRIVERS / "stagectl-cia402.eds").read_text()


def _serve(tmp_path: Path, data: dict) -> tuple[int, str]:  # type: ignore[type-arg]
    data = copy.deepcopy(data)
    data["daemon"]["runs_dir"] = str(tmp_path / "runs")
    proc = run_cli("serve", "--config", str(write_toml(tmp_path / "can.toml", data)), timeout=60)
    assert "Traceback" not in proc.stderr + proc.stdout
    return proc.returncode, proc.stderr.strip()


@pytest.mark.parametrize("name", ["can-emulated", "can-emulated-1khz"])
def test_the_shipped_can_config_finds_its_device_files_from_any_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    monkeypatch.chdir(tmp_path)  # paths are relative to the config file, not the cwd
    cfg = load_config(ROOT / "configs" / f"{name}.toml")
    assert cfg.can is not None and Path(cfg.can.z.eds) == DRIVERS / "stagectl-cia402.eds"
    preflight(cfg)  # the EDS and DBC pass the backend's checks, the bus load fits


def test_a_missing_eds_file_names_the_field(tmp_path: Path) -> None:
    data = can_demo()
    data["can"]["z"]["eds"] = "no-such.eds"
    rc, err = _serve(tmp_path, data)
    assert rc == 2 and len(err.splitlines()) == 1
    assert "can.z.eds: no such file" in err


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (lambda t: t.replace("DefaultValue=0x00000080", "DefaultValue=0x00000001"), "0x6502"),
        (lambda t: t.replace("[607A]", "[Garbage", 1), "not a valid EDS"),
    ],
)
def test_an_eds_lacking_csp_or_not_parsing_is_refused_at_start_up(
    tmp_path: Path,
    edit,
    expect: str,  # type: ignore[no-untyped-def]
) -> None:
    eds = tmp_path / "drive.eds"
    eds.write_text(edit(EDS))
    data = can_demo()
    data["can"]["x"]["eds"] = str(eds)
    rc, err = _serve(tmp_path, data)
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "can.x.eds" in err and expect in err


def test_a_bus_load_above_100_percent_is_refused(tmp_path: Path) -> None:
    data = can_demo()
    data["can"]["bitrate"] = 250_000  # 830 bits × 500 Hz = 415 kbit/s
    rc, err = _serve(tmp_path, data)
    assert rc == 2 and "refusing to start" in err and "bus load 167" in err


def test_a_dbc_without_the_gauge_replies_is_refused(tmp_path: Path) -> None:
    dbc = tmp_path / "bad.dbc"
    dbc.write_text(
        (DRIVERS / "sensors" / "ati-canoem.dbc").read_text().replace("BO_ 513", "BO_ 600")
    )
    data = can_demo()
    data["can"]["sensor"]["dbc"] = str(dbc)
    rc, err = _serve(tmp_path, data)
    assert rc == 2 and "can.sensor.dbc" in err and "opcode 0x1" in err


def _identity(edit: tuple[int, int, float] | None = None) -> list[list[float]]:
    rows = [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
    if edit is not None:
        rows[edit[0]][edit[1]] = edit[2]
    return rows


@pytest.mark.parametrize(
    ("matrix", "expect"),
    [
        (_identity((2, 2, float("nan"))), "matrix's row 3, column 3 is nan; every entry must"),
        (_identity((0, 5, float("-inf"))), "matrix's row 1, column 6 is -inf; every entry must"),
        (_identity()[:5], "matrix has 5 rows; it needs 6 rows of 6 numbers"),
        ([*_identity()[:5], [1.0] * 5], "matrix's row 6 has 5 numbers; it needs 6 rows"),
    ],
)
def test_a_calibration_matrix_that_is_not_finite_or_not_6_by_6_is_named(
    tmp_path: Path, matrix: list[list[float]], expect: str
) -> None:
    """A matrix is the calibration's other form beside "read": its problem is the matrix's."""
    data = can_demo()
    data["can"]["sensor"]["calibration"] = matrix
    rc, err = _serve(tmp_path, data)
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"can.sensor.calibration: the calibration {expect}" in err
    assert "'read'" not in err


def test_a_consumer_heartbeat_shorter_than_two_host_periods_is_a_config_error(
    tmp_path: Path,
) -> None:
    data = can_demo()
    data["can"]["z"]["consumer_heartbeat_ms"] = 60  # the host beats every 50 ms
    proc = run_cli("sim", str(write_toml(tmp_path / "c.toml", data)))
    assert proc.returncode == 2
    assert "z.consumer_heartbeat_ms 60 must be 0 or at least twice host_heartbeat_ms" in proc.stderr


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("interface", "socketcan", 'emulator.enabled needs interface = "virtual"'),
        ("z", {"quick_stop": "coast"}, "can.z.quick_stop"),
    ],
)
def test_an_emulator_on_a_real_bus_or_an_unknown_quick_stop_is_a_config_error(
    tmp_path: Path, field: str, value: object, says: str
) -> None:
    data = can_demo()
    if isinstance(value, dict):
        data["can"][field].update(value)
    else:
        data["can"][field] = value
    proc = run_cli("sim", str(write_toml(tmp_path / "c.toml", data)))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and says in proc.stderr, proc.stderr


def test_a_drive_that_cannot_watch_the_host_is_refused_unless_the_config_says_so(
    tmp_path: Path,
) -> None:
    from stagectl.config import parse_config
    from stagectl.hardware.interface import DriverError
    from stagectl.hardware.registry import create_driver
    from test_eds_check import project_text, without

    eds = tmp_path / "no-1016.eds"
    eds.write_text(without(without(project_text(), 0x1016), 0x6007))
    data = can_demo()
    data["can"]["z"]["eds"] = str(eds)
    driver = create_driver(parse_config(data))
    try:
        with pytest.raises(DriverError, match=r"drive z .*no 0x1016, so it cannot watch the host"):
            driver.configure()
    finally:
        driver.close()
    data["can"]["z"]["consumer_heartbeat_ms"] = 0  # a person's explicit choice
    driver = create_driver(parse_config(data))
    try:
        driver.configure()  # brought up: the drive simply does not watch
    finally:
        driver.close()


def test_every_backend_is_described_once_and_its_parts_load() -> None:
    """config/backends.py names each backend's driver and preflight by import path."""
    import importlib

    from stagectl.config.backends import BACKENDS

    for backend in BACKENDS.values():
        for where in filter(None, (backend.driver, backend.preflight)):
            module, _, name = where.partition(":")
            assert callable(getattr(importlib.import_module(module), name)), where
