"""Which site is dialing: the hello and the accept signed with the pair's key.

The token says a dialer belongs to the session; the proof says which site it is. The
hello carries a fresh ``nonce``, the sender's wall clock ``time_ms`` and ``proof``, an
HMAC-SHA256 under the key of the pair (dialer, acceptor)
(:func:`cohaptic.security.site_secrets.link_secret`) over the protocol, both ids, the
fingerprint, the dialer's epoch, nonce and time. The acceptor refuses a wrong proof
(``identity``), a nonce it has seen (``replay``) and a clock more than
:data:`MAX_CLOCK_SKEW_S` off (``clock``, which bounds how long nonces are remembered);
its accept proves the acceptor back over the hello's nonce and its own epoch.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import time
from collections import OrderedDict
from typing import Any, Callable

from .handshake import BRIDGE_PROTOCOL_VERSION, Refusal

__all__ = ["MAX_CLOCK_SKEW_S", "ReplayGuard", "sign_hello", "verify_hello", "sign_accept",
           "verify_accept"]

MAX_CLOCK_SKEW_S = 60.0
NONCE_CHARS = 32              # 16 random bytes, hex
MAX_REMEMBERED = 65536        # nonces kept (at most 2 min of hellos)


def _mac(key: bytes, *parts: Any) -> str:
    text = "|".join(str(p) for p in parts).encode("utf-8")
    return hmac.new(key, text, hashlib.sha256).hexdigest()


def _offer(msg: dict[str, Any]) -> str:
    """The datagram offer (port, nonce, mode) as signed: canonical JSON, so a man in the
    middle of a plain-ws handshake can't redirect the link's datagrams or change its keys."""
    return json.dumps(msg.get("udp"), sort_keys=True, separators=(",", ":"))


def _hello_mac(key: bytes, msg: dict[str, Any], acceptor: int) -> str:
    return _mac(key, "cohaptic hello", BRIDGE_PROTOCOL_VERSION, msg.get("site"), acceptor,
                msg.get("session"), msg.get("epoch", 0), msg.get("nonce"), msg.get("time_ms"),
                _offer(msg))


def sign_hello(hello_text: str, key: bytes, acceptor: int,
               clock: Callable[[], float] = time.time) -> tuple[str, str]:
    """``hello_text`` (from :func:`~.handshake.encode_hello`) with nonce, time and proof
    added; returns (the signed text, its nonce)."""
    msg = json.loads(hello_text)
    msg["nonce"] = secrets.token_hex(NONCE_CHARS // 2)
    msg["time_ms"] = int(clock() * 1000)
    msg["proof"] = _hello_mac(key, msg, acceptor)
    return json.dumps(msg), msg["nonce"]


class ReplayGuard:
    """Nonces seen within the clock window (a hello older than that is refused anyway)."""

    def __init__(self, window_s: float = 2 * MAX_CLOCK_SKEW_S) -> None:
        self.window_s = window_s
        self._seen: OrderedDict[str, float] = OrderedDict()

    def fresh(self, nonce: str, now_s: float) -> bool:
        """True (and remembered) the first time ``nonce`` is offered."""
        seen = self._seen
        while seen and (len(seen) >= MAX_REMEMBERED
                        or now_s - next(iter(seen.values())) > self.window_s):
            seen.popitem(last=False)
        if nonce in seen:
            return False
        seen[nonce] = now_s
        return True


def verify_hello(msg: dict[str, Any], key: bytes, acceptor: int, guard: ReplayGuard,
                 clock: Callable[[], float] = time.time) -> str:
    """Check a hello's proof at the acceptor (after :func:`~.handshake.check_hello`);
    its nonce, or :class:`Refusal` ``identity``, ``clock`` or ``replay``."""
    nonce, time_ms, proof = msg.get("nonce"), msg.get("time_ms"), msg.get("proof")
    if not (isinstance(nonce, str) and len(nonce) == NONCE_CHARS and isinstance(proof, str)
            and isinstance(time_ms, int) and not isinstance(time_ms, bool)
            and abs(time_ms) < 2**53):
        raise Refusal("identity", "the hello carries no proof of the site's identity "
                                  "(nonce, time_ms and proof)")
    if not hmac.compare_digest(proof.encode("ascii", "replace"),
                               _hello_mac(key, msg, acceptor).encode("ascii")):
        raise Refusal("identity", f"the hello does not prove it comes from site "
                                  f"{msg.get('site')}: signed with another key than that "
                                  f"pair's (check --site-secrets at both sites)")
    now = clock()
    skew_s = time_ms / 1000.0 - now
    if abs(skew_s) > MAX_CLOCK_SKEW_S:
        raise Refusal("clock", f"the dialer's clock is {skew_s:+.0f} s off this site's "
                               f"(at most {MAX_CLOCK_SKEW_S:g} s; synchronise both clocks)")
    if not guard.fresh(nonce, now):
        raise Refusal("replay", "a hello already seen (replayed)")
    return nonce


def sign_accept(accept_text: str, key: bytes, dialer: int, hello_nonce: str) -> str:
    """The acceptor's ``accept`` with its proof over the hello's nonce."""
    msg = json.loads(accept_text)
    msg["proof"] = _mac(key, "cohaptic accept", BRIDGE_PROTOCOL_VERSION, msg.get("site"),
                        dialer, msg.get("session"), msg.get("epoch", 0), hello_nonce, _offer(msg))
    return json.dumps(msg)


def verify_accept(msg: dict[str, Any], key: bytes, dialer: int, hello_nonce: str) -> None:
    """Check the acceptor's proof at the dialer; :class:`Refusal` ``identity`` if wrong."""
    proof = msg.get("proof")
    want = _mac(key, "cohaptic accept", BRIDGE_PROTOCOL_VERSION, msg.get("site"), dialer,
                msg.get("session"), msg.get("epoch", 0), hello_nonce, _offer(msg))
    if not isinstance(proof, str) or not hmac.compare_digest(
            proof.encode("ascii", "replace"), want.encode("ascii")):
        raise Refusal("identity", f"site {msg.get('site')} did not prove its identity "
                                  "(its accept is not signed with this pair's key)")
