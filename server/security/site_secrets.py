"""Per-site identity without TLS: one secret key per pair of sites, each site holding only its own.

``cohaptic tokens --sites N`` (and ``cohaptic certs``) write ``siteI.secrets`` for each
site I: the keys of the pairs (I, J) for every other site J, and nothing else. A site
signs its peer hello with the key of that pair (``bridge/identity.py``), so a process
that holds the session token, or even another site's file, cannot pass for site I to
site J: only I and J know the key of (I, J). Without a file, the pair key is derived
from the session token (anyone holding the token can then be any site, as before).
:func:`link_secret` is the one place a pair's key comes from; the peer handshake and the
datagram link keys both derive from it. File format: ``docs/site.md``.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from ..engine.errors import CohapticError

__all__ = ["SiteSecretsError", "SiteSecrets", "load_site_secrets", "write_site_secrets",
           "make_pair_keys", "link_secret", "PAIR_KEY_BYTES", "FORMAT"]

PAIR_KEY_BYTES = 32
FORMAT = "cohaptic-site-secrets/1"
MAX_FILE_BYTES = 64 * 1024
_TOKEN_LABEL = b"cohaptic pair key from the session token"


class SiteSecretsError(CohapticError):
    """A site-secrets file is missing, malformed or for another site."""


@dataclass(frozen=True)
class SiteSecrets:
    """The pair keys one site holds: ``pair_keys[J]`` is the key of the pair (site, J)."""

    site_id: int
    pair_keys: Mapping[int, bytes]

    def key_for(self, peer_id: int) -> bytes | None:
        """The key shared with ``peer_id``, or None when this file holds none for it."""
        return self.pair_keys.get(peer_id)


def make_pair_keys(site_ids: Iterable[int]) -> dict[tuple[int, int], bytes]:
    """A fresh random key for every unordered pair (i < j) of ``site_ids``."""
    ids = sorted(set(int(s) for s in site_ids))
    return {(a, b): secrets.token_bytes(PAIR_KEY_BYTES)
            for k, a in enumerate(ids) for b in ids[k + 1:]}


def write_site_secrets(out_dir: str | Path, site_ids: Iterable[int]) -> dict[int, Path]:
    """Write ``siteI.secrets`` (mode 0600) for each site: the keys of its pairs only."""
    ids = sorted(set(int(s) for s in site_ids))
    if not ids:
        raise SiteSecretsError("--sites must be at least 1")
    out = Path(out_dir)
    keys = make_pair_keys(ids)
    written: dict[int, Path] = {}
    try:
        out.mkdir(parents=True, exist_ok=True)
        for sid in ids:
            pairs = {str(b if a == sid else a): k.hex()
                     for (a, b), k in keys.items() if sid in (a, b)}
            path = out / f"site{sid}.secrets"
            path.write_text(json.dumps({"format": FORMAT, "site": sid, "pairs": pairs},
                                       indent=1) + "\n", encoding="utf-8")
            os.chmod(path, 0o600)
            written[sid] = path
    except OSError as exc:
        raise SiteSecretsError(f"--out {out}: {exc.strerror or exc}") from None
    return written


def load_site_secrets(path: str | Path, site_id: int) -> SiteSecrets:
    """The pair keys of ``path``, which must be site ``site_id``'s file (one-line errors)."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_FILE_BYTES:
            raise SiteSecretsError(f"--site-secrets {p}: larger than {MAX_FILE_BYTES} bytes")
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SiteSecretsError(f"--site-secrets {p}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise SiteSecretsError(f"--site-secrets {p}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise SiteSecretsError(f"--site-secrets {p}: not a {FORMAT} file "
                               "(make one with cohaptic tokens --sites N)")
    if doc.get("site") != site_id:
        raise SiteSecretsError(f"--site-secrets {p} is site {doc.get('site')!r}'s file, "
                               f"not site {site_id}'s")
    pairs = doc.get("pairs")
    if not isinstance(pairs, dict):
        raise SiteSecretsError(f"--site-secrets {p}: 'pairs' must be an object")
    keys: dict[int, bytes] = {}
    for peer, text in pairs.items():
        try:
            pid, key = int(peer), bytes.fromhex(text)
        except (TypeError, ValueError):
            raise SiteSecretsError(f"--site-secrets {p}: pair {peer!r} is not a site id "
                                   "with a hex key") from None
        if len(key) != PAIR_KEY_BYTES or pid == site_id:
            raise SiteSecretsError(f"--site-secrets {p}: pair {peer!r} needs a "
                                   f"{PAIR_KEY_BYTES}-byte key of another site")
        keys[pid] = key
    return SiteSecrets(site_id, keys)


def link_secret(site_id: int, peer_id: int, token: str,
                site_secrets: SiteSecrets | None = None) -> bytes:
    """The secret of the link between ``site_id`` and ``peer_id`` (the same at both ends).

    The pair key from ``site_secrets`` when it holds one for ``peer_id``; else a key
    derived from the session token and the pair (HMAC-SHA256), which any token holder
    can compute. The peer hello is signed with it, and link keys (datagrams) derive
    from it with a label of their own: ``hmac.new(link_secret(...), b"label", sha256)``.
    """
    if site_secrets is not None:
        key = site_secrets.key_for(peer_id)
        if key is not None:
            return key
    lo, hi = sorted((int(site_id), int(peer_id)))
    return hmac.new(token.encode("utf-8"), _TOKEN_LABEL + f" {lo} {hi}".encode(),
                    hashlib.sha256).digest()
