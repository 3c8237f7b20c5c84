"""Configs that would switch safety off or contradict themselves are refused, one line each.

Three kinds: a non-finite number anywhere (TOML writes ``inf`` and ``nan``),
settings that contradict another section, and sizes absurd enough to exhaust
memory or overflow before anything runs. Each must name its field, in
``stagectl sim``, ``stagectl serve`` and the API alike, and never reach a
traceback or an "internal error".
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import pytest

from conftest import config_dict, run_cli, with_value, write_toml
from stagectl.config import ConfigError, parse_config


def _numbers(node: Any, prefix: str = "") -> list[tuple[str, str]]:
    """Dotted paths of every number in a config (lists: their first entry)."""
    out: list[tuple[str, str]] = []
    if isinstance(node, dict):
        for key, value in node.items():
            out += _numbers(value, f"{prefix}.{key}" if prefix else key)
    elif isinstance(node, list) and node:
        first = node[0]
        if isinstance(first, (dict, float, int)) and not isinstance(first, bool):
            out += _numbers(first, f"{prefix}.0")
    elif isinstance(node, (float, int)) and not isinstance(node, bool):
        out.append((prefix, prefix))  # TOML's 1000 is an int: a float field takes it
    return out


def _error_name(path: str) -> str:
    """stages.0.duration_s -> stages[#1].duration_s (lists counted from 1)."""
    parts = []
    for part in path.split("."):
        if part.isdigit():
            parts[-1] += f"[#{int(part) + 1}]"
        else:
            parts.append(part)
    return ".".join(parts)


DEMO = config_dict("sim")
#: Limits, gains and times the demo leaves at their defaults: an inf there is as bad.
DEFAULTED = [
    "safety.feed_position_max_mm",
    "safety.feed_velocity_max_mm_per_s",
    "motion.probe_velocity_mm_per_s",
    "motion.approach_clearance_mm",
    "motion.timeout_margin_s",
    "run.force_ramp_n_per_s",
    "run.blend_time_s",
    "run.contact_threshold_n",
    "contact.approach_velocity_mm_per_s",
    "servo.force_limit_n",
    "servo.velocity_limit_mm_per_s",
    "feed.acceleration_mm_per_s2",
    "ilc.saturation_mm",
    "ilc.settle_s",
    "daemon.stop_timeout_s",
    "generator.seraji.delta1_mm_per_n_s",
    "generator.integral.gain_mm_per_n_s",
]
FLOATS = [p for p, _ in _numbers(DEMO)] + DEFAULTED


def test_the_demo_has_the_numbers_this_file_fuzzes() -> None:
    assert len(FLOATS) >= 60 and "safety.force_max_n" in FLOATS
    assert "stages.0.duration_s" in FLOATS and "environment.stiffness_factor.value.0" in FLOATS


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("path", FLOATS)
def test_no_number_may_be_nan_or_infinite(path: str, value: float) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(with_value(DEMO, path, value), "cfg.toml")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"cfg.toml: {_error_name(path)}: "), msg


