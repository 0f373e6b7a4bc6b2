"""Viewer clients for the tests, the benchmark and the screenshots.

Headless Chromium: one home for how it is launched (Debian's ``/usr/bin/chromium``;
WebGL through SwiftShader, since the machines that run these have no GPU; no background
network traffic of its own). Raw clients: a websocket that speaks just enough of viser's
protocol to count as a viewer and receive every scene update, without rendering.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any, Sequence

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "launch_options", "raw_viewer_client", "RawViewerClients",
           "RawGuiClient", "decode_viser_frame", "connect_as_viewer"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync",
                 "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--mute-audio")


def launch_options() -> dict:
    """Keyword arguments for Playwright's ``chromium.launch``."""
    return {"executable_path": CHROMIUM, "args": list(CHROMIUM_ARGS)}


async def connect_as_viewer(url: str, **connect_kw: object):
    """A websocket to a viser server that counts as a viewer: viser's subprotocol, then a
    camera announcement (viser streams the scene to a client from its first camera
    message). Returns the open connection."""
    import msgspec
    import viser
    import websockets
    from viser import _messages

    ws = await websockets.connect(url, max_size=None, compression=None,
                                  subprotocols=[f"viser-v{viser.__version__}"], **connect_kw)
    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.2, 0.2, 0.2), fov=0.87, near=0.01, far=100.0,
        image_height=520, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
    try:
        await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
    except websockets.ConnectionClosed:
        pass                        # closed at once (an Origin refusal): the reader says why
    return ws


async def raw_viewer_client(port: int, stop: asyncio.Event, *, host: str = "127.0.0.1") -> int:
    """A viewer client without a browser that reads every message until ``stop``.
    Returns how many messages it received. For the benchmark and the tests."""
    received = 0
    ws = await connect_as_viewer(f"ws://{host}:{port}")
    async with ws:
        while not stop.is_set():
            try:
                await asyncio.wait_for(ws.recv(), timeout=0.2)
                received += 1
            except asyncio.TimeoutError:
                pass
    return received


class RawViewerClients:
    """``n`` :func:`raw_viewer_client` s on a thread of their own (for synchronous code)."""

    def __init__(self, port: int, n: int = 1) -> None:
        self.port, self.n = port, n
        self.received: list[int] = []
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._stop: asyncio.Event | None = None
        self._future = None

    def __enter__(self) -> "RawViewerClients":
        self._thread.start()

        async def run() -> list[int]:
            self._stop = asyncio.Event()
            return list(await asyncio.gather(
                *(raw_viewer_client(self.port, self._stop) for _ in range(self.n))))

        self._future = asyncio.run_coroutine_threadsafe(run(), self._loop)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        try:
            self.received = self._future.result(timeout=10.0)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5.0)
            self._loop.close()


def decode_viser_frame(raw: bytes) -> list[dict]:
    """The messages of one server→client websocket frame, numpy arrays in place.

    viser's wire format: two little-endian uint64 sizes (msgpack decompressed and
    compressed), the zstd-compressed msgpack body ``{"messages", "binaryBufferLengths"}``,
    then the raw binary buffers, each 8-byte aligned from the frame's start. A buffer is
    referred to in a message by ``{"__binary_index": i, "dtype": "<f4"}``; here that is
    replaced by a read-only 1-D ``numpy`` array of that dtype (the shape is the field's
    to know: points are (N, 2, 3), plot series 1-D)."""
    import msgspec
    import zstandard

    size = int.from_bytes(raw[0:8], "little")
    csize = int.from_bytes(raw[8:16], "little")
    body = msgspec.msgpack.decode(
        zstandard.ZstdDecompressor().decompress(raw[16:16 + csize], max_output_size=size))
    buffers = _binary_buffers(raw, 16 + csize, body.get("binaryBufferLengths") or ())
    return [_resolve_binary(m, buffers) for m in body.get("messages", ())]


