"""The fast read path: plain GETs of the read endpoints answered before FastAPI.

A site must stay within 30 % of a core, and its main process spent 15–20 % of one
answering the dashboard's and the benchmarks' reads: most of it in FastAPI's and
Starlette's layers (middlewares, routing, dependency solving, the thread pool of sync
routes), not in building the answer. :class:`FastReads` sits in front of the app and
answers ``GET /api/health``, ``/api/state``, ``/api/peers``, ``/api/metrics`` and
``/api/session`` itself, from the same document functions the routes call, encoded by the
same :func:`~cohaptic.site.api.json_out.json_bytes`: the same status, body and headers.

It answers only what it can answer exactly as FastAPI would: method ``GET``, no query
string, one of those paths (``scope["path"]``, already percent-decoded, as FastAPI routes
on it) with no ``root_path``, and a document that builds. Everything else, and any error
the document raises (the 503 before the loop's first snapshot), goes to FastAPI
untouched, which answers it the usual way. None of these routes needs the token, and the
app's own middleware (:class:`~cohaptic.site.api.http_limits.BodyGuard`) acts only on write
methods, so nothing that guards a request is stepped over; the connection limits and
timeouts are uvicorn's protocol's, before any app.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Awaitable, Callable, Mapping

from .http_limits import Receive, Scope, Send
from .json_out import MEDIA_TYPE, json_bytes
from .routes.health import health_document
from .routes.metrics import metrics_document
from .routes.session import session_document
from .routes.state import peers_document, state_document

if TYPE_CHECKING:
    from .context import SiteContext

__all__ = ["FastReads", "READ_DOCUMENTS"]

Document = Callable[["SiteContext"], Awaitable[Any]]

READ_DOCUMENTS: Mapping[str, Document] = {
    "/api/health": health_document,
    "/api/state": state_document,
    "/api/peers": peers_document,
    "/api/metrics": metrics_document,
    "/api/session": session_document,
}
_CONTENT_TYPE = (b"content-type", MEDIA_TYPE.encode("latin-1"))


class FastReads:
    """ASGI middleware: plain GETs of :data:`READ_DOCUMENTS` answered from their
    document; every other request passed to ``app`` as it came."""

    def __init__(self, app: Any, *, ctx: SiteContext,
                 documents: Mapping[str, Document] = READ_DOCUMENTS) -> None:
        self.app = app
        self.ctx = ctx
        self.documents = documents

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        document = self._document_for(scope)
        if document is not None:
            try:
                body = json_bytes(await document(self.ctx))
            except Exception:          # FastAPI answers it (and the same error) its own way
                body = None
            if body is not None:
                self.ctx.fast_reads += 1
                await _send_json(send, body)
                return
        await self.app(scope, receive, send)

    def _document_for(self, scope: Scope) -> Document | None:
        """The document that answers this request, or None if FastAPI must."""
        if scope["type"] != "http" or scope["method"] != "GET" or scope.get("query_string") \
                or scope.get("root_path"):
            return None
        return self.documents.get(scope["path"])


async def _send_json(send: Send, body: bytes) -> None:
    """A 200 with the headers Starlette's ``Response`` gives the same body."""
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-length", str(len(body)).encode("latin-1")), _CONTENT_TYPE]})
    await send({"type": "http.response.body", "body": body})
