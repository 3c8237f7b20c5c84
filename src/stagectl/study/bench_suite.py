"""The bench's scenarios: plants the paper's controller does not assume, as run configs.

One tuning for every scenario (the paper's simulation gains, paper-fig6, with
the ``approach`` contact transition): what a user would run before knowing the
plate. Each scenario changes only the plant and the recipe. The plant of every
scenario is a real rig's: a force sensor at 1 kHz with 1 ms of latency and its
noise, the Z servo's own compliance, and the contact models of sim/.

A suite is a list of scenarios by name; ``standard`` is the one the README's
command runs, ``quick`` a short one for the tests. The suite's plates are
parameterised (:func:`hertz_plate`, :func:`linear_plate`), so a suite of other
plates is a list of calls.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any, NamedTuple

Config = dict[str, Any]

F_D_N = 20.0


class Scenario(NamedTuple):
    name: str
    what: str  # one line, for the table's title
    config: Config
    settle_from_s: float | None = None  # judge settling from this set-point step
    published: str | None = None  # the published scenario it is modelled on (published.py)


def base() -> Config:
    """The one tuning: paper-fig6's gains, the approach transition, a real sensor."""
    return {
        "run": {"name": "bench", "rate_hz": 1000, "seed": 25, "start_position_mm": 0.0},
        "impedance": {
            "mass_n_s2_per_mm": 50,
            "damping_n_s_per_mm": 1500,
            "stiffness_n_per_mm": 500,
        },
        "generator": {
            "fixed": {"reference_mm": 0.0},
            "adaptive": {
                "lambda1": 16,
                "lambda2": 15,
                "lambda3": 15,
                "stiffness_initial_n_per_mm": 1000,
            },
        },
        "ilc": {
            "gain_k0_mm_per_n": 7e-6,
            "cycle_period_s": 0.001,
            "lead_s": 0.001,
            "allow_nonconvergent": True,  # the bench shows what happens where it does not
        },
        "contact": {"strategy": "approach", "approach_velocity_mm_per_s": 0.05},
        "environment": hertz_plate("steel"),
        "sensor": {"rate_hz": 1000, "latency_s": 0.001, "noise_std_n": 0.05, "resolution_n": 0.01},
        "safety": {"force_max_n": 200.0, "retract_position_mm": -1.0, "position_min_mm": -2.0},
        "stages": [],
    }


def hertz_plate(material: str, location_mm: float = 0.1, tip_radius_mm: float = 5.0) -> Config:
    """A plate of ``material`` under a steel tip: Hertz, with its stiffness and damping."""
    law = {"material": material, "tip_radius_mm": tip_radius_mm, "reference_force_n": F_D_N}
    return {"location_mm": location_mm, "contact_law": law}


def linear_plate(stiffness_n_per_mm: float, location_mm: float = 0.1) -> Config:
    """The paper's plate: a linear spring of k_e."""
    return {"stiffness_n_per_mm": stiffness_n_per_mm, "location_mm": location_mm}


def _stage(name: str, seconds: float, force_n: float = F_D_N, feed: float = 0.0) -> Config:
    return {
        "name": name,
        "duration_s": seconds,
        "force_desired_n": force_n,
        "generator": "adaptive",
        "ilc": False,
        "feed_velocity_mm_per_s": feed,
    }


def _scenario(
    name: str,
    what: str,
    stages: list[Config],
    change: Callable[[Config], None] | None = None,
    **extra: Any,
) -> Scenario:
    cfg = base()
    cfg["run"]["name"] = name
    cfg["stages"] = stages
    if change is not None:
        change(cfg)
    return Scenario(name, what, cfg, **extra)


def _plate(**env: Any) -> Callable[[Config], None]:
    def change(cfg: Config) -> None:
        cfg["environment"].update(env)

    return change


def approach(speed_mm_per_s: float) -> Scenario:
    def change(cfg: Config) -> None:
        cfg["contact"]["approach_velocity_mm_per_s"] = speed_mm_per_s

    return _scenario(
        f"approach-{speed_mm_per_s:g}",
        f"free space to contact at {speed_mm_per_s:g} mm/s onto a Hertz steel plate",
        [_stage("press", 8.0)],
        change,
        published="contact",
    )


