"""``SiteViewer``: one site's browser viewer (viser), fed from the loop's snapshots.

The haptic loop owns time (like MuJoCo's passive viewer, the viewer never drives the
physics clock): a thread of this class reads ``runtime.latest_snapshot()`` — a
non-blocking read of what the loop process last published — at :data:`UPDATE_HZ`, at
least the 32 frames/s of the thesis's graphics (Ch 7.1.4), and moves the scene. It never
calls into the loop, so a slow browser or many of them cost the loop nothing but CPU
(``bench/bench_viewer.py`` measures that). viser serves its bundled client on its own
port; nothing is fetched from the Internet and no share URL is ever requested.
"""

from __future__ import annotations

import collections
import contextlib
import io
import threading
import time
from typing import Any

import viser

from .access import ViewerAccess
from .browser_hand import BrowserHand
from .direct_writes import DirectWrites
from .gui import ControlPanel
from .scene import SceneView
from .protocols import LinkStatusSource, ViewerRuntime
from .session_changes import SessionChanges

__all__ = ["SiteViewer", "UPDATE_HZ"]

UPDATE_HZ = 50.0          # scene updates per second (>= 30 required, the thesis ran 32 fps)
PLOT_HZ = 10.0            # uPlot data pushes per second
LINKS_HZ = 2.0            # link table and session refresh
RATE_WINDOW_S = 2.0       # window of the achieved-rate estimate


def _quiet() -> contextlib.AbstractContextManager:
    return contextlib.redirect_stdout(io.StringIO())


