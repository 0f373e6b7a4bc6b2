"""Safety of the engine against implausible input: range limits, re-synchronisation of a
lost copy, and packet ordering across a peer's restart or a forged sequence number.

Checked against physics (the box's kinetic energy, bounded motion, the coupled mesh
dissipating afterwards), not against the recovery's own formulas.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cohaptic.engine import load_session
from cohaptic.engine import defaults as D
from cohaptic.engine.limits import limits_for, packet_violation
from cohaptic.engine.packet import PeerPacket
from cohaptic.engine.peer import PeerLink
from cohaptic.engine.scenarios import make_behaviours
from cohaptic.engine.simulator import Simulator

Z = (0.0, 0.0, 0.0)


def _hostile(site: int, seq: int, x: float) -> PeerPacket:
    return PeerPacket(site, seq, 0.0, (x, 0.0, 0.0), Z, (x, 0.0, 0.0), Z)


def _sim(preset: str = "three-user", scenario: str = "hands-off") -> Simulator:
    s = load_session(preset)
    return Simulator(s, make_behaviours(scenario, s))


def _discrepancy(sim: Simulator) -> float:
    boxes = [np.array(site.box_pos) for site in sim.sites.values()]
    return max(float(np.linalg.norm(a - b)) for a in boxes for b in boxes)


def _kinetic_energy_j(sim: Simulator, i: int) -> float:
    v = np.array(sim.sites[i].box_vel)
    return 0.5 * sim.session.box.mass_kg * float(v @ v)


def test_limits_accept_nominal_packets_and_name_what_is_implausible():
    s = load_session("three-user")
    lim = limits_for(s)
    assert packet_violation(_hostile(2, 1, 0.01), lim) is None
    assert "copy position" in packet_violation(_hostile(2, 1, 1e9), lim)
    fast = PeerPacket(2, 1, 0.0, Z, Z, Z, (50.0, 0.0, 0.0))
    assert "copy velocity" in packet_violation(fast, lim)
    shove = PeerPacket(2, 1, 0.0, Z, Z, Z, Z, interaction_force=(0.0, 1e6, 0.0))
    assert "interaction force" in packet_violation(shove, lim)


def test_a_hostile_copy_a_billion_metres_away_moves_no_box():
    """The measured defect: one valid-format packet with a 1e9 m copy flung every copy to
    1e8-1e9 m. Refused by the engine, nothing moves; the mesh stays engaged."""
    sim = _sim()
    for _ in range(2000):
        sim.step()
    before = {i: list(site.box_pos) for i, site in sim.sites.items()}
    for k in range(50):                          # 50 packets, 8 ms apart, to every site
        for i, site in sim.sites.items():
            j = site.peer_ids[0]
            site.receive(_hostile(j, 10**6 + k, 1e9))
        for _ in range(8):
            sim.step()
    for i, site in sim.sites.items():
        assert site.range_rejections == 50
        assert np.linalg.norm(np.array(site.box_pos) - before[i]) < 0.02
        assert min(ln.weight for ln in site.links.values()) == 1.0
    assert _discrepancy(sim) < 0.01


def test_a_copy_flung_out_of_the_workspace_comes_back_smoothly_and_re_engages():
    """A box thrown 3 m away at 20 m/s (what a device teleport did): it re-enters at the
    workspace edge, travels back at a bounded speed (its kinetic energy stays that of a
    slow hand motion, not the 80 J it was thrown with), and the mesh re-engages: the
    copies converge and the coupled system then dissipates energy, as a passive one must."""
    sim = _sim()
    for _ in range(3000):
        sim.step()
    site = sim.sites[1]
    lim = limits_for(sim.session)
    site.box_pos[:] = [3.0, 0.0, 0.0]
    site.box_vel[:] = [20.0, 0.0, 0.0]
    thrown_j = 0.5 * sim.session.box.mass_kg * 400.0
    path, energy = [], []
    for _ in range(6000):
        sim.step()
        path.append(list(site.box_pos))
        energy.append(_kinetic_energy_j(sim, 1))
    path_a = np.array(path)
    assert site.recoveries == 1
    lo, hi = np.array(lim.workspace_min_m), np.array(lim.workspace_max_m)
    assert (path_a >= lo - 1e-12).all() and (path_a <= hi + 1e-12).all()    # never outside again
    steps = np.linalg.norm(np.diff(path_a, axis=0), axis=1)
    vmax = 1.5 * D.RECOVERY_SPEED_M_PER_S     # the path's peak, plus the mesh's own motion
    assert steps.max() < vmax * sim.dt
    peak_j = max(energy)
    assert peak_j < 0.5 * sim.session.box.mass_kg * vmax ** 2 < thrown_j / 100
    back = int(np.argmax(np.linalg.norm(path_a - np.array(sim.sites[2].box_pos), axis=1) < 0.01))
    assert 0 < back < 5000                     # back with the others within 5 s
    assert all(ln.weight == 1.0 for s in sim.sites.values() for ln in s.links.values())
    assert _discrepancy(sim) < 0.005
    assert max(energy[-500:]) <= max(energy[back:back + 500]) + 1e-9   # dissipating after


def test_two_copies_split_beyond_the_engage_limit_meet_in_the_middle():
    """Two copies 0.8 m apart (both inside the workspace, so neither guard alone can help:
    a link never engages on a copy farther than 0.5 m): after a second each moves to the
    consensus of the two, the midpoint, and the link re-engages."""
    s = load_session("two-user-no-prediction")
    sim = Simulator(s, make_behaviours("hands-off", s))
    for _ in range(3000):
        sim.step()
    sim.sites[1].box_pos[:] = [-0.4, 0.0, 0.0]
    sim.sites[2].box_pos[:] = [0.4, 0.0, 0.0]
    for site in sim.sites.values():
        site._start = (0.0, 0.0, 0.0)
    for _ in range(7000):
        sim.step()
    assert sim.sites[1].recoveries == 1 and sim.sites[2].recoveries == 1
    assert _discrepancy(sim) < 0.01
    assert abs(sim.sites[1].box_pos[0]) < 0.1   # met near the middle, not swapped sides
    assert all(ln.weight == 1.0 for site in sim.sites.values() for ln in site.links.values())


def test_nominal_runs_never_recover_nor_refuse():
    sim = _sim("three-user", "push-together")
    for _ in range(6000):
        sim.step()
    for site in sim.sites.values():
        assert site.recoveries == 0 and site.range_rejections == 0
        assert all(ln.order_resets == 0 for ln in site.links.values())


def _pkt(seq: int) -> PeerPacket:
    return PeerPacket(2, seq, 0.008 * seq, Z, Z, Z, Z)


def test_a_restarted_peer_is_heard_again_within_a_tenth_of_a_second():
    """The measured defect: after 30 s of uptime the peer restarts with sequence numbers
    from 1, and the receiver dropped everything as not newer for another 30 s."""
    link = PeerLink(2, 0.008)
    t = 0.0
    for seq in range(1, 3751):                   # 30 s of packets
        t += 0.008
        assert link.accept(_pkt(seq), t)
    t += 2.0                                     # down for 2 s, then the new instance
    taken_at = None
    for seq in range(1, 100):
        t += 0.008
        if link.accept(_pkt(seq), t) and taken_at is None:
            taken_at = seq
    assert taken_at is not None and taken_at * 0.008 < 0.1
    assert link.packet.seq == 99                 # and its stream is followed from then on


def test_a_new_instance_announced_by_the_bridge_is_taken_at_once():
    link = PeerLink(2, 0.008)
    link.accept(_pkt(500), 0.0)
    link.reset_order()
    assert link.accept(_pkt(1), 0.01) and link.accept(_pkt(2), 0.02)


def test_a_forged_high_sequence_number_blocks_a_link_for_a_silence_at_most():
    link = PeerLink(2, 0.008)
    t, seq = 0.0, 1
    for _ in range(100):
        t += 0.008
        link.accept(_pkt(seq), t)
        seq += 1
    link.accept(_pkt(2**32 - 1), t)              # one forged frame
    blocked = 0
    for _ in range(200):
        t += 0.008
        if not link.accept(_pkt(seq), t):
            blocked += 1
        seq += 1
    assert blocked * 0.008 <= D.LINK_SILENT_AFTER_S + 0.02
    assert link.packet.seq == seq - 1


def test_limits_follow_the_sessions_box_start():
    s = load_session("three-user")
    moved = s.replace(box=dataclasses.replace(s.box, initial_position_m=(0.3, 0.0, 0.0)))
    lim = limits_for(moved)
    assert lim.workspace_min_m[0] < 0.3 < lim.workspace_max_m[0]
