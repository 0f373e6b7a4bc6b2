"""``GET /api/metrics``: loop timing, synchronisation and rejected input.

* loop: rate and lateness (p50/p99/p99.9/max over the last 1000 ticks, and since start),
  late ticks (> 1 ms), as computed in the loop process;
* sync: the copy discrepancy, |x_o,local − x_o,j| between this site's box copy and the
  copy state last received from each peer j (the quantity the thesis's f2/f3 measure in
  the frequency domain, here as the live distance, in metres);
* rejected: messages refused, by source and reason (``peer:size``, ``device:json``, ...);
* event_loop: the main process's event-loop lag (:mod:`cohaptic.site.lag_probe`);
* viewer: the viewer process's state and update rate, when it runs.
"""

from __future__ import annotations

import math

from fastapi import APIRouter, Request, Response

from .json_out import json_response

__all__ = ["router", "copy_discrepancy"]

router = APIRouter(tags=["metrics"])


def copy_discrepancy(snap) -> dict[str, float]:
    """Distance (m) from this copy to each peer's last-known copy."""
    out = {}
    for p in snap.peers:
        d = math.dist(snap.box_pos, p.copy_pos)
        out[str(p.site_id)] = d
    return out


@router.get("/api/metrics")
def metrics(request: Request) -> Response:
    """Counters of the loop, the bridge, the viewer and every rejection by reason."""
    ctx = request.app.state.ctx
    rt = ctx.runtime
    snap = rt.latest_snapshot()
    rejected = dict(rt.rejected)
    counters = rt.loop_counters()
    if counters.get("ipc_bad"):
        rejected["loop:bad_message"] = counters["ipc_bad"]
    doc = {
        "site": rt.site_id,
        "loop": rt.loop_stats(),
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
    }
    if ctx.lag_probe is not None:
        doc["event_loop"] = ctx.lag_probe.summary()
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
    return json_response(doc)
