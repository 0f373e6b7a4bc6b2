"""The browser hand: a draggable gizmo that is this site's device when none is attached.

A mouse gives position only, so the gizmo sets the HIP through
``runtime.set_browser_hand(position)`` and the force the site renders (which a mouse
cannot push back with) is drawn as an arrow by the scene instead. While nobody drags it,
the gizmo rides on this site's avatar, so grabbing it never makes the hand jump; once
grabbed it holds the hand where it was left until released (``release``), which hands
the HIP back to the device.

Under a planar session the z handle is disabled: the box moves in the x–y plane only.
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
    """The gizmo at ``/browser_hand`` and its link to ``set_hand``."""

    def __init__(self, scene: viser.SceneApi, set_hand: Callable[[Any], None], *,
                 start_m: Sequence[float], planar: bool) -> None:
        self._set_hand = set_hand
        self._lock = threading.Lock()
        self.engaged = False
        self.drags = 0
        lim = (-WORKSPACE_M, WORKSPACE_M)
        self.gizmo = scene.add_transform_controls(
            "/browser_hand", scale=0.05, line_width=3.0, disable_rotations=True,
            active_axes=(True, True, not planar), depth_test=False,
            translation_limits=(lim, lim, lim), position=tuple(start_m))
        self.gizmo.on_update(self._on_update)

    def _on_update(self, event: viser.TransformControlsEvent) -> None:
        pos = _finite3(event.target.position)
        if pos is None:
            return
        with self._lock:
            if getattr(event, "phase", "update") == "start":
                self.drags += 1
            self.engaged = True
            self._set_hand(pos)

    def follow(self, hip_pos: Sequence[float]) -> None:
        """Keep the gizmo on the avatar while it is not the site's hand."""
        if not self.engaged:
            self.gizmo.position = tuple(hip_pos)

    def release(self) -> None:
        """Give the HIP back to the device (or the simulated user)."""
        with self._lock:
            self.engaged = False
            self._set_hand(None)
