"""``PUT /api/links/ID/emulation`` on two running sites: the round trip both sites
measure follows the new emulated delay, and the predictors' horizons walk toward it;
bad input is refused by name (a site that does not emulate: tests/unit)."""

from __future__ import annotations

import pytest

from site_helpers import free_port, site_process, wait_until

SESSION = "two-user-prediction"        # emulated at its own 88 ms each way


@pytest.fixture(scope="module")
def linked(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("emulation")
    p2 = free_port()
    emulate = ("--emulate-links",)
    with site_process(tmp, session=SESSION, site=2, device="sim", api_port=p2,
                      extra_args=emulate) as s2:
        with site_process(tmp, session=SESSION, site=1, device="sim",
                          peers={2: f"ws://127.0.0.1:{p2}"}, extra_args=emulate) as s1:
            wait_until(lambda: all(s.get("/api/peers")[0]["connected"] for s in (s1, s2)), 20,
                       f"the link never came up:\n{s1.log()}")
            yield s1, s2


def _rtt_low_ms(site) -> float | None:
    return site.get("/api/peers")[0]["rtt_low_ms"]


def test_a_new_emulated_round_trip_is_what_both_sites_measure(linked):
    s1, s2 = linked
    wait_until(lambda: all((_rtt_low_ms(s) or 0) > 150 for s in (s1, s2)), 20,
               "the session's 176 ms round trip was never measured")
    horizons_before = [s.get("/api/peers")[0]["horizon_ms"] for s in (s1, s2)]
    for site, peer in ((s1, 2), (s2, 1)):
        r = site.put(f"/api/links/{peer}/emulation", {"rtt_s": 0.4, "jitter_s": 0.0, "loss": 0.0})
        assert r.status_code == 200, r.text
        assert r.json()["emulated_rtt_ms"] == pytest.approx(400.0)
        assert r.json()["outgoing_one_way_delay_ms"] == pytest.approx(200.0)
    # the low percentile of recent samples rises once the old samples have aged out
    wait_until(lambda: all(380 < (_rtt_low_ms(s) or 0) < 480 for s in (s1, s2)), 30,
               f"the 400 ms round trip was never measured: {[s.get('/api/peers') for s in (s1, s2)]}")
    for s in (s1, s2):
        row = s.get("/api/peers")[0]
        assert row["emulated_rtt_ms"] == pytest.approx(400.0) and row["emulation"] == "app"
    # the horizon follows the measured delay at its bounded slew: it has started to move up
    wait_until(lambda: all(s.get("/api/peers")[0]["horizon_ms"] > h + 1.0
                           for s, h in zip((s1, s2), horizons_before)), 30,
               "the prediction horizons never moved toward the new delay")
    # and back: the round trip falls again
    for site, peer in ((s1, 2), (s2, 1)):
        assert site.put(f"/api/links/{peer}/emulation", {"rtt_s": 0.1}).status_code == 200
    wait_until(lambda: all(80 < (_rtt_low_ms(s) or 1e9) < 160 for s in (s1, s2)), 30,
               "the round trip never came back down")


@pytest.mark.parametrize("body, field", [
    ({"rtt_s": -0.1}, "rtt_s"),
    ({"rtt_s": "fast"}, "rtt_s"),
    ({"jitter_s": 0.01}, "rtt_s"),
    ({"rtt_s": 0.2, "loss": 1.0}, "loss"),
    ({"rtt_s": 0.2, "colour": 1}, "colour"),
])
def test_bad_emulation_input_is_a_422_naming_the_field(linked, body, field):
    s1, _ = linked
    r = s1.put("/api/links/2/emulation", body)
    assert r.status_code == 422 and r.json()["detail"]["field"] == field, r.text


def test_the_emulation_needs_the_token_and_a_real_peer(linked):
    s1, _ = linked
    assert s1.put("/api/links/2/emulation", {"rtt_s": 0.2}, token=None).status_code == 401
    assert s1.put("/api/links/2/emulation", {"rtt_s": 0.2}, token="wrong").status_code == 401
    r = s1.put("/api/links/7/emulation", {"rtt_s": 0.2})
    assert r.status_code == 404 and "not a peer" in r.text