# (what, {path: value}, field the message starts with, a phrase in it)
CONTRADICTIONS: list[tuple[str, dict[str, Any], str, str]] = [
    (
        "f_d above force_max",
        {"stages.1.force_desired_n": 150.0},
        "stages[#2].force_desired_n",
        "safety.force_max_n",
    ),
    (
        "threshold at f_d",
        {"run.contact_threshold_n": 20.0},
        "run.contact_threshold_n",
        "below every stage's f_d",
    ),
    (
        "threshold above f_d",
        {"run.contact_threshold_n": 30.0},
        "run.contact_threshold_n",
        "below every stage's f_d",
    ),
    (
        "start outside soft limits",
        {"run.start_position_mm": 100.0, "generator.fixed.reference_mm": 100.0},
        "run.start_position_mm",
        "soft position limits",
    ),
    (
        "start below the soft limit",
        {"run.start_position_mm": -3.0, "generator.fixed.reference_mm": -3.0},
        "run.start_position_mm",
        "soft position limits",
    ),
    (
        "safe height below the start",
        {"safety.retract_position_mm": 0.2},
        "safety.retract_position_mm",
        "closer to the plate",
    ),
    (
        "safe height inside the plate",
        {
            "environment.location_mm": -0.01,
            "run.start_position_mm": 0.0,
            "generator.fixed.reference_mm": 0.0,
            "safety.retract_position_mm": -0.005,
        },
        "safety.retract_position_mm",
        "not clear of the simulated plate",
    ),
    (
        "the feed climbs above the safe height",
        {"environment.surface_profile_mm": {"x_mm": [0.0, 200.0], "value": [0.0, -2.0]}},
        "safety.retract_position_mm",
        "not clear",
    ),
    (
        "estimator's stiffness bound below the plate",
        {
            "generator.adaptive.stiffness_max_n_per_mm": 500.0,
            "generator.adaptive.stiffness_initial_n_per_mm": 400.0,
        },
        "generator.adaptive.stiffness_max_n_per_mm",
        "below the plate's stiffness",
    ),
    (
        "estimator's lower bound above the plate",
        {"generator.adaptive.stiffness_min_n_per_mm": 950.0},
        "generator.adaptive.stiffness_min_n_per_mm",
        "above the plate's stiffness",
    ),
    (
        "scheduled's second integral at its crossover",
        {"generator.scheduled.bandwidth_hz": 10.0, "generator.scheduled.rate_bandwidth_hz": 6.0},
        "generator.scheduled.rate_bandwidth_hz",
        "at most half of bandwidth_hz",
    ),
    (
        "feed beyond the X soft limit",
        {"safety.feed_position_max_mm": 100.0},
        "stages[#4].feed_velocity_mm_per_s",
        "outside the X soft limits",
    ),
    (
        "feed faster than its limit",
        {"stages.2.feed_velocity_mm_per_s": 80.0},
        "stages[#3].feed_velocity_mm_per_s",
        "feed_velocity_max",
    ),
    (
        "start X outside the X limits",
        {"run.start_feed_position_mm": -2000.0},
        "run.start_feed_position_mm",
        "",
    ),
    (
        "start X beside the X limits",
        {"run.start_feed_position_mm": 1500.0},
        "run.start_feed_position_mm",
        "",
    ),
    (
        "X positioning faster than the X limit",
        {"motion.feed_velocity_mm_per_s": 60.0},
        "motion.feed_velocity_mm_per_s",
        "feed_velocity_max",
    ),
    (
        "probe faster than the Z limit",
        {"motion.probe_velocity_mm_per_s": 6.0},
        "motion.probe_velocity_mm_per_s",
        "velocity_max",
    ),
    (
        "approach faster than the Z limit",
        {"contact.approach_velocity_mm_per_s": 6.0},
        "contact.approach_velocity_mm_per_s",
        "velocity_max",
    ),
    (
        "watchdog shorter than a sensor sample",
        {"sensor.rate_hz": 100.0},
        "safety.sensor_timeout_ticks",
        "watchdog",
    ),
    (
        "soft limits beyond the simulated travel",
        {"safety.position_max_mm": 80.0},
        "safety.position_max_mm",
        "travel",
    ),
    (
        "retract faster than the simulated drive",
        {"servo.velocity_limit_mm_per_s": 1.0},
        "safety.retract_velocity_mm_per_s",
        "velocity_limit",
    ),
    (
        "start is not the fixed reference",
        {"run.start_position_mm": 0.2},
        "run.start_position_mm",
        "fixed.reference_mm",
    ),
    (
        "plate edges inverted",
        {"environment.plate_x_min_mm": 10.0, "environment.plate_x_max_mm": 5.0},
        "environment.plate_x_max_mm",
        "above",
    ),
    (
        "X soft limits inverted",
        {"safety.feed_position_min_mm": 10.0, "safety.feed_position_max_mm": 5.0},
        "safety",
        "feed_position_min_mm must be below",
    ),
    (
        "a hardware config that autostarts",
        {"driver.backend": "can"},
        "daemon.autostart",
        "only allowed on the simulator",
    ),
]
SIZES: list[tuple[str, dict[str, Any], str, str]] = [
    ("a stage of 1e12 s", {"stages.0.duration_s": 1e12}, "stages[#1].duration_s", "less than"),
    ("a stage of 1e6 s", {"stages.0.duration_s": 1e6}, "stages[#1].duration_s", "less than"),
    ("latency 1e6 s", {"sensor.latency_s": 1e6}, "sensor.latency_s", "less than"),
    (
        "ILC cycle 1e6 s",
        {"ilc.cycle_period_s": 1e6, "ilc.lead_s": 0.001},
        "ilc.cycle_period_s",
        "less than",
    ),
    ("ILC lead 1e6 s", {"ilc.lead_s": 1e6}, "ilc.lead_s", "less than"),
    ("settle 1e300 s", {"ilc.settle_s": 1e300}, "ilc.settle_s", "less than"),
    ("fade 1e300 s", {"ilc.fade_s": 1e300}, "ilc.fade_s", "less than"),
    ("blend 1e300 s", {"run.blend_time_s": 1e300}, "run.blend_time_s", "less than"),
    (
        "contact lost after 1e9 s",
        {"safety.contact_lost_s": 1e9},
        "safety.contact_lost_s",
        "less than",
    ),
    ("a sensor at 1e-9 Hz", {"sensor.rate_hz": 1e-9}, "sensor.rate_hz", "greater than"),
    (
        "a position of 1e300 mm",
        {"safety.position_max_mm": 1e300},
        "safety.position_max_mm",
        "less than",
    ),
    (
        "a start X of 1e300 mm",
        {"run.start_feed_position_mm": 1e300},
        "run.start_feed_position_mm",
        "less than",
    ),
    (
        "a waviness of 1e-300 mm wavelength",
        {"environment.waviness_wavelength_mm": 1e-300},
        "environment.waviness_wavelength_mm",
        "greater than",
    ),
    (
        "a stall of an hour",
        {"sim.faults": [{"at_s": 1.0, "kind": "loop_stall", "duration_s": 3600.0}]},
        "sim.faults[#1]",
        "at most 10 s",
    ),
    (
        "a stiffness step to zero",
        {"sim.faults": [{"at_s": 1.0, "kind": "stiffness_step"}]},
        "sim.faults[#1]",
        "factor",
    ),
    (
        "a stop timeout of a year",
        {"daemon.stop_timeout_s": 3.2e7},
        "daemon.stop_timeout_s",
        "less than",
    ),
    ("a seed beyond 64 bits", {"run.seed": -1}, "run.seed", "greater than"),
]
CAN = [
    (
        "following error window inf",
        {"can.x.following_error_window_mm": math.inf},
        "can.x.following_error_window_mm",
        "finite",
    ),
]


