"""The controls one browser tab gets: locked until that tab is unlocked.

Everything in the viewer that changes the session or the hand lives here, one set per
connected client (viser's client-scoped GUI): the scheme selector, the gain sliders with
"Allow unstable (force)" and "Apply gains", recording start/stop with its file name,
"Release browser hand", and (through :class:`~cohaptic.viewer.browser_hand.BrowserHand`)
the hand gizmo. Per client, because a lock is per client: one tab unlocked with the token
must not open the controls of another. Each control is drawn disabled with a hint saying
how to unlock, and every event is checked against
:class:`~cohaptic.viewer.access.ViewerAccess` here, on the server: a refused event is
counted, the control is put back to the session's value and the tab is told why.
"""

from __future__ import annotations

import threading
from typing import Any, Callable, Protocol

import viser

from .access import UNLOCK_HINT, ViewerAccess
from .protocols import ViewerRuntime
from .session_changes import SessionChanges

__all__ = ["ClientControls", "SharedPanel", "LOCKED_TEXT", "UNLOCKED_TEXT"]


class SharedPanel(Protocol):
    """What a client's controls need of the shared panel (:class:`~.gui.ControlPanel`):
    its folders to place controls in, and the validated paths that change the session."""

    runtime: ViewerRuntime
    changes: SessionChanges
    schemes: Any
    slider_labels: dict[tuple[int, str], str]
    recording_default: str
    order_after_session_md: float
    session_folder: Any
    recording_folder: Any
    view_folder: Any

    def choose_scheme(self, scheme: str, client: viser.ClientHandle | None = None) -> bool: ...

    def apply_gains(self, values: dict[tuple[int, str], float], *, force: bool = False,
                    client: viser.ClientHandle | None = None) -> bool: ...

    def recording_label(self) -> str: ...

    def toggle_recording(self, path: str) -> None: ...

# every lockable control is created locked, so no client ever sees it enabled before it
# has unlocked (the add and a later disable would be two messages)
LOCKED: dict[str, Any] = {"disabled": True, "hint": UNLOCK_HINT}

LOCKED_TEXT = ("**Read-only** until unlocked: changing the scheme, the gains or the recording, "
               "or dragging the hand, needs the **session token** (the first line of the "
               "site's `--token-file`, or the token `cohaptic site` printed) or this "
               "**viewer's key** (printed next to the viewer URL). Enter it here and press "
               "**Unlock**.")
UNLOCKED_TEXT = ("**Unlocked** for this browser tab: the controls below change the session, "
                 "and the gizmo at your avatar is your hand.")


