"""The dashboard server: viser, one feed, shared displays and per-browser controls.

A refresh thread pulls one frame from the feed at REFRESH_HZ and pushes it to
every browser inside one ``atomic()`` block, so each refresh reaches a
browser as one batch. It runs in the daemon's main process: the control loop
is another process, so nothing here can make it late (MEASURED.md).

Live, every browser watches the same stage, so the charts and panels are built
once and shared. A feed that gives each browser a cursor of its own (replay:
``for_client``) gets each browser its own feed, charts and panels instead.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from typing import Any, Protocol

import viser

from stagectl.web.access import HostPolicy, Throttle
from stagectl.web.dashboard.controls import ALL_FREE_FAILURES, Actions, ClientControls
from stagectl.web.dashboard.displays import Displays, EventList
from stagectl.web.dashboard.drawing import stage_drawing
from stagectl.web.dashboard.frame import Frame
from stagectl.web.dashboard.geometry import StageGeometry
from stagectl.web.dashboard.views import ClientView
from stagectl.web.dashboard.viser_compat import writes_that_may_outlive
from stagectl.web.guard import Guard, GuardError

#: 10 Hz: a 10 s chart window moves in 1 % steps, smooth to the eye. At 20 Hz a
#: GPU-less browser spent 8.8 CPU-seconds in 15 s drawing the dashboard (its
#: renderer) and the daemon's web process 3.2; at 10 Hz 4.8 and 1.9, on a 2-CPU
#: machine where the same CPUs run the control loop and, in tests, everything else.
REFRESH_HZ = 10.0
#: The charts follow every refresh. Text panels re-render as markdown, so they
#: follow at 5 Hz, as fast as anyone reads a number. The stage view follows at
#: ``scene_hz``: each change of the WebGL scene makes viser's client draw for
#: 250 ms (views.py says what that costs without a GPU). At the default 5 Hz
#: both land on the same refreshes, so the others carry chart data only.
PANEL_EVERY = 2
WORK_PANEL_PX = 640
log = logging.getLogger("stagectl.dashboard")
# browsers coming and going are said in the daemon's output (the libraries stay at warnings)
log.setLevel(logging.INFO)


class DashboardError(Exception):
    """The dashboard could not start (its port is taken, say)."""


class Feed(Protocol):
    live: bool

    def frame(self) -> Frame: ...


class BrowserFeed(Feed, Protocol):
    """A feed of one browser's own (replay's cursor), with that browser's controls."""

    def build_gui(self, gui: viser.GuiApi) -> None: ...


class _Browser:
    """One browser's own parts; in replay also its own feed (its cursor) and displays."""

    def __init__(
        self,
        client: viser.ClientHandle,
        controls: ClientControls,
        view: ClientView,
        events: EventList,
        feed: BrowserFeed | None = None,
        displays: Displays | None = None,
    ) -> None:
        self.client = client
        self.controls = controls
        self.view = view
        self.events = events
        self.feed = feed
        self.displays = displays


