"""TLS between sites: the contexts for a site's API port and for dialing its peers.

A site given ``--tls-cert/--tls-key`` serves its API, ``/ws/peer`` and ``/ws/device``
over TLS. With ``--tls-ca`` (the session CA from ``cohaptic certs``) it also

* asks every client for a certificate; one that the session CA did not sign fails the
  handshake, and ``/ws/peer`` refuses a peer that sent none (browsers and device clients
  may come without one: they are held by the token instead);
* verifies every ``wss://`` peer it dials against that CA and the host name in the URL,
  and shows its own certificate, so both ends of a link know the other is of the session.

:func:`explain_tls_error` turns OpenSSL's reasons into a line an operator can act on;
it is what ``/api/peers`` shows as the link's last error.
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["TlsError", "TlsFiles", "server_context", "client_context", "explain_tls_error",
           "peer_certificate_name", "uvicorn_tls_options", "ws_protocol_with_peer_certificate",
           "client_certificate_name"]


class TlsError(CohapticError):
    """A certificate, key or CA file is missing or unusable."""


@dataclass(frozen=True)
class TlsFiles:
    """``--tls-cert``, ``--tls-key`` and the optional ``--tls-ca`` of one site."""

    cert: Path
    key: Path
    ca: Path | None = None

    @classmethod
    def from_args(cls, cert: str | None, key: str | None, ca: str | None) -> "TlsFiles | None":
        """None without TLS; a one-line error for half a pair or a missing file."""
        if cert is None and key is None:
            if ca is not None:
                raise TlsError("--tls-ca needs --tls-cert and --tls-key (this site's own pair)")
            return None
        if cert is None or key is None:
            raise TlsError("--tls-cert and --tls-key go together")
        files = cls(Path(cert), Path(key), Path(ca) if ca is not None else None)
        for flag, path in (("--tls-cert", files.cert), ("--tls-key", files.key),
                           ("--tls-ca", files.ca)):
            if path is not None and not path.is_file():
                raise TlsError(f"{flag} {path}: no such file")
        server_context(files)           # load once now: a bad file fails at start, not later
        return files


def _load_pair(ctx: ssl.SSLContext, files: TlsFiles) -> None:
    try:
        ctx.load_cert_chain(str(files.cert), str(files.key))
    except (ssl.SSLError, OSError) as exc:
        raise TlsError(f"--tls-cert {files.cert} / --tls-key {files.key}: {exc}") from None
    if files.ca is not None:
        try:
            ctx.load_verify_locations(cafile=str(files.ca))
        except (ssl.SSLError, OSError) as exc:
            raise TlsError(f"--tls-ca {files.ca}: {exc}") from None


def server_context(files: TlsFiles) -> ssl.SSLContext:
    """The API port's context: this site's pair; client certificates from the CA checked
    if offered (``CERT_OPTIONAL``), so that a foreign one fails the handshake."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    _load_pair(ctx, files)
    if files.ca is not None:
        ctx.verify_mode = ssl.CERT_OPTIONAL
    return ctx