def _binary_buffers(raw: bytes, offset: int, lengths: Sequence[int]) -> list[memoryview]:
    """The frame's binary buffers (8-byte aligned after the msgpack body)."""
    view = memoryview(raw)
    out = []
    for n in lengths:
        offset += (8 - offset % 8) % 8
        if offset + int(n) > len(raw):
            raise ValueError(f"binary buffer of {n} bytes runs past the frame's {len(raw)}")
        out.append(view[offset:offset + int(n)])
        offset += int(n)
    return out


def _resolve_binary(value: Any, buffers: list[memoryview]) -> Any:
    """``value`` with every binary placeholder replaced by its numpy array."""
    import numpy as np

    if isinstance(value, dict):
        if "__binary_index" in value and "dtype" in value:
            return np.frombuffer(buffers[int(value["__binary_index"])], dtype=value["dtype"])
        return {k: _resolve_binary(v, buffers) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_resolve_binary(v, buffers) for v in value]
    return value


class RawGuiClient:
    """A viewer client that reads the GUI it is sent and sends GUI events back, the way
    the page does (or a hostile page could): for the viewer-lock tests.

    ``async with RawGuiClient(port) as c: uuid = await c.element("Scheme");
    await c.update(uuid, value="distributed")``.
    """

    def __init__(self, port: int, *, host: str = "127.0.0.1", origin: str | None = None) -> None:
        self.url = f"ws://{host}:{port}"
        self.origin = origin
        self.elements: dict[str, dict] = {}       # uuid -> the GUI creation message
        self.values: dict[str, object] = {}       # uuid -> latest value / props sent
        self.props: dict[str, dict] = {}
        self.notifications: list[dict] = []
        self.closed: tuple[int | None, str] | None = None
        self._ws = None
        self._reader: asyncio.Task | None = None

    async def __aenter__(self) -> "RawGuiClient":
        kw = {"origin": self.origin} if self.origin is not None else {}
        self._ws = await connect_as_viewer(self.url, **kw)
        self._reader = asyncio.create_task(self._read())
        if self._ws.close_code is not None:
            await asyncio.wait_for(self._reader, 5.0)    # closed by the server: say why
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._reader is not None:
            self._reader.cancel()
        if self._ws is not None:
            await self._ws.close()

    async def _read(self) -> None:
        import websockets

        try:
            async for raw in self._ws:
                if isinstance(raw, bytes):
                    for m in decode_viser_frame(raw):
                        self._take(m)
        except websockets.ConnectionClosed:
            pass
        self.closed = (self._ws.close_code, self._ws.close_reason or "")

    def _take(self, m: dict) -> None:
        kind = m.get("type", "")
        if kind.startswith("Gui") and "uuid" in m and isinstance(m.get("props"), dict):
            self.elements[m["uuid"]] = m
            self.props[m["uuid"]] = dict(m["props"])
            if "value" in m:
                self.values[m["uuid"]] = m["value"]
        elif kind == "GuiUpdateMessage":
            ups = m.get("updates", {})
            if "value" in ups:
                self.values[m["uuid"]] = ups["value"]
            self.props.setdefault(m["uuid"], {}).update({k: v for k, v in ups.items()
                                                         if k != "value"})
        elif kind == "GuiRemoveMessage":
            self.elements.pop(m.get("uuid"), None)
        elif "Notification" in kind:
            self.notifications.append(m)

    def find(self, label: str) -> list[str]:
        """uuids of the elements with this label."""
        return [u for u, m in self.elements.items() if m["props"].get("label") == label]

    async def element(self, label: str, timeout_s: float = 20.0) -> str:
        """The uuid of the (one) element labelled ``label``, once it has arrived."""
        deadline = asyncio.get_running_loop().time() + timeout_s
        while True:
            found = self.find(label)
            if found:
                return found[-1]
            if self.closed is not None or asyncio.get_running_loop().time() > deadline:
                raise TimeoutError(f"no GUI element {label!r} (closed: {self.closed})")
            await asyncio.sleep(0.05)

    async def update(self, uuid: str, **updates: object) -> None:
        """Send a GUI update, as the page does when a control changes."""
        import msgspec
        from viser import _messages

        msg = _messages.GuiUpdateMessage(uuid, dict(updates))
        await self._ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    async def click(self, uuid: str) -> None:
        await self.update(uuid, value=True)
