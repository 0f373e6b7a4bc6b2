"""Which ``Host`` names a site answers to: against DNS rebinding.

A web page at ``evil.example`` can make its own name resolve to 127.0.0.1 and then read
``http://evil.example:8001/api/state`` as same-origin: the browser sends ``Host:
evil.example:8001`` (and that Origin). A site answers only to IP literals (a rebinding
attack needs a name it controls), ``localhost`` and the names given with
``--allowed-host``; anything else gets 421 (Misdirected Request). A request without a
Host (no browser sends one) is let through: the token guards it as before.
"""

from __future__ import annotations

import ipaddress
from typing import Iterable

__all__ = ["host_allowed", "host_name", "normalise_hosts"]


def host_name(header: str) -> str:
    """The name of a ``Host`` header value, port and IPv6 brackets removed, lower case."""
    h = header.strip().lower()
    if h.startswith("["):                    # [::1]:8001
        return h[1:h.find("]")] if "]" in h else h
    if h.count(":") == 1:
        h = h.split(":", 1)[0]
    return h.rstrip(".")


def normalise_hosts(names: Iterable[str]) -> frozenset[str]:
    """``--allowed-host`` values as :func:`host_allowed` compares them."""
    return frozenset(host_name(n) for n in names if n.strip())


def host_allowed(header: str | None, allowed: frozenset[str] = frozenset()) -> bool:
    """True for no Host, an IP literal, ``localhost`` (and ``*.localhost``) or a name in
    ``allowed`` (from :func:`normalise_hosts`)."""
    if header is None:
        return True
    name = host_name(header)
    if name == "localhost" or name.endswith(".localhost") or name in allowed:
        return True
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True