class Dashboard:
    def __init__(
        self,
        feed: Feed,
        *,
        title: str,
        backend: str,
        config: dict[str, Any],
        host: str,
        port: int,
        actions: Actions | None = None,
        token: str | None = None,
        injections: tuple[str, ...] = (),
        scene_hz: float = 5.0,
        policy: HostPolicy | None = None,
        open_estop: bool = False,
    ) -> None:
        self.feed = feed
        self.title = title
        self.open_estop = open_estop
        self._scene_every = max(1, round(REFRESH_HZ / scene_hz))
        self.backend = backend
        self.actions = actions
        self.token = token
        self.injections = injections
        #: each browser its own cursor (replay), hence its own charts
        self._per_browser = callable(getattr(feed, "for_client", None))
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner; we print our own
            # viser listens where only the guard reaches it; the guard checks each
            # request's Host and Origin (viser has no hook for either) on the real port
            self.server = viser.ViserServer(host="127.0.0.1", port=0, label=title, verbose=False)
        self.policy = policy if policy is not None else HostPolicy.loopback(host)
        try:
            self.guard = Guard(host, port, int(self.server.get_port()), self.policy)
        except GuardError as exc:
            self.server.stop()
            raise DashboardError(str(exc)) from None
        gui = self.server.gui
        gui.configure_theme(show_share_button=False, control_width="large")
        gui.main_panel.dock_right()  # controls, the stage view, the details
        self._lock = threading.Lock()
        self._frame = Frame() if self._per_browser else feed.frame()
        self.displays: Displays | None = None
        if not self._per_browser:
            # What an operator watches, on the left, as wide as the charts need: on a
            # browser without a GPU the canvas between the panels has nothing to show.
            self.work_panel = _work_panel(gui)
            self.displays = Displays(gui, title, feed.live, work=self.work_panel.add_tab("Run"))
        # One stage view per browser: each shows what its renderer can afford.
        self.geometry = StageGeometry.from_config(config)
        self._throttles = (Throttle(), Throttle(ALL_FREE_FAILURES))  # shared by every browser
        self.browsers: dict[int, _Browser] = {}
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dashboard", daemon=True)
        self.refreshes = 0
        self.failures = 0

    @property
    def clients(self) -> dict[int, ClientControls]:
        """Each connected browser's controls, by viser's client id."""
        return {cid: b.controls for cid, b in self.browsers.items()}

    @property
    def views(self) -> dict[int, ClientView]:
        return {cid: b.view for cid, b in self.browsers.items()}

    @property
    def port(self) -> int:
        """Where browsers connect: the guard's port."""
        return self.guard.port

    def start(self) -> None:
        self.guard.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3.0)
        self.guard.stop()
        self.server.stop()

    def _connect(self, client: viser.ClientHandle) -> None:
        client.camera.position = (0.9, -2.6, 1.3)
        client.camera.look_at = (0.2, 0.0, 0.1)
        with self._lock:
            feed: BrowserFeed | None = None
            displays = None
            if self._per_browser:
                feed = self.feed.for_client()  # type: ignore[attr-defined]
                panel = _work_panel(client.gui)
                displays = Displays(client.gui, self.title, False, work=panel.add_tab("Run"))
                feed.build_gui(client.gui)
                frame = feed.frame()
            else:
                frame = self._frame
            view = ClientView(client, self.geometry)
            controls = ClientControls(
                client,
                frame,
                self.actions,
                self.token,
                self.injections,
                throttles=self._throttles,
                on_refused=self._refused,
                open_estop=self.open_estop,
            )
            events = EventList(client.gui, live=self.feed.live)
            if displays is not None:
                displays.update(frame, self.backend)
            controls.update(frame)
            events.update(frame)
            view.update(frame, stage_drawing(frame, self.geometry))
            self.browsers[client.client_id] = _Browser(
                client, controls, view, events, feed, displays
            )
            watching = len(self.browsers)
        log.info("browser %d connected (%d watching)", client.client_id + 1, watching)

    def _refused(self, detail: dict[str, Any]) -> None:
        """A wrong token in a browser: into the journal (where the daemon keeps one)."""
        if self.actions is not None:
            self.actions.log("access", "token_refused", "dashboard", detail)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self.browsers.pop(client.client_id, None)
            watching = len(self.browsers)
        log.info("browser %d left (%d watching)", client.client_id + 1, watching)

    def refresh(self) -> None:
        frame = None if self._per_browser else self.feed.frame()
        with self._lock:
            if frame is not None:
                self._frame = frame
            browsers = list(self.browsers.values())
        with self.server.atomic():
            n = self.refreshes
            panels = n % PANEL_EVERY == 0
            scene = n % self._scene_every == 0
            if self.displays is not None and frame is not None:
                self.displays.update(frame, self.backend, panels=panels)
            # one drawing for every browser of one frame: it has no camera of its own
            shared: str | None = None
            if scene and frame is not None and any(b.view.shows_drawing for b in browsers):
                shared = stage_drawing(frame, self.geometry)
            for b in browsers:
                with writes_that_may_outlive(b.client):  # it may have left since the copy
                    self._refresh_one(b, scene, panels, shared)
        self.server.flush()  # do not wait for viser's 16 ms send window
        self.refreshes += 1

    def _refresh_one(self, b: _Browser, scene: bool, panels: bool, shared: str | None) -> None:
        mine = self._frame if b.feed is None else b.feed.frame()
        if b.displays is not None:
            b.displays.update(mine, self.backend, panels=panels)
        if scene:
            drawing = shared
            if b.feed is not None and b.view.shows_drawing:
                drawing = stage_drawing(mine, self.geometry)
            b.view.update(mine, drawing)
        b.controls.update(mine)
        if panels:
            b.events.update(mine)

    def _run(self) -> None:
        period = 1.0 / REFRESH_HZ
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.refresh()
            except Exception:
                self.failures += 1
                if self.failures in (1, 10, 100):
                    log.exception("dashboard refresh failed (%d so far)", self.failures)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # fell behind (a stall): start afresh, do not burst
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)


def _work_panel(gui: viser.GuiApi) -> Any:
    """The left panel: what an operator watches (the state, the charts, the stages)."""
    panel = gui.add_panel()
    panel.dock_left()
    panel.set_width(WORK_PANEL_PX)
    return panel
