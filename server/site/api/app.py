"""The FastAPI app of one site: routers composed over one :class:`SiteContext`.

One router per resource (``routes/``), the device websocket, the peer websocket
(served by the bridge when it is present), and the dashboard in ``static/`` at ``/``
when it has an ``index.html``. The app's lifespan starts the loop process, then the
bridge and the viewer, and stops them in the reverse order. Routes stay thin: they call
into the runtime and :mod:`cohaptic.site.session_control`; no physics here.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import inspect
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, AsyncIterator

from fastapi import FastAPI, WebSocket

from ...static import STATIC_DIR

from .context import SiteContext

__all__ = ["SiteContext", "SiteApp", "create_app", "STATIC_DIR"]

log = logging.getLogger("cohaptic.site")


class SiteApp(FastAPI):
    """The site's FastAPI app, with the fast read path (:class:`~.fast_reads.FastReads`)
    in front of all of FastAPI's own layers: uvicorn calls this object, so the front
    must be its ``__call__`` (a middleware added to FastAPI runs inside three of them)."""

    front: Any = None
    allowed_hosts: frozenset[str] = frozenset()
    rejected: Any = None

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] in ("http", "websocket") and not _host_ok(scope, self.allowed_hosts):
            await _misdirected(scope, send, self.rejected)
            return
        if self.front is None:
            await super().__call__(scope, receive, send)
        else:
            await self.front(scope, receive, send)


def _host_ok(scope: Any, allowed: frozenset[str]) -> bool:
    """The request's Host is this site's (:mod:`cohaptic.security.hosts`). ``/ws/peer``
    is not asked: peers dial by any name, and their hello proves them before anything."""
    if scope["path"] == "/ws/peer":
        return True
    from ...security.hosts import host_allowed
    for name, value in scope["headers"]:
        if name == b"host":
            return host_allowed(value.decode("latin-1"), allowed)
    return True


async def _misdirected(scope: Any, send: Any, rejected: Any) -> None:
    """421 for HTTP; a refused upgrade (403) for a websocket. Counted ``http:host``."""
    if rejected is not None:
        rejected["http:host"] += 1
    if scope["type"] == "websocket":
        await send({"type": "websocket.close", "code": 1008, "reason": "not this site's host"})
        return
    body = b'{"detail": "this site does not answer to that Host name (--allowed-host)"}'
    await send({"type": "http.response.start", "status": 421,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def _preload_request_modules() -> None:
    """Import what the first request would import on the event loop: anyio's asyncio
    backend (for the thread pool of the sync routes: the write routes still are) took
    50 ms there, a stall of every peer link. Here it runs at composition, before the
    loop serves."""
    import anyio._backends._asyncio  # noqa: F401
    import anyio.streams.memory  # noqa: F401
    import anyio.streams.stapled  # noqa: F401


def _warm_endpoints(app: FastAPI) -> None:
    """FastAPI reads each endpoint's source file on its first request (``inspect``, for
    error context), on the event loop: 15 ms per endpoint here. Done at composition."""
    import fastapi.routing

    extract = getattr(fastapi.routing, "_extract_endpoint_context", None)
    if extract is None:
        return
    for route in app.routes:
        endpoint = getattr(route, "endpoint", None)
        if endpoint is not None:
            with contextlib.suppress(Exception):
                extract(endpoint)


async def _follow_schedule(ctx: SiteContext) -> None:
    """``--schedule``: look at the measured round trip every period; a change is agreed
    off the event loop (it waits for the peers' votes)."""
    import threading

    from ..schedule_live import FOLLOW_PERIOD_S

    follower = ctx.schedule_follower
    assert follower is not None
    loop = asyncio.get_running_loop()

    def look(rtts: list[float], done: asyncio.Future[None]) -> None:
        try:
            follower.step(None, rtts)
        except Exception:                # the site serves on; the next period tries again
            log.exception("site %d: the schedule follower failed", ctx.runtime.site_id)
        finally:
            with contextlib.suppress(RuntimeError):     # the loop closed meanwhile (exit)
                loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))

    while True:
        await asyncio.sleep(FOLLOW_PERIOD_S)
        rtts = follower.measured()                # the bridge's state, read on its loop
        done = loop.create_future()
        # a daemon thread of its own: an agreed change may wait a while for the stability
        # check, and must neither queue behind the shared threads nor hold up the exit
        threading.Thread(target=look, args=(rtts, done), name="schedule", daemon=True).start()
        await done


