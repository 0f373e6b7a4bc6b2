"""``PUT /api/links/ID/emulation``: change a link's emulated delay on a running site
(token required), for demos and tests of sessions that follow the delay.

The body is ``{"rtt_s": 0.3, "jitter_s": 0.0, "loss": 0.0}``: this site delays its
outgoing half of the link to site ID by ``rtt_s / 2`` from the next frame on (frames in
flight keep their release time). Set the peer the same for the whole round trip. Only a
site started with ``--emulate-links`` emulates its links (409 otherwise); a site that is
not a peer is a 404; a bad field a 422 naming it.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from fastapi import APIRouter, Body, Depends, HTTPException, Request

from ..auth import require_token

__all__ = ["router", "MAX_RTT_S", "MAX_JITTER_S"]

router = APIRouter(tags=["links"])
log = logging.getLogger("cohaptic.site")

MAX_RTT_S = 5.0          # far past any design (the model's schedules stop at 0.64 s)
MAX_JITTER_S = 1.0
_FIELDS = {"rtt_s", "jitter_s", "loss"}


def _value(body: dict[str, Any], key: str, default: float | None, lo: float, hi: float,
           *, below_hi: bool = False) -> float:
    if key not in body:
        if default is None:
            raise HTTPException(422, {"field": key, "problem": "missing"})
        return default
    v = body[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise HTTPException(422, {"field": key, "problem": f"must be a finite number, got {v!r}"})
    x = float(v)
    if x < lo or x > hi or (below_hi and x >= hi):
        bound = f"< {hi:g}" if below_hi else f"<= {hi:g}"
        raise HTTPException(422, {"field": key, "problem": f"must be >= {lo:g} and {bound}, got {v!r}"})
    return x


@router.put("/api/links/{peer_id}/emulation", dependencies=[Depends(require_token)])
def put_emulation(peer_id: int, request: Request, body: dict = Body(..., examples=[
        {"rtt_s": 0.3, "jitter_s": 0.002, "loss": 0.0}])) -> dict:
    """Set this site's emulated delay, jitter and loss toward ``peer_id``."""
    extra = sorted(set(body) - _FIELDS)
    if extra:
        raise HTTPException(422, {"field": extra[0], "problem": "unknown field"})
    rtt_s = _value(body, "rtt_s", None, 0.0, MAX_RTT_S)
    jitter_s = _value(body, "jitter_s", 0.0, 0.0, MAX_JITTER_S)
    loss = _value(body, "loss", 0.0, 0.0, 1.0, below_hi=True)
    bridge = request.app.state.ctx.bridge
    if bridge is None:
        raise HTTPException(409, {"error": "no_bridge", "message": "this site has no peer links"})
    try:
        out = bridge.set_emulation(peer_id, rtt_s, jitter_s, loss)
    except KeyError:
        raise HTTPException(404, {"error": "no_such_link",
                                  "message": f"site {peer_id} is not a peer of this site"}) from None
    except ValueError as exc:
        raise HTTPException(409, {"error": "not_emulated", "message": str(exc)}) from None
    log.info("link to site %d: emulated round trip %.0f ms (this site delays its half, %.0f ms), "
             "jitter %.1f ms, loss %.3f", peer_id, rtt_s * 1e3, rtt_s * 5e2, jitter_s * 1e3, loss)
    return out
