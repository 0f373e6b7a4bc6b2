"""The multi-rate linear model of a whole distributed session, at the packet rate.

The thesis chooses coupling gains from a linear model of every site at once (Ch 3.3,
Appendix A). Each site's fast subsystem (hand, one-sample computation delay, local copy)
runs at Tc and is downsampled to the packet period Tt = N·Tc (eq 3.2, A.9) with remote
data held over each packet period; the sites are joined through n-step delay lines of
packets (Appendix A.4). It covers N sites in any topology (a star may relay hands), the
schemes ``distributed`` (eq 5.6), ``predictive`` (eq 5.5), ``ff-predictive`` (eq 5.8) and
``centralized``, the predicted hand, and mixed packet periods (lifted: ``multirate.py``).
Equations and choices: ``docs/analysis.md``, ``docs/open-items.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Literal

import numpy as np

from ..engine.errors import SessionError
from ..engine.session import Session
from .multirate import LiftedLink, common_ticks, lift

__all__ = [
    "ENVIRONMENTS",
    "MODELLED_SCHEMES",
    "Environment",
    "SiteBlock",
    "LinearModel",
    "environment_impedance",
    "predictor_damping",
    "delay_packets",
    "packet_ratio",
    "build_model",
    "disturbance_site",
    "mixed_periods",
    "relayed_users",
    "step_response",
]

Environment = Literal["free", "contact"]
ENVIRONMENTS: tuple[str, ...] = ("free", "contact")
MODELLED_SCHEMES: tuple[str, ...] = ("distributed", "predictive", "ff-predictive", "centralized")

# Indices of the hand states in a site's fast state [x_h, v_h, f_d, x_o, v_o].
_XH, _VH, _FD = 0, 1, 2


# --------------------------------------------------------------------------- session facts
def environment_impedance(session: Session, environment: str) -> tuple[float, float]:
    """(kw, bw) acting on every copy: Ch 6 A's free motion and contact cases.

    Free motion is the box's own damping (bw = 1 N·s/m, kw = 0); contact is the wall's
    penalty spring-damper (kw = 1000 N/m, bw = 10 N·s/m), as the thesis models it — the
    box's free damping is *not* added on top in contact (Ch 6 A.2 says bw = 10).
    """
    if environment == "free":
        return 0.0, session.box.damping_n_s_per_m
    if environment == "contact":
        return session.wall.stiffness_n_per_m, session.wall.damping_n_s_per_m
    raise SessionError("environment", f"unknown environment {environment!r}; "
                       f"choose one of {', '.join(ENVIRONMENTS)}")


def predictor_damping(session: Session, environment: str) -> float:
    """Damping b of the predictor's mass-damper model (eq 5.2): bw of the environment.

    This is the reading that reproduces Table 6.3 (eq 5.2): 1 N·s/m in free motion,
    10 N·s/m in contact. The engine's predictor must use the same value.
    """
    return environment_impedance(session, environment)[1]


def packet_ratio(session: Session) -> int:
    """N = Tt/Tc, the one packet period every link shares (the thesis's assumption)."""
    periods = {round(ln.packet_period_s, 12) for ln in session.links}
    if len(periods) != 1:
        raise SessionError("links.packet_period_s", "the linear model needs one packet period "
                           f"on every link, got {sorted(periods)} s")
    tt = session.links[0].packet_period_s
    n = round(tt / session.control_period_s)
    if n < 1 or abs(n * session.control_period_s - tt) > 1e-9 * tt:
        raise SessionError("links.packet_period_s", f"{tt:g} s is not a whole number of "
                           f"control periods ({session.control_period_s:g} s)")
    return n


def delay_packets(session: Session, sender: int, receiver: int) -> int:
    """One-way delay of sender → receiver in whole packet periods (n_ij, n ≥ 1)."""
    tt = session.packet_period_s(sender, receiver)
    delay_s = session.one_way_delay_s(sender, receiver)
    n = round(delay_s / tt)
    if abs(n * tt - delay_s) > 1e-9 * max(tt, delay_s):
        lo, hi = int(delay_s // tt) * tt, (int(delay_s // tt) + 1) * tt
        raise SessionError(
            f"link {sender}-{receiver}",
            f"one-way delay {delay_s * 1e3:g} ms is not a whole number of packet periods "
            f"({tt * 1e3:g} ms); the linear model needs e.g. {lo * 1e3:g} or {hi * 1e3:g} ms",
        )
    if n < 1:
        raise SessionError(f"link {sender}-{receiver}",
                           f"one-way delay must be at least one packet period ({tt * 1e3:g} ms)")
    return n


def _check_scheme(session: Session) -> None:
    if session.scheme not in MODELLED_SCHEMES:
        raise SessionError("scheme", f"the linear model covers {', '.join(MODELLED_SCHEMES)}; "
                           f"got {session.scheme!r}")


# --------------------------------------------------------------------------- fast subsystem
@dataclass
class SiteBlock:
    """One site's fast subsystem downsampled to the packet rate (eq 3.2 / A.9).

    ``states`` names the local state; ``inputs`` the held inputs (received signals named
    ``(peer, signal)`` then exogenous ``"f_hand"``/``"f_dist"``). ``A, B`` are the
    downsampled matrices; ``A_fast, B_fast`` the Tc ones (for the 1 kHz cross-check).
    ``sent[j]`` gives, for the packet to peer j, the signal names and the output map
    ``y = Cy·x + Dy·u`` (prediction and feedforward make it depend on u).
    """

    site: int
    states: list[str]
    inputs: list[object]
    A_fast: np.ndarray
    B_fast: np.ndarray
    A: np.ndarray
    B: np.ndarray
    sent: dict[int, tuple[list[str], np.ndarray, np.ndarray]] = field(default_factory=dict)


def _copy_force_row(session: Session, site: int, states: list[str], inputs: list[object],
                    coupled: frozenset[int], kw: float, bw: float) -> tuple[np.ndarray, np.ndarray]:
    """f_o = Fx·x + Fu·u, the net force on copy ``site`` (eq A.8 with eq 5.6–5.8)."""
    sx, ix = states.index, inputs.index
    fx, fu = np.zeros(len(states)), np.zeros(len(inputs))
    xo, vo = sx("x_o"), sx("v_o")
    me = session.site(site)
    if site in coupled:   # local user through the local coupler
        k, b = me.local_stiffness_n_per_m, me.local_damping_n_s_per_m
        fx[sx("x_h")] += k
        fx[sx("v_h")] += b
        fx[xo] -= k
        fx[vo] -= b
    kfb, kff = session.feedback_gain, session.feedforward_gain
    for j in session.peers(site):
        g = session.gains(site, j)
        if j in coupled:  # remote user j: feedback (eq 5.6) and feedforward (eq 5.7–5.8)
            k, b = kfb * g.user_stiffness_n_per_m, kfb * g.user_damping_n_s_per_m
            fu[ix((j, "x_h"))] += k
            fu[ix((j, "v_h"))] += b
            fx[xo] -= k
            fx[vo] -= b
            if session.uses_feedforward:
                fu[ix((j, "f_ff"))] += kff
        k, b = g.copy_stiffness_n_per_m, g.copy_damping_n_s_per_m  # copy-copy coupler
        fu[ix((j, "x_o"))] += k
        fu[ix((j, "v_o"))] += b
        fx[xo] -= k
        fx[vo] -= b
    for j in relayed_users(session, site, coupled):   # leaf j's hand through the hub
        hub = session.relay_via
        g = session.gains(site, hub)
        k, b = kfb * g.user_stiffness_n_per_m, kfb * g.user_damping_n_s_per_m
        fu[ix((hub, f"x_h@{j}"))] += k
        fu[ix((hub, f"v_h@{j}"))] += b
        fx[xo] -= k
        fx[vo] -= b
        if session.uses_feedforward:
            fu[ix((hub, f"f_ff@{j}"))] += kff
    fx[xo] -= kw
    fx[vo] -= bw
    if "f_dist" in inputs:
        fu[ix("f_dist")] += 1.0
    return fx, fu


def relayed_users(session: Session, leaf: int, coupled: frozenset[int]) -> list[int]:
    """The coupled users whose hands reach ``leaf`` through the star's hub (Fig 8.1)."""
    hub = session.relay_via
    if hub is None or leaf == hub:
        return []
    return [j for j in session.site_ids if j not in (leaf, hub) and j in coupled]


def _mass_damper_zoh(mass_kg: float, damping: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation of a mass-damper (eq 5.1–5.4), closed form (b = 0 allowed)."""
    if damping == 0.0:
        a = np.array([[1.0, period_s], [0.0, 1.0]])
        b = np.array([period_s**2 / (2 * mass_kg), period_s / mass_kg])
        return a, b
    r = damping / mass_kg
    e = np.exp(-r * period_s)
    a = np.array([[1.0, (1 - e) / r], [0.0, e]])
    b = np.array([(period_s - (1 - e) / r) / damping, (1 - e) / damping])
    return a, b


def _prediction_maps(session: Session, n: int, environment: str,
                     tt: float) -> tuple[np.ndarray, np.ndarray]:
    """(P, q) with x̃[k+n] = P·[x_o; v_o] + q·f (eq 5.5) at the packet period ``tt``."""
    ad, bd = _mass_damper_zoh(session.box.mass_kg, predictor_damping(session, environment), tt)
    p = np.linalg.matrix_power(ad, n)
    q = sum((np.linalg.matrix_power(ad, m) @ bd for m in range(n)), np.zeros(2))
    return p, q


def site_block(session: Session, site: int, *, environment: str, coupled: frozenset[int],
               exogenous: Iterable[str] = ()) -> SiteBlock:
    """Site ``site``'s fast subsystem at Tc, downsampled to Tt (eq A.5–A.9)."""
    if session.scheme == "centralized":
        return _centralized_block(session, site, environment=environment, coupled=coupled,
                                  exogenous=exogenous)
    kw, bw = environment_impedance(session, environment)
    has_hand = site in coupled
    states = (["x_h", "v_h", "f_d"] if has_hand else []) + ["x_o", "v_o"]
    inputs: list[object] = []
    for j in session.peers(site):
        inputs += [(j, s) for s in _signals(session, j, coupled, site)]
    inputs += [e for e in exogenous if e != "f_hand" or has_hand]
    ns, nu = len(states), len(inputs)
    tc = session.control_period_s
    A, B = np.eye(ns), np.zeros((ns, nu))
    if has_hand:
        me = session.site(site)
        k, b = me.local_stiffness_n_per_m, me.local_damping_n_s_per_m
        _hand_fast(A, me, tc)
        A[_FD, _XH], A[_FD, _VH] = -k, -b
        A[_FD, states.index("x_o")], A[_FD, states.index("v_o")] = k, b
        if "f_hand" in inputs:
            B[_FD, inputs.index("f_hand")] = 1.0
    fx, fu = _copy_force_row(session, site, states, inputs, coupled, kw, bw)
    mo = session.box.mass_kg
    xo, vo = states.index("x_o"), states.index("v_o")
    A[xo, vo] += tc
    A[xo, :] += tc**2 / (2 * mo) * fx
    A[vo, :] += tc / mo * fx
    B[xo, :] += tc**2 / (2 * mo) * fu
    B[vo, :] += tc / mo * fu
    block = _downsampled(session, site, states, inputs, A, B)
    for j in session.peers(site):
        block.sent[j] = _sent_map(session, block, j, fx, fu, environment, coupled)
    return block


def _hand_fast(A: np.ndarray, me, tc: float) -> None:
    """The hand's rows at Tc: ZOH of the mass under f_d, the force of one tick earlier."""
    mh = me.hand_mass_kg
    A[_XH, _VH] = tc
    A[_XH, _FD] = tc**2 / (2 * mh)
    A[_VH, _FD] = tc / mh
    # the arm toward the intent (x = 0): -k_h x_h - b_h v_h, applied within the tick
    # as the simulator's impedance user does; unstated = the thesis's pure mass
    kh, bh = me.hand_stiffness_n_per_m or 0.0, me.hand_damping_n_s_per_m or 0.0
    A[_XH, _XH] -= tc**2 / (2 * mh) * kh
    A[_XH, _VH] -= tc**2 / (2 * mh) * bh
    A[_VH, _XH] -= tc / mh * kh
    A[_VH, _VH] -= tc / mh * bh
    A[_FD, :] = 0.0   # f_d <- f_h + (rendered force)  (eq A.6-A.7)


def _centralized_block(session: Session, site: int, *, environment: str,
                       coupled: frozenset[int], exogenous: Iterable[str] = ()) -> SiteBlock:
    """A site under ``centralized`` (Ch 3.1.1): the hub's box, a client's hand and view.

    The hub couples each client's delayed hand to its one box through that client's
    k_jj, b_jj (no copy couplers, no feedback mix) and sends back the box state and the
    reaction ``f_u`` the client renders. A client has no box: its ``x_o, v_o`` show the
    hub's box as received (set each tick from the held packet), its hand renders ``f_u``.
    """
    kw, bw = environment_impedance(session, environment)
    hub, tc, mo = session.hub_id, session.control_period_s, session.box.mass_kg
    has_hand = site in coupled
    states = (["x_h", "v_h", "f_d"] if has_hand else []) + ["x_o", "v_o"]
    inputs: list[object] = []
    for j in session.peers(site):
        inputs += [(j, s) for s in _central_signals(session, j, coupled, site)]
    inputs += [e for e in exogenous if e != "f_hand" or has_hand]
    if site != hub:
        inputs = [e for e in inputs if e != "f_dist"]
    sx, ix = states.index, inputs.index
    xo, vo = sx("x_o"), sx("v_o")
    A, B = np.eye(len(states)), np.zeros((len(states), len(inputs)))
    if has_hand:
        _hand_fast(A, session.site(site), tc)
        if "f_hand" in inputs:
            B[_FD, ix("f_hand")] = 1.0
    fx, fu = np.zeros(len(states)), np.zeros(len(inputs))
    if site == hub:
        me = session.site(site)
        if has_hand:
            k, b = me.local_stiffness_n_per_m, me.local_damping_n_s_per_m
            A[_FD, _XH], A[_FD, _VH], A[_FD, xo], A[_FD, vo] = -k, -b, k, b
            fx[[_XH, _VH, xo, vo]] += [k, b, -k, -b]
        for j in session.peers(site):
            if j in coupled:
                c = session.site(j)
                k, b = c.local_stiffness_n_per_m, c.local_damping_n_s_per_m
                fu[ix((j, "x_h"))] += k
                fu[ix((j, "v_h"))] += b
                fx[xo] -= k
                fx[vo] -= b
        fx[xo] -= kw
        fx[vo] -= bw
        if "f_dist" in inputs:
            fu[ix("f_dist")] += 1.0
        A[xo, vo] += tc
        A[xo, :] += tc**2 / (2 * mo) * fx
        A[vo, :] += tc / mo * fx
        B[xo, :] += tc**2 / (2 * mo) * fu
        B[vo, :] += tc / mo * fu
    else:
        A[xo, :] = A[vo, :] = 0.0       # the view: the hub's box as held
        B[xo, ix((hub, "x_o"))] = B[vo, ix((hub, "v_o"))] = 1.0
        if has_hand:
            B[_FD, ix((hub, "f_u"))] = 1.0
    block = _downsampled(session, site, states, inputs, A, B)
    for j in session.peers(site):
        names = _central_signals(session, site, coupled, j)
        cy, dy = np.zeros((len(names), len(states))), np.zeros((len(names), len(inputs)))
        for r, name in enumerate(names):
            if name == "f_u":             # -(k_jj(x̄_hj - x_o) + b_jj(v̄_hj - v_o))
                c = session.site(j)
                k, b = c.local_stiffness_n_per_m, c.local_damping_n_s_per_m
                dy[r, ix((j, "x_h"))], dy[r, ix((j, "v_h"))] = -k, -b
                cy[r, xo], cy[r, vo] = k, b
            else:
                cy[r, sx(name)] = 1.0
        block.sent[j] = (names, cy, dy)
    return block


def _central_signals(session: Session, site: int, coupled: frozenset[int], dest: int) -> list[str]:
    """Centralized packets: a client sends its hand; the hub its box and the reaction."""
    if site == session.hub_id:
        return ["x_o", "v_o"] + (["f_u"] if dest in coupled else [])
    return ["x_h", "v_h"] if site in coupled else []


def _downsampled(session: Session, site: int, states: list[str], inputs: list[object],
                 A: np.ndarray, B: np.ndarray) -> SiteBlock:
    """The block with eq 3.2's A^N and Σ_{m<N} A^m B; with mixed packet periods the
    lifted model (:mod:`.multirate`) steps the fast matrices itself, so N = 1 here."""
    n_fast = packet_ratio(session) if not mixed_periods(session) else 1
    Ad, Bd = np.eye(len(states)), np.zeros((len(states), len(inputs)))
    for _ in range(n_fast):        # eq 3.2: A^N and sum_{m<N} A^m B
        Bd = A @ Bd + B
        Ad = A @ Ad
    return SiteBlock(site, states, inputs, A, B, Ad, Bd)


def mixed_periods(session: Session) -> bool:
    """True when the links do not all share one packet period."""
    return len({round(ln.packet_period_s, 12) for ln in session.links}) > 1


def _signals(session: Session, site: int, coupled: frozenset[int], dest: int) -> list[str]:
    """What ``site`` puts in its packets to ``dest``: hand state (if coupled), copy
    state, f_ff; a relaying hub adds the other leaves' hands (``x_h@j``…)."""
    out = ["x_h", "v_h"] if site in coupled else []
    out += ["x_o", "v_o"]
    if session.uses_feedforward and site in coupled:
        out.append("f_ff")
    if session.relay_via == site:
        for j in relayed_users(session, dest, coupled):
            out += [f"x_h@{j}", f"v_h@{j}"] + ([f"f_ff@{j}"] if session.uses_feedforward else [])
    return out


def _sent_map(session: Session, block: SiteBlock, peer: int, fx: np.ndarray, fu: np.ndarray,
              environment: str, coupled: frozenset[int]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """y = Cy·x + Dy·u for the packet from ``block.site`` to ``peer`` at a packet instant.

    Prediction (eq 5.5): the copy state is replaced by its prediction n_ij packets ahead
    under a constant net force — the force at the send instant minus its −b·v term,
    which the predictor's mass-damper (damping b = :func:`predictor_damping`) already
    contains (eq 5.2). Feedforward (§5.2.2):
    f_ff = k_ii(x_h − x_o) + b_ii(v_h − v_o), the local interaction force.
    """
    names = _signals(session, block.site, coupled, peer)
    sx = block.states.index
    ns, nu = len(block.states), len(block.inputs)
    cy, dy = np.zeros((len(names), ns)), np.zeros((len(names), nu))
    horizon_s = session.one_way_delay_s(block.site, peer)
    for r, name in enumerate(names):
        if "@" in name:               # a relayed hand: as held, ahead by the hub's horizon
            sig, j = name.split("@")
            dy[r, block.inputs.index((int(j), sig))] = 1.0
            if sig == "x_h" and session.hand_predictor != "none":
                dy[r, block.inputs.index((int(j), "v_h"))] += horizon_s
        elif name == "f_ff":
            me = session.site(block.site)
            k, b = me.local_stiffness_n_per_m, me.local_damping_n_s_per_m
            cy[r, sx("x_h")], cy[r, sx("v_h")] = k, b
            cy[r, sx("x_o")], cy[r, sx("v_o")] = -k, -b
        else:
            cy[r, sx(name)] = 1.0
    if session.hand_predictor != "none" and "x_h" in names:
        _predict_hand(session, block, names, cy, dy, fx, fu, environment, horizon_s)
    if session.uses_prediction:
        n = delay_packets(session, block.site, peer)
        p, q = _prediction_maps(session, n, environment, session.packet_period_s(block.site, peer))
        fx_net = fx.copy()
        # the predictor's own model already has the -b*v term
        fx_net[sx("v_o")] += predictor_damping(session, environment)
        ro, rv = names.index("x_o"), names.index("v_o")
        xo, vo = sx("x_o"), sx("v_o")
        for r, row in ((ro, 0), (rv, 1)):
            cy[r, :] = 0.0
            cy[r, xo] += p[row, 0]
            cy[r, vo] += p[row, 1]
            cy[r, :] += q[row] * fx_net
            dy[r, :] += q[row] * fu
    return names, cy, dy


def _predict_hand(session: Session, block: SiteBlock, names: list[str], cy: np.ndarray,
                  dy: np.ndarray, fx: np.ndarray, fu: np.ndarray, environment: str,
                  horizon_s: float) -> None:
    """The sent hand predicted ``horizon_s`` ahead (Ch 9.2), rows x_h and v_h in place.

    ``velocity``: x_h + τ·v_h at constant velocity. ``coupled``: the hand keeps its
    offset from the copy, which moves as eq 5.5 predicts it (the copy's mass-damper
    under the net force held): x_h + (x̃_o − x_o), v_h + (ṽ_o − v_o).
    """
    sx = block.states.index
    rh, rv = names.index("x_h"), names.index("v_h")
    if session.hand_predictor == "velocity":
        cy[rh, sx("v_h")] += horizon_s
        return
    b = predictor_damping(session, environment)
    p, q = _mass_damper_zoh(session.box.mass_kg, b, horizon_s)
    fx_net = fx.copy()
    fx_net[sx("v_o")] += b
    xo, vo = sx("x_o"), sx("v_o")
    for r, row, own in ((rh, 0, xo), (rv, 1, vo)):
        cy[r, xo] += p[row, 0]
        cy[r, vo] += p[row, 1]
        cy[r, own] -= 1.0
        cy[r, :] += q[row] * fx_net
        dy[r, :] += q[row] * fu


# --------------------------------------------------------------------------- closed loop
@dataclass
class LinearModel:
    """The closed loop at the packet rate: ``X[k+1] = A X[k] + B w[k]``, ``y = C X``.

    State: every site's fast state at the packet instant, then for each directed link
    i → j a delay line of n_ij packets (slot s holds the packet sent s periods ago).
    ``w`` are the exogenous inputs held over each packet period, ``y`` the hand and copy
    states of every site. ``blocks`` and ``links`` keep the structure for the fast
    frequency response (:func:`cohaptic.analysis.measures.frequency_response`).
    """

    session: Session
    environment: str
    coupled: frozenset[int]
    blocks: dict[int, SiteBlock]
    links: list[tuple[int, int, int]]      # (sender, receiver, n packets)
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    inputs: list[tuple[str, int]]          # ("f_hand"|"f_dist", site)
    outputs: list[tuple[str, int]]         # ("x_h"|"v_h"|"x_o"|"v_o", site)
    site_offset: dict[int, int]
    slot_offset: dict[tuple[int, int], int]  # (sender, receiver) -> first state of its line
    period_s: float
    lifted: bool = False                   # mixed periods: lifted over the common period

    def output_index(self, name: str, site: int) -> int:
        """Row of output ``name`` of ``site`` in C."""
        return self.outputs.index((name, site))

    def input_index(self, name: str, site: int) -> int:
        """Column of input ``name`` of ``site`` in B."""
        return self.inputs.index((name, site))


def build_model(session: Session, *, environment: str = "free",
                coupled: Iterable[int] | None = None,
                hand_force_at: int | None = None,
                disturbance_at: int | None = None) -> LinearModel:
    """The packet-rate closed loop of ``session`` (Appendix A.4, generalised to N sites).

    ``coupled``: users whose hands are coupled (default all); the others' k, b are off.
    ``hand_force_at`` / ``disturbance_at``: where the exogenous inputs f_h and f_dist enter
    (f_h needs that user coupled).
    """
    _check_scheme(session)
    environment_impedance(session, environment)
    ids = session.site_ids
    cset = frozenset(ids if coupled is None else coupled)
    unknown = cset - set(ids)
    if unknown:
        raise SessionError("coupled", f"site {min(unknown)} does not exist")
    for label, site in (("hand_force_at", hand_force_at), ("disturbance_at", disturbance_at)):
        if site is not None and site not in ids:
            raise SessionError(label, f"site {site} does not exist")
    if hand_force_at is not None and hand_force_at not in cset:
        raise SessionError("hand_force_at", f"user {hand_force_at} must be coupled to push")
    if (disturbance_at is not None and session.scheme == "centralized"
            and disturbance_at != session.hub_id):
        raise SessionError("disturbance_at", f"the centralized scheme has one box, at hub "
                           f"{session.hub_id}: disturb it there (disturbance_site)")
    blocks: dict[int, SiteBlock] = {}
    for i in ids:
        exo = (["f_hand"] if i == hand_force_at else []) + (["f_dist"] if i == disturbance_at else [])
        blocks[i] = site_block(session, i, environment=environment, coupled=cset, exogenous=exo)
    links = [(i, j, delay_packets(session, i, j)) for i in ids for j in session.peers(i)]
    if mixed_periods(session):
        return _lifted_model(session, environment, cset, blocks, links)
    delays = {(i, j): n for i, j, n in links}
    site_offset, off = {}, 0
    for i in ids:
        site_offset[i] = off
        off += len(blocks[i].states)
    slot_offset = {}
    for i, j, n in links:
        slot_offset[(i, j)] = off
        off += n * len(blocks[i].sent[j][0])
    inputs = [(e, i) for i in ids for e in blocks[i].inputs if isinstance(e, str)]
    A = np.zeros((off, off))
    B = np.zeros((off, len(inputs)))
    for i in ids:
        blk, r0 = blocks[i], site_offset[i]
        rows = slice(r0, r0 + len(blk.states))
        A[rows, rows] = blk.A
        u_map = _input_map(blk, blocks, slot_offset, links, inputs, off)
        A[rows, :] += blk.B @ u_map[0]
        B[rows, :] += blk.B @ u_map[1]
        for j in session.peers(i):
            names, cy, dy = blk.sent[j]
            s0, m = slot_offset[(i, j)], len(names)
            A[s0:s0 + m, rows] += cy
            A[s0:s0 + m, :] += dy @ u_map[0]
            B[s0:s0 + m, :] += dy @ u_map[1]
            for s in range(1, delays[(i, j)]):   # shift register: slot s+1 <- slot s
                A[s0 + s * m:s0 + (s + 1) * m, s0 + (s - 1) * m:s0 + s * m] = np.eye(m)
    outputs = [(name, i) for i in ids for name in ("x_h", "v_h", "x_o", "v_o")
               if name in blocks[i].states]
    C = np.zeros((len(outputs), off))
    for r, (name, i) in enumerate(outputs):
        C[r, site_offset[i] + blocks[i].states.index(name)] = 1.0
    return LinearModel(session, environment, cset, blocks, links, A, B, C, inputs, outputs,
                       site_offset, slot_offset, session.links[0].packet_period_s)


def disturbance_site(session: Session, site: int) -> int:
    """Where f3's disturbance on ``site``'s copy acts: that copy, or under
    ``centralized`` the one box there is, the hub's."""
    return session.hub_id if session.scheme == "centralized" else site


def _lifted_model(session: Session, environment: str, cset: frozenset[int],
                  blocks: dict[int, SiteBlock], links: list[tuple[int, int, int]]) -> LinearModel:
    """The closed loop with mixed packet periods, lifted over their common period."""
    ids, tc = session.site_ids, session.control_period_s
    lifted = [LiftedLink(i, j, n, round(session.packet_period_s(i, j) / tc),
                         tuple(blocks[i].sent[j][0])) for i, j, n in links]
    inputs = [(e, i) for i in ids for e in blocks[i].inputs if isinstance(e, str)]
    A, B, site_offset, slot_offset = lift(ids, blocks, lifted, inputs)
    outputs = [(name, i) for i in ids for name in ("x_h", "v_h", "x_o", "v_o")
               if name in blocks[i].states]
    C = np.zeros((len(outputs), A.shape[0]))
    for r, (name, i) in enumerate(outputs):
        C[r, site_offset[i] + blocks[i].states.index(name)] = 1.0
    period = common_ticks([ln.ticks for ln in lifted]) * tc
    return LinearModel(session, environment, cset, blocks, links, A, B, C, inputs, outputs,
                       site_offset, slot_offset, period, lifted=True)


def _input_map(blk: SiteBlock, blocks: dict[int, SiteBlock], slot_offset: dict, links: list,
               inputs: list[tuple[str, int]], n_state: int) -> tuple[np.ndarray, np.ndarray]:
    """u_i = Su·X + Sw·w: received signals are the last slot of each incoming line."""
    su = np.zeros((len(blk.inputs), n_state))
    sw = np.zeros((len(blk.inputs), len(inputs)))
    delays = {(a, b): n for a, b, n in links}
    for r, name in enumerate(blk.inputs):
        if isinstance(name, tuple):
            j, sig = name
            sent_names = blocks[j].sent[blk.site][0]
            m = len(sent_names)
            n = delays[(j, blk.site)]
            su[r, slot_offset[(j, blk.site)] + (n - 1) * m + sent_names.index(sig)] = 1.0
        else:
            sw[r, inputs.index((name, blk.site))] = 1.0
    return su, sw


# --------------------------------------------------------------------------- time domain
def step_response(session: Session, *, forcing_site: int | None = None,
                  environment: str = "free", force_n: float = 1.0,
                  n_packets: int = 250) -> dict[str, np.ndarray]:
    """Response to a step force on one hand, all users coupled, sampled at packet instants.

    Conventions, for comparing an engine run sample by sample (grasp mode, pure-mass
    hands, no saturation, world frame with the environment's rest position at 0):

    - everything starts at rest at 0 and every delay line holds zeros (each site "has
      received" zero state from each peer before the first real packet arrives);
    - f_h = ``force_n`` on the hand of ``forcing_site`` at every fast tick t ≥ 0;
    - sample k is the state at fast tick t = k·N *before* that tick's update, i.e. after
      k·N updates; sample 0 is the initial state (all zeros);
    - the hand integrates the force computed one tick earlier (eq A.6–A.7), so f_h first
      moves the hand at t = 2 (x_h[2] = Tc²/(2 m_h)·f_h); the copy integrates its force
      without delay;
    - the packet site i sends at sample k is built from its state at tick k·N (predicted
      n_ij periods ahead for the predictive schemes) and is applied at site j from tick
      (k + n_ij)·N through tick (k + n_ij + 1)·N − 1, held constant.

    Returns ``{"t_s": …, "x_h": {site: array}, "x_o": {site: array}}`` as arrays of
    length ``n_packets + 1`` (key "x_h" and "x_o" map site id → positions in m).
    """
    if n_packets < 1:
        raise SessionError("n_packets", f"must be >= 1, got {n_packets}")
    site = max(session.site_ids) if forcing_site is None else forcing_site
    m = build_model(session, environment=environment, hand_force_at=site)
    x = np.zeros(m.A.shape[0])
    w = np.array([force_n if inp == ("f_hand", site) else 0.0 for inp in m.inputs])
    ys = np.empty((n_packets + 1, m.C.shape[0]))
    for k in range(n_packets + 1):
        ys[k] = m.C @ x
        x = m.A @ x + m.B @ w
    out: dict[str, object] = {"t_s": np.arange(n_packets + 1) * m.period_s}
    for name in ("x_h", "x_o"):
        out[name] = {i: ys[:, m.output_index(name, i)] for i in session.site_ids}
    return out  # type: ignore[return-value]