class ClientControls:
    """One client's lockable controls, placed into the shared panel's folders."""

    def __init__(self, client: viser.ClientHandle, panel: SharedPanel,
                 access: ViewerAccess, *, on_unlock: Callable[[viser.ClientHandle], None],
                 on_release_hand: Callable[[], None]) -> None:
        self.client = client
        self.client_id = client.client_id
        self.panel = panel
        self.access = access
        self._on_unlock = on_unlock
        self._on_release_hand = on_release_hand
        # set while this thread assigns values itself (viser calls the callbacks of a
        # server-side assignment synchronously, in the assigning thread; client events
        # run on a thread pool, so the flag must be per thread)
        self._local = threading.local()
        g = client.gui
        changes, session = panel.changes, panel.runtime.session
        with g.add_folder("Access", order=-10.0):
            self.lock_md = g.add_markdown(LOCKED_TEXT)
            self.secret = g.add_text("Token or key", initial_value="")
            self.unlock_button = g.add_button("Unlock", icon=viser.Icon.LOCK_OPEN)
            self.unlock_button.on_click(lambda e: self._unlock(e))
        with panel.session_folder:
            self.scheme = g.add_dropdown("Scheme", panel.schemes, initial_value=session.scheme,
                                         order=panel.order_after_session_md, **LOCKED)
            self.scheme.on_update(self._on_scheme)
            self.sliders: dict[tuple[int, str], viser.GuiSliderHandle] = {}
            with g.add_folder("Gains", expand_by_default=False,
                              order=panel.order_after_session_md + 0.5):
                for key, label in panel.slider_labels.items():
                    value = changes.value(session, *key)
                    top = max(10.0, 3.0 * value)
                    h = g.add_slider(label, min=0.0, max=float(round(top)),
                                     step=0.1 if top <= 100 else 1.0, initial_value=float(value),
                                     **LOCKED)
                    h.on_update(self._on_slider)
                    self.sliders[key] = h
                self.force_gains = g.add_checkbox("Allow unstable (force)", initial_value=False,
                                                  **LOCKED)
                self.force_gains.on_update(self._on_force)
                self.apply_button = g.add_button("Apply gains", **LOCKED)
                self.apply_button.on_click(self._on_apply)
        with panel.recording_folder:
            self.rec_path = g.add_text("File", initial_value=panel.recording_default, order=-2.0,
                                       **LOCKED)
            self.rec_path.on_update(self._on_rec_path)
            self.rec_button = g.add_button(panel.recording_label(), order=-1.0, **LOCKED)
            self.rec_button.on_click(self._on_record)
        with panel.view_folder:
            self.release_button = g.add_button("Release browser hand", **LOCKED)
            self.release_button.on_click(self._on_release)
        self.lockable: list[Any] = [self.scheme, *self.sliders.values(), self.force_gains,
                                    self.apply_button, self.rec_path, self.rec_button,
                                    self.release_button]
        self._set_locked(True)

    @property
    def _syncing(self) -> bool:
        return getattr(self._local, "syncing", False)

    # ------------------------------------------------------------------ the lock
    @property
    def unlocked(self) -> bool:
        return self.access.is_unlocked(self.client_id)

    def _set_locked(self, locked: bool) -> None:
        for h in self.lockable:
            h.disabled = locked
            h.hint = UNLOCK_HINT if locked else None
        self.lock_md.content = LOCKED_TEXT if locked else UNLOCKED_TEXT
        self.secret.visible = locked
        self.unlock_button.visible = locked

    def _unlock(self, event: viser.GuiEvent) -> None:
        offered = self.secret.value
        self.secret.value = ""
        if event.client_id != self.client_id:
            return
        if not self.access.unlock(self.client_id, offered):
            self.client.add_notification("Locked", "That is neither the session token nor "
                                         "this viewer's key.", color="red",
                                         auto_close_seconds=6.0)
            return
        self._set_locked(False)
        self._on_unlock(self.client)
        self.client.add_notification("Unlocked", "This tab may now change the session.",
                                     color="green", auto_close_seconds=4.0)

    def allowed(self, event: viser.GuiEvent, what: str) -> bool:
        """True if ``event`` comes from this unlocked client; else refuse it visibly
        (an event without a client is this server's own assignment: not a request)."""
        if event.client_id is None:
            return False
        if event.client_id == self.client_id and self.unlocked:
            return True
        self.access.refuse("viewer:locked", f"client {event.client_id}: {what} while locked")
        self.sync(self.panel.runtime.session)
        self._set_locked(True)               # a raw client may have sent disabled=False
        self.client.add_notification("Locked", UNLOCK_HINT, color="yellow",
                                     auto_close_seconds=6.0)
        return False

    # ------------------------------------------------------------------ events
    def _on_scheme(self, event: viser.GuiEvent) -> None:
        if self._syncing or not self.allowed(event, f"scheme → {self.scheme.value}"):
            return
        self.panel.choose_scheme(self.scheme.value, self.client)

    def _on_slider(self, event: viser.GuiEvent) -> None:
        if not self._syncing and event.client_id is not None \
                and not self.allowed(event, "gain slider moved"):
            return                                       # allowed: the value goes in with Apply

    def _on_force(self, event: viser.GuiEvent) -> None:
        if not self._syncing and event.client_id is not None \
                and not self.allowed(event, "force ticked"):
            self.force_gains.value = False

    def _on_apply(self, event: viser.GuiEvent) -> None:
        if not self.allowed(event, "apply gains"):
            return
        values = {key: float(h.value) for key, h in self.sliders.items()}
        self.panel.apply_gains(values, force=bool(self.force_gains.value), client=self.client)

    def _on_rec_path(self, event: viser.GuiEvent) -> None:
        if not self._syncing and event.client_id is not None \
                and not self.allowed(event, "recording file changed"):
            self.rec_path.value = self.panel.recording_default

    def _on_record(self, event: viser.GuiEvent) -> None:
        if self.allowed(event, "recording start/stop"):
            self.panel.toggle_recording(self.rec_path.value)

    def _on_release(self, event: viser.GuiEvent) -> None:
        if self.allowed(event, "release hand"):
            self._on_release_hand()

    # ------------------------------------------------------------------ reads
    def sync(self, session: Any) -> None:
        """Show ``session``'s scheme and gains (after a change anywhere)."""
        self._local.syncing = True
        try:
            if self.scheme.value != session.scheme:
                self.scheme.value = session.scheme
            for (peer, fld), h in self.sliders.items():
                v = self.panel.changes.value(session, peer, fld)
                if v > h.max:
                    h.max = float(round(3.0 * v))
                if h.value != v:
                    h.value = float(v)
            label = self.panel.recording_label()
            if self.rec_button.label != label:
                self.rec_button.label = label
        finally:
            self._local.syncing = False
