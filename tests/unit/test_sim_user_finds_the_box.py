"""The simulated user finds the box wherever it rests, and brings a far one home first
(one site's VE, the engine's physics, the sim user's wall clock driven by the test)."""

from __future__ import annotations

import math

from cohaptic.engine import load_session
from cohaptic.engine.environment import SiteVE
from cohaptic.engine.scenarios import DEFAULT_DURATION_S, SCENARIOS
from cohaptic.site.loop.sim_user import HOME_M, SimUser

SESSION = load_session("two-user-prediction")
HOME = SESSION.box.initial_position_m
CYCLE_S = sum(DEFAULT_DURATION_S[n] for n in SCENARIOS)


def _run(box_at: tuple[float, float, float], seconds: float) -> tuple[SimUser, SiteVE, float]:
    """From just before push-together starts, with the box resting at ``box_at``; returns
    the user, the VE and the biggest force the hand felt."""
    clock = [CYCLE_S - 0.5]
    user = SimUser(SESSION, 1, clock=lambda: clock[0])
    site = SiteVE(SESSION, 1, hip_pos=user.position)
    site.box_pos[:] = box_at
    force, felt = (0.0, 0.0, 0.0), 0.0
    for _ in range(int(seconds * 1000)):
        clock[0] += 1e-3
        site.set_hip(user.position, user.velocity)
        site.step()
        user.step(force, site.box_pos)
        force = tuple(site.user_force)
        felt = max(felt, math.hypot(*force))
    return user, site, felt


def test_a_box_resting_off_the_fixed_paths_is_found_and_pushed():
    at = (HOME[0] + 0.07, HOME[1] + 0.04, HOME[2])          # where fixed paths never reach
    user, site, felt = _run(at, 8.0)
    assert user.homings == 0 and user.scenario == "push-together"
    assert felt > 0.5                                        # the hand is on the box
    assert math.dist(site.box_pos, at) > 1e-3                # and the box moves


def test_a_box_far_from_home_is_pushed_back_home_first():
    at = (HOME[0] + 0.25, HOME[1], HOME[2])
    user, site, felt = _run(at, 6.0)
    assert user.homings == 1 and felt > 0.5
    assert math.dist(site.box_pos, HOME) < HOME_M            # home again
