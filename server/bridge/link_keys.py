"""Per-connection datagram keys: HKDF over the link secret and both sides' handshake nonces.

No key crosses the wire: each side draws a fresh nonce for every connection and sends it
in its hello or accept; both derive the same two ChaCha20-Poly1305 keys (RFC 8439), one
per direction, by HKDF-SHA256 (RFC 5869) with the link secret
(:func:`cohaptic.security.site_secrets.link_secret`: the pair key, or one derived from the
token) as input key material, the two nonces as salt and a label of its own. A restarted site draws new nonces, so it gets new keys and its
old datagrams fail authentication. Each key seals a datagram under a 96-bit nonce made of
its 64-bit counter, which a sender never repeats under one key; :class:`ReplayWindow` is
the receiver's memory of the counters it has taken (RFC 4303 §3.4.3's sliding window).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = ["NONCE_BYTES", "KEY_BYTES", "TAG_BYTES", "REPLAY_WINDOW", "InvalidTag",
           "new_nonce", "LinkKeys", "derive_link_keys", "ReplayWindow"]

NONCE_BYTES = 16          # each side's fresh handshake nonce
KEY_BYTES = 32            # ChaCha20-Poly1305 key
TAG_BYTES = 16            # Poly1305 tag appended to every sealed datagram
REPLAY_WINDOW = 1024      # counters remembered behind the highest (8 s at 125 Hz)
_INFO = b"cohaptic datagram keys v1"


def new_nonce() -> bytes:
    """A fresh random handshake nonce (drawn per connection attempt)."""
    return secrets.token_bytes(NONCE_BYTES)


def _aead_nonce(counter: int) -> bytes:
    return counter.to_bytes(12, "little")


@dataclass(frozen=True)
class LinkKeys:
    """This side's two directions of one connection: seal what it sends, open what it
    receives (a different key each way, so the counters of the two never meet)."""

    send_key: bytes
    recv_key: bytes

    def __post_init__(self) -> None:
        object.__setattr__(self, "_send", ChaCha20Poly1305(self.send_key))
        object.__setattr__(self, "_recv", ChaCha20Poly1305(self.recv_key))

    def seal(self, counter: int, plaintext: bytes, aad: bytes) -> bytes:
        """Ciphertext and tag of ``plaintext`` under the send key, bound to ``aad``."""
        return self._send.encrypt(_aead_nonce(counter), plaintext, aad)   # type: ignore[attr-defined]

    def open(self, counter: int, sealed: bytes, aad: bytes) -> bytes:
        """The plaintext; raises :class:`InvalidTag` for anything not sealed by the peer's
        send key with this counter and ``aad``."""
        return self._recv.decrypt(_aead_nonce(counter), sealed, aad)   # type: ignore[attr-defined]


def derive_link_keys(secret: bytes, *, dialer: int, acceptor: int, dialer_nonce: bytes,
                     acceptor_nonce: bytes, me: int) -> LinkKeys:
    """The keys of one connection between ``dialer`` and ``acceptor`` as seen by ``me``
    (one of the two): HKDF-SHA256(secret, salt = dialer nonce ‖ acceptor nonce, info =
    label ‖ both site ids) → 64 bytes, the dialer→acceptor key then the reverse."""
    if me not in (dialer, acceptor) or dialer == acceptor:
        raise ValueError(f"site {me} is not one end of the link {dialer}->{acceptor}")
    for name, n in (("dialer", dialer_nonce), ("acceptor", acceptor_nonce)):
        if len(n) != NONCE_BYTES:
            raise ValueError(f"the {name}'s nonce must be {NONCE_BYTES} bytes, got {len(n)}")
    info = _INFO + b":%d>%d" % (dialer, acceptor)
    okm = HKDF(algorithm=hashes.SHA256(), length=2 * KEY_BYTES, salt=dialer_nonce + acceptor_nonce,
               info=info).derive(secret)
    d2a, a2d = okm[:KEY_BYTES], okm[KEY_BYTES:]
    return LinkKeys(d2a, a2d) if me == dialer else LinkKeys(a2d, d2a)


class ReplayWindow:
    """Which counters (from 1) were taken: a counter is new once, and one more than
    :data:`REPLAY_WINDOW` behind the highest is too old to tell, so it is refused too."""

    __slots__ = ("size", "highest", "_bits")

    def __init__(self, size: int = REPLAY_WINDOW) -> None:
        if size < 1:
            raise ValueError(f"window size must be >= 1, got {size}")
        self.size = size
        self.highest = 0
        self._bits = 0            # bit i: highest - i was taken

    def fresh(self, counter: int) -> bool:
        """True if ``counter`` has not been taken and is not too old (nothing changes)."""
        if counter <= 0:
            return False
        if counter > self.highest:
            return True
        back = self.highest - counter
        return back < self.size and not (self._bits >> back) & 1

    def take(self, counter: int) -> bool:
        """Take ``counter`` if :meth:`fresh`; True if it was taken now."""
        if not self.fresh(counter):
            return False
        if counter > self.highest:
            shift = counter - self.highest
            self._bits = ((self._bits << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            self.highest = counter
        else:
            self._bits |= 1 << (self.highest - counter)
        return True
