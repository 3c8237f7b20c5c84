"""The stage view without a browser: the SVG drawing and the renderer test.

The drawing is a pure function of a frame; these tests read its numbers back
out of the SVG (the browser tests check that Chromium shows it).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from stagectl.web.dashboard.client_js import WEB
from stagectl.web.dashboard.drawing import ARROW_FULL_PX, stage_drawing
from stagectl.web.dashboard.frame import Frame
from stagectl.web.dashboard.geometry import StageGeometry
from stagectl.web.dashboard.views import PROBE, is_software_renderer, parse_report

# a 300 mm plate at x_e = 0.1 mm; 20 N on 1000 N/mm is 0.02 mm, drawn as 20 px
G = StageGeometry(-50.0, 250.0, 0.1, 0.25 / 0.02, 20.0)
SVG = "{http://www.w3.org/2000/svg}"


def frame(**latest: float) -> Frame:
    row = {
        "position_mm": 0.12,
        "force_n": 20.0,
        "force_desired_n": 20.0,
        "in_contact": 1.0,
        "feed_position_mm": 0.0,
    }
    row.update(latest)
    return Frame(latest=row)


def parse(svg: str) -> ET.Element:
    root = ET.fromstring(svg)  # well-formed XML, or this raises
    assert root.tag == f"{SVG}svg" and root.get("data-stagectl") == "drawing"
    return root


def part(root: ET.Element, name: str) -> ET.Element | None:
    return next((e for e in root.iter() if e.get("data-stagectl") == name), None)


def tip_y(svg: str) -> float:
    tool = part(parse(svg), "tool")
    assert tool is not None
    return float(tool.get("data-tip-y", "nan"))


def test_the_tool_is_drawn_at_its_position_with_z_exaggerated() -> None:
    at_surface = tip_y(stage_drawing(frame(position_mm=0.10), G))
    pressed = tip_y(stage_drawing(frame(position_mm=0.12), G))
    assert pressed - at_surface == pytest.approx(20.0, abs=0.5)  # 20 µm down = 20 px down
    far = tip_y(stage_drawing(frame(position_mm=-5.0, in_contact=0.0), G))
    assert far < at_surface - 50  # far above: drawn at the top of its travel, still in view
    assert far >= 0


def test_the_force_arrow_scales_with_f_over_f_d_and_turns_red_with_the_error() -> None:
    def arrow(force_n: float) -> ET.Element:
        found = part(parse(stage_drawing(frame(force_n=force_n), G)), "force")
        assert found is not None
        return found

    assert float(arrow(20.0).get("data-length-px", "0")) == pytest.approx(ARROW_FULL_PX)
    assert float(arrow(10.0).get("data-length-px", "0")) == pytest.approx(ARROW_FULL_PX / 2)
    assert float(arrow(500.0).get("data-length-px", "0")) == 2 * ARROW_FULL_PX  # capped
    green, red = arrow(20.0).get("data-colour", ""), arrow(30.0).get("data-colour", "")
    assert green != red
    assert int(red[1:3], 16) > int(red[3:5], 16) and int(green[3:5], 16) > int(green[1:3], 16)


def test_the_contact_point_shows_only_in_contact() -> None:
    assert part(parse(stage_drawing(frame(in_contact=1.0), G)), "contact") is not None
    assert part(parse(stage_drawing(frame(in_contact=0.0), G)), "contact") is None


def test_the_plate_moves_under_the_tool_with_the_feed() -> None:
    def plate_left_edge(feed_mm: float) -> float:
        plate = part(parse(stage_drawing(frame(feed_position_mm=feed_mm), G)), "plate")
        assert plate is not None
        top = plate.find(f"{SVG}polygon")
        assert top is not None
        return min(float(p.split(",")[0]) for p in top.get("points", "").split())

    # at feed 0 the plate's left end (−50 mm) is in view; 30 mm of feed moves it left 48 px
    assert plate_left_edge(0.0) - plate_left_edge(30.0) == pytest.approx(48.0, abs=0.5)
    # off the end of the plate: nothing of it is drawn, and the rest still is
    gone = parse(stage_drawing(frame(feed_position_mm=2000.0), G))
    assert part(gone, "plate") is None
    assert part(gone, "tool") is not None


def test_sub_pixel_motion_gives_the_same_text_and_nothing_is_resent() -> None:
    a = stage_drawing(frame(position_mm=0.1200, force_n=20.00), G)
    b = stage_drawing(frame(position_mm=0.1200001, force_n=20.01), G)
    assert a == b
    assert a != stage_drawing(frame(position_mm=0.125), G)


def test_the_felt_surface_is_traced_and_bad_samples_do_not_break_the_drawing() -> None:
    feed = np.linspace(0.0, 60.0, 5000)
    surface = np.stack([feed, 0.1 + 0.002 * np.sin(feed / 5.0)], axis=1)
    f = frame(feed_position_mm=60.0)
    f.surface = surface
    trace = parse(stage_drawing(f, G)).find(f"{SVG}polyline")
    assert trace is not None
    points = trace.get("points", "").split()
    assert 20 < len(points) <= 200  # decimated for the wire
    for bad in (float("nan"), float("inf")):
        root = parse(stage_drawing(frame(position_mm=bad, force_n=bad, feed_position_mm=bad), G))
        assert part(root, "tool") is not None
    assert stage_drawing(Frame(), G) == ""  # before the first sample


@pytest.mark.parametrize(
    ("renderer", "software"),
    [
        ("ANGLE (Google, Vulkan 1.3.0 (SwiftShader Device (Subzero)), SwiftShader driver)", True),
        ("llvmpipe (LLVM 15.0.6, 256 bits)", True),
        ("Microsoft Basic Render Driver", True),
        ("none", True),
        ("", True),
        ("ANGLE (NVIDIA, NVIDIA GeForce RTX 3060 Direct3D11 vs_5_0 ps_5_0)", False),
        ("Mesa Intel(R) UHD Graphics 620 (KBL GT2)", False),
        ("Apple M2", False),
    ],
)
def test_software_renderers_are_told_from_gpus(renderer: str, software: bool) -> None:
    assert is_software_renderer(renderer) is software


def test_the_renderer_probe_ships_with_its_uuid_slot() -> None:
    source = (WEB / PROBE).read_text()
    assert "__STAGECTL_REPORT_UUID__" in source
    assert re.search(r"GuiUpdateMessage", source)


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("ANGLE (SwiftShader)\t568", ("ANGLE (SwiftShader)", 568)),
        ("NVIDIA", ("NVIDIA", 0)),  # an older probe: no width
        ("x\tNaN", ("x", 0)),
        ("x\t-5", ("x", 0)),
        ("x\t1e9", ("x", 0)),
        ("x\t99999999", ("x", 0)),
        ("r" * 1000, ("r" * 200, 0)),
    ],
)
def test_the_probes_answer_is_read_warily(value: str, expected: tuple[str, int]) -> None:
    assert parse_report(value) == expected


def test_the_plant_s_truth_stands_beside_what_the_controller_reads() -> None:
    """The sensor's reading beside the contact force at the tip; a real stage, which
    has no truth to give (NaN), shows a dash, not a number."""
    from stagectl.web.dashboard.displays import estimator_panel

    sim = Frame(
        latest={"force_n": 19.5, "force_true_n": 20.134, "stiffness_true_n_per_mm": 12625.0}
    )
    rows = {line.split("|")[1].strip(): line for line in estimator_panel(sim).splitlines()}
    assert rows["f (N)"].replace(" ", "") == "|f(N)|19.50|20.13|"
    assert "12625.0" in rows["k̂_e (N/mm)"]
    drift = Frame(latest={"force_n": 19.5, "force_zero_drift_n": 0.4321})
    rows = {line.split("|")[1].strip(): line for line in estimator_panel(drift).splitlines()}
    assert rows["sensor zero drift (N)"].replace(" ", "") == "|sensorzerodrift(N)|0.432|—|"
    real = Frame(latest={"force_n": 19.5, "force_true_n": float("nan")})
    assert estimator_panel(real).splitlines()[2].replace(" ", "") == "|f(N)|19.50|—|"


def test_a_force_of_almost_nothing_reads_zero_not_minus_zero() -> None:
    label = part(parse(stage_drawing(frame(force_n=-0.04, in_contact=0.0), G)), "force")
    assert label is not None
    text = label.find(f"{SVG}text")
    assert text is not None and text.text == "f = 0.0 N"
