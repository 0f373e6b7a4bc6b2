"""A viewer client that speaks viser's wire protocol without a browser, for the tests.

It announces a camera (so viser streams the scene to it), decodes every server message
(16-byte header, zstd-compressed msgpack ``{"messages": [...]}``, then the raw binary
buffers that carry numpy arrays: trails, arrows, plot data; see
:func:`~cohaptic.viewer.headless.decode_viser_frame`), remembers the GUI components by
label, the scene nodes' positions and points and the plots' data as they arrive, and sends
GUI updates the way the browser does (``GuiUpdateMessage``; a button fires on any update).
Used to drive a viewer that runs in another process exactly as a user's page would, and
to check that what viser sends is what the loop's snapshots say.
"""

from __future__ import annotations

import asyncio
import collections
import threading
import time
from typing import Any

import numpy as np

from cohaptic.viewer.headless import connect_as_viewer, decode_viser_frame

__all__ = ["WireViewerClient"]


class WireViewerClient:
    """One connection to a viser viewer on a thread of its own (a context manager)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.url = f"ws://{host}:{port}"
        self.components: dict[str, dict[str, Any]] = {}     # label -> create message
        self.positions: dict[str, list[tuple[float, tuple[float, ...]]]] = {}
        self.controls: dict[str, dict[str, Any]] = {}       # transform controls by name
        self.points: dict[str, np.ndarray] = {}             # node -> latest (N, 2, 3) points
        self.gui: dict[str, dict[str, Any]] = {}            # uuid -> create message
        self.gui_updates: dict[str, dict[str, Any]] = {}    # uuid -> latest value per prop
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self.messages = 0
        self.error: str | None = None
        self._lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._ws: Any = None
        self._stop: asyncio.Event | None = None
        self._task: Any = None

    def __enter__(self) -> "WireViewerClient":
        self._thread.start()
        self._task = asyncio.run_coroutine_threadsafe(self._run(), self._loop)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        try:
            self._task.result(timeout=10.0)
        except Exception:
            pass
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5.0)

    async def _run(self) -> None:
        self._stop = asyncio.Event()
        try:
            async with await connect_as_viewer(self.url) as ws:
                self._ws = ws
                while not self._stop.is_set():
                    try:
                        frame = await asyncio.wait_for(ws.recv(), timeout=0.2)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(frame, bytes):
                        self._take(decode_viser_frame(frame))
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"

    def _take(self, messages: list[dict[str, Any]]) -> None:
        now = time.monotonic()
        with self._lock:
            for m in messages:
                self.messages += 1
                kind = m.get("type", "")
                props = m.get("props")
                self.counts[(kind, str(m.get("name", m.get("uuid", ""))))] += 1
                if kind.startswith("Gui") and "uuid" in m and isinstance(props, dict):
                    self.gui[m["uuid"]] = m
                    self.gui_updates.pop(m["uuid"], None)
                    if "label" in props:
                        self.components[str(props["label"])] = m
                elif kind == "GuiUpdateMessage":
                    self.gui_updates.setdefault(m["uuid"], {}).update(m.get("updates", {}))
                elif kind == "TransformControlsMessage":
                    self.controls[m["name"]] = m
                elif kind == "SetPositionMessage":
                    self.positions.setdefault(m["name"], []).append((now, tuple(m["position"])))
                elif kind == "SceneNodeUpdateMessage" and "points" in m.get("updates", {}):
                    self.points[m["name"]] = _segments(m["updates"]["points"])
                elif isinstance(props, dict) and "name" in m and "points" in props:
                    self.points[m["name"]] = _segments(props["points"])   # created with them

    # ------------------------------------------------------------------ queries
    def wait_for(self, label: str, timeout_s: float = 30.0) -> dict[str, Any]:
        """The GUI component with ``label`` (waits for it to arrive)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if label in self.components:
                    return self.components[label]
            time.sleep(0.05)
        raise AssertionError(f"no GUI component {label!r} (have {sorted(self.components)}; "
                             f"error {self.error})")

    def find(self, word: str) -> str | None:
        """The first label containing ``word`` (case-insensitive), if any."""
        with self._lock:
            return next((k for k in self.components if word.lower() in k.lower()), None)

    def track(self, name: str) -> list[tuple[float, tuple[float, ...]]]:
        """(arrival time, position) of every ``SetPositionMessage`` for node ``name``."""
        with self._lock:
            return list(self.positions.get(name, ()))

    def position(self, name: str) -> tuple[float, ...] | None:
        """The position last sent for node ``name`` (None: never sent)."""
        with self._lock:
            track = self.positions.get(name)
            return track[-1][1] if track else None

    def segments(self, name: str) -> np.ndarray | None:
        """The (N, 2, 3) points last sent for a line-segments or arrows node."""
        with self._lock:
            return self.points.get(name)

    def count(self, kind: str, name: str) -> int:
        """How many messages of type ``kind`` for node (or GUI uuid) ``name`` arrived."""
        with self._lock:
            return self.counts[(kind, name)]

    def plot(self, title: str) -> tuple[np.ndarray, ...] | None:
        """The data last sent for the uPlot element titled ``title`` (its creation's data
        until an update came)."""
        with self._lock:
            for uuid, m in self.gui.items():
                if m.get("type") == "GuiUplotMessage" and m["props"].get("title") == title:
                    data = self.gui_updates.get(uuid, {}).get("data", m["props"]["data"])
                    return tuple(np.asarray(a) for a in data)
        return None

    # ------------------------------------------------------------------ actions
    def set_value(self, label: str, value: Any) -> None:
        """Change a GUI component's value as a browser would (a button: click it)."""
        import msgspec
        from viser import _messages

        uuid = self.wait_for(label)["uuid"]
        msg = _messages.GuiUpdateMessage(uuid=uuid, updates={"value": value})
        data = msgspec.msgpack.encode(msg.as_serializable_dict())
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop).result(10.0)

    def click(self, label: str) -> None:
        """Press the button labelled ``label``."""
        self.set_value(label, True)

    def _send(self, msg: Any) -> None:
        import msgspec

        data = msgspec.msgpack.encode(msg.as_serializable_dict())
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop).result(10.0)

    def drag(self, name: str, position: tuple[float, float, float],
             timeout_s: float = 30.0) -> None:
        """Drag the transform control ``name`` to ``position`` (start, move, end), as a
        browser does when the user drags the gizmo."""
        from viser import _messages

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                created = self.controls.get(name)
            if created is not None:
                break
            time.sleep(0.05)
        else:
            raise AssertionError(f"no transform control {name!r} (have {sorted(self.controls)})")
        owner = str(created.get("owner", ""))
        self._send(_messages.TransformControlsDragStartMessage(name=name, owner=owner))
        self._send(_messages.TransformControlsUpdateMessage(
            name=name, wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(position), owner=owner))
        self._send(_messages.TransformControlsDragEndMessage(name=name, owner=owner))


def _segments(flat: Any) -> np.ndarray:
    """A points buffer (flat float32 from the wire) as (N, 2, 3)."""
    return np.asarray(flat, dtype=np.float32).reshape(-1, 2, 3)