def steps() -> Scenario:
    return _scenario(
        "steps-10-20-30",
        "set-point steps 10 → 20 → 30 N in contact (steel, Hertz)",
        [_stage("10 N", 6.0, 10.0), _stage("20 N", 4.0, 20.0), _stage("30 N", 4.0, 30.0)],
        settle_from_s=10.0,
        published="step",
    )


#: The plate of the feeds: a ground steel plate's waviness, 0.5 µm rms at wavelengths of
#: 0.5–5 mm, self-affine as measured surfaces are (Hurst exponent 0.8: Persson et al.,
#: J. Phys.: Condens. Matter 17 (2005) R1), so most of its height is in the long waves.
ROUGHNESS = {
    "rms_mm": 0.0005,
    "wavelength_min_mm": 0.5,
    "wavelength_max_mm": 5.0,
    "length_mm": 400.0,
    "seed": 25,
    "hurst": 0.8,
}

#: The tool of the feeds: a finishing tool on a compliant mount (0.3 kg on 1.5 kN/mm,
#: 356 Hz free). Force-controlled finishing puts compliance between the axis and the
#: plate because a stiff one cannot follow a plate: on steel under a rigid tool 1 µm
#: of height is 8.6 N (the plate's 20 kN/mm in series with the servo's 15 kN/mm),
#: and a loop whose delay bounds its crossover near 40 Hz leaves most of a 10–100 Hz
#: disturbance. The ``rigid`` suite runs the same feeds with a rigid tool, to show it.
FINISHING_TOOL = {"mass_kg": 0.3, "stiffness_n_per_mm": 1500.0, "damping_n_s_per_mm": 0.05}


def _rough(cfg: Config, rigid: bool = False) -> None:
    cfg["environment"]["roughness"] = dict(ROUGHNESS)
    cfg["environment"]["friction_coefficient"] = 0.2
    if not rigid:
        cfg["tool"] = dict(FINISHING_TOOL)


def _tool(rigid: bool) -> str:
    return "a rigid tool" if rigid else "a compliant finishing tool"


def _named(base: str, rigid: bool) -> str:
    """A feed's scenario name: the rigid suite's carry ``-rigid``."""
    return f"{base}-rigid" if rigid else base


def feed(speed_mm_per_s: float, rigid: bool = False) -> Scenario:
    travel = 150.0
    seconds = min(60.0, travel / speed_mm_per_s)
    return _scenario(
        _named(f"feed-{speed_mm_per_s:g}", rigid),
        f"a straight feed at {speed_mm_per_s:g} mm/s over a rough steel plate (0.5 µm rms),"
        f" {_tool(rigid)}",
        [_stage("press", 4.0), _stage("feed", seconds, feed=speed_mm_per_s)],
        lambda cfg: _rough(cfg, rigid),
        published="straight",
    )


def ramp(rigid: bool = False) -> Scenario:
    def change(cfg: Config) -> None:
        _rough(cfg, rigid)
        cfg["environment"]["surface_profile_mm"] = {"x_mm": [0, 20, 80], "value": [0, 0, -0.6]}

    return _scenario(
        _named("ramp", rigid),
        f"a ramp under the feed at 10 mm/s: the plate rises 10 µm per mm (steel), {_tool(rigid)}",
        [_stage("press", 4.0), _stage("feed", 10.0, feed=10.0)],
        change,
        published="ramp",
    )


def step_envelope(
    edge_mm: float, height_mm: float, tip_radius_mm: float, points: int = 12
) -> dict[str, list[float]]:
    """The profile a ball tip of ``tip_radius_mm`` follows over a sharp step up of
    ``height_mm`` at ``edge_mm``: it meets the edge √(2Rh) before it and rolls over
    it on a circle's arc (as a stylus does: its tip is a morphological filter)."""
    r, h = tip_radius_mm, height_mm
    reach = math.sqrt(r * r - (r - h) ** 2)
    x = [edge_mm - reach + reach * i / (points - 1) for i in range(points)]
    rise = [h - r + math.sqrt(r * r - (edge_mm - xi) ** 2) for xi in x]
    rise[0], rise[-1] = 0.0, h
    return {"x_mm": [0.0, *x, edge_mm + 70.0], "value": [0.0, *(0.0 - v for v in rise), -h]}


