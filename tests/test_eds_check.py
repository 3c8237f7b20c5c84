"""`stagectl eds-check`: does a drive's EDS/DCF hold what the CiA 402 CAN backend needs?

Variants are edited copies of the project's own drivers/stagectl-cia402.eds, written into
tmp_path. The third-party vendor files stay outside the project: the team's outside check
(../shared/checks/eds-check) runs the command on them.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import ROOT, run_cli
from stagectl.hardware.can.eds import (
    EdsError,
    Finding,
    check_drive_eds,
    check_drive_od,
    load_od,
)

PROJECT_EDS = ROOT / "drivers" / "stagectl-cia402.eds"

# canopen 2.4.1 calls the deprecated Logger.warn() on a file without [DeviceInfo].
pytestmark = pytest.mark.filterwarnings("ignore:The 'warn' method is deprecated:DeprecationWarning")


def _blocks(text: str) -> list[list[str]]:
    """The file's lines grouped by section; the first group is what precedes any header."""
    blocks: list[list[str]] = [[]]
    for line in text.splitlines():
        if line.startswith("["):
            blocks.append([])
        blocks[-1].append(line)
    return blocks


def _join(blocks: list[list[str]]) -> str:
    return "\n".join(line for block in blocks for line in block) + "\n"


def without(text: str, index: int) -> str:
    """Drop an object: its section, its sub-index sections and its line in the object lists."""
    name = f"{index:04X}"
    header = re.compile(rf"\[{name}(sub[0-9A-Fa-f]+)?\]")
    blocks = [b for b in _blocks(text) if not (b and header.fullmatch(b[0]))]
    assert len(blocks) < len(_blocks(text)), f"no [{name}] to drop"
    listed = re.compile(rf"\d+=0x{name}")
    return _join([[line for line in b if not listed.fullmatch(line)] for b in blocks])


def with_key(text: str, section: str, key: str, value: str | None) -> str:
    """Set ``key`` in ``[section]`` (None: remove it)."""
    blocks = _blocks(text)
    hits = [b for b in blocks if b and b[0] == f"[{section}]"]
    assert len(hits) == 1, f"no [{section}]"
    block = hits[0]
    body = [line for line in block[1:] if not line.startswith(f"{key}=")]
    block[1:] = ([f"{key}={value}"] if value is not None else []) + body
    return _join(blocks)


def write(tmp_path: Path, text: str, name: str = "drive.eds") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def project_text() -> str:
    return PROJECT_EDS.read_text()


def errors(findings: list[Finding]) -> list[Finding]:
    return [f for f in findings if f.severity == "error"]


def check_text(tmp_path: Path, text: str, name: str = "drive.eds") -> list[Finding]:
    return check_drive_od(load_od(write(tmp_path, text, name), node_id=1))


def test_project_eds_is_usable() -> None:
    report = check_drive_eds(PROJECT_EDS)
    assert report.ok, report.lines()
    assert report.product_name == "stagectl emulated CiA 402 drive"
    assert report.lines()[-1].startswith("stagectl-cia402.eds: usable by the CAN backend: 0 errors")


def test_node_id_resolves_nodeid_cob_ids() -> None:
    od = load_od(PROJECT_EDS, node_id=5)
    assert od[0x1400][1].default == 0x205
    assert od[0x1800][1].default == 0x185
    with pytest.raises(ValueError, match="node-ID"):
        load_od(PROJECT_EDS, node_id=0)


def test_csp_bit_cleared_is_an_error_naming_6502(tmp_path: Path) -> None:
    text = with_key(project_text(), "6502", "DefaultValue", "0x0000007F")
    [err] = errors(check_text(tmp_path, text))
    assert str(err) == "0x6502 Supported drive modes: CSP (bit 7) not set (value 0x0000007F)"


def test_6502_removed_is_an_error(tmp_path: Path) -> None:
    text = without(project_text(), 0x6502)
    assert "28=0x6502" not in text
    [err] = errors(check_text(tmp_path, text))
    assert (err.index, err.subindex) == (0x6502, None)
    assert "missing" in err.message and "CSP" in err.message


def test_6502_without_value_is_an_error(tmp_path: Path) -> None:
    text = with_key(project_text(), "6502", "DefaultValue", None)
    [err] = errors(check_text(tmp_path, text))
    assert err.index == 0x6502 and "no value" in err.message


def test_target_position_removed_is_an_error(tmp_path: Path) -> None:
    [err] = errors(check_text(tmp_path, without(project_text(), 0x607A)))
    assert str(err).startswith("0x607A Target position: missing")