def create_app(ctx: SiteContext, *, static_dir: Path | None = STATIC_DIR) -> SiteApp:
    """The site's FastAPI app for ``ctx``: routes, websockets, dashboard, lifecycle, and
    the fast read path in front."""
    _preload_request_modules()
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from .lag_probe import LagProbe
        ctx.lag_probe = LagProbe()
        ctx.lag_probe.start()                # from the first moment: start-up stalls count
        if ctx.session_control is None:
            from ..session_control import SessionControl
            ctx.session_control = SessionControl(ctx.runtime, lambda: ctx.bridge)
        ctx.session_control.bind_loop(asyncio.get_running_loop())
        await ctx.runtime.start()
        follow: asyncio.Task[None] | None = None
        try:
            if ctx.bridge is not None:
                await ctx.bridge.start()
            if ctx.schedule_follower is not None:
                follow = asyncio.ensure_future(_follow_schedule(ctx))
            if ctx.viewer is not None:
                try:
                    started = ctx.viewer.start()
                    if inspect.isawaitable(started):      # the viewer process
                        await started
                except Exception as exc:      # the site serves on without its viewer
                    log.error("site %d: viewer failed to start: %s", ctx.runtime.site_id, exc)
                    ctx.viewer = None
            yield
        finally:
            if follow is not None:
                follow.cancel()
                with contextlib.suppress(BaseException):
                    await follow
            if ctx.viewer is not None:
                with contextlib.suppress(Exception):
                    stopped = ctx.viewer.stop()
                    if inspect.isawaitable(stopped):
                        await stopped
            if ctx.bridge is not None:
                with contextlib.suppress(Exception):
                    await ctx.bridge.stop()
            await ctx.runtime.stop()
            ctx.lag_probe.stop()
            from ..session_control import analysis_worker
            analysis_worker().stop()

    app = SiteApp(title=f"cohaptic site {ctx.runtime.site_id}",
                  description="One site of a shared haptic VE: its loop, devices, peers.",
                  lifespan=lifespan)
    from .fast_reads import FastReads
    app.front = FastReads(functools.partial(FastAPI.__call__, app), ctx=ctx)
    app.allowed_hosts, app.rejected = ctx.allowed_hosts, ctx.runtime.rejected
    app.state.ctx = ctx
    from .http_limits import BodyGuard          # token and size before any body is read
    app.add_middleware(BodyGuard, token=lambda: ctx.token, rejected=ctx.runtime.rejected)
    from .routes import health, links, metrics, recording, session, state
    from .device_endpoint import device_websocket
    for module in (health, state, metrics, session, recording, links):
        app.include_router(module.router)
    app.add_api_websocket_route("/ws/device", device_websocket)

    @app.websocket("/ws/peer")
    async def peer_websocket(websocket: WebSocket) -> None:
        if ctx.bridge is None:
            ctx.runtime.rejected["peer:no_bridge"] += 1
            await websocket.close(code=1013, reason="this site runs without a peer bridge")
            return
        if ctx.peer_cert_required:
            from ...security.tls import client_certificate_name
            if client_certificate_name(websocket.scope) is None:
                ctx.runtime.rejected["peer:tls"] += 1
                log.warning("site %d refused a peer: no client certificate from the session "
                            "CA (this site runs with --tls-ca)", ctx.runtime.site_id)
                await websocket.accept()      # then close: the dialer is told why
                await websocket.close(code=1008, reason="tls: a client certificate from the "
                                                        "session CA is required")
                return
        from ...security.tls import client_certificate_name
        client = websocket.scope.get("client")
        limits = ctx.source_limits
        await ctx.bridge.handle_incoming(
            websocket, certificate_name=client_certificate_name(websocket.scope),
            on_hello=(lambda: limits.authenticated(client)) if limits is not None else None)

    if static_dir is not None and (static_dir / "index.html").is_file():
        from fastapi.staticfiles import StaticFiles
        app.mount("/", StaticFiles(directory=str(static_dir), html=True), name="static")
    _warm_endpoints(app)
    return app
