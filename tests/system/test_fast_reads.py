"""The fast read path (``cohaptic.site.api.fast_reads``) answers exactly as FastAPI does.

Against two real linked sites on loopback (site 1's bridge has a live link, so the peer
and metrics documents carry RTT windows): a plain GET of each read path is answered by the
fast path, the same GET with a query string by FastAPI (it ignores the unknown
parameter), and the two answers must agree: status, headers, and the document's structure
and stable fields (times and counters move between two reads). ``api.fast_reads`` in
``/api/metrics``, read through FastAPI so that reading it does not count, says which path
answered. Everything else (other methods, odd paths, a query) must reach FastAPI, and the
token must still guard the writes.
"""

from __future__ import annotations

import http.client
import json
from typing import Any

import httpx
import pytest

from cohaptic.site.api.fast_reads import READ_DOCUMENTS
from site_helpers import TOKEN, free_port, site_process, wait_until

SESSION = "two-user-prediction"
VIA_FASTAPI = "?via=fastapi"          # any query string: the fast path leaves it to FastAPI
# fields equal in two reads a moment apart, per document (the rest may move)
STABLE = {
    "/api/health": ("status", "site"),
    "/api/state": ("site", "session", "fingerprint", "scheme"),
    "/api/metrics": ("site",),
    "/api/session": ("site", "fingerprint", "session"),
}
# dicts whose keys may change between two reads: counters by reason (one may appear), and
# the RTT percentiles, empty again if the link reconnected in between (a new LinkStats)
VOLATILE = {"rejected", "rtt_recent_ms"}


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fast-reads")
    port2 = free_port()
    with site_process(tmp, session=SESSION, site=2, device="sim", api_port=port2) as s2, \
            site_process(tmp, session=SESSION, site=1, device="sim",
                         peers={2: f"ws://127.0.0.1:{port2}"}) as s1:
        wait_until(lambda: _rtt_known(s1) and _rtt_known(s2), 60,
                   "the link between the two sites did not measure an RTT")
        yield s1, s2


def _rtt_known(site: Any) -> bool:
    peers = site.get("/api/peers")
    return bool(peers) and all(p["connected"] and p["rtt_median_ms"] is not None for p in peers)