def _apply(changes: dict[str, Any], base: dict[str, Any] | None = None) -> dict[str, Any]:
    data = copy.deepcopy(DEMO if base is None else base)
    for path, value in changes.items():
        data = with_value(data, path, value)
    return data


@pytest.mark.parametrize(
    ("what", "changes", "field", "phrase"),
    CONTRADICTIONS + SIZES,
    ids=[c[0] for c in CONTRADICTIONS + SIZES],
)
def test_contradictions_and_absurd_sizes_name_the_field(
    what: str, changes: dict[str, Any], field: str, phrase: str
) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_apply(changes), "cfg.toml")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"cfg.toml: {field}"), msg
    assert phrase in msg, msg


def test_a_can_config_with_an_infinite_window_is_refused() -> None:
    base = config_dict("can-emulated")
    for _what, changes, field, phrase in CAN:
        with pytest.raises(ConfigError) as info:
            parse_config(_apply(changes, base), "cfg.toml")
        assert str(info.value).startswith(f"cfg.toml: {field}: ") and phrase in str(info.value)


def test_the_demo_and_every_shipped_config_pass_the_rules() -> None:
    shipped = ("paper-fig4", "paper-fig5", "paper-fig6", "paper-fig8", "plant-rig")
    for name in ("sim", *shipped, "can-emulated", "can-emulated-1khz"):
        parse_config(config_dict(name), name)


#: What the issue saw, end to end through the command line: exit 2, one line, the field.
CLI_CASES = [
    ("force_max inf", {"safety.force_max_n": math.inf}, "safety.force_max_n"),
    ("k0 inf", {"ilc.gain_k0_mm_per_n": math.inf}, "ilc.gain_k0_mm_per_n"),
    ("damping inf", {"impedance.damping_n_s_per_mm": math.inf}, "impedance.damping_n_s_per_mm"),
    ("feed nan", {"stages.2.feed_velocity_mm_per_s": math.nan}, "stages[#3].feed_velocity"),
    ("f_d 150", {"stages.0.force_desired_n": 150.0}, "stages[#1].force_desired_n"),
    ("duration 1e12", {"stages.0.duration_s": 1e12}, "stages[#1].duration_s"),
    ("latency 1e6", {"sensor.latency_s": 1e6}, "sensor.latency_s"),
    ("cycle 1e6", {"ilc.cycle_period_s": 1e6}, "ilc.cycle_period_s"),
    ("settle 1e300", {"ilc.settle_s": 1e300}, "ilc.settle_s"),
]


@pytest.mark.parametrize(("what", "changes", "field"), CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_sim_exits_2_with_one_line_naming_the_field(
    tmp_path: Path, what: str, changes: dict[str, Any], field: str
) -> None:
    cfg = tmp_path / "bad.toml"
    write_toml(cfg, _apply(changes))
    out = tmp_path / "never.mcap"
    proc = run_cli("sim", str(cfg), "--out", str(out), "--quiet", timeout=120)
    assert proc.returncode == 2, proc.stderr + proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], proc.stderr
    assert "internal error" not in proc.stderr and "Traceback" not in proc.stderr + proc.stdout
    assert not out.exists()


def test_serve_refuses_a_contradiction_before_anything_starts(tmp_path: Path) -> None:
    data = _apply({"run.contact_threshold_n": 30.0, "daemon.runs_dir": str(tmp_path / "runs")})
    cfg = write_toml(tmp_path / "bad.toml", data)
    proc = run_cli("serve", "--config", str(cfg), "--port", "0", "--api-port", "0", timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "contact_threshold_n" in proc.stderr and "Traceback" not in proc.stderr
    assert not list((tmp_path / "runs").glob("*.mcap"))
