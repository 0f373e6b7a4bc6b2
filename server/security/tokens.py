"""The shared session token: read from a file or generated, compared in constant time.

One token guards the peer links, the device endpoint and every write endpoint of a
site. Comparison uses :func:`hmac.compare_digest`, so the time taken does not reveal how
many leading characters of a guess were right.
"""

from __future__ import annotations

import hmac
import secrets
from pathlib import Path

from ..engine.errors import CohapticError

__all__ = ["TokenError", "load_token", "generate_token", "token_matches", "bearer_token"]

MIN_TOKEN_CHARS = 8
MAX_TOKEN_CHARS = 1024


class TokenError(CohapticError):
    """The token file is missing, empty or unusable."""


def generate_token() -> str:
    """A new random session token (URL-safe)."""
    return secrets.token_urlsafe(24)


def load_token(path: str | Path | None) -> tuple[str, bool]:
    """(token, generated): the first line of ``path``, or a fresh random token."""
    if path is None:
        return generate_token(), True
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise TokenError(f"token file {p}: {exc.strerror or exc}") from None
    token = text.splitlines()[0].strip() if text.strip() else ""
    if len(token) < MIN_TOKEN_CHARS:
        raise TokenError(f"token file {p}: the first line must hold a token of at least "
                         f"{MIN_TOKEN_CHARS} characters")
    if len(token) > MAX_TOKEN_CHARS:
        raise TokenError(f"token file {p}: token longer than {MAX_TOKEN_CHARS} characters")
    return token, False


def token_matches(expected: str, offered: str | None) -> bool:
    """Constant-time comparison (``None`` or a non-string never matches)."""
    if not isinstance(offered, str):
        return False
    return hmac.compare_digest(expected.encode("utf-8"), offered.encode("utf-8"))


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, or None."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()
