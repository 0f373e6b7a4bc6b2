"""``GET /api/metrics``: loop timing, synchronisation and rejected input.

* loop: rate and lateness (p50/p99/p99.9/max over the last 1000 ticks, and since start),
  late ticks (> 1 ms), as computed in the loop process;
* sync: the copy discrepancy, |x_o,local − x_o,j| between this site's box copy and the
  copy state last received from each peer j (the quantity the thesis's f2/f3 measure in
  the frequency domain, here as the live distance, in metres);
* rejected: messages refused, by source and reason (``peer:size``, ``device:json``, ...);
* event_loop: the main process's event-loop lag (:mod:`cohaptic.site.api.lag_probe`);
* viewer: the viewer process's state and update rate, when it runs;
* api: how many reads the fast path answered (:mod:`cohaptic.site.api.fast_reads`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Request, Response

from ..json_out import json_response

if TYPE_CHECKING:
    from ..context import SiteContext

__all__ = ["router", "copy_discrepancy", "metrics_document"]

router = APIRouter(tags=["metrics"])


def copy_discrepancy(snap) -> dict[str, float]:
    """Distance (m) from this copy to each peer's last-known copy."""
    out = {}
    for p in snap.peers:
        d = math.dist(snap.box_pos, p.copy_pos)
        out[str(p.site_id)] = d
    return out


async def metrics_document(ctx: SiteContext) -> dict[str, Any]:
    """The ``GET /api/metrics`` document, from one read of the loop's block."""
    rt = ctx.runtime
    got = await rt.read_published()
    snap = got[0] if got is not None else None
    rejected = dict(rt.rejected)
    counters = rt.loop_counters(got)
    if counters.get("ipc_bad"):
        rejected["loop:bad_message"] = counters["ipc_bad"]
    doc = {
        "site": rt.site_id,
        "loop": rt.loop_stats(got),
        "sync": {
            "copy_discrepancy_m": copy_discrepancy(snap) if snap is not None else {},
            "peer_weight": {str(p.site_id): p.weight for p in snap.peers} if snap else {},
            "peer_packets": counters.get("peer_packets", 0),
            "peer_not_newer": counters.get("peer_not_newer", 0),
            # safety (docs/reliability.md): packets the engine refused as implausible,
            # re-synchronisations of this copy, ordering resets (restarted peers)
            "peer_range": counters.get("peer_range", 0),
            "recoveries": counters.get("recoveries", 0),
            "order_resets": counters.get("order_resets", 0),
        },
        "rejected": rejected,
        "rejected_total": sum(rejected.values()),
        "api": {"fast_reads": ctx.fast_reads},
    }
    if ctx.lag_probe is not None:
        doc["event_loop"] = ctx.lag_probe.summary()
    if ctx.session_control is not None:
        doc["session_changes"] = ctx.session_control.status()
    if ctx.viewer is not None and hasattr(ctx.viewer, "stats"):
        try:
            doc["viewer"] = ctx.viewer.stats()
        except Exception as exc:          # nor for a viewer bug
            doc["viewer"] = {"error": str(exc)}
    bridge = ctx.bridge
    if bridge is not None and hasattr(bridge, "metrics"):
        try:
            doc["bridge"] = bridge.metrics()
        except Exception as exc:          # the metrics page must not fail for a bridge bug
            doc["bridge"] = {"error": str(exc)}
    return doc


# async, and answered before FastAPI for plain GETs: see routes/health.py
@router.get("/api/metrics")
async def metrics(request: Request) -> Response:
    """Counters of the loop, the bridge, the viewer and every rejection by reason."""
    return json_response(await metrics_document(request.app.state.ctx))
