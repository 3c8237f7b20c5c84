"""One browser's view of the stage: viser's WebGL scene, the drawing, or neither.

viser's client redraws its WebGL scene for 250 ms after every change. With a
GPU that is nothing; without one (a VM, a lab PC without drivers, this CI
machine) Chromium draws it in software, about half a CPU-second per change,
and three such browsers starve each other and the daemon's web server
(benchmarks/dashboard_latency.py). So each browser is asked which WebGL renderer it has
(web/renderer-probe.js) and starts in the view it can afford: the WebGL scene
on a GPU, the SVG drawing (drawing.py) in software. Its user may choose either,
or neither, at any time; viewers too, since a view changes nothing on the
stage.

A browser that never answers (the probe script missing from an installed
package, or a viser client that has changed) stays on the drawing: the
cheap view is the safe default, the rich one an upgrade.

Where the browser has no GPU, the canvas between the docked panels has nothing
to show; the probe says how wide it is, and when it is wide enough the drawing
moves into a panel of this browser's own that fills it (``_widen``).
"""

from __future__ import annotations

import re
from typing import Any, Final

import viser

from stagectl.web.dashboard.client_js import run_js, script
from stagectl.web.dashboard.displays import ORDER_CHARTS, ChangedOnly
from stagectl.web.dashboard.drawing import HEIGHT_PX, WIDTH_PX
from stagectl.web.dashboard.frame import Frame
from stagectl.web.dashboard.geometry import StageGeometry
from stagectl.web.dashboard.scene import StageScene
from stagectl.web.dashboard.viser_compat import TESTPOINTS, wire_id

VIEW_3D: Final = "3D (WebGL)"
VIEW_DRAWING: Final = "drawing"
VIEW_OFF: Final = "off"
VIEW_CHOICES: Final = (VIEW_3D, VIEW_DRAWING, VIEW_OFF)
ORDER_VIEW = ORDER_CHARTS - 0.5  # the drawing sits above the charts

#: Renderers that mean "no GPU": Chromium's SwiftShader, Mesa's llvmpipe and
#: softpipe, Windows' Basic Render Driver; and a browser without WebGL at all.
_SOFTWARE = re.compile(r"swiftshader|llvmpipe|softpipe|software|basic render|^none$|^$", re.I)
PROBE = "renderer-probe.js"  # in web/; missing, every browser starts on the drawing
SOFTWARE_NOTICE = "software-notice.js"  # closes viser's notice: the page says it itself
CHART_GUARD = "chart-guard.js"  # puts a chart's lost time window back on its data
_UUID_SLOT = "__STAGECTL_REPORT_UUID__"
#: Narrower than this, the drawing stays in the side panel: a strip helps nobody.
WIDE_DRAWING_MIN_PX = 320
_MARGIN_PX = 12  # between the floating panel and the docked ones
_PANEL_CHROME_PX = 64  # the panel's title bar and the drawing's caption
#: A software renderer draws the WebGL canvas at half resolution: a quarter of
#: the pixels, about a third of the CPU when its user chooses the 3D view, and
#: less for the idle canvas viser redraws every second behind the drawing.
#: This is viser's own "Device Pixel Ratio" setting (its settings menu shows and
#: changes it), reached through the store viser's client exposes for its tests.
SOFTWARE_DPR = 0.5
_SET_DPR_JS = (
    f"const t = {TESTPOINTS};"
    " if (t && t.devSettings && t.devSettings.set) t.devSettings.set({fixedDpr: %s});"
)


def is_software_renderer(renderer: str) -> bool:
    return bool(_SOFTWARE.search(renderer.strip()))


def parse_report(value: str) -> tuple[str, int]:
    """The probe's answer, ``renderer<TAB>canvas width``: the renderer's name (at most
    200 characters) and the width in CSS pixels, 0 where it is missing or not a
    plausible number (the answer comes from a browser: anything may arrive)."""
    renderer, _, width = value[:300].partition("\t")
    try:
        px = int(width)
    except ValueError:
        px = 0
    return renderer[:200], px if 0 <= px <= 20_000 else 0


