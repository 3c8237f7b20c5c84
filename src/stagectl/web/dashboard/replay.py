"""The replay feed: a recording, indexed once, shown through the live dashboard's views.

A cursor in run time replaces "now". The charts show the WINDOW_S before the
cursor, read at full rate from the chunks that hold it; the stage toggles show
what was set at the cursor (the recipe's settings with every accepted
operator action up to then applied); events are marked on the timeline.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import viser

from stagectl.daemon.bridge import GENERATOR_NAMES
from stagectl.recording.index import RunIndex, run_state_name
from stagectl.web.dashboard.frame import (
    CHART_COLUMNS,
    WINDOW_S,
    Frame,
    StageRow,
    decimate,
    surface_location,
    surface_points,
)

SPEEDS = {"0.25×": 0.25, "0.5×": 0.5, "1×": 1.0, "2×": 2.0, "5×": 5.0, "10×": 10.0}
MAX_MARKS = 40
_MARKED_KINDS = {"stage": "S", "fault": "F", "operator": "op"}
#: Marks closer than this share of the timeline are one mark ("S2+3op"), so their
#: labels never run into each other.
MARK_GAP_FRACTION = 0.04
_MARK_ORDER = ("F", "E", "S", "op")


def group_marks(marks: list[tuple[float, str]], span_s: float) -> tuple[tuple[float, str], ...]:
    """Neighbouring marks as one, labelled with what it holds: faults and E-stops first."""
    gap = max(span_s * MARK_GAP_FRACTION, 1e-9)
    groups: list[tuple[float, list[str]]] = []
    for t, label in sorted(marks):
        if groups and t - groups[-1][0] < gap:
            groups[-1][1].append(label)
        else:
            groups.append((t, [label]))
    out = []
    for t, labels in groups:
        counts = Counter(labels)
        ordered = sorted(counts, key=lambda lab: (_MARK_ORDER.index(lab.rstrip("0123456789")), lab))
        out.append(
            (t, "+".join(lab if counts[lab] == 1 else f"{counts[lab]}{lab}" for lab in ordered))
        )
    return tuple(out)


class ReplayFeed:
    live = False

    def __init__(self, index: RunIndex) -> None:
        self.index = index
        self.start_s = index.first_t_s
        # the timeline reaches every event: a run's end (an E-stop) comes after its last tick
        times = [float(e["t_s"]) for e in index.events if isinstance(e.get("t_s"), int | float)]
        self.end_s = max([index.last_t_s, *times])
        self.cursor_s = min(self.end_s, self.start_s + WINDOW_S)
        self.playing = False
        self.speed = 1.0
        self._lock = threading.Lock()
        self._last_wall: float | None = None
        self._stage_defs = _stage_defs(index.config)
        self.slider: viser.GuiSliderHandle[float] | None = None
        self.play: viser.GuiButtonHandle | None = None

    # -- the timeline ------------------------------------------------------------
    def build_gui(self, gui: viser.GuiApi) -> None:
        ix = self.index
        state = "complete" if ix.complete else f"cut ({ix.problem}): showing what was read"
        with gui.add_folder("Replay", order=0.5):
            gui.add_markdown(
                f"`{Path(ix.path).name}` · {self.end_s - self.start_s:.1f} s · "
                f"{ix.ticks:,} ticks · {state}"
            )
            self.slider = gui.add_slider(
                "time (s)",
                min=round(self.start_s, 2),
                max=round(max(self.end_s, self.start_s + 0.01), 2),
                step=0.01,
                initial_value=round(self.cursor_s, 2),
                marks=self._marks(),
            )
            self.play = gui.add_button("Play", icon=None)
            speed = gui.add_dropdown("speed", tuple(SPEEDS), initial_value="1×")

        @self.slider.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:
                self.seek(float(event.target.value))

        @self.play.on_click
        def _(_event: viser.GuiEvent[Any]) -> None:
            self.toggle()

        @speed.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            self.speed = SPEEDS.get(str(event.target.value), 1.0)

    def _marks(self) -> tuple[tuple[float, str], ...]:
        marks: list[tuple[float, str]] = []
        for e in self.index.events:
            tag = _MARKED_KINDS.get(str(e.get("kind")))
            t = e.get("t_s")
            if tag is None or not isinstance(t, int | float):
                continue
            if tag == "S":
                tag = f"S{int(e.get('detail', {}).get('index', 0)) + 1}"
            elif tag == "op" and e.get("name") == "estop":
                tag = "E"
            marks.append((round(float(t), 2), tag))
        grouped = group_marks(marks, self.end_s - self.start_s)
        return grouped[:MAX_MARKS]

    def seek(self, t_s: float) -> None:
        with self._lock:
            self.cursor_s = min(max(t_s, self.start_s), self.end_s)

    def toggle(self) -> None:
        with self._lock:
            if not self.playing and self.cursor_s >= self.end_s:
                self.cursor_s = self.start_s  # play again from the start
            self.playing = not self.playing
            self._last_wall = None
        if self.play is not None:
            self.play.label = "Pause" if self.playing else "Play"

    # -- frames --------------------------------------------------------------------
    def _advance(self) -> float:
        now = time.monotonic()
        with self._lock:
            # Only playback moves the slider: when paused, the slider is the truth, and
            # pushing the cursor back could undo a user's move still on its way here.
            moved = self.playing
            if self.playing:
                if self._last_wall is not None:
                    self.cursor_s += (now - self._last_wall) * self.speed
                if self.cursor_s >= self.end_s:
                    self.cursor_s = self.end_s
                    self.playing = False
                    if self.play is not None:
                        self.play.label = "Play"
            self._last_wall = now
            cursor = self.cursor_s
        if moved and self.slider is not None and abs(self.slider.value - cursor) >= 0.01:
            self.slider.value = round(cursor, 2)  # type: ignore[misc]  # asymmetric property
        return cursor

    def frame(self) -> Frame:
        cursor = self._advance()
        ix = self.index
        w = ix.window(cursor - WINDOW_S, cursor)
        rows = np.stack([w[name] for name in CHART_COLUMNS], axis=1) if w["t_s"].size else None
        latest = {k: float(v[-1]) for k, v in w.items()} if w["t_s"].size else {}
        events = [e for e in ix.events if float(e.get("t_s", 0.0)) <= cursor]
        state = run_state_name(latest.get("run_state"))
        states = [e for e in events if e.get("kind") == "state"]
        if states and cursor >= self.end_s - 1e-6:
            state = str(states[-1]["name"])  # the run's end (DONE, FAULT, ESTOP), not RETRACT
        fault = None
        if state == "FAULT":  # an E-stop is no fault: the banner says E-STOP for it
            faults = [e for e in events if e.get("kind") == "fault"]
            fault = str(faults[-1]["name"]) if faults else "fault"
        stage = int(latest.get("stage_index", 0.0)) if latest else 0
        return Frame(
            state=state,
            fault=fault,
            stage=max(0, min(stage, len(self._stage_defs) - 1)),
            stages=_stages_at(self._stage_defs, events),
            chart=decimate(rows) if rows is not None else {},
            latest=latest,
            loop=_loop_at(ix.stats, cursor, ix.rate_hz),
            health={},
            events=events,
            surface=_surface_until(ix.overview, cursor),
            sample_wall_ms=None,
        )


def _stage_defs(cfg: dict[str, Any]) -> list[StageRow]:
    stages = cfg.get("stages")
    out = []
    for i, s in enumerate(stages if isinstance(stages, list) else []):
        if not isinstance(s, dict):
            continue
        out.append(
            StageRow(
                i,
                str(s.get("name", f"stage {i + 1}")),
                float(s.get("duration_s", 0.0)),
                float(s.get("force_desired_n", 0.0)),
                str(s.get("generator", "fixed")),
                bool(s.get("ilc", False)),
            )
        )
    return out


def _stages_at(defs: list[StageRow], events: list[dict[str, Any]]) -> list[StageRow]:
    """The recipe's stage settings with every accepted operator change applied."""
    rows = [StageRow(**vars(s)) for s in defs]
    for e in events:
        if e.get("kind") != "operator":
            continue
        detail = e.get("detail", {})
        i = detail.get("stage") if isinstance(detail, dict) else None
        if not isinstance(i, int) or not 0 <= i < len(rows):
            continue
        if "ilc" in detail:
            rows[i].ilc = bool(detail["ilc"])
        if detail.get("generator") in GENERATOR_NAMES:
            rows[i].generator = str(detail["generator"])
        if isinstance(detail.get("force_desired_n"), int | float):
            rows[i].force_desired_n = float(detail["force_desired_n"])
    return rows


def _loop_at(stats: list[dict[str, Any]], cursor: float, rate_hz: float) -> dict[str, Any]:
    before = [s for s in stats if float(s.get("t_s", math.inf)) <= cursor]
    out: dict[str, Any] = {"rate_hz_configured": rate_hz}
    if before:
        out.update(before[-1])
    return out


def _surface_until(overview: dict[str, np.ndarray], cursor: float) -> np.ndarray:
    t = overview.get("t_s")
    if t is None or t.size == 0:
        return np.zeros((0, 2))
    keep = t <= cursor
    location = surface_location(
        overview["location_true_mm"][keep],
        overview["location_estimate_mm"][keep],
        overview["in_contact"][keep],
    )
    return surface_points(overview["feed_position_mm"][keep], location)
