"""The live link emulation's pure parts: a retuned emulator draws by the new impairment,
and the route answers a site without emulation or without that peer plainly."""

from __future__ import annotations

import random
from types import SimpleNamespace

import pytest
from fastapi import HTTPException

from cohaptic.bridge.emulation import LinkEmulator, LinkImpairment
from cohaptic.site.api.routes.links import put_emulation


def test_a_retuned_emulator_delays_and_drops_by_the_new_impairment():
    em = LinkEmulator(LinkImpairment(0.088), lambda frame: None, rng=random.Random(1))
    assert em.plan() == [0.088]
    em.retune(LinkImpairment(0.2, loss=0.5))
    plans = [em.plan() for _ in range(2000)]
    kept = [p for p in plans if p]
    assert all(p == [0.2] for p in kept)
    assert 0.45 < 1 - len(kept) / len(plans) < 0.55


class _Bridge:
    def __init__(self, error: Exception | None) -> None:
        self.error = error

    def set_emulation(self, peer_id, rtt_s, jitter_s, loss):
        if self.error is not None:
            raise self.error
        return {"site": peer_id, "emulated_rtt_ms": rtt_s * 1e3}


def _request(bridge) -> SimpleNamespace:
    return SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(ctx=SimpleNamespace(bridge=bridge))))


@pytest.mark.parametrize("bridge, status, text", [
    (_Bridge(ValueError("this site does not emulate its links (start it with --emulate-links)")),
     409, "--emulate-links"),
    (_Bridge(KeyError(7)), 404, "not a peer"),
    (None, 409, "no peer links"),
])
def test_the_route_says_why_it_cannot_change_the_link(bridge, status, text):
    with pytest.raises(HTTPException) as err:
        put_emulation(7, _request(bridge), {"rtt_s": 0.2})
    assert err.value.status_code == status and text in str(err.value.detail)


def test_the_route_passes_the_values_through():
    assert put_emulation(2, _request(_Bridge(None)), {"rtt_s": 0.3})["emulated_rtt_ms"] == pytest.approx(300)
