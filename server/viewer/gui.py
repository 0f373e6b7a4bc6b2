"""The viewer's control panel: scheme and gains, links, live plots, recording, cameras.

**Session**: the scheme and this site's gain sliders (Ch 3.3, eq 5.6), one set per
browser tab, locked until that tab is unlocked (:mod:`~cohaptic.viewer.client_controls`);
a change takes the same validated path as ``PUT /api/session/…`` and a refusal (with its
spectral radius) is shown here. **Links**: per peer RTT, jitter, loss, rate and the
horizon in use, from the link status source (the peer bridge) when there is one, else
what the snapshot knows. **Plots**: the live Fig 7.4/7.5. **Recording** and **cameras**.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

import numpy as np
import viser
import viser.uplot as uplot

from ..engine.session import SCHEMES, Session
from ..engine.environment import SiteSnapshot
from .access import ViewerAccess
from .client_controls import ClientControls
from .direct_writes import DirectWrites
from .history import SnapshotHistory
from .palette import site_css
from .protocols import ViewerRuntime
from .session_changes import GAIN_FIELDS, LOCAL_FIELDS, SessionChanges
from ..engine.vec import Vec3

__all__ = ["ControlPanel", "links_markdown", "camera_pose"]

log = logging.getLogger("cohaptic.viewer")

PLOT_HEIGHT_PX = 170


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    if value is None or (isinstance(value, float) and value != value):
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    try:
        return f"{float(value):{spec}}{unit}"
    except (TypeError, ValueError):
        return str(value)


def links_markdown(status: list[dict[str, Any]], snap: SiteSnapshot | None) -> str:
    """The link table: the bridge's ``peers_status()`` rows, or the snapshot's view."""
    if status:
        rows = ["| site | up | RTT | jitter | loss | rx | horizon |",
                "|---|---|---|---|---|---|---|"]
        for s in status:
            rows.append("| {} | {} | {} | {} | {} | {} | {} |".format(
                s.get("site", "?"), _fmt(bool(s.get("connected")), ""),
                _fmt(s.get("rtt_ms"), ".1f", " ms"), _fmt(s.get("jitter_ms"), ".2f", " ms"),
                _fmt(100.0 * s["loss"] if s.get("loss") is not None else None, ".1f", " %"),
                _fmt(s.get("rx_hz"), ".0f", " Hz"), _fmt(s.get("horizon_ms"), ".0f", " ms")))
        return "\n".join(rows)
    if snap is None or not snap.peers:
        return "_no peers yet_"
    rows = ["| site | weight | age | extrap. | horizon |", "|---|---|---|---|---|"]
    for p in snap.peers:
        rows.append("| {} | {} | {} | {} | {} |".format(
            p.site_id, _fmt(p.weight, ".2f"),
            _fmt(p.age_s * 1e3 if p.age_s >= 0 else None, ".0f", " ms"),
            _fmt(p.extrapolating, ""), _fmt(p.prediction_horizon_s * 1e3, ".0f", " ms")))
    return "\n".join(rows)


def camera_pose(preset: str, snap: SiteSnapshot | None) -> tuple[Vec3, Vec3]:
    """(camera position, look-at point) for ``top``, ``side`` or ``user``.

    ``user`` stands behind this site's hand, looking at the box along the hand-to-box
    direction (the way this user pushes).
    """
    box = snap.box_pos if snap is not None else (0.0, 0.0, 0.0)
    if preset == "top":
        return (box[0], box[1] - 1e-3, box[2] + 0.32), box
    if preset == "side":
        return (box[0] + 0.32, box[1], box[2] + 0.04), box
    if preset == "user":
        hip = snap.hip_pos if snap is not None else (0.0, -0.05, 0.0)
        dx, dy = hip[0] - box[0], hip[1] - box[1]
        norm = (dx * dx + dy * dy) ** 0.5 or 1.0
        back = 0.22
        return (box[0] + dx / norm * back, box[1] + dy / norm * back, box[2] + 0.09), box
    raise ValueError(f"unknown camera preset {preset!r}; choose top, side or user")


class ControlPanel:
    """The viewer's panel: shared read-outs (session, links, plots, cameras) for every
    browser, and one :class:`~cohaptic.viewer.client_controls.ClientControls` per
    connected client for everything that changes the session, locked until unlocked."""

    def __init__(self, server: viser.ViserServer, runtime: ViewerRuntime, changes: SessionChanges,
                 *, status: Callable[[], list[dict[str, Any]]],
                 on_show_predicted: Callable[[bool], None],
                 on_release_hand: Callable[[], None], access: ViewerAccess | None = None,
                 on_unlock: Callable[[viser.ClientHandle], None] | None = None,
                 history_samples: int = 300, writes: DirectWrites | None = None) -> None:
        """``writes``: how the plot data reaches viser (default: direct writes, checked
        against the installed viser)."""
        self.server = server
        self.writes = writes if writes is not None else DirectWrites()
        self.gui = server.gui
        self.runtime = runtime
        self.changes = changes
        self.status = status
        self.access = access if access is not None else ViewerAccess(None)
        self.site_id = runtime.site_id
        session: Session = runtime.session
        self.peer_ids = tuple(session.peers(self.site_id))
        self.schemes = SCHEMES
        self.slider_labels = self._slider_labels()
        self.history = SnapshotHistory(self.peer_ids, history_samples)
        self._latest: SiteSnapshot | None = None
        self._recording_path: str | None = None
        self.recording_default = (f"out/recording-site{self.site_id}-"
                                  f"{time.strftime('%Y%m%d-%H%M%S')}.csv")
        self._on_release_hand = on_release_hand
        self._on_unlock = on_unlock or (lambda client: None)
        self.clients: dict[int, ClientControls] = {}
        self._clients_lock = threading.Lock()
        self._build_session(session, on_show_predicted)
        self._build_links()
        self._build_plots()
        self._build_recording()
        self._build_camera()

    # ------------------------------------------------------------------ clients
    def add_client(self, client: viser.ClientHandle) -> ClientControls | None:
        """Build ``client``'s own (locked) controls into the shared folders (None if it
        went away meanwhile: its handles are removed under our feet)."""
        if self.access.is_blocked(client.client_id):
            return None                   # closed for its Origin
        with self._clients_lock:          # a folder is one ``with`` context at a time
            try:
                controls = ClientControls(client, self, self.access, on_unlock=self._on_unlock,
                                          on_release_hand=self._on_release_hand)
            except RuntimeError as exc:   # "... on a removed handle": the client left
                level = logging.INFO if "removed" in str(exc) or "closed" in str(exc) \
                    else logging.WARNING
                log.log(level, "viewer: no controls for client %d (%s)", client.client_id, exc)
                return None
            self.clients[client.client_id] = controls
        return controls

    def remove_client(self, client_id: int) -> None:
        """Forget a browser tab that went away."""
        with self._clients_lock:
            self.clients.pop(client_id, None)
        self.access.lock(client_id)

    def _client_controls(self) -> list[ClientControls]:
        with self._clients_lock:
            return list(self.clients.values())

    # ------------------------------------------------------------------ session
    def _slider_labels(self) -> dict[tuple[int, str], str]:
        me = self.site_id
        labels = {(me, fld): label.format(i=me) for fld, (label, _) in LOCAL_FIELDS.items()}
        for j in self.peer_ids:
            for fld, (label, _) in GAIN_FIELDS.items():
                labels[(j, fld)] = label.format(i=me, j=j)
        return labels

    def _build_session(self, session: Session, on_show_predicted: Callable[[bool], None]) -> None:
        g = self.gui
        self.session_folder = g.add_folder("Session", order=0.0)
        with self.session_folder:
            self.session_md = g.add_markdown(self._session_text(session), order=1.0)
            self.order_after_session_md = 2.0          # the clients' scheme and gains
            self.show_predicted = g.add_checkbox("Show transmitted copy",
                                                 initial_value=session.uses_prediction, order=4.0)
            self.show_predicted.on_update(lambda e: self._on_show_predicted(e, on_show_predicted))
            self.refusal = g.add_markdown("", order=5.0)

    def _on_show_predicted(self, event: viser.GuiEvent, show: Callable[[bool], None]) -> None:
        """Shared by every tab, so a locked tab may not flip it for the others either."""
        value = bool(event.target.value)
        if event.client_id is not None and not self.access.is_unlocked(event.client_id):
            self.access.refuse("viewer:locked", f"client {event.client_id}: transmitted copy")
            self.show_predicted.value = not value      # back (calls us with no client)
            return
        show(value)

    def _session_text(self, s: Session) -> str:
        sites = ", ".join(c.label + (" (here)" if c.site_id == self.site_id else "")
                          for c in s.sites)
        return (f"**{s.name}** · scheme **{s.scheme}**  \n"
                f"sites: {sites}  \nfingerprint `{s.fingerprint()}`")

    def _show(self, ok: bool, message: str, client: viser.ClientHandle | None) -> None:
        """The outcome under the sliders (for everyone) and as a toast (for who asked)."""
        self.refusal.content = ("" if ok else "**Refused:** ") + message
        if client is not None:
            client.add_notification("Session" if ok else "Refused", message,
                                    color="green" if ok else "red", auto_close_seconds=6.0)

    def choose_scheme(self, scheme: str, client: viser.ClientHandle | None = None) -> bool:
        """Ask for ``scheme`` through the validated path; the panel shows the outcome.
        Callers from the GUI have checked the client's lock (``ClientControls``)."""
        ok, message = self.changes.set_scheme(scheme)
        self._show(ok, message, client)
        self.sync_session(self.runtime.session)
        return ok

    def apply_gains(self, values: dict[tuple[int, str], float], *, force: bool = False,
                    client: viser.ClientHandle | None = None) -> bool:
        """Send slider values ``{(peer, field): value}`` through the validated path (the
        "Apply gains" button of an unlocked client)."""
        ok, message = self.changes.set_gains(values, force=force)
        self._show(ok, message, client)
        if ok:
            self.sync_session(self.runtime.session)
        return ok

    def sync_session(self, session: Session) -> None:
        """Show ``session`` (after a change here, at a peer, or through the API)."""
        self.session_md.content = self._session_text(session)
        for controls in self._client_controls():
            try:
                controls.sync(session)
            except RuntimeError:          # that client left while we drew it
                self.remove_client(controls.client_id)

    # ------------------------------------------------------------------ links
    def _build_links(self) -> None:
        with self.gui.add_folder("Links", order=2.0):
            self.links_md = self.gui.add_markdown("_waiting for the loop_")

    def refresh_links(self) -> None:
        """Redraw the link table from the status source."""
        try:
            status = self.status()
        except Exception as exc:   # the bridge is another engineer's thread: report, don't die
            status = []
            self.links_md.content = f"_link status unavailable: {exc}_"
            return
        self.links_md.content = links_markdown(status, self._latest)

    # ------------------------------------------------------------------ plots
    def _series(self, labels_colours: list[tuple[str, str]]) -> tuple[uplot.Series, ...]:
        return (uplot.Series(label="t (s)"),) + tuple(
            uplot.Series(label=lab, stroke=col, width=2) for lab, col in labels_colours)

    def _build_plots(self) -> None:
        g, me = self.gui, self.site_id
        empty = np.zeros(0)
        scales = {"x": uplot.Scale(time=False, auto=True)}
        with g.add_folder("Plots", order=3.0):
            pos = [(f"copy {me} (local)", site_css(me))] + [
                (f"copy {j} (received)", site_css(j)) for j in self.peer_ids]
            self.plot_pos = g.add_uplot((empty,) * (1 + len(pos)), self._series(pos),
                                        title="copy position y (mm)", scales=scales,
                                        height=PLOT_HEIGHT_PX)
            gap = [(f"|copy {me} − copy {j}|", site_css(j)) for j in self.peer_ids]
            self.plot_gap = g.add_uplot((empty,) * (1 + max(1, len(gap))),
                                        self._series(gap or [("none", "#888888")]),
                                        title="copy discrepancy (mm)", scales=scales,
                                        height=PLOT_HEIGHT_PX)
            frc = [("user force y", site_css(me)), ("|user force|", "#555555")]
            self.plot_force = g.add_uplot((empty,) * 3, self._series(frc),
                                          title=f"force rendered to user {me} (N)",
                                          scales=scales, height=PLOT_HEIGHT_PX)
        for plot in (self.plot_pos, self.plot_gap, self.plot_force):
            self.writes.adopt(plot, "data")

    def record(self, snap: SiteSnapshot) -> None:
        """Add one snapshot to the plot window (cheap; call at the scene rate)."""
        self._latest = snap
        self.history.append(snap)

    def refresh_plots(self) -> None:
        """Push the recent history to the plots (fresh float64 arrays, as the writes
        want)."""
        h = self.history
        if h.count < 2:
            return
        t = h.times_s()
        put = self.writes.plot_data
        with self.server.atomic():          # one wake-up of viser's sender, not three
            put(self.plot_pos, (t, h.box_y_m() * 1e3, *(h.peer_y_m() * 1e3)))
            gaps = h.discrepancy_m() * 1e3
            put(self.plot_gap, (t, *gaps) if len(gaps) else (t, np.zeros_like(t)))
            put(self.plot_force, (t, h.user_force_y_n(), h.user_force_norm_n()))

    # ------------------------------------------------------------------ recording
    def _build_recording(self) -> None:
        self.recording_folder = self.gui.add_folder("Recording", expand_by_default=False,
                                                    order=3.5)
        with self.recording_folder:
            self.rec_md = self.gui.add_markdown("", order=1.0)

    def recording_label(self) -> str:
        """The recording button's label for its state."""
        return "Start recording" if self._recording_path is None else "Stop recording"

    def toggle_recording(self, path: str) -> None:
        """Start a recording to ``path``, or stop the one running (an unlocked client's
        button); the outcome is shown to everyone."""
        try:
            if self._recording_path is None:
                path = path.strip()
                self.runtime.recording_start(path)
                self._recording_path = path
                self.rec_md.content = f"recording to `{path}`"
            else:
                result = self.runtime.recording_stop()
                self.rec_md.content = f"saved `{self._recording_path}`: " + ", ".join(
                    f"{k} = {v}" for k, v in (result or {}).items())
                self._recording_path = None
        except Exception as exc:    # a bad path or a full disk: tell the user
            self.rec_md.content = f"**recording failed:** {exc}"
        self.sync_session(self.runtime.session)

    # ------------------------------------------------------------------ camera
    def _build_camera(self) -> None:
        g = self.gui
        self.view_folder = g.add_folder("View", order=5.0)
        with self.view_folder:
            buttons = g.add_button_group("Camera", ("top", "side", "user"), order=-5.0)
            buttons.on_click(self._on_camera)

    def _on_camera(self, event: viser.GuiEvent) -> None:
        client = event.client
        if client is None:
            return
        position, look_at = camera_pose(event.target.value, self._latest)
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = position
            client.camera.look_at = look_at