@pytest.mark.parametrize(
    ("section", "key", "value", "expected"),
    [
        ("6040", "AccessType", "ro", "0x6040 Controlword: access 'ro' is not writable"),
        ("6061", "AccessType", "wo", "0x6061 Modes of operation display: access 'wo' is not"),
        ("6064", "PDOMapping", "0", "0x6064 Position actual value: not PDO-mappable"),
        ("1017", "AccessType", "ro", "0x1017 Producer heartbeat time: access 'ro'"),
        ("607Dsub2", "AccessType", "ro", "0x607Dsub2 Software position limit: access 'ro'"),
    ],
)
def test_wrong_access_or_mapping_is_an_error(
    tmp_path: Path, section: str, key: str, value: str, expected: str
) -> None:
    [err] = errors(check_text(tmp_path, with_key(project_text(), section, key, value)))
    assert str(err).startswith(expected)


def test_no_way_to_set_the_cycle_is_an_error(tmp_path: Path) -> None:
    text = without(without(project_text(), 0x60C2), 0x1006)
    [err] = errors(check_text(tmp_path, text))
    assert err.index == 0x60C2 and "0x1006" in err.message


@pytest.mark.parametrize("dropped", [0x60C2, 0x1006])
def test_one_cycle_object_is_enough(tmp_path: Path, dropped: int) -> None:
    findings = check_text(tmp_path, without(project_text(), dropped))
    assert errors(findings) == []
    assert not [f for f in findings if f.index in (0x60C2, 0x1006)]


def test_cycle_objects_disagreeing_is_an_error_only_where_the_backend_cannot_set_both(
    tmp_path: Path,
) -> None:
    text = with_key(project_text(), "1006", "DefaultValue", "2000")
    [warn] = [f for f in check_text(tmp_path, text) if f.index == 0x60C2]
    assert warn.severity == "warning" and "sets both" in warn.message  # it writes both
    fixed = with_key(text, "1006", "AccessType", "ro")
    [err] = errors(check_text(tmp_path, fixed))
    assert err.index == 0x60C2
    assert "1000 µs" in err.message and "2000 µs" in err.message


@pytest.mark.parametrize(
    ("section", "key", "value", "says"),
    [
        ("607A", "DataType", "0x0003", "declared INTEGER16, the backend uses it as INTEGER32"),
        ("6041", "DataType", "0x0005", "declared UNSIGNED8, the backend uses it as UNSIGNED16"),
        ("6502", "DefaultValue", "-1", "not an UNSIGNED32 bit set"),
        ("60C2sub2", "DefaultValue", "1000", "exponent 1000"),
        ("60C2sub2", "DefaultValue", "100", "not a control cycle"),
    ],
)
def test_wrong_types_and_values_are_errors_not_crashes(
    tmp_path: Path, section: str, key: str, value: str, says: str
) -> None:
    text = with_key(project_text(), section, key, value)
    assert any(says in e.message for e in errors(check_text(tmp_path, text)))
    path = tmp_path / "bad.eds"
    path.write_text(text)
    proc = run_cli("eds-check", str(path))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr


def test_cycle_objects_agreeing_and_unset(tmp_path: Path) -> None:
    # The project's file says 1 ms in both: they agree.
    assert not [f for f in check_drive_eds(PROJECT_EDS).findings if f.index in (0x60C2, 0x1006)]
    unset = with_key(project_text(), "1006", "DefaultValue", "0")
    [warn] = [f for f in check_text(tmp_path, unset) if f.index == 0x1006]
    assert warn.severity == "warning" and "unset" in warn.message


def _fixed_tpdo1(text: str, entries: tuple[str, str]) -> str:
    for sub in range(3):
        text = with_key(text, f"1A00sub{sub}", "AccessType", "ro")
    text = with_key(text, "1A00sub0", "DefaultValue", "2")
    text = with_key(text, "1A00sub1", "DefaultValue", entries[0])
    return with_key(text, "1A00sub2", "DefaultValue", entries[1])


def test_fixed_mapping_with_the_wrong_layout_is_an_error(tmp_path: Path) -> None:
    text = _fixed_tpdo1(project_text(), ("0x60410010", "0x606C0020"))
    [err] = errors(check_text(tmp_path, text))
    assert err.index == 0x1A00 and "fixed mapping" in err.message
    assert "0x606C0020" in err.message and "0x60640020" in err.message


def test_fixed_mapping_with_the_needed_layout_is_a_warning(tmp_path: Path) -> None:
    findings = check_text(tmp_path, _fixed_tpdo1(project_text(), ("0x60410010", "0x60640020")))
    assert errors(findings) == []
    assert [f.message for f in findings if f.index == 0x1A00] == [
        "fixed mapping, but already the needed 0x60410010 0x60640020"
    ]


