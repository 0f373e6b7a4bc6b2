"""The API's edges: how long, how many and how big before a request is refused.

Measured on the first version: 500 half-open connections stayed open indefinitely, and a
10 MB body was read in full before its token was checked. So the HTTP server (uvicorn's
httptools protocol, subclassed) closes a connection whose request head has not arrived
within :data:`HEAD_TIMEOUT_S`; :class:`SourceLimits` bounds what one client address may
hold before it authenticates (a peer past its hello, a device past its hello no longer
count); and :class:`BodyGuard` checks the token of a write request and its declared size before
one byte of the body is read, caps the body as it streams (413) and its arrival time
(408). JSON integers too large for a float are refused with 422, naming the field.
Everything refused is counted in the site's ``rejected`` counters (``http:<reason>``).
"""

from __future__ import annotations

import asyncio
import json
from collections import Counter
from typing import Any, Awaitable, Callable, MutableMapping

from ...security.tokens import bearer_token, token_matches

__all__ = ["HEAD_TIMEOUT_S", "BODY_TIMEOUT_S", "MAX_CONNECTIONS", "MAX_BODY_BYTES",
           "MAX_JSON_INT", "MAX_PER_SOURCE", "MAX_HALF_OPEN_PER_SOURCE", "SourceLimits",
           "BodyGuard", "guarded_protocol", "guarded_ws_protocol", "uvicorn_limits",
           "huge_number_path"]

HEAD_TIMEOUT_S = 5.0          # a request head must arrive within this of the connection (or of
                              # the previous response, on a kept-alive one)
BODY_TIMEOUT_S = 10.0         # ... and its body within this
MAX_CONNECTIONS = 256         # unauthenticated connections from all addresses; beyond: closed
MAX_PER_SOURCE = 48           # ... from one client address
MAX_HALF_OPEN_PER_SOURCE = 16 # ... of which still without a complete request head
MAX_BODY_BYTES = 64 * 1024    # a session is ~2 KB, a gain change ~100 B
MAX_JSON_INT = 10**18         # no SI quantity of this project needs a bigger integer
WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})

Scope = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
Send = Callable[[MutableMapping[str, Any]], Awaitable[None]]


Client = tuple[str, int]


class SourceLimits:
    """The connections each client address holds before it authenticates.

    A connection is admitted (:meth:`admit`) when the address holds fewer than
    ``per_source`` unauthenticated connections, fewer than ``half_open`` of them without
    a complete request head, and all addresses fewer than ``total``. A websocket whose
    hello proved the token (a peer, a device) stops counting (:meth:`authenticated`), so
    a stranger holding everything it may still leaves room for every site, device and
    probe from another address. Pure bookkeeping: the protocols call it on the loop.
    """

    def __init__(self, *, per_source: int = MAX_PER_SOURCE,
                 half_open: int = MAX_HALF_OPEN_PER_SOURCE, total: int = MAX_CONNECTIONS) -> None:
        self.per_source, self.half_open_max, self.total_max = per_source, half_open, total
        self._open: dict[str, set[int]] = {}        # address -> ports, unauthenticated
        self._half: dict[str, set[int]] = {}        # address -> ports, no request head yet
        self.total = 0

    def admit(self, client: Client | None) -> str | None:
        """Register a new connection; None if admitted, else why not (a counter name)."""
        if client is None:
            return None
        host, port = client[0], client[1]
        opened = self._open.get(host, ())
        if self.total >= self.total_max:
            return "connection_limit"
        if len(opened) >= self.per_source:
            return "source_limit"
        if len(self._half.get(host, ())) >= self.half_open_max:
            return "source_half_open"
        self._open.setdefault(host, set()).add(port)
        self._half.setdefault(host, set()).add(port)
        self.total += 1
        return None

    def head_complete(self, client: Client | None) -> None:
        """The connection's request head arrived: it is no longer half-open."""
        if client is not None:
            self._drop(self._half, client)

    def authenticated(self, client: Any) -> None:
        """The connection proved the token (a hello): it no longer counts at all."""
        if client is not None and len(client) >= 2:
            self.release((client[0], client[1]))

    def release(self, client: Client | None) -> None:
        """The connection is gone (or authenticated); safe to call twice."""
        if client is None:
            return
        self._drop(self._half, client)
        if self._drop(self._open, client):
            self.total -= 1

    def held(self, host: str) -> tuple[int, int]:
        """(unauthenticated, half-open) connections of ``host`` now."""
        return len(self._open.get(host, ())), len(self._half.get(host, ()))

    @staticmethod
    def _drop(table: dict[str, set[int]], client: Client) -> bool:
        ports = table.get(client[0])
        if ports is None or client[1] not in ports:
            return False
        ports.discard(client[1])
        if not ports:
            del table[client[0]]
        return True


def huge_number_path(doc: Any, path: str = "body") -> str | None:
    """Where in a parsed JSON document an integer beyond :data:`MAX_JSON_INT` sits (the
    field named as the 422 names it), or None."""
    if isinstance(doc, bool):
        return None
    if isinstance(doc, int):
        return path if abs(doc) > MAX_JSON_INT else None
    if isinstance(doc, dict):
        for k, v in doc.items():
            found = huge_number_path(v, str(k) if path == "body" else f"{path}.{k}")
            if found:
                return found
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            found = huge_number_path(v, f"{path}[{i}]")
            if found:
                return found
    return None


