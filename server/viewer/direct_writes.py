"""The viewer's per-frame writes, straight into viser's state.

viser's public setters cast, compare and copy every value for any caller; ours are already
typed and we know when they changed, so :class:`DirectWrites` updates the handle's
server-side state and queues the very message the setter would, through viser's own queue
(coalescing, the late-joiner buffer and atomic batches work unchanged). These are viser
internals, checked once at start (:func:`internals_problem`, :meth:`DirectWrites.adopt`):
if anything differs, every write goes through the public setter and the log says so once.
A node that moved less than :data:`DEADBAND_M` is not sent again. Cost: docs/viewer.md.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import Any, Sequence

import numpy as np

__all__ = ["DirectWrites", "DEADBAND_M", "internals_problem"]

log = logging.getLogger("cohaptic.viewer")

DEADBAND_M = 10e-6        # 10 µm: far below a pixel at any camera distance the viewer offers
_DEADBAND_SQ = DEADBAND_M * DEADBAND_M

# the wire fields each message must have for the writes below to build it like viser does
_MESSAGE_FIELDS = {
    "SetPositionMessage": ("name", "position", "owner"),
    "SceneNodeUpdateMessage": ("name", "updates", "owner"),
    "GuiUpdateMessage": ("uuid", "updates"),
}


@functools.cache
def internals_problem() -> str | None:
    """What in the installed viser differs from what the direct writes rely on (None: all
    as expected). Computed once per process."""
    try:
        from viser import _messages
        from viser._scene_api import SceneApi
    except ImportError as exc:
        return f"cannot import viser's internals ({exc})"
    for cls_name, wanted in _MESSAGE_FIELDS.items():
        cls = getattr(_messages, cls_name, None)
        if cls is None or not dataclasses.is_dataclass(cls):
            return f"viser._messages.{cls_name} is missing or not a dataclass"
        have = tuple(f.name for f in dataclasses.fields(cls))
        if have != wanted:
            return f"viser._messages.{cls_name} has fields {have}, expected {wanted}"
    if not callable(getattr(SceneApi, "_queue_scene_message", None)):
        return "viser.SceneApi._queue_scene_message is missing"
    return None


def _handle_problem(handle: Any, kind: str) -> str | None:
    """Why ``handle`` (a scene node or a GUI element) cannot take direct writes of
    ``kind`` (``position``, ``points`` or ``data``), or None."""
    impl = getattr(handle, "__dict__", {}).get("_impl")
    if impl is None or not isinstance(getattr(impl, "removed", None), bool):
        return f"{type(handle).__name__} has no _impl with a 'removed' flag"
    if kind == "data":
        ws = getattr(getattr(impl, "gui_api", None), "_websock_interface", None)
        if not isinstance(getattr(impl, "uuid", None), str) or ws is None:
            return f"{type(handle).__name__}._impl has no uuid/gui_api._websock_interface"
        if not isinstance(getattr(impl.props, "data", None), tuple):
            return f"{type(handle).__name__}._impl.props.data is not a tuple"
        return None
    if not isinstance(getattr(impl, "name", None), str) or not callable(
            getattr(getattr(impl, "api", None), "_queue_scene_message", None)):
        return f"{type(handle).__name__}._impl has no name/api._queue_scene_message"
    if kind == "position":
        pos = getattr(impl, "position", None)
        if not (isinstance(pos, np.ndarray) and pos.shape == (3,) and pos.dtype == np.float64):
            return f"{type(handle).__name__}._impl.position is not a float64 array of 3"
        return None
    pts = getattr(getattr(impl, "props", None), "points", None)
    if not (isinstance(pts, np.ndarray) and pts.dtype == np.float32):
        return f"{type(handle).__name__}._impl.props.points is not a float32 array"
    return None


class DirectWrites:
    """The per-frame writes of one viewer: direct into viser's state while its internals
    are as expected, through the public setters otherwise (``direct=False`` forces that:
    the benchmark's "before")."""

    def __init__(self, *, direct: bool = True) -> None:
        self.problem: str | None = None if direct else "direct writes turned off"
        if direct:
            self._give_up(internals_problem())
        if self.problem is None:        # bound once: a frame has no import statements
            from viser import _messages

            self._set_position = _messages.SetPositionMessage
            self._node_update = _messages.SceneNodeUpdateMessage
            self._gui_update = _messages.GuiUpdateMessage
        self.sent = 0            # positions sent
        self.held = 0            # positions not sent: inside the dead-band

    @property
    def direct(self) -> bool:
        """Whether writes bypass the public setters."""
        return self.problem is None

    def _give_up(self, problem: str | None) -> None:
        """Fall back to the public setters for good, and say so once."""
        if problem is None or self.problem is not None:
            return
        self.problem = problem
        import viser

        log.warning("viewer: viser %s internals not as expected (%s); the per-frame "
                    "updates use the public setters", viser.__version__, problem)

    def adopt(self, handle: Any, kind: str) -> None:
        """Check, once at start, that ``handle`` takes direct writes of ``kind``
        (``position``, ``points`` or ``data``); if not, fall back everywhere."""
        if self.direct:
            self._give_up(_handle_problem(handle, kind))

    # ------------------------------------------------------------------ the writes
    def position(self, handle: Any, pos: Sequence[float]) -> bool:
        """Move a scene node to ``pos`` unless it is within the dead-band of the position
        last sent; True if a message was queued."""
        x, y, z = float(pos[0]), float(pos[1]), float(pos[2])
        if self.problem is not None:
            last = handle.position
        else:
            impl = handle._impl
            last = impl.position
        dx, dy, dz = x - last[0], y - last[1], z - last[2]
        if dx * dx + dy * dy + dz * dz < _DEADBAND_SQ:
            self.held += 1
            return False
        self.sent += 1
        if self.problem is not None:
            handle.position = (x, y, z)
            return True
        if impl.removed:                    # as the setter: no ghost node on the client
            raise RuntimeError(f"Cannot assign to 'position' on a removed {type(handle).__name__}.")
        last[0], last[1], last[2] = x, y, z
        impl.api._queue_scene_message(self._set_position(impl.name, (x, y, z)))
        return True

    def points(self, handle: Any, points: np.ndarray) -> None:
        """Replace a line-segment or arrow node's points (float32, shape (N, 2, 3));
        ``points`` becomes the queued message's own: the caller must not reuse it."""
        impl = self._direct_target(handle, "points", points)
        if impl is None:
            return
        current = impl.props.points
        if current.shape == points.shape:
            current[...] = points           # the handle's state, never the queued array
        else:
            impl.props.points = points.copy()
        impl.api._queue_scene_message(self._node_update(impl.name, {"points": points}))

    def plot_data(self, handle: Any, data: tuple[np.ndarray, ...]) -> None:
        """Replace a uPlot element's data (1-D float64 arrays, fresh: they become the
        queued message's own)."""
        impl = self._direct_target(handle, "data", data)
        if impl is None:
            return
        impl.props.data = data
        impl.gui_api._websock_interface.queue_message(self._gui_update(impl.uuid, {"data": data}))

    def _direct_target(self, handle: Any, attr: str, value: Any) -> Any:
        """The handle's internal state to write ``value`` into directly, or None when the
        public setter took it (the fallback). A removed handle raises, as the setter does."""
        if self.problem is not None:
            setattr(handle, attr, value)
            return None
        impl = handle._impl
        if impl.removed:
            raise RuntimeError(f"Cannot assign to {attr!r} on a removed {type(handle).__name__}.")
        return impl
