"""``cohaptic certs``: make a session CA and one certificate per site, for TLS between sites.

``cohaptic certs --sites 3 --out certs/ --host site2.example.org`` writes ``certs/ca.pem``
(and the CA's key ``ca.key``, to keep off the sites) and ``certs/siteI.pem`` +
``certs/siteI.key`` for I = 1..3, valid for 127.0.0.1, localhost and every ``--host``, and
``certs/siteI.secrets`` (the site's pair keys, as ``cohaptic tokens`` writes them). Each
site then runs ``cohaptic site --tls-cert certs/siteI.pem --tls-key certs/siteI.key
--tls-ca certs/ca.pem --site-secrets certs/siteI.secrets``. See docs/site.md.
"""

from __future__ import annotations

import argparse
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``certs`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "certs", help="make a session CA and one TLS certificate per site",
        description="Write DIR/ca.pem and DIR/siteI.pem + DIR/siteI.key for sites 1..N, "
                    "each valid for 127.0.0.1, localhost and every --host.")
    p.add_argument("--sites", required=True, type=int, metavar="N", help="number of sites (ids 1..N)")
    p.add_argument("--out", required=True, metavar="DIR", help="directory to write into")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="another host name or IP address the sites are reached at (repeat)")
    p.add_argument("--days", type=int, default=365, metavar="D", help="validity (default 365)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic certs`` with the parsed ``args``; the exit status."""
    from ..security.certificates import make_session_certificates

    if not 1 <= args.sites <= 64:
        raise CohapticError(f"--sites {args.sites}: must be in [1, 64]")
    from ..security.site_secrets import write_site_secrets

    ca, files = make_session_certificates(args.out, range(1, args.sites + 1), args.host,
                                          valid_days=args.days)
    secrets = write_site_secrets(args.out, range(1, args.sites + 1))
    print(f"session CA: {ca}  (its key {ca.with_suffix('.key')}: keep it off the sites)")
    for f in files:
        print(f"  site {f.site_id}: --tls-cert {f.cert} --tls-key {f.key} --tls-ca {ca} "
              f"--site-secrets {secrets[f.site_id]}")
    return 0
