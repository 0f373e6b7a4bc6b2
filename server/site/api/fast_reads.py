"""The fast read path: plain GETs of the read endpoints answered before FastAPI.

:class:`FastReads` sits in front of the app and answers ``GET /api/health``, ``/api/state``,
``/api/peers``, ``/api/metrics`` and ``/api/session`` from the same document functions and
JSON encoder the routes use, so status, body and headers are the same; FastAPI's layers
cost the main process most of its CPU on these reads (docs/site.md). Only what it can
answer exactly as FastAPI would (GET, no query, no root_path, a document that builds) is
answered here; everything else, errors included, goes to FastAPI untouched. None of these
routes needs the token and the body guard acts only on writes, so no guard is stepped over.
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