class SiteViewer:
    """The viser server of one site: scene, control panel and browser hand."""

    def __init__(self, runtime: ViewerRuntime, *, host: str = "127.0.0.1", port: int,
                 session_control: Any = None, links: LinkStatusSource | None = None,
                 update_hz: float = UPDATE_HZ,
                 token: str | None = None, key: str | None = None,
                 allowed_origins: tuple[str, ...] = (), direct_writes: bool = True,
                 allowed_hosts: frozenset[str] = frozenset()) -> None:
        """``links``: the link table's source (the peer bridge), if the site has peers;
        ``token``: the session token that unlocks a browser tab's controls (so does
        ``key``, default derived from the token: :func:`~cohaptic.viewer.access.viewer_key`);
        ``allowed_origins``: web origins besides the viewer's own page whose websockets
        are served (e.g. a reverse proxy's); ``direct_writes``: False sends the per-frame
        updates through viser's public setters (the benchmark's "before")."""
        if not 1.0 <= update_hz <= 240.0:
            raise ValueError(f"update_hz must be in [1, 240], got {update_hz!r}")
        self.runtime = runtime
        self.host = host
        self.port = int(port)
        self.update_hz = float(update_hz)
        self._session_control = session_control
        self.links = links
        self.access = ViewerAccess(token, key=key, allowed_origins=allowed_origins,
                                   allowed_hosts=allowed_hosts)
        self.server: viser.ViserServer | None = None
        self.scene: SceneView | None = None
        self.panel: ControlPanel | None = None
        self.hand: BrowserHand | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._stamps: collections.deque[float] = collections.deque()
        self.updates = 0
        self.errors = 0
        self.last_error = ""
        self._session_fp = ""
        self.writes = DirectWrites(direct=direct_writes)
        self.plot_pushes = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, thread: bool = True) -> None:
        """Bind the port, build the scene and GUI, start the update thread (``thread=False``:
        no thread; the caller draws with :meth:`frame`, as the benchmark and tests do)."""
        if self.server is not None:
            return
        rt = self.runtime
        session = rt.session
        with _quiet():   # viser prints a banner; the site prints its own viewer line
            self.server = server = viser.ViserServer(host=self.host, port=self.port,
                                                     label=f"cohaptic · site {rt.site_id}",
                                                     verbose=False)
        self.port = server.get_port()
        server.initial_camera.position = (0.13, 0.17, 0.12)
        server.initial_camera.look_at = (0.0, -0.025, -0.01)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        server.scene.set_up_direction("+z")
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.access.guard_origins(server)
        self.scene = SceneView(server.scene, session, rt.site_id, writes=self.writes)
        snap = rt.latest_snapshot()
        start = snap.hip_pos if snap is not None else session.box.initial_position_m
        access = self.access
        self.hand = BrowserHand(
            rt.set_browser_hand, start_m=start, planar=session.planar,
            allowed=access.is_unlocked,
            on_refused=lambda cid: access.refuse("viewer:locked", f"client {cid}: hand drag"))
        changes = SessionChanges(rt, self._session_control)
        self.panel = panel = ControlPanel(server, rt, changes, status=self._link_status,
                                          on_show_predicted=self.scene.set_show_predicted,
                                          on_release_hand=self.hand.release, access=access,
                                          on_unlock=self.hand.attach, writes=self.writes)
        hand = self.hand
        server.on_client_connect(panel.add_client)

        def gone(client: viser.ClientHandle) -> None:
            panel.remove_client(client.client_id)
            hand.detach(client.client_id)

        server.on_client_disconnect(gone)
        self._session_fp = session.fingerprint()
        self._stop.clear()
        if not thread:
            return
        self._thread = threading.Thread(target=self._run, name=f"viewer-site{rt.site_id}",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the update thread and the viser server (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.server is not None:
            with _quiet():
                self.server.stop()
            self.server = None

    @property
    def url(self) -> str:
        """The viewer's page."""
        return f"http://{self.host}:{self.port}/"

    @property
    def key(self) -> str:
        """This viewer's key (unlocks a tab like the session token; see ``access``)."""
        return self.access.key

    # ------------------------------------------------------------------ helpers
    def _link_status(self) -> list[dict[str, Any]]:
        return [] if self.links is None else list(self.links.peers_status())

    def stats(self) -> dict[str, Any]:
        """Achieved scene update rate over the last :data:`RATE_WINDOW_S`, counters."""
        now = time.monotonic()
        stamps = list(self._stamps)
        recent = [t for t in stamps if now - t <= RATE_WINDOW_S]
        rate = 0.0
        if len(recent) >= 2:
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if recent[-1] > recent[0] else 0.0
        clients = len(self.server.get_clients()) if self.server is not None else 0
        w = self.writes
        return {"update_hz": rate, "target_hz": self.update_hz, "updates": self.updates,
                "clients": clients, "errors": self.errors, "last_error": self.last_error,
                "port": self.port, "access": self.access.stats(),
                "plot_pushes": self.plot_pushes,
                "writes": {"direct": w.direct, "positions_sent": w.sent,
                           "positions_held": w.held}}

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        period = 1.0 / self.update_hz
        next_t = time.monotonic()
        next_plot = next_links = next_t
        last_tick = -1
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                last_tick = self.frame(last_tick)
                if now >= next_plot:
                    next_plot = now + 1.0 / PLOT_HZ
                    self.push_plots()
                if now >= next_links:
                    next_links = now + 1.0 / LINKS_HZ
                    self.panel.refresh_links()
                    self._sync_session()
            except Exception as exc:   # never let one bad frame kill the viewer
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:        # fell behind (a busy machine): do not burst
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def push_plots(self) -> bool:
        """Push the plot window, only while some browser is connected to see it (viser
        does not tell which folders a page has open); one that connects later gets the
        next push, 1 / ``PLOT_HZ`` later. True if pushed."""
        if not self.server.get_clients():
            return False
        self.panel.refresh_plots()
        self.plot_pushes += 1
        return True

    def frame(self, last_tick: int) -> int:
        """Draw the newest snapshot if it is newer than ``last_tick`` (and a browser is
        connected; the plot window records it either way). Returns its tick."""
        snap = self.runtime.latest_snapshot()
        if snap is None or snap.tick == last_tick:
            return last_tick
        self.panel.record(snap)
        if self.server.get_clients():
            with self.server.atomic():
                self.scene.update(snap)
                self.hand.follow(snap.hip_pos)
            self.updates += 1
            now = time.monotonic()
            self._stamps.append(now)
            while self._stamps and now - self._stamps[0] > RATE_WINDOW_S:
                self._stamps.popleft()
        return snap.tick

    def _sync_session(self) -> None:
        session = self.runtime.session
        fp = session.fingerprint()
        if fp != self._session_fp:
            self._session_fp = fp
            self.panel.sync_session(session)
            self.scene.set_show_predicted(session.uses_prediction)