class ClientView:
    """The stage view of one browser, and the choice of which one it shows."""

    def __init__(self, client: viser.ClientHandle, geometry: StageGeometry) -> None:
        self._client = client
        gui = client.gui
        self.scene = StageScene(client.scene, geometry)
        self.drawing = gui.add_html("", order=ORDER_VIEW)
        self.choice = gui.add_dropdown(
            "stage view",
            VIEW_CHOICES,
            initial_value=VIEW_DRAWING,
            hint="3D needs a GPU: in software it costs this browser a CPU",
            order=ORDER_VIEW + 0.01,
        )
        self.note = gui.add_markdown("WebGL renderer: not reported yet", order=ORDER_VIEW + 0.02)
        # The probe writes the renderer's name here; it is never shown.
        self._report = gui.add_text("webgl renderer", "", visible=False)
        self.chosen_by_user = False
        self._wide: Any = None  # the panel the drawing moved to, where it did
        self._set = ChangedOnly()
        self.mode = ""
        self._show(VIEW_DRAWING)
        self.choice.on_update(self._on_choice)
        self._report.on_update(self._on_report)
        source = script(PROBE)
        if source is not None:
            run_js(client, source.replace(_UUID_SLOT, wire_id(self._report)))
        for name in (SOFTWARE_NOTICE, CHART_GUARD):
            source = script(name)
            if source is not None:
                run_js(client, source)

    @property
    def shows_drawing(self) -> bool:
        return self.mode == VIEW_DRAWING

    def _on_choice(self, event: viser.GuiEvent[Any]) -> None:
        if event.client is not None:
            self.chosen_by_user = True
        self._show(str(event.target.value))

    def _on_report(self, event: viser.GuiEvent[Any]) -> None:
        if event.client is None:
            return
        renderer, canvas_px = parse_report(str(event.target.value))
        software = is_software_renderer(renderer)
        kind = "software, no GPU" if software else "GPU"
        shown = renderer if len(renderer) <= 60 else renderer[:57] + "…"
        self.note.content = f"WebGL renderer: `{shown or 'none'}` ({kind})"
        if software:
            run_js(self._client, _SET_DPR_JS % SOFTWARE_DPR)
            self._widen(canvas_px)
        if not self.chosen_by_user and not software:
            self.choice.value = VIEW_3D  # type: ignore[misc]  # viser: asymmetric property; fires _on_choice

    def _widen(self, canvas_px: int) -> None:
        """Move the drawing into a panel of this browser's own over the empty canvas.

        The panel floats at the canvas's top left, as wide as the canvas was when
        the browser connected (a panel's size is a command in viser, not a layout
        rule: a user who resizes the window may drag the panel's edge). Docked, it
        would share the work panel's region and take its width from it.
        """
        width = canvas_px - 2 * _MARGIN_PX
        if self._wide is not None or width < WIDE_DRAWING_MIN_PX:
            return
        gui = self._client.gui
        self._wide = gui.add_panel()
        with self._wide.add_tab("Stage"):
            wide = gui.add_html("")
        height = width * HEIGHT_PX / WIDTH_PX + _PANEL_CHROME_PX
        self._wide.float(x=_MARGIN_PX, y=_MARGIN_PX, width=width, height=height)
        self.drawing.visible = False
        self.drawing.content = ""  # one drawing on the page: the side panel's is gone
        self.drawing = wide
        self.mode = ""
        self._show(self.choice.value)

    def _show(self, mode: str) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self.scene.set_visible(mode == VIEW_3D)
        self.drawing.visible = mode == VIEW_DRAWING
        if self._wide is not None:
            self._wide.visible = mode == VIEW_DRAWING  # the canvas is the scene's again
        self._set.forget()  # shown again: send the drawing afresh

    def update(self, frame: Frame, drawing: str | None) -> None:
        """At the view's cadence: the scene if shown, else the drawing if given."""
        if self.mode == VIEW_3D:
            self.scene.update(frame)
        elif self.mode == VIEW_DRAWING and drawing is not None:
            self._set(self.drawing, "content", drawing)
