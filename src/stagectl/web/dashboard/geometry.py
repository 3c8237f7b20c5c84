"""Where things are drawn: the stage's geometry in view units, shared by both views.

Contact work happens at micrometres in Z and at centimetres in X, so the views
scale Z so that the nominal penetration f_d / k_e shows as a visible fraction
of the tool (the scale is printed in the view). X is in 1 unit per 100 mm.
"""

from __future__ import annotations

import math
from typing import NamedTuple, TypeVar

import numpy as np

#: A position, or an array of them (the drawing projects whole surface traces).
Mm = TypeVar("Mm", float, np.ndarray)

X_UNITS_PER_MM = 0.01  # 100 mm of plate = 1 unit
#: The penetration at the largest f_d, in view units (a quarter of a unit).
PENETRATION_SHOWN = 0.25


class StageGeometry(NamedTuple):
    plate_min_mm: float
    plate_max_mm: float
    surface_mm: float  # nominal x_e
    z_units_per_mm: float
    force_ref_n: float

    @classmethod
    def from_config(cls, cfg: dict[str, object]) -> StageGeometry:
        """From a config dict (the daemon's, or a recording's stored copy)."""
        env = _section(cfg, "environment")
        stages = cfg.get("stages")
        forces = [
            float(s.get("force_desired_n", 0.0))
            for s in (stages if isinstance(stages, list) else [])
            if isinstance(s, dict)
        ]
        force_ref = max([f for f in forces if f > 0] or [10.0])
        stiffness = float(env.get("stiffness_n_per_mm", 1000.0) or 1000.0)  # type: ignore[arg-type]
        penetration = max(force_ref / stiffness, 1e-4)
        lo = env.get("plate_x_min_mm")
        hi = env.get("plate_x_max_mm")
        return cls(
            # a plate without edges is drawn 300 mm long, centred on the start
            float(lo) if isinstance(lo, int | float) else -50.0,
            float(hi) if isinstance(hi, int | float) else 250.0,
            float(env.get("location_mm", 0.0) or 0.0),  # type: ignore[arg-type]
            PENETRATION_SHOWN / penetration,
            force_ref,
        )

    def z(self, x_mm: Mm) -> Mm:
        """View height of a Z position: up is away from the plate, 0 at nominal x_e."""
        # named with its type: numpy's operators on an array are typed Any
        height: Mm = (self.surface_mm - x_mm) * self.z_units_per_mm
        return height


def _section(cfg: dict[str, object], name: str) -> dict[str, object]:
    value = cfg.get(name)
    return value if isinstance(value, dict) else {}


def error_colour(
    force_n: float, desired_n: float, steps: int | None = None
) -> tuple[int, int, int]:
    """Green at zero error, red at 20 % of f_d or more; in ``steps`` levels if given
    (so that sensor noise does not recolour a view that is sent only on change)."""
    if not (math.isfinite(force_n) and math.isfinite(desired_n)) or desired_n <= 0:
        return (128, 128, 128)
    r = min(1.0, abs(force_n - desired_n) / (0.2 * desired_n))
    if steps is not None:
        r = round(r * steps) / steps
    return (int(40 + 200 * r), int(180 - 140 * r), 60)