def test_dcf_parameter_values_win_and_mapping_sub0_may_lack_a_value(tmp_path: Path) -> None:
    text = with_key(project_text(), "6502", "DefaultValue", None)
    text = with_key(text, "6502", "ParameterValue", "0x000000A5")
    text = with_key(text, "1006", "ParameterValue", "1000")
    text = with_key(text, "1600sub0", "DefaultValue", None)
    text = "[DeviceComissioning]\nNodeID=1\nBaudrate=1000\n\n" + text
    findings = check_text(tmp_path, text, "drive.dcf")
    assert errors(findings) == []
    [warn] = [f for f in findings if f.index == 0x1600]
    assert (warn.severity, warn.subindex) == ("warning", 0)
    # 0x1006's ParameterValue (1000 µs) is read, not its DefaultValue 0: no "unset" warning.
    assert not [f for f in findings if f.index in (0x60C2, 0x1006)]


def test_missing_optional_object_is_a_warning(tmp_path: Path) -> None:
    findings = check_text(tmp_path, without(project_text(), 0x1016))
    assert errors(findings) == []
    assert [str(f) for f in findings if f.index == 0x1016] == [
        "0x1016 Consumer heartbeat time: missing: the drive cannot watch stagectl's heartbeat"
        " and keeps going if stagectl dies; bring-up refuses it unless consumer_heartbeat_ms = 0"
    ]


BROKEN = {
    "garbage": ("[FileInfo]\nFileName=broken.eds\n[Garbage\n", "line 3: section header"),
    "empty": ("", "empty file"),
    "binary": (bytes(range(256)) * 4, "binary data"),
    "dummy": (re.sub(r"Dummy0003=0\n", "", PROJECT_EDS.read_text()), "Dummy0003"),
    "no-header": ("FileName=x\n[FileInfo]\n", "line 1: 'FileName=x' comes before"),
    "duplicate": (PROJECT_EDS.read_text() + "\n[6041]\nParameterName=x\n", "appears twice"),
    "no-objects": ("[FileInfo]\nFileName=x\n", "holds no objects"),
}


def _broken(tmp_path: Path, kind: str) -> tuple[Path, str]:
    if kind == "missing":
        return tmp_path / "missing.eds", "No such file or directory"
    content, expected = BROKEN[kind]
    path = tmp_path / "broken.eds"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path, expected


@pytest.mark.parametrize("kind", [*BROKEN, "missing"])
def test_unusable_file_raises_one_line_eds_error(tmp_path: Path, kind: str) -> None:
    path, expected = _broken(tmp_path, kind)
    with pytest.raises(EdsError) as caught:
        check_drive_eds(path)
    message = str(caught.value)
    assert message.startswith(f"{path.name}: ")
    assert expected in message
    assert "\n" not in message


def test_garbage_header_message(tmp_path: Path) -> None:
    path, _ = _broken(tmp_path, "garbage")
    with pytest.raises(EdsError) as caught:
        load_od(path, node_id=1)
    assert str(caught.value) == (
        "broken.eds: not a valid EDS: line 3: section header '[Garbage' is not closed"
    )


@pytest.mark.parametrize("kind", [*BROKEN, "missing"])
def test_cli_unusable_file_exits_2_with_one_line(tmp_path: Path, kind: str) -> None:
    path, expected = _broken(tmp_path, kind)
    r = run_cli("eds-check", str(path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout == ""
    assert r.stderr.count("\n") == 1 and expected in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_project_eds_exits_0() -> None:
    r = run_cli("eds-check", str(PROJECT_EDS), "--node-id", "3")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "(node-ID 3)" in r.stdout
    assert "usable by the CAN backend: 0 errors" in r.stdout.splitlines()[-1]


def test_cli_errors_exit_1_and_are_named(tmp_path: Path) -> None:
    text = without(with_key(project_text(), "6502", "DefaultValue", "0x25"), 0x607A)
    r = run_cli("eds-check", str(write(tmp_path, text)))
    assert r.returncode == 1, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert "error: 0x6502 Supported drive modes: CSP (bit 7) not set (value 0x00000025)" in lines
    assert any(line.startswith("error: 0x607A Target position: missing") for line in lines)
    assert lines[-1].startswith("drive.eds: NOT usable by the CAN backend: 2 errors")
    assert "Traceback" not in r.stdout + r.stderr


def test_cli_bad_node_id_exits_2() -> None:
    r = run_cli("eds-check", str(PROJECT_EDS), "--node-id", "200")
    assert r.returncode == 2 and "outside 1..127" in r.stderr and "Traceback" not in r.stderr


def test_canopens_own_warnings_come_prefixed(tmp_path: Path) -> None:
    path = tmp_path / "odd.eds"
    path.write_text(with_key(project_text(), "6064", "DataType", "0x0099"))
    proc = run_cli("eds-check", str(path))
    said = [line for line in proc.stderr.splitlines() if "unsupported data type" in line]
    assert said and all(line.startswith("canopen: warning: ") for line in said), proc.stderr
