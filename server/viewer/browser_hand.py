"""The browser hand: a draggable gizmo that is this site's device when none is attached.

A mouse gives position only, so the gizmo sets the HIP through
``runtime.set_browser_hand(position)`` and the force the site renders (which a mouse
cannot push back with) is drawn as an arrow by the scene instead. While nobody drags it,
the gizmo rides on this site's avatar, so grabbing it never makes the hand jump; once
grabbed it holds the hand where it was left until released (``release``), which hands
the HIP back to the device.

Only an unlocked browser tab gets a gizmo (a client-scoped scene node, added when the
tab is unlocked): a locked tab has nothing to drag, and a drag event from a client that
is not unlocked is refused and counted. Under a planar session the z handle is disabled:
the box moves in the x–y plane only.
"""

from __future__ import annotations

import math
import threading
from typing import Any, Callable, Sequence

import viser

__all__ = ["BrowserHand", "WORKSPACE_M"]

WORKSPACE_M = 0.2     # the gizmo stays within ±20 cm of the origin on each axis


def _finite3(pos: Sequence[float]) -> tuple[float, float, float] | None:
    try:
        x, y, z = (float(c) for c in pos)
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(c) for c in (x, y, z)):
        return None
    return (x, y, z)


class BrowserHand:
    """The gizmos at ``/browser_hand`` (one per unlocked client) and their link to
    ``set_hand``; ``allowed(client_id)`` is the viewer's lock."""

    def __init__(self, set_hand: Callable[[Any], None], *, start_m: Sequence[float],
                 planar: bool, allowed: Callable[[int | None], bool],
                 on_refused: Callable[[int | None], None] = lambda client_id: None) -> None:
        self._set_hand = set_hand
        self._allowed = allowed
        self._on_refused = on_refused
        self._planar = planar
        self._lock = threading.Lock()
        self._position = tuple(float(c) for c in start_m)
        self.gizmos: dict[int, viser.TransformControlsHandle] = {}
        self.engaged = False
        self.drags = 0
        self.refused = 0

    def attach(self, client: viser.ClientHandle) -> None:
        """Give ``client`` (just unlocked) its gizmo at the hand."""
        lim = (-WORKSPACE_M, WORKSPACE_M)
        gizmo = client.scene.add_transform_controls(
            "/browser_hand", scale=0.05, line_width=3.0, disable_rotations=True,
            active_axes=(True, True, not self._planar), depth_test=False,
            translation_limits=(lim, lim, lim), position=self._position)
        gizmo.on_update(self._on_update)
        with self._lock:
            old = self.gizmos.pop(client.client_id, None)
            self.gizmos[client.client_id] = gizmo
        if old is not None:
            old.remove()

    def detach(self, client_id: int) -> None:
        """Forget a client's gizmo (it went away; its scene nodes went with it)."""
        with self._lock:
            self.gizmos.pop(client_id, None)

    def _on_update(self, event: viser.TransformControlsEvent) -> None:
        if event.client_id is None:
            return                           # this server moved it (follow)
        if not self._allowed(event.client_id):
            self.refused += 1
            self._on_refused(event.client_id)
            return
        pos = _finite3(event.target.position)
        if pos is None:
            return
        with self._lock:
            if getattr(event, "phase", "update") == "start":
                self.drags += 1
            self.engaged = True
            self._position = pos
            self._set_hand(pos)
            others = [g for cid, g in self.gizmos.items() if cid != event.client_id]
        for g in others:                     # the other unlocked tabs see the hand move
            g.position = pos

    def follow(self, hip_pos: Sequence[float]) -> None:
        """Keep the gizmos on the avatar while the browser is not the site's hand."""
        if self.engaged:
            return
        self._position = tuple(float(c) for c in hip_pos)
        with self._lock:
            gizmos = list(self.gizmos.values())
        for g in gizmos:
            g.position = self._position

    def release(self) -> None:
        """Give the HIP back to the device (or the simulated user)."""
        with self._lock:
            self.engaged = False
            self._set_hand(None)
