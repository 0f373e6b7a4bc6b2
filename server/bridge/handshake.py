"""The peer handshake: who may join a site's mesh, and why a link is refused.

The dialing site (the lower id) sends ``hello``; the accepting site answers ``accept`` or
``refuse`` with a reason and closes with 1008 (policy violation). A link carries packets
only between sites that run the same protocol, hold the session token (compared in
constant time, before anything about the session is revealed), are peers in the
session's topology, and agree on the session fingerprint (masses, periods, scheme, gains:
copies coupled with different gains do not converge to one VE, Ch 3.3). ``epoch`` is the
sender's instance id, new at each start. Messages and order of checks: ``docs/bridge.md``.
"""

from __future__ import annotations

import hmac
import json
from dataclasses import dataclass
from typing import Any, Iterable

from ..engine.errors import CohapticError

__all__ = [
    "BRIDGE_PROTOCOL_VERSION", "CLOSE_POLICY_VIOLATION", "REFUSAL_REASONS", "Refusal",
    "Hello", "encode_hello", "encode_accept", "encode_refuse", "parse_control",
    "check_hello", "check_accept", "tokens_match",
]

BRIDGE_PROTOCOL_VERSION = 1
CLOSE_POLICY_VIOLATION = 1008
MAX_TOKEN_CHARS = 1024
REFUSAL_REASONS = ("malformed", "protocol", "token", "site", "dialing_rule", "fingerprint",
                   "identity", "clock", "replay", "duplicate",   # these four: identity.py, bridge.py
                   "transport")                                   # transport_choice.py


class Refusal(CohapticError):
    """A handshake that must not go on; ``reason`` is one of :data:`REFUSAL_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


MAX_EPOCH = 2**32 - 1


@dataclass(frozen=True)
class Hello:
    protocol: int
    site_id: int
    fingerprint: str
    session_name: str
    epoch: int = 0


def tokens_match(given: str, expected: str) -> bool:
    """Constant-time token comparison (no early exit on the first differing byte)."""
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


def encode_hello(site_id: int, fingerprint: str, token: str, session_name: str = "",
                 epoch: int = 0, extra: dict[str, Any] | None = None) -> str:
    """The dialer's ``hello`` text frame (``extra``: more fields, e.g. the datagram offer)."""
    return json.dumps({"type": "hello", "protocol": BRIDGE_PROTOCOL_VERSION, "site": site_id,
                       "session": fingerprint, "token": token, "name": session_name,
                       "epoch": epoch, **(extra or {})})


def encode_accept(site_id: int, fingerprint: str, epoch: int = 0,
                  extra: dict[str, Any] | None = None) -> str:
    """The accepting site's ``accept`` text frame (``extra`` as in :func:`encode_hello`)."""
    return json.dumps({"type": "accept", "protocol": BRIDGE_PROTOCOL_VERSION, "site": site_id,
                       "session": fingerprint, "epoch": epoch, **(extra or {})})


def encode_refuse(reason: str, detail: str) -> str:
    """A ``refuse`` text frame naming the reason (sent before the 1008 close)."""
    return json.dumps({"type": "refuse", "reason": reason, "detail": detail})


def parse_control(text: str | bytes, max_bytes: int) -> dict[str, Any]:
    """A JSON object with a string ``type``; anything else is ``malformed``."""
    if isinstance(text, bytes):
        raise Refusal("malformed", "expected a JSON text frame, got binary")
    if len(text) > max_bytes:
        raise Refusal("malformed", f"control frame of {len(text)} chars exceeds {max_bytes}")
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise Refusal("malformed", f"not JSON: {str(exc)[:200]}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise Refusal("malformed", "expected a JSON object with a string 'type'")
    return msg


def _int_field(msg: dict[str, Any], key: str) -> int:
    v = msg.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise Refusal("malformed", f"'{key}' must be an integer, got {str(v)[:40]!r}")
    if abs(v) > 2**63:                # a JSON integer of hundreds of digits
        raise Refusal("malformed", f"'{key}' is an integer of {len(str(v))} digits")
    return v


def _epoch_field(msg: dict[str, Any]) -> int:
    """The sender's instance id; 0 when absent (an older peer: every connection is then
    taken as a new instance, the safe reading)."""
    if "epoch" not in msg:
        return 0
    v = _int_field(msg, "epoch")
    if not 0 <= v <= MAX_EPOCH:
        raise Refusal("malformed", f"'epoch' must be in [0, {MAX_EPOCH}], got {v}")
    return v


def _str_field(msg: dict[str, Any], key: str, max_chars: int = MAX_TOKEN_CHARS) -> str:
    v = msg.get(key)
    if not isinstance(v, str) or len(v) > max_chars:
        raise Refusal("malformed", f"'{key}' must be a string of at most {max_chars} chars")
    return v


def _check_protocol(msg: dict[str, Any]) -> int:
    version = _int_field(msg, "protocol")
    if version != BRIDGE_PROTOCOL_VERSION:
        raise Refusal("protocol", f"peer protocol {version}, this site speaks "
                                  f"{BRIDGE_PROTOCOL_VERSION}")
    return version


def _check_fingerprint(theirs: str, ours: str) -> None:
    if theirs != ours:
        raise Refusal("fingerprint", f"session fingerprint {theirs} differs from this site's "
                                     f"{ours}: masses, periods, scheme and gains must agree")


def check_hello(msg: dict[str, Any], *, my_site: int, peers: Iterable[int], fingerprint: str,
                token: str) -> Hello:
    """Validate a dialer's hello at the accepting site; raises :class:`Refusal`."""
    if msg.get("type") != "hello":
        raise Refusal("malformed", f"expected 'hello', got {msg.get('type')!r}")
    version = _check_protocol(msg)
    if not tokens_match(_str_field(msg, "token"), token):
        raise Refusal("token", "wrong session token")
    site = _int_field(msg, "site")
    if site not in set(peers):
        raise Refusal("site", f"site {site} is not a peer of site {my_site} in this session")
    if site > my_site:
        raise Refusal("dialing_rule", f"site {site} must accept site {my_site}'s connection, "
                                      f"not dial it (lower ids dial higher ids)")
    _check_fingerprint(_str_field(msg, "session"), fingerprint)
    name = msg.get("name", "")
    return Hello(version, site, fingerprint, name if isinstance(name, str) else "",
                 _epoch_field(msg))


def check_accept(msg: dict[str, Any], *, expected_site: int, fingerprint: str) -> int:
    """Validate the acceptor's answer at the dialing site; its epoch (0: not given).
    Raises :class:`Refusal` (with the acceptor's own reason when it refused)."""
    kind = msg.get("type")
    if kind == "refuse":
        reason = msg.get("reason")
        detail = msg.get("detail")
        raise Refusal(reason if reason in REFUSAL_REASONS else "malformed",
                      f"refused by site {expected_site}: {detail}")
    if kind != "accept":
        raise Refusal("malformed", f"expected 'accept' or 'refuse', got {kind!r}")
    _check_protocol(msg)
    site = _int_field(msg, "site")
    if site != expected_site:
        raise Refusal("site", f"dialed site {expected_site} but site {site} answered")
    _check_fingerprint(_str_field(msg, "session"), fingerprint)
    return _epoch_field(msg)
