"""The viewer's lock without a viewer: the Origin rule, the secrets and the counts."""

from __future__ import annotations

from cohaptic.viewer.access import ViewerAccess, origin_allowed, viewer_key


def test_origin_rule_admits_the_viewers_own_page_and_non_browsers_only():
    assert origin_allowed(None, "127.0.0.1:8081")                 # not a browser: locked anyway
    assert origin_allowed("http://127.0.0.1:8081", "127.0.0.1:8081")
    assert origin_allowed("https://Site1.example:8081/", "site1.example:8081")
    assert not origin_allowed("http://127.0.0.1:8082", "127.0.0.1:8081")   # another port
    assert not origin_allowed("http://localhost:8081", "127.0.0.1:8081")
    assert not origin_allowed("null", "127.0.0.1:8081")           # sandboxed frames, file:
    assert not origin_allowed("http://evil.example", "127.0.0.1:8081")
    assert not origin_allowed("http://evil.example", None)
    assert origin_allowed("http://proxy.example", "127.0.0.1:8081", ["http://proxy.example/"])


def test_viewer_key_is_derived_one_way_and_random_without_a_token():
    token = "a-session-token-0123"
    assert viewer_key(token) == viewer_key(token) != viewer_key(token + "x")
    assert token not in viewer_key(token) and len(viewer_key(token)) == 16
    assert viewer_key(None) != viewer_key(None)                   # per start


def test_unlock_takes_the_token_or_the_key_and_counts_the_rest():
    a = ViewerAccess("a-session-token-0123")
    assert not a.is_unlocked(3) and not a.is_unlocked(None)
    for bad in ("", "a-session-token-012", "a-session-token-01234", None, 42, "x" * 5000):
        assert not a.unlock(3, bad)
    assert a.counts["viewer:bad_secret"] == 6 and not a.is_unlocked(3)
    assert a.unlock(3, " a-session-token-0123 ")                 # pasted with spaces
    assert a.unlock(4, a.key) and a.key == viewer_key("a-session-token-0123")
    assert a.is_unlocked(3) and a.is_unlocked(4) and not a.is_unlocked(5)
    a.lock(3)
    assert not a.is_unlocked(3) and a.stats()["unlocked_clients"] == 1


def test_without_a_token_only_the_key_opens():
    a = ViewerAccess(None)
    assert not a.unlock(1, "anything-at-all")
    assert a.unlock(1, a.key)
