"""The engine and the analysis check each other: the engine in its linear
configuration (grasp couplers, pure-mass users, no force limit) against the multi-rate
model's step response, sample by sample at the packet instants, free and in contact."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cohaptic.analysis import step_response
from cohaptic.engine import load_session
from cohaptic.engine.simulator import Simulator
from cohaptic.engine.users import HandCommand

N_PACKETS = 250


@dataclasses.dataclass(frozen=True)
class Push:
    force_y_n: float

    def command(self, t_s: float) -> HandCommand:
        return HandCommand((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, self.force_y_n, 0.0))


def linear(preset: str, scheme: str | None, environment: str):
    s = load_session(preset)
    if scheme:
        s = s.with_scheme(scheme)
    sites = tuple(dataclasses.replace(x, max_force_n=1e9) for x in s.sites)
    s = s.replace(interaction="grasp", sites=sites)
    if environment == "contact":
        # The model's contact case is a spring-damper (kw, bw) about the rest position.
        # The engine's wall is unilateral: start the box touching it and push into it, so
        # it stays engaged (linear); drop the box's free damping, which the model's
        # contact case does not add on top of bw (Ch 6 A.2).
        box = dataclasses.replace(s.box, damping_n_s_per_m=0.0, initial_position_m=(0.0, 0.0, 0.0))
        wall = dataclasses.replace(s.wall, surface_y_m=-s.box.half_extents_m[1])
        s = s.replace(box=box, wall=wall)
    return s


PRELOAD_N = 5.0   # contact: every user presses the box into the wall (keeps it engaged)


def model_response(session, forcing: int, force: float, environment: str) -> dict:
    """The model's response to the engine run's forces, by superposition: a step
    ``force`` on ``forcing``'s hand, plus in contact a preload on every hand."""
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


@pytest.mark.parametrize("environment", ["free", "contact"])
@pytest.mark.parametrize("preset, scheme", [
    ("two-user-no-prediction", None),
    ("two-user-prediction", None),
    ("two-user-ff-prediction", None),
    ("three-user", "distributed"),
    ("three-user", None),
])
def test_engine_matches_the_multirate_model_step_response(preset, scheme, environment):
    session = linear(preset, scheme, environment)
    forcing = max(session.site_ids)
    # a step small enough to keep the box well inside the sync guard's runaway radius
    force = 0.1 if environment == "free" else -1.0          # into the wall in contact
    preload = PRELOAD_N if environment == "contact" else 0.0
    model = model_response(session, forcing, force, environment)
    behaviours = {i: Push((force if i == forcing else 0.0) - preload) for i in session.site_ids}
    sim = Simulator(session, behaviours, user_model="linear",
                    hand_start={i: (0.0, 0.0, 0.0) for i in session.site_ids})
    ticks_per_packet = round(session.links[0].packet_period_s / session.control_period_s)
    trace = sim.run(N_PACKETS * ticks_per_packet * session.control_period_s)
    if environment == "contact":          # pressed into the wall throughout: still linear
        for i in session.site_ids:
            assert trace.column(f"wall{i}")[ticks_per_packet:].min() == 1.0
    rows = np.arange(1, N_PACKETS + 1) * ticks_per_packet - 1   # state after k·N updates
    for i in session.site_ids:
        for kind, key in (("box", "x_o"), ("hip", "x_h")):
            eng = trace.positions(kind, i)[rows, 1]
            ref = model[key][i][1:]
            scale = np.abs(ref).max()
            assert scale > 1e-4
            np.testing.assert_allclose(eng, ref, atol=1e-9 * scale, rtol=0,
                                       err_msg=f"{kind} of site {i}")
