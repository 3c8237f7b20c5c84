"""Each model of the simulated plant against its own equations.

The stage is stepped as the daemon's sim backend steps it (sim/rig.py, the same
compiled physics `stagectl sim` runs), with the tool held by an ideal servo
where a test needs the position exact.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from stage_support import demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.config.build import sensor_noise, stage_params
from stagectl.config.materials import MATERIALS, hertz_tangent_n_per_mm
from stagectl.sim.rig import SimRig
from stagectl.sim.servo import DryFriction, dry_friction_step, stribeck_n


def _rig(**sections: dict[str, Any]) -> tuple[SimRig, Any]:
    data = demo(2.0, **sections)
    data["sensor"] = {"rate_hz": 1000, **sections.get("sensor", {})}
    cfg = parse_config(data)
    return SimRig(stage_params(cfg), cfg.run.start_position_mm, sensor_noise(cfg) * 0.0), cfg


def test_a_static_hertz_indentation_gives_the_hertz_force() -> None:
    """A steel tip (R = 5 mm) held 2 µm into a steel plate: F = (4/3)·E*·√R·δ^1.5."""
    law = {"material": "steel", "tip_radius_mm": 5.0, "reference_force_n": 20.0}
    env = {"stiffness_n_per_mm": None, "location_mm": 0.1, "contact_law": law}
    rig, cfg = _rig(servo={"ideal": True}, environment=env)
    for depth_mm in (0.5e-3, 2e-3, 8e-3):
        rig.step(0.1 + depth_mm, 0.0, 5)
        m = MATERIALS["steel"]
        e_star = 1.0 / ((1 - m.poisson**2) / m.youngs_modulus_n_per_mm2 + 0.91 / 210_000.0)
        hertz = 4.0 / 3.0 * e_star * math.sqrt(5.0) * depth_mm**1.5
        assert rig.state.contact_force_n == pytest.approx(hertz, rel=1e-9)
    # the tangent stiffness recorded as the plate's truth is dF/dδ there
    rig.step(0.1 + (20.0 / (4.0 / 3.0 * e_star * math.sqrt(5.0))) ** (2 / 3), 0.0, 5)
    assert rig.state.contact_force_n == pytest.approx(20.0, rel=1e-9)
    assert rig.state.stiffness_n_per_mm == pytest.approx(
        hertz_tangent_n_per_mm(m, 5.0, 20.0), rel=1e-9
    )
    assert cfg.environment.stiffness_n_per_mm == pytest.approx(19990.1, rel=1e-5)


def test_the_stribeck_curve_and_the_stick_band() -> None:
    f = DryFriction(
        coulomb_n=2.0, static_n=5.0, stribeck_velocity_mm_per_s=0.1, stick_velocity_mm_per_s=1e-3
    )
    for v in (0.0, 0.05, 0.1, 0.3, 2.0):
        want = 2.0 + 3.0 * math.exp(-((v / 0.1) ** 2))
        assert stribeck_n(f, v) == pytest.approx(want)
        assert stribeck_n(f, -v) == pytest.approx(want)  # a magnitude, whichever way
    mass, dt = 1e-3, 1e-4
    assert dry_friction_step(f, 0.0, 4.9, mass, dt) == 0.0  # below static: sticks
    broke = dry_friction_step(f, 0.0, 5.5, mass, dt)
    assert broke == pytest.approx(0.5 * dt / mass)  # breaks away with F − F_s
    assert dry_friction_step(f, 0.01, -100.0, mass, dt) == 0.0  # stops, never reverses
    # with a tangential μ·F_n on top (the X axis), the static friction grows by it
    assert dry_friction_step(f, 0.0, 9.0, mass, dt, extra_n=5.0) == 0.0


def test_the_compliant_tool_rings_at_its_resonance() -> None:
    """Free of the plate, the tool on its spring below a carriage held still: the sensed
    force rings at √(k/m)/2π (within 2 %)."""
    tool = {"mass_kg": 0.2, "stiffness_n_per_mm": 800.0, "damping_n_s_per_mm": 0.0}
    env = {"stiffness_n_per_mm": 1000.0, "location_mm": 5.0}  # the plate far below
    # a 10 µm step of the carriage leaves the tool behind; the frequency from the
    # zero crossings of the spring's force at every drive step
    samples = np.array(_sensor_trace(tool, env))
    crossings = np.flatnonzero(np.diff(np.signbit(samples - samples.mean())))
    period_s = 2.0 * np.mean(np.diff(crossings)) / 32000.0
    want_hz = math.sqrt(800.0 / 2e-4) / (2.0 * math.pi)
    assert 1.0 / period_s == pytest.approx(want_hz, rel=0.02)
    assert np.ptp(samples) > 10.0  # it rang: 800 N/mm × 10 µm each way


def _sensor_trace(tool: dict[str, float], env: dict[str, float]) -> list[float]:
    """The spring's force at every drive step after the carriage's step."""
    rig, _ = _rig(servo={"ideal": True, "rate_hz": 32000}, tool=tool, environment=env)
    rig.step(0.0, 0.0, 1)
    rig.step(0.01, 0.0, 1)
    out = []
    for _ in range(100):
        rig.step(0.01, 0.0, 1)
        out.extend(_ring_in_order(rig))
    return out


def _ring_in_order(rig: SimRig) -> list[float]:
    n = rig.params.servo.substeps
    size = rig.ring.shape[0]
    last = rig.state.substep % size
    return [float(rig.ring[(last - n + 1 + i) % size]) for i in range(n)]


def test_the_sensor_zero_drifts_at_its_rate_and_creeps_under_load() -> None:
    sensor = {"drift_n_per_s": 0.01, "creep_fraction": 0.02, "creep_time_constant_s": 5.0}
    env = {"stiffness_n_per_mm": 1000.0, "location_mm": 5.0}  # no contact: no load, no creep
    rig, _ = _rig(servo={"ideal": True}, sensor=sensor, environment=env)
    rig.step(0.0, 0.0, 1000)
    f1, _ = rig.sense()
    rig.step(0.0, 0.0, 10000)
    f2, _ = rig.sense()
    assert (f2 - f1) / 10.0 == pytest.approx(0.01, rel=1e-3)
    # under a steady 20 N load the reading creeps to 2 % more, with τ = 5 s
    rig, _ = _rig(
        servo={"ideal": True},
        sensor={"creep_fraction": 0.02, "creep_time_constant_s": 5.0},
        environment={"stiffness_n_per_mm": 1000.0, "location_mm": 0.1},
    )
    rig.step(0.12, 0.0, 10)
    start, _ = rig.sense()
    rig.step(0.12, 0.0, 5000)
    after_tau, _ = rig.sense()
    rig.step(0.12, 0.0, 45000)
    settled, _ = rig.sense()
    assert start == pytest.approx(20.0, abs=0.01)
    assert settled == pytest.approx(20.0 * 1.02, rel=1e-3)
    assert after_tau - start == pytest.approx(0.4 * (1 - math.exp(-1.0)), rel=0.02)


def test_hunt_crossley_damping_adds_while_pressing_and_never_pulls() -> None:
    from stagectl.config.build import environment
    from stagectl.sim.environment import hunt_crossley_n

    cfg = parse_config(
        demo(
            2.0,
            environment={
                "stiffness_n_per_mm": 1000.0,
                "location_mm": 0.1,
                "contact_law": {"exponent": 1.0, "damping_s_per_mm": 0.5},
            },
        )
    )
    env = environment(cfg.environment)
    assert hunt_crossley_n(env, 1000.0, 0.1, 0.12, 0.0) == pytest.approx(20.0)
    assert hunt_crossley_n(env, 1000.0, 0.1, 0.12, 1.0) == pytest.approx(30.0)  # ×(1 + α·δ̇)
    assert hunt_crossley_n(env, 1000.0, 0.1, 0.12, -5.0) == 0.0  # a fast rebound: no pull
    assert hunt_crossley_n(env, 1000.0, 0.1, 0.09, 1.0) == 0.0  # out of contact


def test_roughness_is_band_limited_seeded_and_of_its_rms() -> None:
    from stagectl.config.build import roughness_table

    rough = {"rms_mm": 0.001, "wavelength_min_mm": 0.5, "wavelength_max_mm": 5.0, "seed": 3}
    env = parse_config(
        demo(
            2.0, environment={"stiffness_n_per_mm": 1000.0, "location_mm": 0.1, "roughness": rough}
        )
    ).environment
    _, dx, h = roughness_table(env)
    assert np.sqrt(np.mean(h**2)) == pytest.approx(0.001, rel=1e-9)
    spectrum = np.abs(np.fft.rfft(h)) ** 2
    wavelength = h.size * dx / np.maximum(np.arange(spectrum.size), 1)
    outside = spectrum[(wavelength < 0.5) | (wavelength > 5.0)].sum()
    assert outside < 1e-12 * spectrum.sum()  # nothing outside the band
    again = roughness_table(env)[2]
    assert np.array_equal(h, again)  # the same seed, the same plate


def test_self_affine_roughness_has_its_hurst_slope() -> None:
    """With ``hurst`` H the power falls as q^-(1 + 2H) across the band (fitted on
    log-log over the band's wavenumbers), the rms and the band stay as asked."""
    from stagectl.config.build import roughness_table

    slopes = {}
    for hurst in (None, 0.8):
        rough = {"rms_mm": 0.001, "wavelength_min_mm": 0.1, "wavelength_max_mm": 10.0}
        if hurst is not None:
            rough["hurst"] = hurst
        env = parse_config(
            demo(
                2.0,
                environment={"stiffness_n_per_mm": 1000.0, "location_mm": 0.1, "roughness": rough},
            )
        ).environment
        _, dx, h = roughness_table(env)
        assert np.sqrt(np.mean(h**2)) == pytest.approx(0.001, rel=1e-9)
        power = np.abs(np.fft.rfft(h)) ** 2
        q = np.arange(power.size) / (h.size * dx)
        band = (q >= 1 / 10.0) & (q <= 1 / 0.1)
        slopes[hurst] = np.polyfit(np.log(q[band]), np.log(power[band]), 1)[0]
        assert power[~band].sum() < 1e-12 * power.sum()
    assert abs(slopes[None]) < 0.1  # flat
    assert slopes[0.8] == pytest.approx(-(1 + 2 * 0.8), abs=0.1)


def test_a_ball_tip_meets_a_step_on_its_arc() -> None:
    """The bench's step is what a 5 mm ball can follow over a sharp 20 µm edge: it
    rises from √(2Rh − h²) before the edge, on the circle about the edge's corner."""
    from stagectl.study.bench_suite import step_envelope

    r, h, edge = 5.0, 0.02, 30.0
    prof = step_envelope(edge, h, r)
    x, v = np.array(prof["x_mm"]), -np.array(prof["value"])
    reach = math.sqrt(2 * r * h - h * h)
    assert x[1] == pytest.approx(edge - reach) and v[1] == 0.0 and v[-2] == h
    assert np.all(np.diff(x) > 0) and np.all(np.diff(v) >= 0)
    # each point: the ball resting there touches the corner (its centre is R from it)
    centre_z = v[1:-1] + r
    assert np.hypot(edge - x[1:-1], centre_z - h) == pytest.approx(r, abs=1e-12)


def _force_per_height(wavelength_mm: float) -> float:
    """N per mm of a waviness of ``wavelength_mm`` under the bench's finishing tool fed
    at 50 mm/s, pressed by the paper's adaptive x_r (too slow to follow 50 Hz)."""
    from stagectl.study.bench import run_one
    from stagectl.study.bench_suite import suite
    from stagectl.study.methods import METHODS

    [scenario] = [s for s in suite("standard") if s.name == "feed-50"]
    env = scenario.config["environment"]
    del env["roughness"]
    env["waviness_amplitude_mm"], env["waviness_wavelength_mm"] = 1e-4, wavelength_mm
    [method] = [m for m in METHODS if m.name == "adaptive"]
    trace = run_one(scenario, method).trace
    assert trace is not None
    on = trace.feeding & (trace.t_s > trace.t_s[trace.feeding][0] + 0.5)
    t, f = trace.t_s[on], trace.force_n[on]
    hz = 50.0 / wavelength_mm
    return float(2 * abs(np.mean((f - f.mean()) * np.exp(-2j * np.pi * hz * t)))) / 1e-4


def test_the_plate_moves_under_the_tool_continuously_within_a_tick() -> None:
    # Held for a whole tick, the plate struck the tool a step each tick and the tool's
    # contact resonance (1.6 kHz) rang at each: a force that grew with the height's
    # rate, 2.5 N/µm at 50 Hz and 4.9 at 100 Hz. The springs in series set it at both.
    tool = 1500.0  # N/mm: the finishing tool's mount
    series = 1.0 / (1.0 / tool + 1.0 / hertz_tangent_n_per_mm(MATERIALS["steel"], 5.0, 20.0))
    at_50, at_100 = _force_per_height(1.0), _force_per_height(0.5)
    assert at_100 == pytest.approx(at_50, rel=0.2)
    assert 0.6 * series < at_100 < 1.1 * series


def test_backlash_loses_motion_on_a_reversal() -> None:
    """With 20 µm of play the tool's carriage stays put while the nut turns back 20 µm."""
    rig, _ = _rig(
        servo={"ideal": True, "backlash_mm": 0.02},
        environment={"stiffness_n_per_mm": 1000.0, "location_mm": 5.0},
    )
    rig.step(0.2, 0.0, 20)  # down from 0.103
    down = rig.state.z.carriage_mm
    assert down == pytest.approx(0.2 - 0.01)  # pushed from above: it lags by half the play
    rig.step(0.19, 0.0, 20)  # back up 10 µm: the nut crosses the gap, the carriage waits
    assert rig.state.z.carriage_mm == pytest.approx(down)
    assert rig.state.z.position_mm == pytest.approx(0.19)  # the encoder, on the motor, moved
    rig.step(0.17, 0.0, 20)  # up 30 µm in all: 10 beyond the gap
    assert rig.state.z.carriage_mm == pytest.approx(0.17 + 0.01)


def test_a_carriage_pressed_by_the_plate_follows_the_nut_back_at_once() -> None:
    """Loaded, the carriage rides on the nut's pushing flank: no gap to cross."""
    rig, _ = _rig(
        servo={"ideal": True, "backlash_mm": 0.02},
        environment={"stiffness_n_per_mm": 1000.0, "location_mm": 0.15},
    )
    rig.step(0.2, 0.0, 20)  # down from 0.103 into the plate
    assert rig.state.z.carriage_mm == pytest.approx(0.2 - 0.01)
    pressed = rig.state.contact_force_n
    rig.step(0.19, 0.0, 20)  # back up 10 µm: the plate pushes the carriage after the nut
    assert rig.state.z.carriage_mm == pytest.approx(0.19 - 0.01)
    assert rig.state.contact_force_n == pytest.approx(pressed - 1000.0 * 0.01, rel=1e-6)


def test_a_slow_feed_over_stribeck_friction_sticks_and_slips() -> None:
    feed = {
        "model": "dynamic",
        "mass_kg": 10.0,
        "kp_n_per_mm": 20.0,
        "kd_n_s_per_mm": 0.0,
        "coulomb_friction_n": 5.0,
        "static_friction_n": 8.0,
        "stribeck_velocity_mm_per_s": 0.5,
    }
    rig, _ = _rig(feed=feed, environment={"stiffness_n_per_mm": 1000.0, "location_mm": 5.0})
    v = []
    for _ in range(4000):
        rig.step(0.103, 0.5, 1)
        v.append(rig.state.feed_velocity_mm_per_s)
    v = np.asarray(v[1000:])
    stuck = np.mean(v == 0.0)
    assert 0.2 < stuck < 0.95  # it sticks for part of each cycle ...
    assert v.max() > 2 * 0.5  # ... and slips faster than it is fed
    assert abs(rig.state.feed_mm - rig.state.feed_reference_mm) < 1.0  # and keeps up on average


def test_a_plant_the_estimator_does_not_assume_runs_on_the_daemon(tmp_path: Any) -> None:
    """configs/plant-rig.toml on the daemon's simulated backend (on simulated time, at
    most 3x the machine's pace: the seconds of contact stay long enough for a poll to
    see): it reaches contact on its Hertz plate through the compliant tool, and records
    both forces."""
    from conftest import config_dict, until
    from stagectl.daemon.events import Source
    from stagectl.recording.reader import read_run

    data = config_dict("plant-rig")
    data["daemon"] = {"autostart": False, "runs_dir": str(tmp_path / "runs")}
    data["safety"]["overrun_streak_max"] = 1000  # a loaded machine: not what this is about
    data["stages"][0]["duration_s"] = 4.0
    data["stages"][1]["duration_s"] = 2.0
    with simulated_runtime(parse_config(data), speed=3.0) as rt:
        b = rt.bridge
        b.start(source=Source.API)
        until(lambda: b.status().state == "IN_CONTACT", timeout=30)
        until(lambda: b.status().run_active is False, timeout=30)
        assert b.status().fault is None
        until(lambda: rt.recorder.current is None, timeout=10)
        [path] = rt.recorder.paths
    log = read_run(path)
    st = log.states
    pressing = st["force_true_n"] > 15.0
    assert pressing.sum() > 1000  # seconds at the set force on the plate
    # the sensor reads the tool's spring, not the contact: the two differ, a little
    gap = np.abs(st["force_n"][pressing] - st["force_true_n"][pressing])
    assert 0.0 < float(np.median(gap)) < 1.0
    # the truth recorded is the Hertz plate's tangent stiffness at the load, about 12.6 kN/mm
    k = st["stiffness_true_n_per_mm"][pressing]
    assert 10_000 < float(np.median(k)) < 15_000


def test_the_plants_settings_are_judged_like_every_other(tmp_path: Any) -> None:
    """A material's config round-trips (the resolved stiffness said again is no
    contradiction); a contradiction, a NaN or an impossible plant is one line, exit 2."""
    from conftest import config_dict, run_cli, write_toml
    from stagectl.config.secrets import public_config

    cfg = parse_config(config_dict("plant-rig"))
    again = parse_config(public_config(cfg))
    assert again.environment.stiffness_n_per_mm == cfg.environment.stiffness_n_per_mm
    cases = {
        "environment.stiffness_n_per_mm": {"environment": {"stiffness_n_per_mm": 5000.0}},
        "tool.stiffness_n_per_mm": {"tool": {"stiffness_n_per_mm": float("nan")}},
        "servo.static_friction_n": {"servo": {"coulomb_friction_n": 5.0, "static_friction_n": 1.0}},
        "environment.roughness.wavelength_min_mm": {
            "environment": {"roughness": {"rms_mm": 0.001, "wavelength_min_mm": 9.0}}
        },
        "sensor.creep_fraction": {"sensor": {"creep_fraction": 0.5}},
        "tool.mass_kg": {"tool": {"mass_kg": 50.0}},
    }
    for field, change in cases.items():
        data = config_dict("plant-rig")
        for section, values in change.items():
            data[section] = {**data.get(section, {}), **values}
        r = run_cli("sim", str(write_toml(tmp_path / "bad.toml", data)), "--quiet")
        assert r.returncode == 2, (field, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert all(part in r.stderr for part in field.split(".")), (field, r.stderr)
