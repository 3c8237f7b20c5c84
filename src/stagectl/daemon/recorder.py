"""The recorder: telemetry ring → one MCAP per run, in the daemon's main process.

It polls the rings every ``poll_s``, writes every row of a run (rows carry the
run's id and an active flag, so the file holds exactly the run), turns the
numeric events into named ones, computes loop statistics at 10 Hz from the
rows' lateness column, and flushes at least every ``flush_interval_s`` of wall
time so that a kill -9 loses no more than that (plus one poll).

Beside the runs, every event of the daemon's life (operator actions between
runs, faults, a Reset after the last run) goes into one JSON Lines journal,
``<UTC>-<recipe>.events.jsonl``, as it happens: an action after the last run
is in no run's file, and must still be in a record.

If the control process ends while a run is open (it was killed, or it
crashed), that run's file gets a ``control_lost`` fault and an ``end`` event
saying so: the recording never passes for a run that simply was that short.

Any OSError while writing (disk full, folder gone, file too large) is a
recording fault: the callback tells the control process, which retracts, and
the error is kept for the status and the exit message.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from multiprocessing.connection import Connection
from pathlib import Path
from typing import IO, Any

import numpy as np

from stagectl import __version__
from stagectl.config.schema import RunConfig
from stagectl.config.secrets import public_config
from stagectl.daemon.events import Fault, event_from_row
from stagectl.daemon.messages import DriverNote
from stagectl.daemon.names import describe_event
from stagectl.daemon.telemetry import ROW, Ring
from stagectl.recording.schema import (
    HEALTH_TOPIC,
    STATE_NAMES,
    STATS_TOPIC,
    health_schema,
    stats_schema,
)
from stagectl.recording.writer import RunWriter, TimeOrigin

STATS_PERIOD_NS = 100_000_000  # 10 Hz
HEALTH_EVERY = 5  # backend health with every 5th statistics message: 2 Hz
LATENESS_BINS_US = (10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000)
STATS_SCHEMA = stats_schema(LATENESS_BINS_US)


def _stamp() -> str:
    """UTC to the millisecond, as file names carry it: 20261215T150102.123Z."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")[:-4] + "Z"


def lateness_stats(lateness_ns: np.ndarray) -> dict[str, Any]:
    """p50/p99/max in µs and a histogram (counts per bin, last bin open-ended)."""
    if lateness_ns.size == 0:
        return {"ticks": 0}
    us = lateness_ns / 1e3
    hist = np.histogram(us, bins=(-np.inf, *LATENESS_BINS_US, np.inf))[0]
    return {
        "ticks": int(us.size),
        "lateness_p50_us": float(np.percentile(us, 50)),
        "lateness_p99_us": float(np.percentile(us, 99)),
        "lateness_max_us": float(np.max(us)),
        "histogram_bins_us": list(LATENESS_BINS_US),
        "histogram": hist.tolist(),
    }


