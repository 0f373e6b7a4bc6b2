"""``GET /api/state`` and ``GET /api/peers``: what this site's loop last published.

The state is this site's box copy, its user's avatar (HIP) and forces, and per peer the
copy and avatar as last received (with fade weight, age, prediction horizon). Thin:
everything comes from :meth:`SiteRuntime.latest_snapshot`; no physics here.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response

from .json_out import json_response

__all__ = ["router", "state_document"]

router = APIRouter(tags=["state"])


def state_document(ctx) -> dict:
    """The ``GET /api/state`` document: snapshot, loop, device and peers."""
    rt = ctx.runtime
    snap = rt.latest_snapshot()
    if snap is None:
        raise HTTPException(503, "the loop has not published a snapshot yet")
    doc = snap.to_dict()
    doc["site"] = doc.pop("site_id")
    doc["session"] = rt.session.name
    doc["fingerprint"] = rt.session.fingerprint()
    doc["device"] = rt.device_status()
    doc["avatars"] = [{"site": rt.site_id, "hip_pos": doc["hip_pos"], "local": True}] + [
        {"site": p["site_id"], "hip_pos": p["hip_pos"], "local": False} for p in doc["peers"]]
    return doc


@router.get("/api/state")
def state(request: Request) -> Response:
    """This site's state now (one snapshot of the loop)."""
    return json_response(state_document(request.app.state.ctx))


@router.get("/api/peers")
def peers(request: Request) -> list[dict]:
    """The peer links: connection, delay, jitter, loss, horizon."""
    bridge = request.app.state.ctx.bridge
    if bridge is None:
        return []
    return bridge.peers_status()
