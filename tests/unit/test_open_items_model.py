"""The thesis's open items (Ch 9.2) in the engine and the linear model, checked against
each other as test_engine_vs_analysis checks the thesis's schemes: ring and line, a star
whose hub relays the leaves' hands, the centralized scheme, mixed packet periods and
the predicted hand, sample by sample at the packet instants, free and in contact."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cohaptic.analysis import step_response
from cohaptic.analysis.model import build_model
from cohaptic.engine import load_session
from cohaptic.engine.errors import SessionError
from cohaptic.engine.session import parse_session
from cohaptic.engine.simulator import Simulator
from cohaptic.engine.users import HandCommand

N_PACKETS = 200
PRELOAD_N = 5.0


@dataclasses.dataclass(frozen=True)
class Push:
    force_y_n: float

    def command(self, t_s: float) -> HandCommand:
        return HandCommand((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, self.force_y_n, 0.0))


def four_sites(topology: str, **top) -> dict:
    """Three-user's sites and gains plus a fourth user like the third, 48 ms from all."""
    doc = load_session("three-user").to_dict()
    site3 = dict(doc["sites"][2])
    doc["sites"].append({**site3, "id": 4, "name": "site 4"})
    link13 = next(ln for ln in doc["links"] if ln["sites"] == [1, 3])
    for a in (1, 2, 3):
        doc["links"].append({**link13, "sites": [a, 4], "one_way_delay_s": 0.048})
    keep = {"ring": {(1, 2), (2, 3), (3, 4), (1, 4)}, "line": {(1, 2), (2, 3), (3, 4)},
            "star": {(1, 2), (1, 3), (1, 4)}, "full": None}[topology]
    if keep is not None:
        doc["links"] = [ln for ln in doc["links"] if tuple(sorted(ln["sites"])) in keep]
    doc.update(topology=topology, **top)
    return doc


def session_of(name: str):
    """The sessions the tests compare, by a short name."""
    if name.startswith("four-"):
        _, topology, *rest = name.split("-")
        doc = four_sites(topology, **({"hub": 1, "relay_via": 1} if rest == ["relay"] else {}))
        return parse_session(doc)
    if name == "three-star-relay":
        doc = load_session("three-user").to_dict()
        doc["links"] = [ln for ln in doc["links"] if 1 in ln["sites"]]
        doc.update(topology="star", hub=1, relay_via=1)
        return parse_session(doc)
    if name.startswith("mixed-"):
        doc = load_session("three-user").to_dict()
        period = {"mixed-4": 0.004, "mixed-16": 0.016}[name]
        for ln in doc["links"]:
            if ln["sites"] == [1, 2]:
                ln["packet_period_s"] = period
                ln["one_way_delay_s"] = 0.096 if period == 0.016 else 0.088
        return parse_session(doc)
    preset, _, option = name.partition(":")
    s = load_session(preset)
    if option in ("velocity", "coupled"):
        return s.replace(hand_predictor=option)
    if option == "centralized":
        # at the distributed designs' gains the centralized loop is unstable (the
        # comparison table shows it); a softer coupler and damped arms hold it
        sites = tuple(dataclasses.replace(x, local_stiffness_n_per_m=100.0, local_damping_n_s_per_m=5.0,
                                          hand_stiffness_n_per_m=50.0, hand_damping_n_s_per_m=10.0)
                      for x in s.sites)
        return s.with_scheme("centralized").replace(sites=sites)
    return s.with_scheme(option) if option else s


def linear(s, environment: str):
    sites = tuple(dataclasses.replace(x, max_force_n=1e9) for x in s.sites)
    s = s.replace(interaction="grasp", sites=sites)
    if environment == "contact":
        box = dataclasses.replace(s.box, damping_n_s_per_m=0.0, initial_position_m=(0.0, 0.0, 0.0))
        wall = dataclasses.replace(s.wall, surface_y_m=-s.box.half_extents_m[1])
        s = s.replace(box=box, wall=wall)
    return s


def preload_n(session) -> float:
    """Contact: what every hand presses with, its hand staying clear of the wall (the
    centralized cases' soft couplers let a hand sink further behind the box)."""
    return 1.0 if session.scheme == "centralized" else PRELOAD_N


def model_response(session, forcing: int, force: float, environment: str) -> dict:
    total = step_response(session, forcing_site=forcing, environment=environment,
                          force_n=force, n_packets=N_PACKETS)
    if environment == "contact":
        for i in session.site_ids:
            extra = step_response(session, forcing_site=i, environment=environment,
                                  force_n=-preload_n(session), n_packets=N_PACKETS)
            for key in ("x_h", "x_o"):
                for j in session.site_ids:
                    total[key][j] = total[key][j] + extra[key][j]
    return total