class Recorder(threading.Thread):
    def __init__(
        self,
        cfg: RunConfig,
        ring: Ring,
        events: Ring,
        runs_dir: Path,
        on_error: Callable[[str], None],
        *,
        poll_s: float = 0.05,
        health: Callable[[], dict[str, float]] | None = None,
        notes: Connection | None = None,
    ) -> None:
        super().__init__(name="recorder", daemon=True)
        self.cfg = cfg
        self.ring = ring
        self.events = events
        self.runs_dir = runs_dir
        self.on_error = on_error
        self.poll_s = poll_s
        self.health = health  # the backend's counters, so a fault's circumstances are logged
        self._stats_written = 0
        self._last_stats = (0, 0.0)
        self.notes_in = notes  # DriverNote from the control process: why a driver failed
        self.notes: list[str] = []
        self._pending_notes: list[DriverNote] = []
        self._outside: queue.SimpleQueue[tuple[int, str, str, str, dict[str, Any]]] = (
            queue.SimpleQueue()
        )  # events for the journal that do not come through the event ring
        self.flush_s = cfg.daemon.flush_interval_s
        self._config = public_config(cfg)
        self._stop_event = threading.Event()
        self._row_seen = 0
        self._event_seen = 0
        self._pending_events: list[tuple[float, ...]] = []
        self._writer: RunWriter | None = None
        self._run_id = 0
        self._run_start_ns = 0.0
        self._last_flush = time.monotonic()
        self._stats_rows: list[np.ndarray] = []
        self._stats_end_ns: float | None = None  # where the statistics window open ends
        self.paths: list[Path] = []
        self.error: str | None = None
        self.lost_rows = 0
        self.journal_path = runs_dir / f"{_stamp()}-{cfg.run.name}.events.jsonl"
        self._journal: IO[str] | None = None
        self._started_ns = time.monotonic_ns()

    @property
    def current(self) -> Path | None:
        return None if self._writer is None else self._writer.path

    def stop(self) -> None:
        self._stop_event.set()

    @property
    def rows_seen(self) -> int:
        """How many rows of the ring it has read (written or passed over)."""
        return self._row_seen

    @property
    def ended(self) -> bool:
        """Asked to stop, or its thread has run and ended: it reads no more rows."""
        return self._stop_event.is_set() or (self.ident is not None and not self.is_alive())

    def run(self) -> None:
        while True:
            stopping = self._stop_event.is_set()
            self.poll()
            if stopping:
                self._control_lost()
                self._close()
                if self._journal is not None:
                    with contextlib.suppress(OSError):
                        self._journal.close()
                return
            self._stop_event.wait(self.poll_s)

    def _control_lost(self) -> None:
        """The recorder stops with a run still open: its control process ended mid-run."""
        if self._writer is None or self.error is not None:
            return
        fault = Fault.CONTROL_LOST.label
        why = "the control process ended without ending the run (killed or crashed)"
        t_ns = time.monotonic_ns()
        t_s = (t_ns - self._run_start_ns) / 1e9
        try:
            for kind, name, detail in (
                ("fault", fault, {"message": why}),
                ("run", "end", {"fault": fault, "reason": why}),
            ):
                self._writer.write_event(t_ns, kind, name, source="daemon", detail=detail, t_s=t_s)
                self._journal_line(t_ns, kind, name, "daemon", detail)
        except OSError as exc:
            self._fail(exc)

    # -- one poll ------------------------------------------------------------
    def poll(self) -> None:
        # Rows first, then events: the loop pushes a tick's events before its row,
        # so every event up to the newest row read is in the event read that follows.
        self._read_notes()  # before the events: a note is sent before its tick's events
        block = self.ring.read(self._row_seen)
        self._row_seen = block.first + block.rows.shape[0]
        self.lost_rows += block.lost
        ev = self.events.read(self._event_seen)
        self._event_seen = ev.first + ev.rows.shape[0]
        self._pending_events.extend(tuple(r) for r in ev.rows)
        if self.error is None:
            try:
                self._journal_events(ev.rows)
                while not self._outside.empty():
                    self._journal_line(*self._outside.get_nowait())
                if self._journal is not None:
                    self._journal.flush()  # as it happens: a kill -9 loses at most a poll
                self._consume(block.rows)
                if self._stop_event.is_set():
                    # The last poll: what is left goes to a run still open. After the rows,
                    # which close a run that ended in them: a recorder a busy machine held
                    # off for the run's last polls wrote the operator's later E-stop into it.
                    self._write_events(upto_ns=float("inf"))
                if self._writer is not None and time.monotonic() - self._last_flush >= self.flush_s:
                    self._writer.flush()
                    self._last_flush = time.monotonic()
            except OSError as exc:
                self._fail(exc)

    def journal(
        self,
        kind: str,
        name: str,
        source: str,
        detail: dict[str, Any],
        time_ns: int | None = None,
    ) -> None:
        """An event that does not come through the event ring (the web layer's access
        log, the driver's notes), for the journal; from any thread."""
        when = time.monotonic_ns() if time_ns is None else int(time_ns)
        self._outside.put((when, kind, name, source, detail))

    def _journal_events(self, rows: np.ndarray) -> None:
        for row in rows:
            event = event_from_row(row)
            w = describe_event(event, self.cfg)
            self._journal_line(event.time_ns, w.kind, w.name, w.source, w.detail)

    def _journal_line(
        self, time_ns: int, kind: str, name: str, source: str, detail: dict[str, Any]
    ) -> None:
        if self._journal is None:
            self.runs_dir.mkdir(parents=True, exist_ok=True)
            self._journal = open(self.journal_path, "a", encoding="utf-8")  # noqa: SIM115
        line = {
            "utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "daemon_t_s": round((time_ns - self._started_ns) / 1e9, 6),
            "kind": kind,
            "name": name,
            "source": source,
            "detail": detail,
        }
        self._journal.write(json.dumps(line, default=str) + "\n")

    def _read_notes(self) -> None:
        if self.notes_in is None:
            return
        with contextlib.suppress(EOFError, OSError):
            while self.notes_in.poll(0):
                note = self.notes_in.recv()
                if not isinstance(note, DriverNote):
                    continue  # nothing else is sent on this pipe
                self._pending_notes.append(note)
                detail = {"message": note.text}
                self.journal("note", "driver_error", "daemon", detail, note.time_ns)
                if len(self.notes) < 100:
                    self.notes.append(note.text)

    def _fail(self, exc: OSError) -> None:
        where = self._writer.path if self._writer is not None else self.runs_dir
        self.error = f"recording failed at {where}: {exc.strerror or exc}"
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(OSError):
                writer.close()
        self.on_error(self.error)

    def _consume(self, rows: np.ndarray) -> None:
        if rows.shape[0] == 0:
            return
        active = rows[:, ROW["run_active"]] > 0.5
        run_ids = rows[:, ROW["run_id"]]
        # split where the run changes, so each piece goes to one file or none
        change = np.nonzero((np.diff(active.astype(int)) != 0) | (np.diff(run_ids) != 0))[0] + 1
        for piece in np.split(np.arange(rows.shape[0]), change):
            part = rows[piece]
            if active[piece[0]]:
                run_id = int(run_ids[piece[0]])
                if self._writer is None or run_id != self._run_id:
                    self._close()
                    self._open(run_id)
                self._write(part)
            else:
                self._write_events(upto_ns=float(part[0, ROW["time_ns"]]))  # the run's end event
                self._close()

    def _open(self, run_id: int) -> None:
        path = self.runs_dir / f"{_stamp()}-{self.cfg.run.name}.mcap"
        # log times in epoch ns, from one offset taken now: the rows carry CLOCK_MONOTONIC
        self._writer = RunWriter(
            path, self._config, origin=TimeOrigin.monotonic_now(), flush_every_s=1e9
        )
        self._writer.write_metadata("daemon", {"run_id": str(run_id), "version": __version__})
        self._run_id = run_id
        self._run_start_ns = 0.0
        self.paths.append(path)
        self._journal_line(time.monotonic_ns(), "recording", "open", "daemon", {"file": path.name})
        self._last_flush = time.monotonic()
        self._stats_rows = []
        self._stats_end_ns = None

    def _write(self, part: np.ndarray) -> None:
        assert self._writer is not None
        times = part[:, ROW["time_ns"]].astype(np.int64)
        if self._run_start_ns == 0.0:
            self._run_start_ns = float(times[0])
        self._writer.write_states(part[:, : len(STATE_NAMES)], times)
        self._write_events(upto_ns=float(times[-1]))
        self._stats(part)

    def _write_events(self, upto_ns: float) -> None:
        """Write buffered events up to ``upto_ns`` into the open file; keep later ones.

        Events from between runs (an operator changing a stage while IDLE) wait
        for the next run's file, so every operator action lands in a recording.
        """
        if self._writer is None:
            return
        keep: list[tuple[float, ...]] = []
        for row in self._pending_events:
            if row[0] <= upto_ns:
                event = event_from_row(row)
                w = describe_event(event, self.cfg)
                t_s = (event.time_ns - self._run_start_ns) / 1e9
                self._writer.write_event(
                    event.time_ns, w.kind, w.name, source=w.source, detail=w.detail, t_s=t_s
                )
            else:
                keep.append(row)
        self._pending_events = keep
        later: list[DriverNote] = []
        for note in self._pending_notes:
            if note.time_ns <= upto_ns:
                t_s = (note.time_ns - self._run_start_ns) / 1e9
                detail = {"message": note.text}
                self._writer.write_event(
                    note.time_ns, "note", "driver_error", source="daemon", detail=detail, t_s=t_s
                )
            else:
                later.append(note)
        self._pending_notes = later

    def _stats(self, part: np.ndarray) -> None:
        """A statistics message per STATS_PERIOD_NS of the loop's own clock, cut from the
        rows however many this turn brought: a recorder that a busy machine let run
        seldom writes the same windows as an idle one (it wrote one per turn before,
        170 ms apart on a loaded machine instead of 100)."""
        self._stats_rows.append(part)
        rows = np.concatenate(self._stats_rows) if len(self._stats_rows) > 1 else part
        times = rows[:, ROW["time_ns"]]
        if self._stats_end_ns is None:  # windows on a grid from the run's first tick
            self._stats_end_ns = float(times[0]) + STATS_PERIOD_NS
        start = 0
        while True:  # a window is written once a row past its end has come
            end = int(np.searchsorted(times, self._stats_end_ns, side="left"))
            if end >= rows.shape[0]:
                break
            if end > start:  # a window the loop stalled through has no rows to tell of
                self._stats_window(rows[start:end])
            start = end
            self._stats_end_ns += STATS_PERIOD_NS
        self._stats_rows = [rows[start:]]

    def _stats_window(self, rows: np.ndarray) -> None:
        assert self._writer is not None
        t_first = float(rows[0, ROW["time_ns"]])
        t_last = float(rows[-1, ROW["time_ns"]])
        body = lateness_stats(rows[:, ROW["lateness_ns"]])
        span_s = (t_last - t_first) / 1e9
        body.update(
            {
                "t_s": float(rows[-1, ROW["t_s"]]),
                "rate_hz": (rows.shape[0] - 1) / span_s if span_s > 0 else 0.0,
                "overruns": int(rows[-1, ROW["overruns"]]),
                "overrun_streak_max": int(np.max(rows[:, ROW["overrun_streak"]])),
                "lost_rows": self.lost_rows,
            }
        )
        if self.cfg.daemon.record_lateness:
            body["lateness_us"] = np.round(rows[:, ROW["lateness_ns"]] / 1e3, 2).tolist()
        self._writer.write_json(STATS_TOPIC, int(t_last), body, schema=STATS_SCHEMA)
        self._stats_written += 1
        self._last_stats = (int(t_last), float(body["t_s"]))
        if self._stats_written % HEALTH_EVERY == 0:
            self._write_health()

    def _write_health(self) -> None:
        values = self.health() if self.health is not None else {}
        if values and self._writer is not None:
            time_ns, t_s = self._last_stats
            body = {"t_s": t_s, **values}
            # the keys are the backend's own (its HEALTH_FIELDS): the schema names them
            schema = health_schema(tuple(values))
            self._writer.write_json(HEALTH_TOPIC, time_ns, body, schema=schema)

    def _close(self) -> None:
        if self._writer is not None:
            with contextlib.suppress(OSError):
                self._write_health()  # the counters as the run ended: after any fault
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
            detail = {"file": writer.path.name}
            self._journal_line(time.monotonic_ns(), "recording", "close", "daemon", detail)
        except OSError as exc:
            self._fail(exc)