def _raw(site: Any, method: str, target: str, headers: dict[str, str] | None = None,
         body: bytes | None = None) -> tuple[int, list[tuple[str, str]], bytes]:
    """One request exactly as written (no client-side path normalisation)."""
    conn = http.client.HTTPConnection("127.0.0.1", site.api_port, timeout=30)
    try:
        conn.request(method, target, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, [(k.lower(), v) for k, v in r.getheaders()], r.read()
    finally:
        conn.close()


def _fast_reads(site: Any) -> int:
    return site.get("/api/metrics" + VIA_FASTAPI)["api"]["fast_reads"]


def _shape(doc: Any, key: str = "") -> Any:
    """The document's structure: dict keys and list lengths, recursively; scalars as one
    mark (a value may be None in one read and a number in the next)."""
    if isinstance(doc, dict):
        return "volatile" if key in VOLATILE else {k: _shape(v, k) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_shape(v, key) for v in doc]
    return "scalar"


def _without_date(headers: list[tuple[str, str]]) -> list[tuple[str, str]]:
    return [(k, v if k != "content-length" else "n") for k, v in headers if k != "date"]


@pytest.mark.parametrize("path", sorted(READ_DOCUMENTS))
def test_the_fast_answer_equals_fastapis_own_answer(sites, path):
    site = sites[0]
    before = _fast_reads(site)
    status, headers, body = _raw(site, "GET", path)
    assert _fast_reads(site) == before + 1, "the plain GET was not answered by the fast path"
    slow_status, slow_headers, slow_body = _raw(site, "GET", path + VIA_FASTAPI)
    assert _fast_reads(site) == before + 1, "the GET with a query was not left to FastAPI"
    assert status == slow_status == 200
    assert _without_date(headers) == _without_date(slow_headers)
    assert dict(headers)["content-type"] == "application/json"
    assert int(dict(headers)["content-length"]) == len(body)
    fast, slow = json.loads(body), json.loads(slow_body)
    assert _shape(fast) == _shape(slow)
    for key in STABLE.get(path, ()):
        assert fast[key] == slow[key], key
    if path == "/api/peers":
        assert [p["site"] for p in fast] == [p["site"] for p in slow] == [2]
        assert fast[0]["url"] == slow[0]["url"] and fast[0]["role"] == slow[0]["role"] == "dial"
    if path == "/api/metrics":
        assert fast["loop"]["loop_pid"] == slow["loop"]["loop_pid"]
        assert set(fast["bridge"]["peers"]) == {"2"} and "rtt_recent_ms" in fast["bridge"]["peers"]["2"]


def test_every_path_the_fast_path_answers_is_a_documented_get_route(sites):
    schema = sites[0].get("/openapi.json")
    for path in READ_DOCUMENTS:
        assert "get" in schema["paths"].get(path, {}), f"{path} is not a documented GET route"


@pytest.mark.parametrize("method,target,expected", [
    ("GET", "/api/health?x=1", 200),          # a query string: FastAPI's (it ignores x)
    ("GET", "/api/health/", 404),             # a trailing slash
    ("GET", "/api/health%2F", 404),           # ... encoded
    ("GET", "//api/health", 404),
    ("GET", "/api/healthz", 404),             # unknown paths
    ("GET", "/api", 404),
    ("GET", "/API/HEALTH", 404),
    ("GET", "/api/session/scheme", None),     # a PUT-only route (the dashboard mount: 404)
    ("HEAD", "/api/health", None),            # not a GET: whatever FastAPI makes of it
    ("OPTIONS", "/api/state", 405),
    ("DELETE", "/api/metrics", 401),          # a write method: the token first (BodyGuard)
    ("POST", "/api/health", 401),
    ("PUT", "/api/session", 401),
])
def test_anything_but_a_plain_get_of_a_read_path_is_left_to_fastapi(sites, method, target, expected):
    site = sites[0]
    before = _fast_reads(site)
    status, _, _ = _raw(site, method, target)
    assert _fast_reads(site) == before, f"{method} {target} was answered by the fast path"
    if expected is not None:
        assert status == expected


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE"])
def test_writes_to_the_read_paths_still_need_the_token_and_then_meet_fastapis_405(sites, method):
    site = sites[0]
    before = _fast_reads(site)
    for path in READ_DOCUMENTS:
        status, headers, _ = _raw(site, method, path, body=b"{}",
                                  headers={"content-type": "application/json"})
        assert status == 401 and dict(headers)["www-authenticate"] == "Bearer", (method, path)
        status, _, _ = _raw(site, method, path, body=b"{}", headers={
            "content-type": "application/json", "authorization": f"Bearer {TOKEN}"})
        assert status == 405, (method, path)
    assert _fast_reads(site) == before


def test_percent_encoded_paths_are_routed_on_the_decoded_path_as_fastapi_does(sites):
    site = sites[0]
    before = _fast_reads(site)
    status, _, body = _raw(site, "GET", "/api/%68ealth")      # "/api/health"
    assert _fast_reads(site) == before + 1
    slow_status, _, slow_body = _raw(site, "GET", "/api/%68ealth" + VIA_FASTAPI)
    assert status == slow_status == 200 and body == slow_body == b'{"status":"ok","site":1}'


def test_a_get_with_a_body_gets_the_same_answer_as_without(sites):
    site = sites[0]
    status, _, body = _raw(site, "GET", "/api/session", body=b'{"x": 1}',
                           headers={"content-type": "application/json"})
    assert status == 200 and json.loads(body) == site.get("/api/session" + VIA_FASTAPI)


def test_what_the_document_cannot_answer_falls_through_to_fastapi():
    """In-process, with the loop never started: no snapshot, so ``/api/state`` is
    FastAPI's 503; ``/api/health`` is answered fast (``degraded``)."""
    import asyncio

    from cohaptic.engine import load_session
    from cohaptic.site.api.app import SiteContext, create_app
    from cohaptic.site.runtime import SiteRuntime

    ctx = SiteContext(runtime=SiteRuntime(load_session(SESSION), 1), token=TOKEN)
    app = create_app(ctx, static_dir=None)

    async def get(path: str) -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as client:
            return await client.get(path)

    async def main() -> tuple[httpx.Response, httpx.Response]:
        return await get("/api/health"), await get("/api/state")

    health, state = asyncio.run(main())
    assert health.status_code == 200 and health.json() == {"status": "degraded", "site": 1}
    assert state.status_code == 503
    assert state.json() == {"detail": "the loop has not published a snapshot yet"}
    assert ctx.fast_reads == 1
