"""The mirror's datagrams: an authenticated hello, its ACK, wrapped data and echo probes.

A hello (68 B) registers one endpoint of one link: magic, version, kind (a link's
site, or a probe wanting echoes), site id, link id, a timestamp and a fresh nonce,
under HMAC-SHA256 keyed by the mirror token. The ACK (32 B) is smaller than the hello,
so the mirror never amplifies. Data is ``MAGIC_DATA | link id | payload``: the payload
(the datagram transport's sealed packet) is forwarded as is; the mirror can neither read
nor alter it undetected. Echo probes are ``MAGIC_ECHO | link id | seq | send time``,
returned as they came (the same size) to a registered probe.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from dataclasses import dataclass

__all__ = ["Hello", "HELLO_SIZE", "ACK_SIZE", "DATA_HEADER_SIZE", "ECHO_SIZE",
           "KIND_SITE", "KIND_PROBE", "MAGIC_HELLO", "MAGIC_ACK", "MAGIC_DATA", "MAGIC_ECHO",
           "encode_hello", "decode_hello", "verify_hello", "encode_ack", "check_ack",
           "wrap_data", "unwrap_data", "encode_echo", "decode_echo", "link_id_for"]

MAGIC_HELLO, MAGIC_ACK, MAGIC_DATA, MAGIC_ECHO = b"CMH1", b"CMA1", b"CMD1", b"CME1"
VERSION = 1
KIND_SITE, KIND_PROBE = 1, 2
NONCE_BYTES = 16
MAC_BYTES = 32
ACK_MAC_BYTES = 16

_HELLO_BODY = struct.Struct("!4sBBHIQ16s")      # magic, version, kind, site, link, t_ns, nonce
HELLO_SIZE = _HELLO_BODY.size + MAC_BYTES        # 68
_ACK_BODY = struct.Struct("!4sI8s")              # magic, link, nonce[:8]
ACK_SIZE = _ACK_BODY.size + ACK_MAC_BYTES        # 32
_DATA = struct.Struct("!4sI")
DATA_HEADER_SIZE = _DATA.size
_ECHO = struct.Struct("!4sIIQ")                  # magic, link, seq, sent_ns
ECHO_SIZE = _ECHO.size


@dataclass(frozen=True)
class Hello:
    """One endpoint's registration: who (site), for which link, when (ns), and a nonce."""

    kind: int
    site_id: int
    link_id: int
    timestamp_ns: int
    nonce: bytes


def _key(token: str) -> bytes:
    return hashlib.sha256(b"cohaptic-mirror-v1" + token.encode("utf-8")).digest()


def encode_hello(token: str, hello: Hello) -> bytes:
    """The hello's bytes, MAC appended."""
    body = _HELLO_BODY.pack(MAGIC_HELLO, VERSION, hello.kind, hello.site_id, hello.link_id,
                            hello.timestamp_ns, hello.nonce)
    return body + hmac.new(_key(token), body, hashlib.sha256).digest()


def decode_hello(data: bytes) -> Hello | None:
    """The hello's fields, unchecked, or None if ``data`` is not shaped like one."""
    if len(data) != HELLO_SIZE or not data.startswith(MAGIC_HELLO):
        return None
    _, version, kind, site, link, t_ns, nonce = _HELLO_BODY.unpack_from(data)
    if version != VERSION or kind not in (KIND_SITE, KIND_PROBE):
        return None
    return Hello(kind, site, link, t_ns, nonce)


def verify_hello(token: str, data: bytes) -> bool:
    """The hello's MAC is right under ``token`` (constant-time)."""
    body, mac = data[:_HELLO_BODY.size], data[_HELLO_BODY.size:]
    return hmac.compare_digest(hmac.new(_key(token), body, hashlib.sha256).digest(), mac)


def encode_ack(token: str, hello: Hello) -> bytes:
    """The mirror's answer to an accepted hello (smaller than the hello)."""
    body = _ACK_BODY.pack(MAGIC_ACK, hello.link_id, hello.nonce[:8])
    return body + hmac.new(_key(token), body, hashlib.sha256).digest()[:ACK_MAC_BYTES]


def check_ack(token: str, data: bytes, link_id: int) -> bytes | None:
    """The nonce prefix an ACK answers, if it is an authentic ACK for ``link_id``."""
    if len(data) != ACK_SIZE or not data.startswith(MAGIC_ACK):
        return None
    body, mac = data[:_ACK_BODY.size], data[_ACK_BODY.size:]
    good = hmac.new(_key(token), body, hashlib.sha256).digest()[:ACK_MAC_BYTES]
    _, link, nonce8 = _ACK_BODY.unpack(body)
    if link != link_id or not hmac.compare_digest(good, mac):
        return None
    return nonce8


def wrap_data(link_id: int, payload: bytes) -> bytes:
    """A datagram for the mirror to forward on ``link_id``."""
    return _DATA.pack(MAGIC_DATA, link_id) + payload


def unwrap_data(data: bytes) -> tuple[int, bytes] | None:
    """(link id, payload) of a wrapped datagram, or None."""
    if len(data) < DATA_HEADER_SIZE or not data.startswith(MAGIC_DATA):
        return None
    _, link = _DATA.unpack_from(data)
    return link, data[DATA_HEADER_SIZE:]


def encode_echo(link_id: int, seq: int, sent_ns: int) -> bytes:
    """A probe packet."""
    return _ECHO.pack(MAGIC_ECHO, link_id, seq, sent_ns)


def decode_echo(data: bytes) -> tuple[int, int, int] | None:
    """(link id, seq, sent ns) of a probe packet, or None."""
    if len(data) != ECHO_SIZE or not data.startswith(MAGIC_ECHO):
        return None
    _, link, seq, sent_ns = _ECHO.unpack(data)
    return link, seq, sent_ns


def link_id_for(site_a: int, site_b: int, session_fingerprint: str) -> int:
    """The link id both sites of a link derive on their own (no negotiation): a hash of
    the session's fingerprint and the two site ids, in order."""
    lo, hi = sorted((site_a, site_b))
    digest = hashlib.sha256(f"cohaptic-link|{session_fingerprint}|{lo}|{hi}".encode()).digest()
    return int.from_bytes(digest[:4], "big")
