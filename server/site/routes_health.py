"""``GET /api/health``: is the site up (and is its loop alive)?"""

from __future__ import annotations

from fastapi import APIRouter, Request

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get("/api/health")
def health(request: Request) -> dict:
    """Liveness: ``ok`` while the loop runs, else ``degraded``, and the site id."""
    rt = request.app.state.ctx.runtime
    return {"status": "ok" if rt.running else "degraded", "site": rt.site_id}
