"""Hands in the linear model: a site's stated arm (mass, damper, spring toward the intent)
is the simulator's impedance user, sample by sample at the packet instants."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from cohaptic.analysis import step_response
from cohaptic.engine import load_session
from cohaptic.engine.errors import SessionError
from cohaptic.engine.session import parse_session, session_to_toml
from cohaptic.engine.simulator import Simulator
from cohaptic.engine.users import HandCommand

N_PACKETS = 200
PRELOAD_N = 5.0


@dataclasses.dataclass(frozen=True)
class Push:
    force_y_n: float

    def command(self, t_s: float) -> HandCommand:
        return HandCommand((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, self.force_y_n, 0.0))


def linear(preset: str, environment: str):
    """The engine's linear configuration (as tests/unit/test_engine_vs_analysis.py)."""
    s = load_session(preset)
    s = s.replace(interaction="grasp",
                  sites=tuple(dataclasses.replace(x, max_force_n=1e9) for x in s.sites))
    if environment == "contact":
        box = dataclasses.replace(s.box, damping_n_s_per_m=0.0, initial_position_m=(0.0, 0.0, 0.0))
        s = s.replace(box=box, wall=dataclasses.replace(s.wall, surface_y_m=-s.box.half_extents_m[1]))
    return s


def model_response(session, forcing: int, force: float, environment: str) -> dict:
    total = step_response(session, forcing_site=forcing, environment=environment,
                          force_n=force, n_packets=N_PACKETS)
    if environment == "contact":
        for i in session.site_ids:
            extra = step_response(session, forcing_site=i, environment=environment,
                                  force_n=-PRELOAD_N, n_packets=N_PACKETS)
            for key in ("x_h", "x_o"):
                for j in session.site_ids:
                    total[key][j] = total[key][j] + extra[key][j]
    return total


def with_hands(session, mass_kg: float, stiffness: float, damping: float):
    sites = tuple(dataclasses.replace(x, hand_mass_kg=mass_kg, hand_stiffness_n_per_m=stiffness,
                                      hand_damping_n_s_per_m=damping) for x in session.sites)
    return session.replace(sites=sites)


@pytest.mark.parametrize("environment", ["free", "contact"])
@pytest.mark.parametrize("preset", ["two-user-prediction", "two-user-ff-prediction"])
def test_model_with_hands_matches_the_impedance_user(preset, environment):
    session = with_hands(linear(preset, environment), 0.5, 300.0, 10.0)
    forcing = max(session.site_ids)
    force = 0.1 if environment == "free" else -1.0
    preload = PRELOAD_N if environment == "contact" else 0.0
    model = model_response(session, forcing, force, environment)
    behaviours = {i: Push((force if i == forcing else 0.0) - preload) for i in session.site_ids}
    sim = Simulator(session, behaviours, user_model="impedance",
                    hand_start={i: (0.0, 0.0, 0.0) for i in session.site_ids})
    n = round(session.links[0].packet_period_s / session.control_period_s)
    trace = sim.run(N_PACKETS * n * session.control_period_s)
    rows = np.arange(1, N_PACKETS + 1) * n - 1
    for i in session.site_ids:
        for kind, key in (("box", "x_o"), ("hip", "x_h")):
            ref = model[key][i][1:]
            np.testing.assert_allclose(trace.positions(kind, i)[rows, 1], ref,
                                       atol=1e-9 * np.abs(ref).max(), rtol=0,
                                       err_msg=f"{kind} of site {i}")


def test_hand_fields_round_trip_and_unstated_stays_unstated():
    s = with_hands(load_session("two-user-prediction"), 0.3, 120.0, 5.0)
    back = parse_session(__import__("tomllib").loads(session_to_toml(s)))
    assert back.site(1).hand_stiffness_n_per_m == 120.0
    assert back.site(2).hand_damping_n_s_per_m == 5.0
    plain = load_session("two-user-prediction")
    assert "hand_stiffness" not in session_to_toml(plain)
    assert plain.site(1).hand_stiffness_n_per_m is None


def test_negative_hand_stiffness_is_refused_naming_the_field():
    doc = load_session("two-user-prediction").to_dict()
    doc["sites"][0]["hand_stiffness_n_per_m"] = -1.0
    with pytest.raises(SessionError, match="hand_stiffness_n_per_m"):
        parse_session(doc)
