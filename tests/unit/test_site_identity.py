"""Per-site identity, pure: pair keys (each site holds only its pairs'), the signed hello
and accept (wrong key, replay, clock), and a forged sequence number kept out of the loss."""

from __future__ import annotations

import json

import pytest

from cohaptic.bridge.handshake import Refusal, encode_accept, encode_hello
from cohaptic.bridge.identity import (MAX_CLOCK_SKEW_S, ReplayGuard, sign_accept, sign_hello,
                                      verify_accept, verify_hello)
from cohaptic.bridge.link_stats import LinkStats
from cohaptic.security.site_secrets import (SiteSecretsError, link_secret, load_site_secrets,
                                            write_site_secrets)

T0 = 1.8e9


def _clock(t: float = T0):
    return lambda: t


def test_each_site_file_holds_only_its_pairs_and_both_ends_agree(tmp_path):
    files = write_site_secrets(tmp_path, [1, 2, 3])
    s1, s2, s3 = (load_site_secrets(files[i], i) for i in (1, 2, 3))
    assert set(s1.pair_keys) == {2, 3} and set(s3.pair_keys) == {1, 2}
    assert link_secret(1, 2, "tok", s1) == link_secret(2, 1, "tok", s2)
    # site 3's file gives no key of the pair (1, 2): site 3 cannot be site 1 to site 2
    assert s3.key_for(1) != s1.key_for(2) and s3.key_for(2) != s1.key_for(2)
    assert link_secret(1, 2, "tok") == link_secret(2, 1, "tok") != link_secret(1, 2, "tok", s1)
    with pytest.raises(SiteSecretsError, match="site 1's file"):
        load_site_secrets(files[1], 2)
    (tmp_path / "bad").write_text("{}")
    with pytest.raises(SiteSecretsError, match="not a"):
        load_site_secrets(tmp_path / "bad", 1)


def _hello(key: bytes, t: float = T0) -> tuple[dict, str]:
    text, nonce = sign_hello(encode_hello(1, "fp", "tok", "s", epoch=7), key, 2, _clock(t))
    return json.loads(text), nonce


def test_a_hello_proves_its_pair_key_once_within_the_clock_window():
    key, other = b"k" * 32, b"o" * 32
    guard = ReplayGuard()
    msg, nonce = _hello(key)
    assert verify_hello(msg, key, 2, guard, _clock()) == nonce
    for bad, reason in [(lambda: verify_hello(msg, key, 2, guard, _clock()), "replay"),
                        (lambda: verify_hello(_hello(other)[0], key, 2, guard, _clock()), "identity"),
                        (lambda: verify_hello(_hello(key)[0], key, 3, guard, _clock()), "identity"),
                        (lambda: verify_hello(_hello(key, T0 - MAX_CLOCK_SKEW_S - 1)[0], key, 2,
                                              guard, _clock()), "clock")]:
        with pytest.raises(Refusal) as err:
            bad()
        assert err.value.reason == reason
    tampered = dict(_hello(key)[0], epoch=8)        # any signed field changed: refused
    with pytest.raises(Refusal, match="does not prove"):
        verify_hello(tampered, key, 2, guard, _clock())
    unsigned = json.loads(encode_hello(1, "fp", "tok", "s"))
    with pytest.raises(Refusal, match="no proof"):
        verify_hello(unsigned, key, 2, guard, _clock())


def test_the_accept_proves_the_acceptor_over_the_hellos_nonce():
    key = b"k" * 32
    acc = json.loads(sign_accept(encode_accept(2, "fp", 9), key, 1, "n" * 32))
    verify_accept(acc, key, 1, "n" * 32)
    for k, nonce in ((b"x" * 32, "n" * 32), (key, "m" * 32)):
        with pytest.raises(Refusal, match="did not prove"):
            verify_accept(acc, k, 1, nonce)


def test_a_forged_sequence_number_does_not_poison_the_loss():
    st = LinkStats()
    for k in range(1, 101):
        assert st.on_frame(k, k * 1e-3, k * 1e-3) == "new"
    assert st.on_frame(2**31, 0.1, 0.1005) == "implausible"
    assert st.on_frame(-(2**31), 0.1, 0.1006) == "implausible"
    for k in range(101, 201):
        st.on_frame(k, k * 1e-3, k * 1e-3)
    assert st.loss == 0.0 and st.received == 200
    # an honest gap (a second of silence, then numbers 1000 on) is still a loss
    assert st.on_frame(1200, 1.2, 1.2) == "new" and st.lost == 999


def test_the_datagram_offer_is_signed_in_the_hello_and_the_accept():
    """A man in the middle of a plain-ws handshake can't redirect a link's datagrams (the
    offer's port) or change its keys (the offer's nonce): either change breaks the proof."""
    key = b"k" * 32
    offer = {"udp": {"port": 9001, "nonce": "a" * 32, "transport": "auto"}}
    text, nonce = sign_hello(encode_hello(1, "fp", "tok", "s", 7, offer), key, 2, _clock())
    hello = json.loads(text)
    verify_hello(dict(hello), key, 2, ReplayGuard(), _clock())
    redirected = dict(hello, udp=dict(hello["udp"], port=6666))
    with pytest.raises(Refusal, match="does not prove"):
        verify_hello(redirected, key, 2, ReplayGuard(), _clock())
    acc = json.loads(sign_accept(encode_accept(2, "fp", 9, offer), key, 1, nonce))
    verify_accept(acc, key, 1, nonce)
    with pytest.raises(Refusal, match="did not prove"):
        verify_accept(dict(acc, udp=dict(acc["udp"], nonce="b" * 32)), key, 1, nonce)
