"""Who may change the session from the viewer: each browser tab starts read-only.

Browsers apply no same-origin rule to websockets, so any web page a user has open could
reach the viewer's port and send GUI updates (a scheme change is broadcast to every
site). So the controls that change the session or the hand are locked for every
connection until it is unlocked with the session token (typed into the panel, compared
in constant time) or this viewer's key (printed with its URL; derived from the token, it
opens the viewer but not the API or the peer links; random per start without a token). The lock is checked by
the viewer itself, on every event: a disabled control in the page is only a hint, and a
raw websocket can send anything. A websocket whose ``Origin`` is not the viewer's own
page is closed before it is served. See ``docs/viewer.md``.
"""

from __future__ import annotations

import base64
import collections
import hashlib
import hmac
import logging
import secrets
import threading
import time
from typing import Any, Iterable
from urllib.parse import urlsplit

from ..security.hosts import host_allowed

__all__ = ["ViewerAccess", "UNLOCK_HINT", "origin_allowed", "viewer_key"]

log = logging.getLogger("cohaptic.viewer")

MAX_SECRET_CHARS = 1024
LOG_EVERY_S = 10.0       # at most one warning per reason per 10 s (counts are kept)
UNLOCK_HINT = ("Locked (read-only): open Access at the top of the panel and enter the "
               "session token or this viewer's key, then press Unlock")


def viewer_key(token: str | None) -> str:
    """The viewer's key: derived from the session token (HMAC-SHA256 of a fixed label),
    so the site can print it without talking to the viewer, and so it opens only the
    viewer: it cannot be turned back into the token that guards the peer links, the
    device endpoint and the API. Without a token, a random key for this start."""
    if not token:
        return secrets.token_urlsafe(12)
    digest = hmac.new(token.encode("utf-8"), b"cohaptic viewer key", hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest[:12]).decode("ascii")


def origin_allowed(origin: str | None, host: str | None,
                   extra: Iterable[str] = ()) -> bool:
    """True for no ``Origin`` (not a browser: it still needs the secret to unlock), the
    viewer's own page (``http(s)://`` + the request's ``Host``) or an origin in ``extra``."""
    if origin is None:
        return True
    origin = origin.strip().lower().rstrip("/")
    if origin in {o.strip().lower().rstrip("/") for o in extra}:
        return True
    parts = urlsplit(origin)
    if parts.scheme not in ("http", "https") or not parts.netloc or not host:
        return False               # "null" (sandboxed frames, file:) and the like
    return parts.netloc == host.strip().lower()


class ViewerAccess:
    """The lock of one viewer: which connected clients are unlocked, and counts."""

    def __init__(self, token: str | None, *, key: str | None = None,
                 allowed_origins: Iterable[str] = (),
                 allowed_hosts: frozenset[str] = frozenset()) -> None:
        self.key = key or viewer_key(token)
        self.allowed_hosts = allowed_hosts     # --allowed-host (security/hosts.py)
        self._secrets = [s.encode("utf-8") for s in (token, self.key) if s]
        self.allowed_origins = tuple(allowed_origins)
        self._unlocked: set[int] = set()
        self._blocked: set[int] = set()     # closed for their Origin: never served
        self._lock = threading.Lock()
        self.counts: collections.Counter[str] = collections.Counter()
        self._last_log: dict[str, float] = {}

    # ------------------------------------------------------------------ the lock
    def matches(self, offered: Any) -> bool:
        """Constant-time check of ``offered`` against the token and the key (both are
        always compared, so the time taken tells neither which nor how much matched)."""
        if not isinstance(offered, str) or not offered or len(offered) > MAX_SECRET_CHARS:
            return False
        raw = offered.strip().encode("utf-8")
        hit = False
        for s in self._secrets:
            hit |= hmac.compare_digest(s, raw)
        return hit

    def unlock(self, client_id: int, offered: Any) -> bool:
        """Unlock ``client_id`` if ``offered`` is the token or the key."""
        if not self.matches(offered):
            self.refuse("viewer:bad_secret", f"client {client_id}: wrong token or key")
            return False
        with self._lock:
            self._unlocked.add(int(client_id))
        self.counts["viewer:unlocked"] += 1
        return True

    def lock(self, client_id: int) -> None:
        """Lock ``client_id`` again (its tab asked, or it went away)."""
        with self._lock:
            self._unlocked.discard(int(client_id))
            self._blocked.discard(int(client_id))

    def is_blocked(self, client_id: int) -> bool:
        """True for a client closed for its Origin (build nothing for it)."""
        with self._lock:
            return int(client_id) in self._blocked

    def is_unlocked(self, client_id: int | None) -> bool:
        """True if browser tab ``client_id`` may change the session."""
        if client_id is None:
            return False
        with self._lock:
            return int(client_id) in self._unlocked

    def refuse(self, reason: str, detail: str) -> None:
        """Count a refusal (``viewer:locked``, ``viewer:origin``, ...); log it, rate-limited."""
        self.counts[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -LOG_EVERY_S) >= LOG_EVERY_S:
            self._last_log[reason] = now
            log.warning("viewer refused (%s, %d so far): %s", reason, self.counts[reason], detail)

    # ------------------------------------------------------------------ Origin
    def guard_origins(self, server: Any) -> bool:
        """Close websockets from other pages' origins as they connect (before anything is
        sent to them). viser has no public handshake hook, so this uses its websocket
        server's connect callback and live connections; False if they are not there
        (the lock still holds)."""
        ws_server = getattr(server, "_websock_server", None)
        live = getattr(ws_server, "_live_connections", None)
        if ws_server is None or live is None or not hasattr(ws_server, "on_client_connect"):
            log.warning("viewer: this viser offers no connection hook; Origin not checked "
                        "(the controls stay locked without the token)")
            return False

        async def check(conn: Any) -> None:
            ws = live.get(conn.client_id)
            request = getattr(ws, "request", None)
            if request is None:
                return
            origin = request.headers.get("Origin")
            host = request.headers.get("Host")
            if not host_allowed(host, self.allowed_hosts):     # DNS rebinding
                self.refuse("viewer:host", f"websocket for host {host!r} (origin {origin!r})")
                with self._lock:
                    self._blocked.add(int(conn.client_id))
                await ws.close(1008, "not this viewer's host name")
                return
            if not origin_allowed(origin, host, self.allowed_origins):
                self.refuse("viewer:origin", f"websocket from origin {origin!r} (host {host!r})")
                with self._lock:
                    self._blocked.add(int(conn.client_id))
                await ws.close(1008, f"origin {origin} may not use this viewer")

        ws_server.on_client_connect(check)
        return True

    def stats(self) -> dict[str, int]:
        """Unlocked tabs and refusals by reason."""
        with self._lock:
            unlocked = len(self._unlocked)
        return {"unlocked_clients": unlocked, **dict(self.counts)}
