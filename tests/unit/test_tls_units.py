"""TLS pieces without sites: certificates, contexts, and the reasons shown for failures."""

from __future__ import annotations

import ssl

import pytest

from cohaptic.security.certificates import CertificateError, make_session_certificates
from cohaptic.security.tls import TlsError, TlsFiles, client_context, explain_tls_error, \
    server_context, uvicorn_tls_options


def test_tls_flags_go_together_and_files_must_load(tmp_path):
    ca, files = make_session_certificates(tmp_path, [1, 2], ["site.example"])
    assert TlsFiles.from_args(None, None, None) is None
    with pytest.raises(TlsError, match="go together"):
        TlsFiles.from_args(str(files[0].cert), None, None)
    with pytest.raises(TlsError, match="needs --tls-cert"):
        TlsFiles.from_args(None, None, str(ca))
    with pytest.raises(TlsError, match="no such file"):
        TlsFiles.from_args(str(tmp_path / "nope.pem"), str(files[0].key), None)
    with pytest.raises(TlsError, match="--tls-cert"):          # a key that is not its pair
        TlsFiles.from_args(str(files[0].cert), str(files[1].key), None)
    tls = TlsFiles.from_args(str(files[0].cert), str(files[0].key), str(ca))
    assert server_context(tls).verify_mode == ssl.CERT_OPTIONAL
    ctx = client_context(tls)
    assert ctx.verify_mode == ssl.CERT_REQUIRED and ctx.check_hostname
    opts = uvicorn_tls_options(tls)
    assert opts["ssl_cert_reqs"] == ssl.CERT_OPTIONAL and opts["ssl_ca_certs"] == str(ca)
    assert uvicorn_tls_options(None) == {}


def test_bad_host_names_are_refused(tmp_path):
    with pytest.raises(CertificateError, match="--host"):
        make_session_certificates(tmp_path, [1], ["has space"])
    with pytest.raises(CertificateError, match="at least 1"):
        make_session_certificates(tmp_path, [], [])


def test_tls_failures_read_as_reasons():
    foreign = ssl.SSLCertVerificationError(
        1, "[SSL: CERTIFICATE_VERIFY_FAILED] certificate verify failed: self-signed "
           "certificate in certificate chain (_ssl.c:1006)")
    assert "not signed by the session CA" in explain_tls_error(foreign)
    name = ssl.SSLCertVerificationError(
        1, "[SSL: CERTIFICATE_VERIFY_FAILED] certificate verify failed: Hostname mismatch, "
           "certificate is not valid for 'other.example'. (_ssl.c:1006)")
    assert "--host" in explain_tls_error(name)
    wrapped = OSError("handshake failed")
    wrapped.__cause__ = ssl.SSLError(1, "[SSL: WRONG_VERSION_NUMBER] wrong version number")
    assert "does not speak TLS" in explain_tls_error(wrapped)
    eof = Exception("did not receive a valid HTTP response")
    assert explain_tls_error(eof) is None                     # over ws://: not a TLS matter
    assert "refused this site's certificate" in explain_tls_error(eof, over_tls=True)
    assert explain_tls_error(ConnectionRefusedError(111, "Connect call failed")) is None
