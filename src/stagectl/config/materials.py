"""Contact presets: a hardened steel sphere (the tool's tip) on a flat plate of a material.

Hertz (Johnson, *Contact Mechanics*, 1985, §4.2): a sphere of radius R on a
flat, F = (4/3)·E*·√R·δ^1.5, with 1/E* = (1 − ν₁²)/E₁ + (1 − ν₂²)/E₂, so its
tangent stiffness at a load F is dF/dδ = (6·F·E*²·R)^(1/3). Hunt–Crossley
(Hunt & Crossley 1975, *J. Appl. Mech.* 42:440) add damping λ = α·k with
α ≈ (3/2)·(1 − e)/v for a coefficient of restitution e at an impact speed v
(Marhefka & Orin 1999, *IEEE SMC-A* 29:566). E and ν are handbook values
(MatWeb / ASM for the metals and POM, the silicone's from its datasheets: a
~40 Shore A silicone rubber); e at 0.1 m/s is typical of Goldsmith's tables
(*Impact*, 1960) and of the order that matters here, not a measurement.
docs/bench.md lists them with the tangent stiffness each gives at 20 N.
"""

from __future__ import annotations

from typing import NamedTuple

#: the tool's tip: hardened steel
TOOL_E_N_PER_MM2 = 210_000.0
TOOL_POISSON = 0.30
#: the impact speed the restitution values are quoted at
RESTITUTION_SPEED_MM_PER_S = 100.0


class Material(NamedTuple):
    youngs_modulus_n_per_mm2: float  # E (N/mm² = MPa)
    poisson: float  # ν
    restitution: float  # e at RESTITUTION_SPEED_MM_PER_S
    what: str


MATERIALS: dict[str, Material] = {
    "steel": Material(210_000.0, 0.30, 0.90, "structural steel plate"),
    "aluminium": Material(68_900.0, 0.33, 0.80, "aluminium 6061-T6"),
    "polymer": Material(2_900.0, 0.35, 0.60, "acetal (POM) sheet"),
    "elastomer": Material(2.0, 0.49, 0.50, "silicone rubber, about 40 Shore A"),
}


def effective_modulus_n_per_mm2(m: Material) -> float:
    """E* of the steel tip on the plate."""
    plate = (1.0 - m.poisson**2) / m.youngs_modulus_n_per_mm2
    tip = (1.0 - TOOL_POISSON**2) / TOOL_E_N_PER_MM2
    return 1.0 / (plate + tip)


def hertz_tangent_n_per_mm(m: Material, tip_radius_mm: float, force_n: float) -> float:
    """dF/dδ of the Hertz contact at ``force_n``: (6·F·E*²·R)^(1/3)."""
    e_star = effective_modulus_n_per_mm2(m)
    return float((6.0 * force_n * e_star**2 * tip_radius_mm) ** (1.0 / 3.0))


def hunt_crossley_alpha_s_per_mm(m: Material) -> float:
    """α = (3/2)·(1 − e)/v: the damping that gives the material's restitution."""
    return 1.5 * (1.0 - m.restitution) / RESTITUTION_SPEED_MM_PER_S


def law_stiffness(tangent_n_per_mm: float, exponent: float, reference_force_n: float) -> float:
    """The law's k (N/mm^n) whose tangent stiffness at ``reference_force_n`` is the one given.

    F = k·δ^n has dF/dδ = n·k^(1/n)·F^((n−1)/n); for n = 1 it is k itself.
    """
    if exponent == 1.0:
        return tangent_n_per_mm
    n = exponent
    return float((tangent_n_per_mm / (n * reference_force_n ** ((n - 1.0) / n))) ** n)