class BodyGuard:
    """ASGI middleware: token and size of a write request checked before its body is read."""

    def __init__(self, app: Any, *, token: Callable[[], str], rejected: Counter,
                 max_body_bytes: int = MAX_BODY_BYTES, body_timeout_s: float = BODY_TIMEOUT_S) -> None:
        self.app = app
        self.token = token
        self.rejected = rejected
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in WRITE_METHODS \
                or not scope["path"].startswith("/api/"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        if not token_matches(self.token(), bearer_token(headers.get("authorization"))):
            self.rejected["api:token"] += 1
            await _reply(send, 401, "a valid session token is required (Authorization: Bearer <token>)",
                         {"www-authenticate": "Bearer"})
            return
        declared = headers.get("content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_body_bytes):
            self.rejected["http:body_size"] += 1
            await _reply(send, 413, f"a request body is at most {self.max_body_bytes} bytes")
            return
        try:
            body = await asyncio.wait_for(self._read(receive), self.body_timeout_s)
        except _TooLarge:
            self.rejected["http:body_size"] += 1
            await _reply(send, 413, f"a request body is at most {self.max_body_bytes} bytes")
            return
        except asyncio.TimeoutError:
            self.rejected["http:body_timeout"] += 1
            await _reply(send, 408, f"the request body did not arrive within {self.body_timeout_s:g} s")
            return
        if body and "json" in headers.get("content-type", ""):
            try:
                where = huge_number_path(json.loads(body))
            except (ValueError, RecursionError):
                where = None            # FastAPI answers malformed JSON with its own 422
            if where is not None:
                self.rejected["api:huge_number"] += 1
                await _reply(send, 422, {"field": where, "problem": f"a number beyond ±{MAX_JSON_INT:g}"})
                return
        await self.app(scope, _replay(body), send)

    async def _read(self, receive: Receive) -> bytes:
        chunks, size = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                break
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                raise _TooLarge()
            chunks.append(chunk)
            if not msg.get("more_body", False):
                break
        return b"".join(chunks)


class _TooLarge(Exception):
    pass


def _replay(body: bytes) -> Receive:
    sent = False

    async def receive() -> MutableMapping[str, Any]:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        await asyncio.Event().wait()        # like a client that stays: until cancelled
        return {"type": "http.disconnect"}

    return receive


async def _reply(send: Send, status: int, detail: Any, headers: dict[str, str] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
            (b"connection", b"close")]
    hdrs += [(k.encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": hdrs})
    await send({"type": "http.response.body", "body": body})


def guarded_protocol(rejected: Counter, limits: SourceLimits | None = None, *,
                     head_timeout_s: float = HEAD_TIMEOUT_S) -> type:
    """uvicorn's httptools protocol with a request-head timeout and the per-source limits,
    counting into ``rejected`` (``http:head_timeout``, ``http:connection_limit``,
    ``http:source_limit``, ``http:source_half_open``)."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    limits = limits if limits is not None else SourceLimits()

    class GuardedHttpToolsProtocol(HttpToolsProtocol):
        _head_timer: asyncio.TimerHandle | None = None
        _upgraded = False
        _refused = False

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            peer = transport.get_extra_info("peername")
            refused = limits.admit((peer[0], peer[1]) if isinstance(peer, tuple) else None)
            if refused is not None:           # before uvicorn sets anything up: a flood of
                rejected[f"http:{refused}"] += 1      # refusals costs as little as it can
                self._refused = True
                transport.abort()             # no FIN handshake to wait on: gone at once
                return
            super().connection_made(transport)
            self._arm()

        def handle_websocket_upgrade(self) -> None:
            self._upgraded = True             # the websocket protocol releases it
            super().handle_websocket_upgrade()

        def _arm(self) -> None:
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(head_timeout_s, self._head_timeout)

        def _disarm(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timeout(self) -> None:
            self._head_timer = None
            cycle = self.cycle
            if cycle is None or cycle.response_complete:      # no request under way
                rejected["http:head_timeout"] += 1
                self.transport.close()

        def on_headers_complete(self) -> None:
            self._disarm()
            limits.head_complete(self.client)
            super().on_headers_complete()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:
                return
            self._disarm()
            if not self._upgraded:
                limits.release(self.client)
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if self._refused:
                return
            cycle = self.cycle
            if cycle is None or cycle.response_complete:      # a new request begins
                self._arm()
            HttpToolsProtocol.data_received(self, data)

    return GuardedHttpToolsProtocol


def guarded_ws_protocol(limits: SourceLimits, base: type | None = None) -> type:
    """uvicorn's websocket protocol (or ``base``) releasing the connection's place in
    ``limits`` when it closes (the HTTP protocol hands the connection over on upgrade)."""
    if base is None:
        from uvicorn.protocols.websockets.auto import AutoWebSocketsProtocol
        base = AutoWebSocketsProtocol
    parent: Any = base

    class GuardedWebSocketProtocol(parent):   # type: ignore[misc, valid-type]
        def connection_lost(self, exc: Exception | None) -> None:
            limits.release(getattr(self, "client", None))
            super().connection_lost(exc)

    return GuardedWebSocketProtocol


def uvicorn_limits(rejected: Counter, limits: SourceLimits | None = None,
                   ws_base: type | None = None) -> dict[str, Any]:
    """Keyword arguments for ``uvicorn.Config``: the guarded HTTP and websocket protocols
    sharing ``limits``, and a short keep-alive. ``ws_base``: the websocket protocol to
    guard (the TLS one, when the site asks for client certificates)."""
    limits = limits if limits is not None else SourceLimits()
    return {"http": guarded_protocol(rejected, limits),
            "ws": guarded_ws_protocol(limits, ws_base),
            "timeout_keep_alive": int(HEAD_TIMEOUT_S)}
