"""``cohaptic tokens``: a session token and per-site pair keys, for identity without TLS.

``cohaptic tokens --sites 3 --out keys/`` writes ``keys/token`` (the session token, for
``--token-file``) and ``keys/siteI.secrets`` for I = 1..3, each holding the keys of site
I's pairs only (:mod:`cohaptic.security.site_secrets`). Each site then runs ``cohaptic
site --token-file keys/token --site-secrets keys/siteI.secrets``: holding the token lets a
process into the session, only site I's file lets it be site I. See docs/site.md.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``tokens`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "tokens", help="make a session token and one pair-key file per site",
        description="Write DIR/token and DIR/siteI.secrets for sites 1..N: each site's "
                    "file holds the keys of its own pairs, so it proves which site it is.")
    p.add_argument("--sites", required=True, type=int, metavar="N", help="number of sites (ids 1..N)")
    p.add_argument("--out", required=True, metavar="DIR", help="directory to write into")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic tokens`` with the parsed ``args``; the exit status."""
    from ..security.site_secrets import write_site_secrets
    from ..security.tokens import generate_token

    if not 1 <= args.sites <= 64:
        raise CohapticError(f"--sites {args.sites}: must be in [1, 64]")
    files = write_site_secrets(args.out, range(1, args.sites + 1))
    token_path = Path(args.out) / "token"
    try:
        token_path.write_text(generate_token() + "\n", encoding="utf-8")
        os.chmod(token_path, 0o600)
    except OSError as exc:
        raise CohapticError(f"--out {args.out}: {exc.strerror or exc}") from None
    print(f"session token: {token_path}  (every site and device: --token-file {token_path})")
    for sid, path in files.items():
        print(f"  site {sid}: --site-secrets {path}   (give it to site {sid} alone)")
    return 0
