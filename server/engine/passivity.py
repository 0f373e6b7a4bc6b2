"""Time-domain passivity backstop of the couplers (TDPA: Hannaford & Ryu 2002; Ryu,
Artigas & Preusche 2010), beyond the thesis's gain design (Ch 9.2: larger, varying delays).

Each coupler of a link is a two-port network. The copy coupler joins copy i and copy j
(the couplers at both sites and the channel between them): each site integrates the
power at its own port (split into energy in and energy out) and reports it in its
packets. The user coupler joins remote hand j, as received, and copy i: both its ports
are at site i (flows v_hj and v_oi, force ±f). The observer sums both ports' energies,
a remote one as last received: W = E_in,1 − E_out,1 + E_in,2 − E_out,2. W < 0 means the
network has generated energy (delay, loss, over-prediction); a variable damper on copy
i's velocity then dissipates exactly the deficit (capped), so the network as observed
stays passive and cannot drive the copies apart. Reasoning and measurements:
``docs/beyond.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PassivityConfig", "PortEnergy", "CouplerPassivity", "SitePassivity"]


@dataclass(frozen=True)
class PassivityConfig:
    """``[passivity]`` session table; off by default (the thesis's scheme unchanged)."""

    enabled: bool = False
    # Cap of the variable damper. A damper β on a mass m at Tc is monotone for β < m/Tc
    # (400 N·s/m for the 0.4 kg box at 1 kHz); half that keeps a margin.
    max_damping_n_s_per_m: float = 200.0
    # Passive means ∫P dt ≥ −E₀ for some finite stored energy E₀ (Willems): a small E₀ per
    # coupler lets the couplers' ordinary give-and-take through without a damper chattering.
    initial_energy_j: float = 0.0


class PortEnergy:
    """Cumulative energy into (``e_in``) and out of (``e_out``) a network at one port."""

    __slots__ = ("e_in", "e_out")

    def __init__(self) -> None:
        self.e_in = 0.0
        self.e_out = 0.0

    def add(self, power_out_w: float, dt_s: float) -> None:
        """Account ``power_out_w`` (power the network delivers at this port) over ``dt_s``."""
        if power_out_w > 0.0:
            self.e_out += power_out_w * dt_s
        else:
            self.e_in -= power_out_w * dt_s

    @property
    def net_j(self) -> float:
        """Energy the network has absorbed at this port (in − out)."""
        return self.e_in - self.e_out


class CouplerPassivity:
    """Observer and controller of one coupler at one site (the local port of a two-port)."""

    __slots__ = ("port", "dissipated_j", "active_ticks", "beta")

    def __init__(self) -> None:
        self.port = PortEnergy()
        self.dissipated_j = 0.0
        self.active_ticks = 0
        self.beta = 0.0

    def correct(self, force: list[float], vel: list[float], remote_net_j: float,
                dt_s: float, max_damping: float, initial_j: float = 0.0) -> None:
        """Observe and, if needed, damp ``force`` (the coupler's force on the copy, N)
        in place; ``vel`` is the copy's velocity (the port's flow), ``remote_net_j`` the
        other port's in − out as last reported."""
        p = force[0] * vel[0] + force[1] * vel[1] + force[2] * vel[2]
        w = initial_j + self.port.net_j + remote_net_j - p * dt_s
        beta = 0.0
        if w < 0.0:
            v2 = vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]
            if v2 > 0.0:
                beta = min(max_damping, -w / (dt_s * v2))
                force[0] -= beta * vel[0]
                force[1] -= beta * vel[1]
                force[2] -= beta * vel[2]
                p -= beta * v2
                self.dissipated_j += beta * v2 * dt_s
                self.active_ticks += 1
        self.beta = beta
        self.port.add(p, dt_s)


class SitePassivity:
    """Every coupler's observer at one site, and the energies it reports to each peer."""

    def __init__(self, config: PassivityConfig, peer_ids: tuple[int, ...], dt_s: float) -> None:
        self.config = config
        self.dt = dt_s
        self.copy = {j: CouplerPassivity() for j in peer_ids}
        self.user = {j: CouplerPassivity() for j in peer_ids}
        # the user coupler's other port: remote hand j as received (force −f, flow v_hj)
        self.hand_port = {j: PortEnergy() for j in peer_ids}
        self.hand = PortEnergy()     # this site's hand's work on the VE: reported, for monitoring

    def observe_hand(self, local_force: list[float], hip_vel: list[float]) -> None:
        """This hand's port: it feeds ``local_force · v_hip`` into the VE (reaction −f on
        the hand). Reported to the peers (a user's work; no observer needs it)."""
        p = local_force[0] * hip_vel[0] + local_force[1] * hip_vel[1] + local_force[2] * hip_vel[2]
        self.hand.add(-p, self.dt)

    def couple(self, j: int, user_force: list[float], copy_force: list[float],
               box_vel: list[float], hand_vel: list[float],
               remote: tuple[float, float, float, float], out: list[float]) -> None:
        """Both couplers of link ``j`` observed and corrected; their sum into ``out``.

        ``hand_vel`` is remote hand j's velocity as received, ``remote`` j's report (its
        copy coupler's port energy in, out, then its hand's), zero before any.
        """
        cap, dt, e0 = self.config.max_damping_n_s_per_m, self.dt, self.config.initial_energy_j
        self.copy[j].correct(copy_force, box_vel, remote[0] - remote[1], dt, cap, e0)
        # the hand port's power is the coupler's own (the damper acts at the copy's port)
        p_hand = user_force[0] * hand_vel[0] + user_force[1] * hand_vel[1] + user_force[2] * hand_vel[2]
        hand = self.hand_port[j]
        self.user[j].correct(user_force, box_vel, hand.net_j, dt, cap, e0)
        hand.add(-p_hand, dt)
        for a in range(3):
            out[a] = user_force[a] + copy_force[a]

    def damping_n_s_per_m(self) -> float:
        """The variable dampers acting on the copy this tick, summed over couplers."""
        return sum(c.beta for c in self.copy.values()) + sum(c.beta for c in self.user.values())

    def report(self, j: int) -> tuple[float, float, float, float]:
        """What this site tells ``j``: its copy coupler's port energies for j, its hand's."""
        c = self.copy[j].port
        return (c.e_in, c.e_out, self.hand.e_in, self.hand.e_out)

    @property
    def dissipated_j(self) -> float:
        """Energy the variable dampers have taken out at this site, J."""
        return (sum(c.dissipated_j for c in self.copy.values())
                + sum(c.dissipated_j for c in self.user.values()))
