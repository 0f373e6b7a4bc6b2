"""Viewer clients for the tests, the benchmark and the screenshots.

Headless Chromium: one home for how it is launched (Debian's ``/usr/bin/chromium``;
WebGL through SwiftShader, since the machines that run these have no GPU; no background
network traffic of its own). Raw clients: a websocket that speaks just enough of viser's
protocol to count as a viewer and receive every scene update, without rendering.
"""

from __future__ import annotations

import asyncio
import threading

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "launch_options", "raw_viewer_client", "RawViewerClients"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync",
                 "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--mute-audio")


def launch_options() -> dict:
    """Keyword arguments for Playwright's ``chromium.launch``."""
    return {"executable_path": CHROMIUM, "args": list(CHROMIUM_ARGS)}


async def raw_viewer_client(port: int, stop: asyncio.Event, *, host: str = "127.0.0.1") -> int:
    """A viewer client without a browser: it announces a camera (viser counts a client as
    connected from its first camera message), then reads every message until ``stop``.
    Returns how many messages it received. For the benchmark and the tests."""
    import msgspec
    import viser
    import websockets
    from viser import _messages

    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.2, 0.2, 0.2), fov=0.87, near=0.01, far=100.0,
        image_height=520, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
    received = 0
    async with websockets.connect(f"ws://{host}:{port}", max_size=None,
                                  subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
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
