"""Socket adapters: one small interface over the two websocket libraries the bridge meets.

The accepting side gets a Starlette/FastAPI websocket from the site's ASGI app; the dialing
side opens a ``websockets`` client connection. Both are wrapped as a :class:`Socket`
(send, recv, close) whose only failure is :class:`Closed`, so the link code in
``bridge.py`` never sees either library's exception types.
"""

from __future__ import annotations

from typing import Any, Protocol

__all__ = ["Closed", "Socket", "ServerSocket", "ClientSocket", "CLOSE_MESSAGE_TOO_BIG"]


CLOSE_MESSAGE_TOO_BIG = 1009


class Closed(Exception):
    """The websocket is gone (closed by either side, or the connection was lost);
    ``code`` is the close code when one is known (1009: a frame was too big)."""

    def __init__(self, detail: str, code: int | None = None) -> None:
        super().__init__(detail)
        self.code = code


def _close_code(exc: Any) -> int | None:
    """The close code of a ``websockets`` ConnectionClosed (ours if we sent one)."""
    frame = exc.sent or exc.rcvd
    return frame.code if frame is not None else None


class Socket(Protocol):
    """What the bridge needs of a connected websocket."""

    async def send(self, data: bytes | str) -> None: ...
    async def recv(self) -> bytes | str: ...
    async def close(self, code: int, reason: str) -> None: ...


class ServerSocket:
    """A Starlette/FastAPI websocket accepted at ``/ws/peer``."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws

    async def send(self, data: bytes | str) -> None:
        """Send one frame (binary for bytes, text for str); :class:`Closed` once gone."""
        try:
            if isinstance(data, bytes):
                await self.ws.send_bytes(data)
            else:
                await self.ws.send_text(data)
        except Exception as exc:  # the ASGI server raises various types once closed
            raise Closed(str(exc)) from None

    async def recv(self) -> bytes | str:
        """The next frame; :class:`Closed` on a disconnect."""
        try:
            msg = await self.ws.receive()
        except Exception as exc:
            raise Closed(str(exc)) from None
        if msg.get("type") == "websocket.disconnect":
            raise Closed(f"closed by peer ({msg.get('code')})", msg.get("code"))
        data = msg.get("bytes")
        if data is not None:
            return data
        text = msg.get("text")
        return text if text is not None else b""

    async def close(self, code: int, reason: str) -> None:
        """Close with ``code``; never raises (the socket may already be gone)."""
        try:
            await self.ws.close(code=code, reason=reason[:120])
        except Exception:
            pass


class ClientSocket:
    """A ``websockets`` client connection (the dialing side)."""

    __slots__ = ("ws", "_connection_closed")

    def __init__(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        self.ws = ws
        # imported once per connection, not per frame: a ``from … import`` in send/recv
        # went through the import machinery (and websockets' lazy module __getattr__)
        # twice per frame
        self._connection_closed = ConnectionClosed

    async def send(self, data: bytes | str) -> None:
        """Send one frame; :class:`Closed` once the connection is closed."""
        try:
            await self.ws.send(data)
        except self._connection_closed as exc:
            raise Closed(str(exc), _close_code(exc)) from None

    async def recv(self) -> bytes | str:
        """The next frame; :class:`Closed` once the connection is closed."""
        try:
            return await self.ws.recv()
        except self._connection_closed as exc:
            raise Closed(str(exc), _close_code(exc)) from None

    async def close(self, code: int, reason: str) -> None:
        """Close with ``code``; never raises."""
        try:
            await self.ws.close(code=code, reason=reason[:120])
        except Exception:
            pass
