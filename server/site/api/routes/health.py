"""``GET /api/health``: is the site up (and is its loop alive)?"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Request, Response

from ..json_out import json_response

if TYPE_CHECKING:
    from ..context import SiteContext

__all__ = ["router", "health_document"]

router = APIRouter(tags=["health"])


async def health_document(ctx: SiteContext) -> dict[str, Any]:
    """Liveness: ``ok`` while the loop runs, else ``degraded``, and the site id."""
    rt = ctx.runtime
    return {"status": "ok" if rt.running else "degraded", "site": rt.site_id}


# The read routes are ``async``: a sync route runs in the thread pool, and that hop was
# the larger part of a read's CPU. Plain GETs of them are answered before FastAPI by
# :mod:`cohaptic.site.api.fast_reads`, from the same document function.
@router.get("/api/health")
async def health(request: Request) -> Response:
    """Liveness: ``ok`` while the loop runs, else ``degraded``, and the site id."""
    return json_response(await health_document(request.app.state.ctx))
