"""Per-peer command-line items, ``--flag ID=VALUE``: each ID a peer of this site in the
session, each given once, each value converted (or a one-line error naming the item)."""

from __future__ import annotations

from typing import Any, Callable, TypeVar

from ..engine.errors import CohapticError

__all__ = ["parse_peer_items"]

T = TypeVar("T")


def parse_peer_items(items: list[str], session: Any, site_id: int, *, flag: str, form: str,
                     convert: Callable[[str, str], T]) -> dict[int, T]:
    """``items`` as {peer id: convert(value, item)}; ``form`` is the expected spelling
    shown in errors (``ID=SECONDS``); ``convert`` raises :class:`CohapticError`."""
    allowed = set(session.peers(site_id))
    out: dict[int, T] = {}
    for item in items:
        sid, sep, value = item.partition("=")
        try:
            peer = int(sid)
        except ValueError:
            raise CohapticError(f"{flag} {item!r}: expected {form}") from None
        if not sep:
            raise CohapticError(f"{flag} {item!r}: expected {form}")
        if peer not in allowed:
            raise CohapticError(f"{flag} {item!r}: site {peer} is not a peer of site {site_id} in "
                                f"session {session.name!r} (peers: {', '.join(map(str, sorted(allowed)))})")
        if peer in out:
            raise CohapticError(f"{flag}: site {peer} given twice")
        out[peer] = convert(value, item)
    return out
