"""``GET /api/state`` and ``GET /api/peers``: what this site's loop last published.

The state is this site's box copy, its user's avatar (HIP) and forces, and per peer the
copy and avatar as last received (with fade weight, age, prediction horizon). Thin:
everything comes from one :meth:`SiteRuntime.read_published`; no physics here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, HTTPException, Request, Response

from ..json_out import json_response

if TYPE_CHECKING:
    from ..context import SiteContext

__all__ = ["router", "state_document", "peers_document"]

router = APIRouter(tags=["state"])


async def state_document(ctx: SiteContext) -> dict[str, Any]:
    """The ``GET /api/state`` document: snapshot, loop, device and peers, from one read
    of the loop's block."""
    rt = ctx.runtime
    got = await rt.read_published()
    if got is None:
        raise HTTPException(503, "the loop has not published a snapshot yet")
    doc = got[0].to_dict()
    doc["site"] = doc.pop("site_id")
    doc["session"] = rt.session.name
    doc["fingerprint"] = rt.fingerprint
    doc["device"] = rt.device_status(got)
    doc["avatars"] = [{"site": rt.site_id, "hip_pos": doc["hip_pos"], "local": True}] + [
        {"site": p["site_id"], "hip_pos": p["hip_pos"], "local": False} for p in doc["peers"]]
    return doc


async def peers_document(ctx: SiteContext) -> list[dict[str, Any]]:
    """The ``GET /api/peers`` document: the bridge's link table (``[]`` without one)."""
    return [] if ctx.bridge is None else ctx.bridge.peers_status()


# async, and answered before FastAPI for plain GETs: see routes/health.py
@router.get("/api/state")
async def state(request: Request) -> Response:
    """This site's state now (one snapshot of the loop)."""
    return json_response(await state_document(request.app.state.ctx))


@router.get("/api/peers")
async def peers(request: Request) -> Response:
    """The peer links: connection, delay, jitter, loss, horizon."""
    return json_response(await peers_document(request.app.state.ctx))