def height_step(rigid: bool = False) -> Scenario:
    def change(cfg: Config) -> None:
        _rough(cfg, rigid)
        tip = cfg["environment"]["contact_law"]["tip_radius_mm"]
        cfg["environment"]["surface_profile_mm"] = step_envelope(30.0, 0.02, tip)

    return _scenario(
        _named("height-step", rigid),
        f"a 20 µm step up in the plate under the feed at 10 mm/s (steel), {_tool(rigid)}",
        [_stage("press", 4.0), _stage("feed", 8.0, feed=10.0)],
        change,
        published="step",
    )


def sweep(material: str) -> Scenario:
    return _scenario(
        f"sweep-{material}",
        f"the one tuning on {material} (Hertz, steel tip R = 5 mm)",
        [_stage("press", 10.0)],
        _plate(**hertz_plate(material)),
    )


def compliant_tool() -> Scenario:
    def change(cfg: Config) -> None:
        # a 0.3 kg tool on a sensor of 1.5 kN/mm: 356 Hz free, higher on the plate
        cfg["tool"] = {"mass_kg": 0.3, "stiffness_n_per_mm": 1500.0, "damping_n_s_per_mm": 0.05}
        cfg["sensor"]["latency_s"] = 0.002

    return _scenario(
        "compliant-tool",
        "a compliant tool (0.3 kg on 1.5 kN/mm: 356 Hz free) and 2 ms of latency (steel)",
        [_stage("press", 8.0)],
        change,
    )


def stick_slip() -> Scenario:
    def change(cfg: Config) -> None:
        _rough(cfg)
        cfg["feed"] = {
            "model": "dynamic",
            "mass_kg": 10.0,
            "kp_n_per_mm": 40.0,
            "kd_n_s_per_mm": 0.5,
            "coulomb_friction_n": 4.0,
            "static_friction_n": 8.0,
            "stribeck_velocity_mm_per_s": 0.5,
        }
        cfg["servo"] = {"coulomb_friction_n": 2.0, "static_friction_n": 3.0, "backlash_mm": 0.001}

    return _scenario(
        "stick-slip",
        "a slow feed (0.5 mm/s) over Stribeck friction: X sticks and slips (steel, backlash)",
        [_stage("press", 4.0), _stage("feed", 20.0, feed=0.5)],
        change,
    )


def hold(minutes: float) -> Scenario:
    def change(cfg: Config) -> None:
        cfg["sensor"].update(
            drift_n_per_s=0.0005,
            thermal_amplitude_n=0.2,
            thermal_period_s=600.0,
            creep_fraction=0.01,
            creep_time_constant_s=120.0,
        )

    return _scenario(
        f"hold-{minutes:g}min",
        f"a {minutes:g}-minute hold with the sensor's zero drifting and creeping (steel)",
        [_stage("hold", 60.0 * minutes)],
        change,
    )


SUITES: dict[str, Callable[[], list[Scenario]]] = {
    "standard": lambda: [
        approach(0.02),
        approach(0.1),
        approach(0.5),
        steps(),
        feed(2.0),
        feed(10.0),
        feed(50.0),
        ramp(),
        height_step(),
        sweep("elastomer"),
        sweep("polymer"),
        sweep("aluminium"),
        sweep("steel"),
        compliant_tool(),
        stick_slip(),
        hold(30.0),
    ],
    "quick": lambda: [approach(0.1), steps(), feed(10.0)],
    # the feeds with a rigid tool: what no controller with this sensor's delay can hold
    "rigid": lambda: [
        feed(2.0, rigid=True),
        feed(10.0, rigid=True),
        feed(50.0, rigid=True),
        ramp(rigid=True),
        height_step(rigid=True),
    ],
}


def suite(name: str) -> list[Scenario]:
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}: known are {', '.join(SUITES)}")
    return [s._replace(config=copy.deepcopy(s.config)) for s in SUITES[name]()]
