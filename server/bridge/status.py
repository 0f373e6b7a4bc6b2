"""The bridge's status tables: one row per peer link for ``GET /api/peers`` and the
viewer's link table, and the counters for ``GET /api/metrics``. Pure reads of
:class:`~.link.Link` state; times in ms, rates in Hz, losses as fractions.
"""

from __future__ import annotations

from typing import Any

from .link import Link

__all__ = ["peer_row", "metrics_row", "transport_of"]


def _emulated_rtt_ms(link: Link) -> float | None:
    return link.emulated_rtt_s * 1e3 if link.emulated_rtt_s is not None else None


def transport_of(link: Link, now_s: float) -> tuple[str | None, str]:
    """What carries ``link``'s outgoing packets now (``udp``, ``ws``, None: not
    connected) and why."""
    if not link.connected:
        return None, "not connected"
    if link.udp is None:
        return "ws", link.ws_reason
    return link.udp.choice.current(now_s), link.udp.choice.reason(now_s)


def peer_row(link: Link, *, site_id: int, configured_delay_s: float,
             now_s: float, shaped_by: str | None = None) -> dict[str, Any]:
    """One ``/api/peers`` entry for ``link`` seen from site ``site_id``; the horizon shown
    is the measured one once it drives the predictor, else ``configured_delay_s``.
    ``emulation`` says who delays the link: ``"app"`` (this site's emulator),
    ``shaped_by`` (e.g. ``"netem"``, the kernel) or None (the network alone)."""
    pid = link.peer_id
    s = link.stats.summary(now_s) if link.connected else None
    transport, transport_reason = transport_of(link, now_s)

    def ms(key: str) -> float | None:
        v = s.get(key) if s else None
        return None if v is None else float(v) * 1e3

    return {
        "site": pid, "connected": link.connected,
        "rtt_ms": ms("rtt_s"), "jitter_ms": ms("jitter_s"),
        "loss": s["loss"] if s else None, "rx_hz": s["rx_hz"] if s else 0.0,
        "one_way_delay_ms": ms("one_way_delay_s"),
        "reordered": s["reordered"] if s else 0,
        "horizon_ms": link.horizon.in_use_s(configured_delay_s) * 1e3,
        "horizon_measured": link.horizon.measured,
        "rtt_last_ms": ms("rtt_last_s"), "rtt_min_ms": ms("rtt_min_s"),
        "rtt_median_ms": ms("rtt_median_s"), "rtt_low_ms": ms("rtt_low_s"),
        "duplicates": s["duplicates"] if s else 0, "received": s["received"] if s else 0,
        "role": "dial" if link.url else ("accept" if pid < site_id else "none"),
        "url": link.url, "connects": link.connects, "last_error": link.last_error,
        "emulated_rtt_ms": _emulated_rtt_ms(link),
        "emulation": "app" if link.outgoing is not None else shaped_by,
        "emulator": link.emulator.stats() if link.emulator else None,
        "tx_frames": link.tx_frames, "tx_dropped": link.tx_unconnected + link.tx_queue_full,
        "rejected": dict(link.rejected),
        "transport": transport, "transport_reason": transport_reason,
        "udp": link.udp.stats() if link.udp is not None else None,
    }


def metrics_row(link: Link) -> dict[str, Any]:
    """One peer's ``/api/metrics`` counters: sent, dropped, emulated, rejected, recent RTT
    percentiles (ms)."""
    return {
        "connected": link.connected, "connects": link.connects,
        "tx_frames": link.tx_frames, "tx_unconnected": link.tx_unconnected,
        "tx_queue_full": link.tx_queue_full, "tx_udp_failed": link.tx_udp_failed,
        "rejected": dict(link.rejected),
        "udp": link.udp.stats() if link.udp is not None else None,
        "emulation": link.emulator.stats() if link.emulator else None,
        "emulated_rtt_ms": _emulated_rtt_ms(link),
        "rtt_recent_ms": {k: (v * 1e3 if k != "n" else v) for k, v in
                          link.stats.rtt_percentiles_s((50.0, 99.0, 99.9)).items()},
    }
