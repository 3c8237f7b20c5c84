"""The WebGL view (viser's 3D scene): the plate moving in X, the tool in Z, the
contact, the force. World X is fixed to the tool; the plate frame moves by
−feed. Z is up, the tool presses down; Z is exaggerated (geometry.py).

viser's client draws the scene continuously for 250 ms after every change. A
browser without a GPU does that in software, so such browsers are shown the
drawing (drawing.py) instead unless their operator asks for this view.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from stagectl.web.dashboard.frame import Frame
from stagectl.web.dashboard.geometry import X_UNITS_PER_MM, StageGeometry, error_colour

TOOL_LENGTH = 0.6
TOOL_TRAVEL_SHOWN = 1.5  # units above the surface; further away the tool is drawn here
ARROW_FULL = 0.5  # arrow length at f = f_d
ARROW_OFFSET = 0.09  # beside the tool, so the tool does not hide it
SKY, GROUND, SKY_INTENSITY = (255, 255, 255), (110, 110, 120), 2.4  # the box's faces told apart
VISIBLE = 0.004  # scene units: about a pixel in the default view; smaller moves are not sent


class StageScene:
    def __init__(self, scene: viser.SceneApi, geometry: StageGeometry) -> None:
        self.g = geometry
        g = geometry
        scene.set_up_direction("+z")
        # Lit by a sky above and viser's lights, without viser's environment map
        # and shadows: in software the map's first frame took Chromium 8 CPU-s and
        # 5 s before the view showed at all (0.5 s without), and on a GPU a
        # schematic of a box and a cylinder gains nothing from either.
        scene.configure_environment_map(hdri=None)
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        scene.add_light_hemisphere(
            "/sky", sky_color=SKY, ground_color=GROUND, intensity=SKY_INTENSITY, position=(0, 0, 1)
        )
        length = (g.plate_max_mm - g.plate_min_mm) * X_UNITS_PER_MM
        centre = (g.plate_max_mm + g.plate_min_mm) / 2 * X_UNITS_PER_MM
        self.plate = scene.add_frame("/plate", show_axes=False)
        scene.add_box(
            "/plate/body",
            color=(170, 175, 185),
            dimensions=(length, 0.6, 0.2),
            position=(centre, 0.0, -0.1),
        )
        self.surface = scene.add_line_segments(
            "/plate/surface", np.zeros((1, 2, 3)), (20, 90, 200), thickness=0.01, visible=False
        )
        self.tool = scene.add_cylinder(
            "/tool",
            radius=0.04,
            height=TOOL_LENGTH,
            color=(60, 60, 70),
            position=(0.0, 0.0, TOOL_LENGTH / 2),
        )
        self.contact = scene.add_icosphere(
            "/contact", radius=0.06, color=(255, 200, 0), visible=False
        )
        self.arrow = scene.add_arrows(
            "/force",
            np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]]),
            (0, 180, 0),
            shaft_radius=0.012,
            head_radius=0.03,
            head_length=0.06,
        )
        # The label names the arrow; the numbers are in the panels. A label that
        # changed with f would make every refresh a redraw.
        self.label = scene.add_label("/force_label", "force", position=(0.08, 0.0, 0.4))
        note = scene.add_label(
            "/scale_note",
            f"Z ×{g.z_units_per_mm / X_UNITS_PER_MM:,.0f} against X",
            position=(centre, -0.4, -0.25),
        )
        self._surface_points = -1
        self._nodes = [self.plate, self.tool, self.arrow, self.label, note]
        self._sent: dict[str, tuple[float, ...]] = {}

    def set_visible(self, visible: bool) -> None:
        """Show or hide the whole view (hidden, it costs the browser nothing)."""
        for node in self._nodes:
            node.visible = visible
        if not visible:
            self.contact.visible = False
            self.surface.visible = False
        else:
            self.surface.visible = self._surface_points >= 2
        self._sent.clear()  # shown again: send everything afresh

    def _changed(self, key: str, value: tuple[float, ...], tolerance: float) -> bool:
        """Whether ``value`` moved visibly since it was last sent (each send redraws)."""
        last = self._sent.get(key)
        if last is not None and all(
            abs(a - b) <= tolerance for a, b in zip(value, last, strict=True)
        ):
            return False
        self._sent[key] = value
        return True

    def update(self, frame: Frame) -> None:
        latest = frame.latest
        if not latest:
            return
        g = self.g
        x = latest.get("position_mm", math.nan)
        feed = latest.get("feed_position_mm", 0.0)
        force = latest.get("force_n", math.nan)
        desired = latest.get("force_desired_n", math.nan)
        if math.isfinite(feed) and self._changed("plate", (-feed * X_UNITS_PER_MM,), VISIBLE):
            self.plate.position = (-feed * X_UNITS_PER_MM, 0.0, 0.0)
        tip = min(g.z(x) if math.isfinite(x) else TOOL_TRAVEL_SHOWN, TOOL_TRAVEL_SHOWN)
        if self._changed("tip", (tip,), VISIBLE):
            self.tool.position = (0.0, 0.0, tip + TOOL_LENGTH / 2)
            self.contact.position = (0.0, 0.0, tip)
            self.label.position = (ARROW_OFFSET + 0.05, 0.0, tip + 0.3)
        in_contact = latest.get("in_contact", 0.0) > 0.5
        if self._changed("contact", (float(in_contact),), 0.0):
            self.contact.visible = in_contact
        ref = desired if math.isfinite(desired) and desired > 0 else g.force_ref_n
        length = ARROW_FULL * min(2.0, max(0.0, force / ref)) if math.isfinite(force) else 0.0
        colour = error_colour(force, desired)
        moved = self._changed("arrow", (tip, length), VISIBLE)
        recoloured = self._changed("colour", colour, 8.0)
        if moved or recoloured:
            self.arrow.visible = length > VISIBLE
            if length > VISIBLE:
                self.arrow.points = np.array(
                    [[[ARROW_OFFSET, 0.0, tip + length], [ARROW_OFFSET, 0.0, tip]]],
                    dtype=np.float32,
                )
                self.arrow.colors = np.array([colour], dtype=np.uint8)
        pts = frame.surface
        if pts.shape[0] >= 2 and pts.shape[0] != self._surface_points:
            self._surface_points = pts.shape[0]
            u = pts[:, 0] * X_UNITS_PER_MM
            z = -(pts[:, 1] - g.surface_mm) * g.z_units_per_mm
            xyz = np.stack([u, np.zeros_like(u), z], axis=1)
            self.surface.points = np.stack([xyz[:-1], xyz[1:]], axis=1).astype(np.float32)
            self.surface.visible = True
