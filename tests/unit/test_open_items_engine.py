"""The open items in the fast engine: the predicted hand, ring and line and mixed packet
periods run compiled and agree with the reference tick; a relaying star runs on the
reference (named)."""

from __future__ import annotations

import numpy as np
import pytest

from cohaptic.engine import load_session
from cohaptic.engine.fast.run import run_scenario as fast_run_scenario
from cohaptic.engine.session import parse_session
from cohaptic.engine.simulator import run_scenario

from test_open_items_model import four_sites

DURATION_S = 2.0


def _cases():
    two, three = load_session("two-user-no-prediction"), load_session("three-user")
    yield "velocity", two.replace(hand_predictor="velocity"), "push-to-wall"
    yield "coupled", two.replace(hand_predictor="coupled"), "push-together"
    yield "three-coupled", three.replace(hand_predictor="coupled"), "push-to-wall"
    yield "four-ring", parse_session(four_sites("ring")), "push-together"
    yield "four-line-velocity", parse_session(four_sites("line", hand_predictor="velocity")), "push-together"
    mixed = three.to_dict()
    mixed["links"][0]["packet_period_s"] = 0.004      # 1-2 at 4 ms, the others at 8 ms
    yield "mixed-periods", parse_session(mixed), "push-together"


@pytest.mark.parametrize("name, session, scenario", list(_cases()), ids=[c[0] for c in _cases()])
def test_fast_engine_agrees_with_the_reference(name, session, scenario):
    ref = run_scenario(session, scenario, duration_s=DURATION_S)
    fast, note = fast_run_scenario(session, scenario, duration_s=DURATION_S)
    assert note == ""
    assert fast.trace.rows == ref.trace.rows
    a, b = fast.trace.data[: fast.trace.rows], ref.trace.data[: ref.trace.rows]
    np.testing.assert_allclose(a, b, atol=1e-9, rtol=0)


def test_a_relaying_star_runs_on_the_reference_and_says_why():
    session = parse_session(four_sites("star", hub=1, relay_via=1))
    result, note = fast_run_scenario(session, "push-together", duration_s=1.0)
    assert "relay_via" in note
    ref = run_scenario(session, "push-together", duration_s=1.0)
    assert np.array_equal(result.trace.data[: result.trace.rows], ref.trace.data[: ref.trace.rows])