CASES = [
    "four-ring", "four-line", "four-star", "four-star-relay", "three-star-relay",
    "two-user-no-prediction:centralized", "three-user:centralized",
    "mixed-4", "mixed-16",
    "two-user-no-prediction:velocity", "two-user-no-prediction:coupled",
    "three-user:velocity", "three-user:coupled", "two-user-ff-prediction:coupled",
]


@pytest.mark.parametrize("environment", ["free", "contact"])
@pytest.mark.parametrize("name", CASES)
def test_engine_matches_the_model(name, environment):
    session = linear(session_of(name), environment)
    forcing = max(session.site_ids)
    # small enough that no copy nor predicted hand nears the packets' plausible ranges
    force = 0.02 if environment == "free" else -1.0
    preload = preload_n(session) if environment == "contact" else 0.0
    model = model_response(session, forcing, force, environment)
    behaviours = {i: Push((force if i == forcing else 0.0) - preload) for i in session.site_ids}
    arms = any(x.hand_stiffness_n_per_m is not None for x in session.sites)
    sim = Simulator(session, behaviours, user_model="impedance" if arms else "linear",
                    hand_start={i: (0.0, 0.0, 0.0) for i in session.site_ids})
    ticks = round((model["t_s"][1] - model["t_s"][0]) / session.control_period_s)
    trace = sim.run(N_PACKETS * ticks * session.control_period_s)
    assert not sim.aborted
    assert all(ln.guard_trips == 0 for s in sim.sites.values() for ln in s.links.values())
    assert all(s.range_rejections == 0 for s in sim.sites.values())
    if environment == "contact":          # pressed into the wall throughout: still linear
        for i in session.site_ids:
            if sim.sites[i].has_box:
                assert trace.column(f"wall{i}")[ticks:].min() == 1.0
    rows = np.arange(1, N_PACKETS + 1) * ticks - 1
    for i in session.site_ids:
        for kind, key in (("box", "x_o"), ("hip", "x_h")):
            eng = trace.positions(kind, i)[rows, 1]
            ref = model[key][i][1:]
            scale = np.abs(ref).max()
            assert scale > 1e-5
            np.testing.assert_allclose(eng, ref, atol=1e-9 * scale, rtol=0,
                                       err_msg=f"{kind} of site {i}")


def test_a_relayed_hand_moves_the_far_leaf_and_arrives_through_the_hub():
    """Pushing at leaf 3 of a relaying star moves leaf 2's copy earlier than the copies
    alone would bring it (the hand's path is 3 -> hub -> 2), and exactly that late."""
    plain, relay = session_of("four-star"), session_of("four-star-relay")
    r_plain = step_response(linear(plain, "free"), forcing_site=3, n_packets=60)
    r_relay = step_response(linear(relay, "free"), forcing_site=3, n_packets=60)
    gap = np.abs(r_relay["x_o"][2] - r_plain["x_o"][2])
    first = int(np.argmax(gap > 1e-12))
    n = relay.one_way_delay_s(3, 1) / 0.008 + relay.one_way_delay_s(1, 2) / 0.008
    # the hand moves within the first packet period, so its first packet is sample 1's;
    # the hub relays it on arrival, and the copy shows the force one period after it acts
    assert first == round(n) + 2


@pytest.mark.parametrize("name", ["four-ring", "four-line", "mixed-4", "mixed-16"])
def test_the_model_is_one_closed_loop(name):
    """Free motion, all users coupled: one rigid mode at z = 1 and a finite radius."""
    m = build_model(session_of(name), environment="free")
    lam = np.linalg.eigvals(m.A)
    assert np.sum(np.abs(lam - 1.0) < 1e-7) == 1
    assert np.isfinite(np.abs(lam)).all()


@pytest.mark.parametrize("change, field", [
    ({"topology": "line", "links": "drop-2-3"}, "links"),
    ({"topology": "star", "hub": 1, "relay_via": 2}, "relay_via"),
    ({"relay_via": 1}, "relay_via"),
    ({"hand_predictor": "psychic"}, "hand_predictor"),
    ({"links": "period-0.0085"}, "links[0].packet_period_s"),
])
def test_bad_open_item_options_name_the_field(change, field):
    doc = load_session("three-user").to_dict()
    links = change.pop("links", None)
    if change.get("topology") == "star":
        doc["links"] = [ln for ln in doc["links"] if 1 in ln["sites"]]
    if links == "drop-2-3":
        doc["links"] = [ln for ln in doc["links"] if ln["sites"] == [1, 2]]
    elif links == "period-0.0085":
        doc["links"][0]["packet_period_s"] = 0.0085
    doc.update(change)
    with pytest.raises(SessionError) as info:
        parse_session(doc)
    assert info.value.field == field
    assert "\n" not in str(info.value)


def test_an_unreachable_site_is_named():
    doc = load_session("three-user").to_dict()
    doc["links"] = [ln for ln in doc["links"] if ln["sites"] == [1, 2]]
    with pytest.raises(SessionError, match="site 3 is unreachable"):
        parse_session(doc)