def client_context(files: TlsFiles | None) -> ssl.SSLContext:
    """The context for dialing ``wss://`` peers: verify them against the session CA (the
    system's CAs without one) and the URL's host, and show this site's certificate."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.check_hostname = True
    ctx.verify_mode = ssl.CERT_REQUIRED
    if files is None:
        ctx.load_default_certs()
        return ctx
    try:
        ctx.load_cert_chain(str(files.cert), str(files.key))
        if files.ca is not None:
            ctx.load_verify_locations(cafile=str(files.ca))
        else:
            ctx.load_default_certs()
    except (ssl.SSLError, OSError) as exc:
        raise TlsError(f"TLS files of this site: {exc}") from None
    return ctx


def uvicorn_tls_options(files: TlsFiles | None) -> dict[str, Any]:
    """uvicorn ``Config`` keywords serving the API over TLS (none without it)."""
    if files is None:
        return {}
    out: dict[str, Any] = {"ssl_certfile": str(files.cert), "ssl_keyfile": str(files.key)}
    if files.ca is not None:
        out.update(ssl_ca_certs=str(files.ca), ssl_cert_reqs=ssl.CERT_OPTIONAL,
                   ws=ws_protocol_with_peer_certificate())
    return out


def peer_certificate_name(transport: Any) -> str | None:
    """The common name of the verified client certificate on ``transport``, else None."""
    if transport is None:
        return None
    try:
        cert = transport.get_extra_info("peercert")
    except Exception:
        return None
    if not cert:
        return None
    for rdn in cert.get("subject", ()):
        for key, value in rdn:
            if key == "commonName":
                return str(value)
    return "(no common name)"


_NOT_OURS = "the peer's certificate is not signed by the session CA (a certificate of another "\
            "cohaptic certs run, or none of ours)"
_THEY_REFUSE = ("the peer refused this site's certificate: it does not trust the CA that "
                "signed it (both sites need certificates from the same cohaptic certs run)")
_NO_TLS = "the peer does not speak TLS there (use ws://, or start it with --tls-cert/--tls-key)"
_HINTS = (          # most specific first: OpenSSL's reason inside CERTIFICATE_VERIFY_FAILED
    ("self-signed certificate", _NOT_OURS),
    ("unable to get local issuer", _NOT_OURS),
    ("certificate has expired", "the peer's certificate has expired (make new ones: cohaptic certs)"),
    ("not yet valid", "the peer's certificate is not valid yet (check both clocks)"),
    ("mismatch", "the peer's certificate does not name the host in its URL "
                 "(make it with cohaptic certs --host NAME)"),
    ("CERTIFICATE_VERIFY_FAILED", "the peer's certificate did not verify against the session CA"),
    ("UNKNOWN_CA", _THEY_REFUSE),
    ("unknown ca", _THEY_REFUSE),
    ("CERTIFICATE_REQUIRED", "the peer requires a client certificate from the session CA "
                             "(run this site with --tls-cert/--tls-key)"),
    ("WRONG_VERSION_NUMBER", _NO_TLS),
    ("record layer failure", _NO_TLS),
)


_CLOSED_AFTER_HANDSHAKE = (
    "the peer closed the connection right after the TLS handshake: it most likely refused "
    "this site's certificate (not signed by the CA it trusts; both sites need certificates "
    "from the same cohaptic certs run)")


def explain_tls_error(exc: BaseException, *, over_tls: bool = False) -> str | None:
    """A plain reason for a TLS failure (None if ``exc`` is no TLS error). ``over_tls``:
    the connection was ``wss://``; under TLS 1.3 a server that refuses the client's
    certificate just closes after the handshake, and the client sees no HTTP answer."""
    text = f"{type(exc).__name__}: {exc}"
    if over_tls and "did not receive a valid HTTP response" in text:
        return f"TLS: {_CLOSED_AFTER_HANDSHAKE} [{text}]"
    seen = exc
    for _ in range(4):                # websockets wraps the SSL error as a cause
        if isinstance(seen, (ssl.SSLError, ssl.CertificateError)):
            break
        seen = seen.__cause__ or seen.__context__
        if seen is None:
            break
    if seen is not None and seen is not exc:
        text += f" ({type(seen).__name__}: {seen})"
    if not isinstance(seen, (ssl.SSLError, ssl.CertificateError)) and "SSL" not in text:
        return None
    for needle, hint in _HINTS:
        if needle in text:
            return f"TLS: {hint} [{text}]"
    return f"TLS: {text}"


def ws_protocol_with_peer_certificate() -> type:
    """uvicorn's websocket protocol, telling the app who the TLS client is: the ASGI
    ``tls`` scope extension's ``client_cert_name`` (None when the client sent no verified
    certificate), which ``/ws/peer`` needs to refuse a peer without one."""
    from uvicorn.protocols.websockets.auto import AutoWebSocketsProtocol

    base: Any = AutoWebSocketsProtocol

    class PeerCertificateProtocol(base):   # type: ignore[misc, valid-type]
        def connection_made(self, transport: Any) -> None:
            name = peer_certificate_name(transport)
            app = self.app

            async def with_certificate(scope: Any, receive: Any, send: Any) -> Any:
                scope.setdefault("extensions", {})["tls"] = {"client_cert_name": name}
                return await app(scope, receive, send)

            self.app = with_certificate
            super().connection_made(transport)

    return PeerCertificateProtocol


def client_certificate_name(scope: Any) -> str | None:
    """The verified client certificate's common name from an ASGI scope, else None."""
    tls = (scope.get("extensions") or {}).get("tls") or {}
    name = tls.get("client_cert_name")
    return name if isinstance(name, str) else None
