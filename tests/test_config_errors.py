"""Bad configs: one line naming the field, exit status 2, no traceback."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from conftest import DELETE, config_dict, run_cli, with_value, write_toml
from stagectl.config import ConfigError, parse_config

CASES = [
    ("unknown key", "run.bogus", 1, "run.bogus", "unknown key"),
    (
        "missing field",
        "impedance.mass_n_s2_per_mm",
        DELETE,
        "impedance.mass_n_s2_per_mm",
        "missing",
    ),
    (
        "wrong type",
        "impedance.damping_n_s_per_mm",
        "fast",
        "impedance.damping_n_s_per_mm",
        "number",
    ),
    ("zero mass", "impedance.mass_n_s2_per_mm", 0, "impedance.mass_n_s2_per_mm", "greater than 0"),
    # positive, but b/m overflows a double: the design refuses, naming the mass
    (
        "subnormal mass",
        "impedance.mass_n_s2_per_mm",
        1e-310,
        "impedance.mass_n_s2_per_mm",
        "too small",
    ),
    (
        "negative damping",
        "impedance.damping_n_s_per_mm",
        -3.0,
        "impedance.damping_n_s_per_mm",
        "greater",
    ),
    (
        "inverted bounds",
        "generator.adaptive.stiffness_min_n_per_mm",
        1e7,
        "generator.adaptive",
        "below",
    ),
    (
        "Γ not PD",
        "generator.adaptive.lambda2",
        100.0,
        "generator.adaptive.lambda2",
        "positive definite",
    ),
    ("ILC fails eq 16", "ilc.gain_k0_mm_per_n", 0.01, "ilc.gain_k0_mm_per_n", "does not converge"),
    ("zero duration", "stages.1.duration_s", 0, "stages[#2].duration_s", "greater than 0"),
    ("servo rate not a multiple", "servo.rate_hz", 1500.0, "servo.rate_hz", "multiple"),
    ("servo unstable at its rate", "servo.kp_n_per_mm", 1e7, "servo.rate_hz", "unstable"),
    ("control faster than servo", "run.rate_hz", 16000.0, "servo.rate_hz", "multiple"),
    ("bad generator", "stages.0.generator", "magic", "stages[#1].generator", "fixed"),
    ("bool as number", "run.rate_hz", True, "run.rate_hz", "number"),
]


@pytest.mark.parametrize(
    ("what", "path", "value", "field", "phrase"), CASES, ids=[c[0] for c in CASES]
)
def test_config_error_names_the_field(
    what: str, path: str, value: Any, field: str, phrase: str
) -> None:
    data = with_value(config_dict("paper-fig6"), path, value)
    with pytest.raises(ConfigError) as info:
        parse_config(data, "cfg.toml")
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"cfg.toml: {field}"), msg
    assert phrase in msg, msg


def test_override_lets_a_nonconvergent_ilc_run() -> None:
    data = with_value(config_dict("paper-fig6"), "ilc.gain_k0_mm_per_n", 0.01)
    data["ilc"]["allow_nonconvergent"] = True
    assert parse_config(data).ilc.gain_k0_mm_per_n == 0.01


@pytest.mark.parametrize(
    ("what", "path", "value", "field", "phrase"), CASES[:4], ids=[c[0] for c in CASES[:4]]
)
def test_cli_exits_2_with_one_line(
    tmp_path: Path, what: str, path: str, value: Any, field: str, phrase: str
) -> None:
    cfg = write_toml(tmp_path / "bad.toml", with_value(config_dict("paper-fig6"), path, value))
    out = tmp_path / "never.mcap"
    proc = run_cli("sim", str(cfg), "--out", str(out), "--quiet")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert field in lines[0] and "Traceback" not in proc.stderr + proc.stdout
    assert not out.exists()  # nothing half-written


@pytest.mark.parametrize(
    "text",
    ["this is = = not toml", "[run]\nname = 'x'\n", "\xff\xfe garbage"],
    ids=["syntax", "incomplete", "binary"],
)
def test_cli_rejects_unparseable_files(tmp_path: Path, text: str) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_bytes(text.encode("latin-1"))
    # as a user runs it: the interpreter's whole stderr, import-time warnings included
    proc = run_cli("sim", str(cfg), "--quiet", cwd=tmp_path, process=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_cli_missing_file(tmp_path: Path) -> None:
    proc = run_cli("sim", str(tmp_path / "nope.toml"), "--quiet")
    assert proc.returncode == 2 and "cannot read" in proc.stderr


def test_a_config_written_as_toml_reads_back_the_same() -> None:
    import tomllib

    from stagectl.config.toml_write import dumps_config

    data = config_dict("paper-fig6")
    data["run"]["name"] = 'odd "name"\twith\\ control\x01'
    data["environment"]["steps"] = [{"t_s": 3.0, "stiffness_n_per_mm": 2400.0}]
    data["extra key"] = {"a.b": [1, 2.5, True]}
    assert tomllib.loads(dumps_config(data)) == data
    data["run"]["seed"] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        dumps_config(data)
