"""A session's certificates: one session CA and one certificate per site, signed by it.

Sites across the internet authenticate each other by certificate, not by address: every
site trusts only the session CA (``ca.pem``), so a peer whose certificate another CA
signed is refused in the TLS handshake. Each site certificate is valid for 127.0.0.1,
localhost and the host names given (subject alternative names), for both ends of a link
(server and client authentication), so the same pair of files serves the site's API and
dials its peers. Keys are ECDSA P-256; the CA's key is written too, for adding a site
later, and should be kept off the sites. See ``docs/site.md``.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..engine.errors import CohapticError

__all__ = ["CertificateError", "SiteFiles", "make_session_certificates", "DEFAULT_HOSTS",
           "VALID_DAYS"]

DEFAULT_HOSTS = ("127.0.0.1", "localhost")
VALID_DAYS = 365


class CertificateError(CohapticError):
    """The certificates cannot be made (a bad host name, an unwritable directory)."""


@dataclass(frozen=True)
class SiteFiles:
    """Where one site's certificate and key were written."""

    site_id: int
    cert: Path
    key: Path


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _san_entries(hosts: Sequence[str]) -> list:
    from cryptography import x509

    out: list = []
    for host in dict.fromkeys(hosts):          # keep order, drop repeats
        name = host.strip()
        if not name or any(c.isspace() for c in name) or "/" in name:
            raise CertificateError(f"--host {host!r} is not a host name or IP address")
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            out.append(x509.DNSName(name))
    return out


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cohaptic session"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _write(path: Path, data: bytes, private: bool) -> None:
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def make_session_certificates(out_dir: str | Path, sites: Sequence[int],
                              hosts: Sequence[str] = (), *, ca_name: str = "cohaptic session CA",
                              valid_days: int = VALID_DAYS) -> tuple[Path, list[SiteFiles]]:
    """Write ``ca.pem`` (+ ``ca.key``) and ``siteI.pem`` + ``siteI.key`` for each site I.

    Every site certificate names 127.0.0.1, localhost and ``hosts``. Returns the CA's
    path and one :class:`SiteFiles` per site.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    if not sites:
        raise CertificateError("--sites must be at least 1")
    if not 1 <= valid_days <= 3650:
        raise CertificateError(f"valid_days must be in [1, 3650], got {valid_days}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CertificateError(f"--out {out}: {exc.strerror or exc}") from None
    san = x509.SubjectAlternativeName(_san_entries([*DEFAULT_HOSTS, *hosts]))
    now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)   # small clock skew
    until = now + dt.timedelta(days=valid_days)

    ca_key = _new_key()
    ca_subject = _name(ca_name)
    ca_cert = (x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now).not_valid_after(until)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                            crl_sign=True, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False,
                                            key_agreement=False, encipher_only=False,
                                            decipher_only=False), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                              critical=False)
               .sign(ca_key, hashes.SHA256()))
    ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    files: list[SiteFiles] = []
    try:
        _write(out / "ca.pem", _pem_cert(ca_cert), private=False)
        _write(out / "ca.key", _pem_key(ca_key), private=True)
        for sid in sites:
            key = _new_key()
            cert = (x509.CertificateBuilder().subject_name(_name(f"site {sid}"))
                    .issuer_name(ca_subject).public_key(key.public_key())
                    .serial_number(x509.random_serial_number())
                    .not_valid_before(now).not_valid_after(until)
                    .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                    .add_extension(san, critical=False)
                    .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                          ExtendedKeyUsageOID.CLIENT_AUTH]),
                                   critical=False)
                    .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski),
                                   critical=False)
                    .sign(ca_key, hashes.SHA256()))
            sf = SiteFiles(int(sid), out / f"site{sid}.pem", out / f"site{sid}.key")
            _write(sf.cert, _pem_cert(cert), private=False)
            _write(sf.key, _pem_key(key), private=True)
            files.append(sf)
    except OSError as exc:
        raise CertificateError(f"--out {out}: {exc.strerror or exc}") from None
    return out / "ca.pem", files
