"""The fast engine's kernel: every site, link and hand of one run in one compiled loop.

A line-by-line port of one :class:`~cohaptic.engine.simulator.Simulator` tick (site.py's
steps 1–4, peer.py's receiver and sync guard, contact.py's couplers, predictor.py's
eq 5.5 and force_predictor.py, limits, recovery, passivity, deadband, the hands' ZOH)
on flat float arrays, compiled by numba (no compiler step: numba ships LLVM in its
wheel). Every floating-point expression keeps the reference's order of operations,
so the engines agree to the last bit in practice and to 1e-9 by test. A channel's draws
do not depend on the state, so :mod:`.layout` draws every transmit's fate beforehand
with the reference's own channels; the kernel queues the packets in the heap's order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Site parameters (rows of ``site_f``).
SF_HAS_BOX, SF_IS_HUB, SF_KII, SF_BII, SF_HAND_MASS, SF_ARM_K, SF_ARM_B, SF_FMAX, SF_IMP_MASS = range(9)
SF_OFF = 9                    # 3: grasp offset of this site's user
SF_TREND_N, SF_TREND_SXX = 12, 13   # force_predictor.ForceTrend: window, Σ(t − t̄)²
N_SF = 14
# Link parameters, at site s about its p-th peer (``link_f``, ``link_i``).
LF_PERIOD_S, LF_HORIZON_S, LF_KU, LF_BU, LF_KO, LF_BO, LF_MAX_EXTRAP, LF_SILENT, LF_FADE, \
    LF_GUARD_M, LF_GUARD_HOLD, LF_GUARD_FADE, LF_ENGAGE = range(13)
LF_DB = 13                    # 5: the deadband's weights of the receiver's errors (ko, bo, ku, bu, kff)
N_LF = 18
LI_PEER, LI_PERIOD_TICKS, LI_OUT_STREAM, LI_IN_STREAM = range(4)
N_LI = 4
# Global parameters (``glob``).
G_DT, G_MASS, G_HX, G_HY, G_HZ, G_BOX_B, G_WALL_Y, G_WALL_K, G_WALL_B, G_KFB, G_KFF, \
    G_PUSH, G_PREDICTIVE, G_PLANAR, G_NC, G_RUN_SPEED, G_RUN_RADIUS, G_X0, G_Y0, G_Z0, \
    G_WORKSPACE, G_VMAX, G_FMAX, G_STALE_RESET, G_SPLIT_AFTER, G_REC_SPEED, G_REC_MIN, \
    G_REC_FACTOR, G_PASSIVE, G_PAS_CAP, G_PAS_E0, G_DEADBAND, G_DB_FRACTION, G_DB_ADAPTIVE, \
    G_DB_VGAIN, G_DB_FLOOR, G_DB_MAXINT, G_DB_HOLD, G_DB_MAXEXTRAP, G_TREND, G_COUPLED = range(41)
G_LO, G_HI = 41, 44           # 3 each: the plausible workspace (limits.py)
G_HANDPRED = 47               # the sent hand: 0 as measured, 1 velocity, 2 coupled (Ch 9.2)
N_G = 48
# A packet as stored in flight and as held by a receiver.
P_HIP, P_HIPV, P_COPY, P_COPYV, P_IF, P_UF, P_CONTACT = 0, 3, 6, 9, 12, 15, 18
P_EN = 19                     # 4: the sender's port energies (passivity.py), J
N_P = 23
# Trace columns per site (trace.py's order).
T_PER_SITE = 11

ABORT_NONE, ABORT_NONFINITE, ABORT_BEYOND = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _smoothstep(u):
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


@njit(cache=True, error_model="numpy")
def _wall_force(depth, vy, k, b):
    if depth <= 0.0:
        return 0.0
    mag = k * depth - b * vy
    return mag if mag > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def _face_force(ct_i, ct_f, s, c, r0, r1, r2, w0, w1, w2, hx, hy, hz, k, b):
    """box_face_force (with FaceContact.update) for contact slot (s, c) on scalars.

    r = HIP − box, w = HIP velocity − box velocity; ct_i[s, c] = (axis, has previous),
    ct_f[s, c] = (side, previous r). Returns (onset, v_c, f0, f1, f2): force on the box.
    """
    has_prev = ct_i[s, c, 1]
    p0, p1, p2 = ct_f[s, c, 1], ct_f[s, c, 2], ct_f[s, c, 3]
    ct_f[s, c, 1] = r0
    ct_f[s, c, 2] = r1
    ct_f[s, c, 3] = r2
    ct_i[s, c, 1] = 1
    if not (-hx < r0 < hx and -hy < r1 < hy and -hz < r2 < hz):
        ct_i[s, c, 0] = -1
        return False, 0.0, 0.0, 0.0, 0.0
    onset = False
    if ct_i[s, c, 0] < 0:               # came in through / nearest face
        if has_prev == 1:
            q0, q1, q2 = p0, p1, p2
        else:
            q0, q1, q2 = r0, r1, r2
        best, best_score = 0, -1.0
        score = abs(q0) / hx
        if score > best_score:
            best, best_score = 0, score
        score = abs(q1) / hy
        if score > best_score:
            best, best_score = 1, score
        score = abs(q2) / hz
        if score > best_score:
            best, best_score = 2, score
        ct_i[s, c, 0] = best
        qb = q0 if best == 0 else (q1 if best == 1 else q2)
        ct_f[s, c, 0] = 1.0 if qb >= 0.0 else -1.0
        onset = True
    a = ct_i[s, c, 0]
    side = ct_f[s, c, 0]
    if a == 0:
        rel_a, w_a, half_a = r0, w0, hx
    elif a == 1:
        rel_a, w_a, half_a = r1, w1, hy
    else:
        rel_a, w_a, half_a = r2, w2, hz
    depth = half_a - side * rel_a
    v_out = side * w_a                  # > 0: the point is leaving the face
    mag = k * depth - b * v_out
    f0 = f1 = f2 = 0.0
    if mag > 0.0:
        f = -side * mag                 # pushes the box away from the HIP
        if a == 0:
            f0 = f
        elif a == 1:
            f1 = f
        else:
            f2 = f
    return onset, (-v_out if v_out < 0.0 else 0.0), f0, f1, f2


@njit(cache=True, error_model="numpy")
def _phi(a, tau):
    at = a * tau
    if at < 1e-6:
        return 1.0 - at, tau * (1.0 - 0.5 * at), 0.5 * tau * tau * (1.0 - at / 3.0)
    em1 = -math.expm1(-at)
    g = em1 / a
    return 1.0 - em1, g, (tau - g) / a


@njit(cache=True, error_model="numpy")
def _predict(pos, vel, force, mass, damp, horizon, out):
    """predictor.predict into out[P_COPY:P_COPY+3], out[P_COPYV:P_COPYV+3] (eq 5.5)."""
    for a in range(3):
        x, v, f = pos[a], vel[a], force[a]
        if horizon <= 0.0:
            out[P_COPY + a], out[P_COPYV + a] = x, v
            continue
        e, g, h = _phi(damp[a] / mass, horizon)
        out[P_COPY + a] = x + v * g + f / mass * h
        out[P_COPYV + a] = v * e + f / mass * g


@njit(cache=True, error_model="numpy")
def _ramp_axis(x, v, f0, fd, ad, mass, horizon):
    """One axis of eq 5.5 under a ramp force f0 + fd·τ (force_predictor.predict_ramp_axis):
    the predicted (position, velocity) after ``horizon``."""
    e, g, h = _phi(ad, horizon)
    at = ad * horizon
    if at < 1e-4:
        q = horizon ** 3 / 6.0 * (1.0 - 0.25 * at)
    else:
        q = (0.5 * horizon * horizon - h) / ad
    return x + v * g + (f0 * h + fd * q) / mass, v * e + (f0 * g + fd * h) / mass


@njit(cache=True, error_model="numpy")
def _predict_ramp(pos, vel, force, fdot, mass, damp, horizon, out):
    """force_predictor.predict_ramp into out's copy state: f(τ) = f0 + ḟ·τ over eq 5.5."""
    for a in range(3):
        x, v, f0, fd = pos[a], vel[a], force[a], fdot[a]
        if horizon <= 0.0:
            out[P_COPY + a], out[P_COPYV + a] = x, v
            continue
        out[P_COPY + a], out[P_COPYV + a] = _ramp_axis(x, v, f0, fd, damp[a] / mass, mass, horizon)


@njit(cache=True, error_model="numpy")
def _expm2(a11, a12, a21, a22, tau):
    """force_predictor._expm2: exp(A·τ) of a real 2×2 matrix (Putzer)."""
    s = 0.5 * (a11 + a22)
    disc = s * s - (a11 * a22 - a12 * a21)
    if disc > 1e-12:
        q = math.sqrt(disc)
        c, sh = math.cosh(q * tau), math.sinh(q * tau) / q
    elif disc < -1e-12:
        q = math.sqrt(-disc)
        c, sh = math.cos(q * tau), math.sin(q * tau) / q
    else:
        c, sh = 1.0, tau
    e = math.exp(s * tau)
    return (e * (c + sh * (a11 - s)), e * sh * a12, e * sh * a21, e * (c + sh * (a22 - s)))


@njit(cache=True, error_model="numpy")
def _predict_coupled(pos, vel, force, ks, bs, qs, mass, damp, horizon, out):
    """force_predictor.predict_coupled into out's copy state: eq 5.5 with the couplers
    (K, B per axis, targets drifting by Q) following the copy over the horizon."""
    for a in range(3):
        x, v, f0 = pos[a], vel[a], force[a]
        k, bc = ks[a], bs[a]
        if horizon <= 0.0:
            out[P_COPY + a], out[P_COPYV + a] = x, v
            continue
        bt = damp[a] + bc
        if k <= 1e-9:                                   # predict_ramp_axis
            f0r, fd = f0 + bc * v, qs[a]
            out[P_COPY + a], out[P_COPYV + a] = _ramp_axis(x, v, f0r, fd, bt / mass, mass, horizon)
            continue
        gamma = qs[a] / k
        alpha = (f0 + k * x + bc * v - bt * gamma) / k
        e0, de0 = x - alpha, v - gamma
        p11, p12, p21, p22 = _expm2(0.0, 1.0, -k / mass, -bt / mass, horizon)
        out[P_COPY + a] = alpha + gamma * horizon + p11 * e0 + p12 * de0
        out[P_COPYV + a] = gamma + p21 * e0 + p22 * de0


@njit(cache=True, error_model="numpy")
def _in_box(x0, x1, x2, glob, grow):
    """limits.in_box against the workspace, grown by ``grow`` spans on each side."""
    for a in range(3):
        lo, hi = glob[G_LO + a], glob[G_HI + a]
        span = hi - lo
        if grow:
            lo, hi = lo - span, hi + span
        x = x0 if a == 0 else (x1 if a == 1 else x2)
        if not (lo <= x <= hi):
            return False
    return True


@njit(cache=True, error_model="numpy")
def _implausible(pk, glob):
    """limits.packet_violation is not None: a packet the receiver refuses."""
    if not _in_box(pk[P_COPY], pk[P_COPY + 1], pk[P_COPY + 2], glob, False):
        return True
    if not _in_box(pk[P_HIP], pk[P_HIP + 1], pk[P_HIP + 2], glob, True):
        return True
    vmax, fmax = glob[G_VMAX], glob[G_FMAX]
    for base, limit in ((P_COPYV, vmax), (P_HIPV, vmax), (P_IF, fmax), (P_UF, fmax)):
        n = math.sqrt(pk[base] * pk[base] + pk[base + 1] * pk[base + 1] + pk[base + 2] * pk[base + 2])
        if n > limit:
            return True
    return False


@njit(cache=True, error_model="numpy")
def _port_add(e, i, power_out, dt):
    """PortEnergy.add on e[i] = (e_in, e_out): power the network delivers at the port."""
    if power_out > 0.0:
        e[i, 1] += power_out * dt
    else:
        e[i, 0] -= power_out * dt


@njit(cache=True, error_model="numpy")
def _passivity_correct(e, i, f0, f1, f2, v0, v1, v2, remote_net, dt, cap, e0, state, k):
    """CouplerPassivity.correct: the coupler's force on the copy, damped if the two-port
    has generated energy; state[k] = (beta, dissipated). Returns the corrected force."""
    p = f0 * v0 + f1 * v1 + f2 * v2
    w = e0 + (e[i, 0] - e[i, 1]) + remote_net - p * dt
    beta = 0.0
    if w < 0.0:
        v2s = v0 * v0 + v1 * v1 + v2 * v2
        if v2s > 0.0:
            beta = min(cap, -w / (dt * v2s))
            f0 -= beta * v0
            f1 -= beta * v1
            f2 -= beta * v2
            p -= beta * v2s
            state[k, 1] += beta * v2s * dt
    state[k, 0] = beta
    _port_add(e, i, p, dt)
    return f0, f1, f2


@njit(cache=True, error_model="numpy")
def _db_dist(last, i, age, recon, pk, j, hold, max_extrap):
    """deadband._dist(reconstruct(last[i:i+3], last[i+3:i+6], age), pk[j:j+3]) when
    ``recon``, else the plain distance of last[i:i+3] to pk[j:j+3]."""
    a = 0.0
    if recon and not hold and age > 0.0:
        a = min(age, max_extrap)
    d2 = 0.0
    for c in range(3):
        x = last[i + c] + last[i + 3 + c] * a if a > 0.0 else last[i + c]
        d = x - pk[j + c]
        if c == 0:
            d2 = d * d
        else:
            d2 = d2 + d * d
    return math.sqrt(d2)


@njit(cache=True, error_model="numpy")
def _median(values, n):
    """recovery.median of values[:n] (the mean of the middle two for an even count)."""
    v = np.sort(values[:n])
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


@njit(cache=True, error_model="numpy")
def _recovery_target(s, now, has_anchor, anchor, npeer, lk_f, lk_val, link_f, glob, planar,
                     target, tvel):
    """SiteVE._recovery_target into target/tvel: the median of the usable peers' copies
    (recently heard, within reach; plus our own vote when split), else the start."""
    P = lk_f.shape[1]
    pts = np.empty((3, P + 1))
    vel = np.empty((3, P))
    n = 0
    r2 = glob[G_RUN_RADIUS] ** 2
    for p in range(npeer[s]):
        if not (now - lk_f[s, p, 0] <= link_f[s, p, LF_SILENT]):
            continue
        c0, c1, c2 = lk_val[s, p, P_COPY], lk_val[s, p, P_COPY + 1], lk_val[s, p, P_COPY + 2]
        if not _in_box(c0, c1, c2, glob, False):
            continue
        dx, dy, dz = c0 - glob[G_X0], c1 - glob[G_Y0], c2 - glob[G_Z0]
        if not (dx * dx + dy * dy + dz * dz <= r2):
            continue
        for a in range(3):
            pts[a, n] = lk_val[s, p, P_COPY + a]
            vel[a, n] = lk_val[s, p, P_COPYV + a]
        n += 1
    if n == 0:
        target[0], target[1], target[2] = glob[G_X0], glob[G_Y0], glob[G_Z0]
        tvel[0] = tvel[1] = tvel[2] = 0.0
        return
    for a in range(3):
        tvel[a] = _median(vel[a], n)
    m = n
    if has_anchor:
        for a in range(3):
            pts[a, n] = anchor[s, a]
        m = n + 1
    if planar:
        tvel[2] = 0.0
    for a in range(3):
        target[a] = _median(pts[a], m)


@njit(cache=True, error_model="numpy")
def _enqueue(q_tick, q_seq, q_head, q_len, st, C, tick, seq):
    """Insert (tick, seq) into stream st's circular queue after every entry due no later:
    the order of the simulator's heap, (arrival, push order)."""
    i = q_len[st]
    while i > 0:
        prev = (q_head[st] + i - 1) % C
        if q_tick[st, prev] <= tick:
            break
        nxt = (q_head[st] + i) % C
        q_tick[st, nxt] = q_tick[st, prev]
        q_seq[st, nxt] = q_seq[st, prev]
        i -= 1
    at = (q_head[st] + i) % C
    q_tick[st, at] = tick
    q_seq[st, at] = seq
    q_len[st] += 1


@njit(cache=True, error_model="numpy")
def _trip(lk_f, lk_i, s, p, now, hold_s):
    """PeerLink.trip: lk_f[s, p, 3] = hold until, lk_f[s, p, 4] = engaged reference
    (< 0: none), lk_i[s, p, 3] = trips."""
    if now < lk_f[s, p, 3]:
        return
    lk_f[s, p, 3] = now + hold_s
    lk_i[s, p, 3] += 1
    lk_f[s, p, 4] = -1.0


@njit(cache=True, error_model="numpy")
def run_kernel(n_ticks, glob, site_f, npeer, link_f, link_i, f_off, f_drop, f_delay, f_dup,
               in_flight, seeds, cmd, trace):
    """Run ``n_ticks`` control periods; fill ``trace``; return (rows, abort code, site,
    guard trips and re-synchronisations per site, transmits/drops/duplicates per stream)."""
    S = site_f.shape[0]
    P = link_f.shape[1]
    NS = f_off.shape[0] - 1
    dt = glob[G_DT]
    mass = glob[G_MASS]
    hx, hy, hz = glob[G_HX], glob[G_HY], glob[G_HZ]
    b0 = glob[G_BOX_B]
    wall_y, kw, bw = glob[G_WALL_Y], glob[G_WALL_K], glob[G_WALL_B]
    kfb, kff = glob[G_KFB], glob[G_KFF]
    push = glob[G_PUSH] != 0.0
    predictive = glob[G_PREDICTIVE] != 0.0
    planar = glob[G_PLANAR] != 0.0
    nc = int(glob[G_NC])
    run_speed2 = glob[G_RUN_SPEED] ** 2
    run_radius2 = glob[G_RUN_RADIUS] ** 2
    x00, x01, x02 = glob[G_X0], glob[G_Y0], glob[G_Z0]
    beyond = glob[G_WORKSPACE]
    stale_reset = int(glob[G_STALE_RESET])
    split_after = glob[G_SPLIT_AFTER]
    zh = 0.5 * dt * dt / mass            # zoh_step's h and g for the box
    zg = dt / mass

    # ---- site state
    box_p = np.empty((S, 3))
    box_v = np.zeros((S, 3))
    hip_p = np.empty((S, 3))
    hip_v = np.zeros((S, 3))
    hand_p = np.empty((S, 3))
    hand_v = np.zeros((S, 3))
    prev_force = np.zeros((S, 3))
    lf = np.zeros((S, 3))                # local_force
    uf = np.zeros((S, 3))                # user_force
    fex = np.zeros(3)
    damp = np.empty(3)
    contact = np.zeros(S, dtype=np.bool_)
    wall_contact = np.zeros(S, dtype=np.bool_)
    hip_wall = np.zeros(S, dtype=np.bool_)
    away_since = np.full(S, -1.0)        # SiteVE._away_since_s (< 0: None)
    imp_left = np.zeros(S, dtype=np.int64)
    imp_f = np.zeros((S, 3))
    seq_out = np.zeros((S, P), dtype=np.int64)
    for s in range(S):
        box_p[s, 0], box_p[s, 1], box_p[s, 2] = x00, x01, x02
        for a in range(3):
            hip_p[s, a] = cmd[0, s, a]
            hand_p[s, a] = cmd[0, s, a]
    # ---- link state (site s about its p-th peer); contact slot P is the local user's
    lk_f = np.zeros((S, P, 5))      # arrival, ramp, weight, hold until, engaged reference
    lk_i = np.zeros((S, P, 4), dtype=np.int64)   # held seq, stale run, -, guard trips
    lk_pkt = np.zeros((S, P, N_P))  # the held packet
    lk_val = np.zeros((S, P, 18))   # its hip, hipv, copy, copyv, forces (held/extrapolated)
    ct_i = np.zeros((S, P + 1, 2), dtype=np.int64)   # FaceContact: axis, has previous
    ct_f = np.zeros((S, P + 1, 4))                   # side, previous relative position
    hub_uf = np.zeros((S, P, 3))
    pk = np.zeros(N_P)
    # ---- the channel: packets in flight per stream (ring by seq), and the delivery
    # queue in the simulator heap's order (arrival tick, then push order)
    W = in_flight + 1
    ring = np.zeros((NS, W, N_P))
    C = 2 * in_flight
    q_tick = np.zeros((NS, C), dtype=np.int64)
    q_seq = np.zeros((NS, C), dtype=np.int64)
    q_head = np.zeros(NS, dtype=np.int64)
    q_len = np.zeros(NS, dtype=np.int64)
    sent = np.zeros(NS, dtype=np.int64)
    dropped = np.zeros(NS, dtype=np.int64)
    duplicated = np.zeros(NS, dtype=np.int64)
    # ---- re-synchronisation (recovery.py's Resync) per site
    rs_active = np.zeros(S, dtype=np.bool_)
    rs_start = np.zeros((S, 3))
    rs_t0 = np.zeros(S)
    rs_dur = np.zeros(S)
    rs_anchor = np.zeros((S, 3))
    rs_has_anchor = np.zeros(S, dtype=np.bool_)
    rs_count = np.zeros(S, dtype=np.int64)
    target = np.zeros(3)
    tvel = np.zeros(3)
    # ---- passivity backstop (passivity.py): port energies (in, out) of each site's hand,
    # of each link's copy and user coupler; (beta, dissipated) of each coupler
    passive = glob[G_PASSIVE] != 0.0
    pas_cap, pas_e0 = glob[G_PAS_CAP], glob[G_PAS_E0]
    hand_e = np.zeros((S, 2))
    copy_e = np.zeros((S * P, 2))
    user_e = np.zeros((S * P, 2))
    hand_pe = np.zeros((S * P, 2))     # the user coupler's other port: the received hand
    pas_c = np.zeros((S * P, 2))
    pas_u = np.zeros((S * P, 2))
    # ---- perceptual deadband (deadband.py): each sender's last sent packet per link
    deadband = glob[G_DEADBAND] != 0.0
    db_hold = glob[G_DB_HOLD] != 0.0
    db_max_extrap = glob[G_DB_MAXEXTRAP]
    db_has = np.zeros((S, P), dtype=np.bool_)
    db_t = np.zeros((S, P))
    db_last = np.zeros((S, P, 15))          # hip, hip vel, copy, copy vel, interaction force
    # ---- the linear force predictor's trend (force_predictor.ForceTrend) per site
    trend = glob[G_TREND] != 0.0
    NW = 2
    for s in range(S):
        NW = max(NW, int(site_f[s, SF_TREND_N]))
    tr_buf = np.zeros((S, NW, 3))           # the last samples of f, oldest at tr_head
    tr_head = np.zeros(S, dtype=np.int64)
    tr_len = np.zeros(S, dtype=np.int64)
    fdot = np.zeros(3)
    coupled = glob[G_COUPLED] != 0.0
    handpred = int(glob[G_HANDPRED])
    hk = np.zeros(N_P)                      # scratch: the copy predicted for the hand
    ks = np.zeros(3)
    bs = np.zeros(3)
    qs = np.zeros(3)
    for s in range(S):
        ct_i[s, P, 0] = -1
        for p in range(npeer[s]):
            j = link_i[s, p, LI_PEER]
            for c in range(N_P):                       # seed(): the agreed initial state
                lk_pkt[s, p, c] = seeds[j, c]
            for c in range(18):
                lk_val[s, p, c] = seeds[j, c]
            lk_f[s, p, 1] = 1.0
            lk_f[s, p, 2] = 1.0
            lk_f[s, p, 3] = -1.0
            lk_f[s, p, 4] = -1.0
            ct_i[s, p, 0] = -1
    rows = 0
    abort, abort_site = ABORT_NONE, -1

    for k in range(n_ticks):
        now = k * dt
        # 1. packets due at k (in the channel heap's order per link direction)
        for r in range(S):
            for q in range(npeer[r]):
                st = link_i[r, q, LI_IN_STREAM]
                while q_len[st] > 0 and q_tick[st, q_head[st]] <= k:
                    seq = q_seq[st, q_head[st]]
                    q_head[st] = (q_head[st] + 1) % C
                    q_len[st] -= 1
                    slot = seq % W
                    if _implausible(ring[st, slot], glob):
                        continue                        # SiteVE.receive: out of range
                    if seq <= lk_i[r, q, 0]:            # duplicate or stale ...
                        lk_i[r, q, 1] += 1
                        if not (lk_i[r, q, 1] >= stale_reset
                                and now - lk_f[r, q, 0] > link_f[r, q, LF_SILENT]):
                            continue                    # ... unless the sender restarted
                    lk_i[r, q, 1] = 0
                    lk_i[r, q, 0] = seq
                    lk_f[r, q, 0] = now
                    for c in range(N_P):
                        lk_pkt[r, q, c] = ring[st, slot, c]
                    for c in range(18):
                        lk_val[r, q, c] = ring[st, slot, c]
        # 2-4. every site steps
        for s in range(S):
            has_box = site_f[s, SF_HAS_BOX] != 0.0
            is_hub = site_f[s, SF_IS_HUB] != 0.0
            bp0, bp1, bp2 = box_p[s, 0], box_p[s, 1], box_p[s, 2]
            bv0, bv1, bv2 = box_v[s, 0], box_v[s, 1], box_v[s, 2]
            hp0, hp1, hp2 = hip_p[s, 0], hip_p[s, 1], hip_p[s, 2]
            hv0, hv1, hv2 = hip_v[s, 0], hip_v[s, 1], hip_v[s, 2]
            # refresh every link (PeerLink.refresh)
            for p in range(npeer[s]):
                per = link_f[s, p, LF_PERIOD_S]
                age = now - lk_f[s, p, 0]
                overdue = age - per
                if deadband:                    # the sender's rule: hold, or extrapolate
                    if not db_hold and age > 0.0:
                        extra = min(age, db_max_extrap)
                        for a in range(3):
                            lk_val[s, p, P_HIP + a] = lk_pkt[s, p, P_HIP + a] + lk_pkt[s, p, P_HIPV + a] * extra
                            lk_val[s, p, P_COPY + a] = lk_pkt[s, p, P_COPY + a] + lk_pkt[s, p, P_COPYV + a] * extra
                elif overdue > 0.5 * per:
                    extra = min(overdue, link_f[s, p, LF_MAX_EXTRAP])
                    for a in range(3):
                        lk_val[s, p, P_HIP + a] = lk_pkt[s, p, P_HIP + a] + lk_pkt[s, p, P_HIPV + a] * extra
                        lk_val[s, p, P_COPY + a] = lk_pkt[s, p, P_COPY + a] + lk_pkt[s, p, P_COPYV + a] * extra
                fade = link_f[s, p, LF_FADE]
                step = dt / fade if fade > 0 else 1.0
                ramp = lk_f[s, p, 1]
                held = now < lk_f[s, p, 3]
                if held or age > link_f[s, p, LF_SILENT]:
                    if ramp > 0.0:
                        gf = link_f[s, p, LF_GUARD_FADE]
                        down = dt / gf if held and gf > 0 else step
                        ramp = max(0.0, ramp - down)
                        lk_f[s, p, 1] = ramp
                        lk_f[s, p, 2] = _smoothstep(ramp)
                elif ramp < 1.0:
                    ramp = min(1.0, ramp + step)
                    lk_f[s, p, 1] = ramp
                    lk_f[s, p, 2] = _smoothstep(ramp)
            lf0, lf1, lf2 = 0.0, 0.0, 0.0
            nf0 = nf1 = nf2 = 0.0
            if has_box:
                # ---- _watch_recovery: left the workspace, or out of reach / split from
                # every live peer for SPLIT_AFTER_S (checked every 8 ticks)
                begin = outside = far = False
                if rs_active[s]:
                    pass
                elif not _in_box(bp0, bp1, bp2, glob, False):
                    begin = outside = True
                elif k % 8 == 0:
                    dx, dy, dz = bp0 - x00, bp1 - x01, bp2 - x02
                    far = dx * dx + dy * dy + dz * dz > run_radius2
                    split = False
                    if not far:
                        usable = 0
                        split = True
                        for p in range(npeer[s]):
                            if not (now - lk_f[s, p, 0] <= link_f[s, p, LF_SILENT]):
                                continue
                            c0 = lk_val[s, p, P_COPY]
                            c1 = lk_val[s, p, P_COPY + 1]
                            c2 = lk_val[s, p, P_COPY + 2]
                            if not _in_box(c0, c1, c2, glob, False):
                                continue
                            ex, ey, ez = c0 - x00, c1 - x01, c2 - x02
                            if not (ex * ex + ey * ey + ez * ez <= run_radius2):
                                continue
                            usable += 1
                            d2 = (c0 - bp0) ** 2 + (c1 - bp1) ** 2 + (c2 - bp2) ** 2
                            if d2 <= link_f[s, p, LF_ENGAGE] ** 2:
                                split = False
                        split = split and usable > 0
                    if not far and not split:
                        away_since[s] = -1.0
                    else:
                        if away_since[s] < 0.0:
                            away_since[s] = now
                        if not (now - away_since[s] < split_after):
                            begin = True
                if begin:                               # Resync.begin
                    away_since[s] = -1.0
                    for a in range(3):                  # clamp_into the workspace
                        c, lo, hi = box_p[s, a], glob[G_LO + a], glob[G_HI + a]
                        rs_start[s, a] = 0.5 * (lo + hi) if not math.isfinite(c) else min(hi, max(lo, c))
                    rs_has_anchor[s] = not (outside or far)     # split: our copy votes too
                    for a in range(3):
                        rs_anchor[s, a] = rs_start[s, a]
                    _recovery_target(s, now, rs_has_anchor[s], rs_anchor, npeer, lk_f, lk_val,
                                     link_f, glob, planar, target, tvel)
                    rs_active[s] = True
                    rs_t0[s] = now
                    d = (0.0 + (target[0] - rs_start[s, 0]) ** 2 + (target[1] - rs_start[s, 1]) ** 2
                         + (target[2] - rs_start[s, 2]) ** 2) ** 0.5
                    rs_dur[s] = max(glob[G_REC_MIN], glob[G_REC_FACTOR] * d / glob[G_REC_SPEED])
                    rs_count[s] += 1
                    for a in range(3):
                        box_p[s, a] = rs_start[s, a]
                        box_v[s, a] = 0.0
                    bp0, bp1, bp2 = box_p[s, 0], box_p[s, 1], box_p[s, 2]
                    bv0 = bv1 = bv2 = 0.0
                # ---- _box_forces: the local user
                if push:
                    onset, vc, lf0, lf1, lf2 = _face_force(
                        ct_i, ct_f, s, P, hp0 - bp0, hp1 - bp1, hp2 - bp2,
                        hv0 - bv0, hv1 - bv1, hv2 - bv2, hx, hy, hz,
                        site_f[s, SF_KII], site_f[s, SF_BII])
                    if onset and nc > 0 and vc > 0.0:      # OnsetImpulse.trigger along n
                        mag = site_f[s, SF_IMP_MASS] * vc / (dt * nc)
                        ax, side = ct_i[s, P, 0], ct_f[s, P, 0]
                        imp_f[s, 0] = (side if ax == 0 else 0.0) * mag
                        imp_f[s, 1] = (side if ax == 1 else 0.0) * mag
                        imp_f[s, 2] = (side if ax == 2 else 0.0) * mag
                        imp_left[s] = nc
                    contact[s] = ct_i[s, P, 0] >= 0
                else:
                    kii, bii = site_f[s, SF_KII], site_f[s, SF_BII]
                    lf0 = kii * (hp0 - bp0 - site_f[s, SF_OFF]) + bii * (hv0 - bv0)
                    lf1 = kii * (hp1 - bp1 - site_f[s, SF_OFF + 1]) + bii * (hv1 - bv1)
                    lf2 = kii * (hp2 - bp2 - site_f[s, SF_OFF + 2]) + bii * (hv2 - bv2)
                    contact[s] = True
                sf0 = sf1 = sf2 = 0.0
                if passive:                             # SitePassivity.observe_hand
                    _port_add(hand_e, s, -(lf0 * hv0 + lf1 * hv1 + lf2 * hv2), dt)
                # runaway guard
                dx, dy, dz = bp0 - x00, bp1 - x01, bp2 - x02
                speed2 = bv0 * bv0 + bv1 * bv1 + bv2 * bv2
                if speed2 > run_speed2 or dx * dx + dy * dy + dz * dz > run_radius2:
                    for p in range(npeer[s]):
                        if lk_f[s, p, 2] > 0.0:
                            _trip(lk_f, lk_i, s, p, now, link_f[s, p, LF_GUARD_HOLD])
                # the peers: remote user (feedback/feedforward) and copy coupler
                for p in range(npeer[s]):
                    w = lk_f[s, p, 2]
                    if w == 0.0:
                        continue
                    cp0 = lk_val[s, p, P_COPY]
                    cp1 = lk_val[s, p, P_COPY + 1]
                    cp2 = lk_val[s, p, P_COPY + 2]
                    dx, dy, dz = cp0 - bp0, cp1 - bp1, cp2 - bp2
                    disc = math.sqrt(dx * dx + dy * dy + dz * dz)
                    if lk_f[s, p, 4] < 0.0:                 # check_guard
                        if disc > link_f[s, p, LF_ENGAGE]:
                            _trip(lk_f, lk_i, s, p, now, link_f[s, p, LF_GUARD_HOLD])
                        else:
                            lk_f[s, p, 4] = disc
                    ref = lk_f[s, p, 4]
                    if ref >= 0.0 and disc > max(link_f[s, p, LF_GUARD_M], 2.0 * ref):
                        _trip(lk_f, lk_i, s, p, now, link_f[s, p, LF_GUARD_HOLD])
                    ku, bu = link_f[s, p, LF_KU], link_f[s, p, LF_BU]
                    rh0 = lk_val[s, p, P_HIP]
                    rh1 = lk_val[s, p, P_HIP + 1]
                    rh2 = lk_val[s, p, P_HIP + 2]
                    rv0 = lk_val[s, p, P_HIPV]
                    rv1 = lk_val[s, p, P_HIPV + 1]
                    rv2 = lk_val[s, p, P_HIPV + 2]
                    if push:
                        _, _, t0, t1, t2 = _face_force(
                            ct_i, ct_f, s, p, rh0 - bp0, rh1 - bp1, rh2 - bp2,
                            rv0 - bv0, rv1 - bv1, rv2 - bv2, hx, hy, hz, ku, bu)
                    else:
                        j = link_i[s, p, LI_PEER]
                        t0 = ku * (rh0 - bp0 - site_f[j, SF_OFF]) + bu * (rv0 - bv0)
                        t1 = ku * (rh1 - bp1 - site_f[j, SF_OFF + 1]) + bu * (rv1 - bv1)
                        t2 = ku * (rh2 - bp2 - site_f[j, SF_OFF + 2]) + bu * (rv2 - bv2)
                    if is_hub:
                        hub_uf[s, p, 0] = -t0
                        hub_uf[s, p, 1] = -t1
                        hub_uf[s, p, 2] = -t2
                    ko, bo = link_f[s, p, LF_KO], link_f[s, p, LF_BO]
                    if not passive:
                        sf0 += w * (kfb * t0 + kff * lk_val[s, p, P_IF] + ko * (cp0 - bp0)
                                    + bo * (lk_val[s, p, P_COPYV] - bv0))
                        sf1 += w * (kfb * t1 + kff * lk_val[s, p, P_IF + 1] + ko * (cp1 - bp1)
                                    + bo * (lk_val[s, p, P_COPYV + 1] - bv1))
                        sf2 += w * (kfb * t2 + kff * lk_val[s, p, P_IF + 2] + ko * (cp2 - bp2)
                                    + bo * (lk_val[s, p, P_COPYV + 2] - bv2))
                    else:                               # SitePassivity.couple
                        sp = s * P + p
                        u0 = w * (kfb * t0 + kff * lk_val[s, p, P_IF])
                        u1 = w * (kfb * t1 + kff * lk_val[s, p, P_IF + 1])
                        u2 = w * (kfb * t2 + kff * lk_val[s, p, P_IF + 2])
                        c0 = w * (ko * (cp0 - bp0) + bo * (lk_val[s, p, P_COPYV] - bv0))
                        c1 = w * (ko * (cp1 - bp1) + bo * (lk_val[s, p, P_COPYV + 1] - bv1))
                        c2 = w * (ko * (cp2 - bp2) + bo * (lk_val[s, p, P_COPYV + 2] - bv2))
                        en = P_EN
                        c0, c1, c2 = _passivity_correct(
                            copy_e, sp, c0, c1, c2, bv0, bv1, bv2,
                            lk_pkt[s, p, en] - lk_pkt[s, p, en + 1], dt, pas_cap, pas_e0, pas_c, sp)
                        ph = (u0 * lk_val[s, p, P_HIPV] + u1 * lk_val[s, p, P_HIPV + 1]
                              + u2 * lk_val[s, p, P_HIPV + 2])
                        u0, u1, u2 = _passivity_correct(
                            user_e, sp, u0, u1, u2, bv0, bv1, bv2,
                            hand_pe[sp, 0] - hand_pe[sp, 1], dt, pas_cap, pas_e0, pas_u, sp)
                        _port_add(hand_pe, sp, -ph, dt)
                        sf0 += u0 + c0
                        sf1 += u1 + c1
                        sf2 += u2 + c2
                # wall
                depth = wall_y - (bp1 - hy)
                fw = _wall_force(depth, bv1, kw, bw)
                wall_contact[s] = fw > 0.0
                fex[0] = lf0 + sf0
                fex[1] = lf1 + sf1
                fex[2] = lf2 + sf2
                by = b0
                if wall_contact[s]:
                    fex[1] += kw * depth
                    by = b0 + bw
                bx = bz = b0
                if passive:            # the variable dampers are damping in eq 5.5's model
                    beta = 0.0
                    for p in range(npeer[s]):
                        beta += pas_c[s * P + p, 0]
                    beta_u = 0.0
                    for p in range(npeer[s]):
                        beta_u += pas_u[s * P + p, 0]
                    beta = beta + beta_u
                    bx, by, bz = bx + beta, by + beta, bz + beta
                    fex[0] += beta * bv0
                    fex[1] += beta * bv1
                    fex[2] += beta * bv2
                damp[0], damp[1], damp[2] = bx, by, bz
                nf0 = fex[0] - bx * bv0
                nf1 = fex[1] - by * bv1
                nf2 = fex[2] - bz * bv2
                if planar:
                    nf2 = 0.0
                    fex[2] = 0.0
                if trend:                               # ForceTrend.push(f)
                    nw = int(site_f[s, SF_TREND_N])
                    if tr_len[s] < nw:
                        slot = (tr_head[s] + tr_len[s]) % nw
                        tr_len[s] += 1
                    else:
                        slot = tr_head[s]
                        tr_head[s] = (tr_head[s] + 1) % nw
                    for a in range(3):
                        tr_buf[s, slot, a] = fex[a]
            else:
                # ---- _client_view (centralized client): the hub's box and force
                w = lk_f[s, 0, 2]
                for a in range(3):
                    box_p[s, a] = lk_val[s, 0, P_COPY + a]
                    box_v[s, a] = lk_val[s, 0, P_COPYV + a]
                lf0 = -lk_val[s, 0, P_UF] * w
                lf1 = -lk_val[s, 0, P_UF + 1] * w
                lf2 = -lk_val[s, 0, P_UF + 2] * w
                contact[s] = lk_pkt[s, 0, P_CONTACT] != 0.0
            lf[s, 0], lf[s, 1], lf[s, 2] = lf0, lf1, lf2
            # ---- packets due at k (make_packet); none while re-synchronising
            for p in range(npeer[s]):
                if k % link_i[s, p, LI_PERIOD_TICKS] or (has_box and rs_active[s]):
                    continue
                pk[P_HIP], pk[P_HIP + 1], pk[P_HIP + 2] = hp0, hp1, hp2
                pk[P_HIPV], pk[P_HIPV + 1], pk[P_HIPV + 2] = hv0, hv1, hv2
                pk[P_IF], pk[P_IF + 1], pk[P_IF + 2] = lf0, lf1, lf2
                for a in range(3):
                    pk[P_UF + a] = hub_uf[s, p, a] if is_hub else 0.0
                if predictive and has_box:
                    if coupled:                         # SiteVE._coupler_springs
                        for a in range(3):
                            ks[a] = bs[a] = qs[a] = 0.0
                        lax = ct_i[s, P, 0]
                        if not push or lax >= 0:
                            kl, bl = site_f[s, SF_KII], site_f[s, SF_BII]
                            for a in range(3):
                                if push and a != lax:
                                    continue
                                ks[a] += kl
                                bs[a] += bl
                                qs[a] += kl * hip_v[s, a]
                        for q in range(npeer[s]):
                            wq = lk_f[s, q, 2]
                            if wq == 0.0:
                                continue
                            kc, bcq = wq * link_f[s, q, LF_KO], wq * link_f[s, q, LF_BO]
                            for a in range(3):
                                ks[a] += kc
                                bs[a] += bcq
                                qs[a] += kc * lk_val[s, q, P_COPYV + a]
                            rax = ct_i[s, q, 0]
                            if not push or rax >= 0:
                                ku_ = wq * kfb * link_f[s, q, LF_KU]
                                bu_ = wq * kfb * link_f[s, q, LF_BU]
                                for a in range(3):
                                    if push and a != rax:
                                        continue
                                    ks[a] += ku_
                                    bs[a] += bu_
                                    qs[a] += ku_ * lk_val[s, q, P_HIPV + a]
                        _predict_coupled(box_p[s], box_v[s], fex, ks, bs, qs, mass, damp,
                                         link_f[s, p, LF_HORIZON_S], pk)
                    elif trend:                         # ForceTrend.slope, then the ramp
                        nw = int(site_f[s, SF_TREND_N])
                        fdot[0] = fdot[1] = fdot[2] = 0.0
                        if tr_len[s] >= nw:
                            tbar = 0.5 * (nw - 1)
                            for kk in range(nw):
                                wt = (kk - tbar) * dt
                                slot = (tr_head[s] + kk) % nw
                                for a in range(3):
                                    fdot[a] += wt * tr_buf[s, slot, a]
                            sxx = site_f[s, SF_TREND_SXX]
                            if math.isfinite(sxx) and sxx > 0:
                                for a in range(3):
                                    fdot[a] = fdot[a] / sxx
                        _predict_ramp(box_p[s], box_v[s], fex, fdot, mass, damp,
                                      link_f[s, p, LF_HORIZON_S], pk)
                    else:
                        _predict(box_p[s], box_v[s], fex, mass, damp, link_f[s, p, LF_HORIZON_S], pk)
                else:
                    for a in range(3):
                        pk[P_COPY + a] = box_p[s, a]
                        pk[P_COPYV + a] = box_v[s, a]
                if handpred != 0 and has_box:           # SiteVE._predicted_hand
                    tau = link_f[s, p, LF_HORIZON_S]
                    if handpred == 1:
                        pk[P_HIP], pk[P_HIP + 1], pk[P_HIP + 2] = hp0 + hv0 * tau, hp1 + hv1 * tau, hp2 + hv2 * tau
                    else:
                        _predict(box_p[s], box_v[s], fex, mass, damp, tau, hk)
                        for a in range(3):
                            pk[P_HIP + a] = hip_p[s, a] + hk[P_COPY + a] - box_p[s, a]
                            pk[P_HIPV + a] = hip_v[s, a] + hk[P_COPYV + a] - box_v[s, a]
                pk[P_CONTACT] = 1.0 if contact[s] else 0.0
                if passive:                             # SitePassivity.report(dest)
                    sp = s * P + p
                    pk[P_EN], pk[P_EN + 1] = copy_e[sp, 0], copy_e[sp, 1]
                    pk[P_EN + 2], pk[P_EN + 3] = hand_e[s, 0], hand_e[s, 1]
                else:
                    pk[P_EN] = pk[P_EN + 1] = pk[P_EN + 2] = pk[P_EN + 3] = 0.0
                if deadband:                            # DeadbandSender.should_send
                    send = (not db_has[s, p]
                            or now - db_t[s, p] >= glob[G_DB_MAXINT] - 1e-9)
                    if not send:
                        age = now - db_t[s, p]
                        L = db_last[s, p]
                        wdb = link_f[s, p, LF_DB:LF_DB + 5]
                        err = (wdb[0] * _db_dist(L, 6, age, True, pk, P_COPY, db_hold, db_max_extrap)
                               + wdb[1] * _db_dist(L, 9, age, False, pk, P_COPYV, db_hold, db_max_extrap)
                               + wdb[2] * _db_dist(L, 0, age, True, pk, P_HIP, db_hold, db_max_extrap)
                               + wdb[3] * _db_dist(L, 3, age, False, pk, P_HIPV, db_hold, db_max_extrap)
                               + wdb[4] * _db_dist(L, 12, age, False, pk, P_IF, db_hold, db_max_extrap))
                        felt = math.sqrt(uf[s, 0] * uf[s, 0] + uf[s, 1] * uf[s, 1] + uf[s, 2] * uf[s, 2])
                        speed = math.sqrt(0.0 + pk[P_COPYV] * pk[P_COPYV] + pk[P_COPYV + 1] * pk[P_COPYV + 1]
                                          + pk[P_COPYV + 2] * pk[P_COPYV + 2])
                        kdb = glob[G_DB_FRACTION] * ((1.0 + glob[G_DB_VGAIN] * speed)
                                                     if glob[G_DB_ADAPTIVE] != 0.0 else 1.0)
                        send = err > kdb * max(felt, glob[G_DB_FLOOR])
                    if not send:
                        continue                        # suppressed: no seq, no transmit
                    db_has[s, p] = True
                    db_t[s, p] = now
                    for c in range(15):
                        db_last[s, p, c] = pk[c]
                seq_out[s, p] += 1
                st = link_i[s, p, LI_OUT_STREAM]
                slot = seq_out[s, p] % W
                for c in range(N_P):
                    ring[st, slot, c] = pk[c]
                m = sent[st]                            # Channel.transmit
                sent[st] += 1
                if m >= f_off[st + 1] - f_off[st]:
                    continue                            # past the drawn fates (cannot happen)
                fate = f_off[st] + m
                if f_drop[fate]:
                    dropped[st] += 1
                    continue
                arrival = k + f_delay[fate]
                _enqueue(q_tick, q_seq, q_head, q_len, st, C, arrival, seq_out[s, p])
                if f_dup[fate]:
                    duplicated[st] += 1
                    _enqueue(q_tick, q_seq, q_head, q_len, st, C, arrival + 1, seq_out[s, p])
            if has_box and rs_active[s]:
                # ---- _resync_step: along the minimum-jerk path to the moving consensus
                _recovery_target(s, now, rs_has_anchor[s], rs_anchor, npeer, lk_f, lk_val,
                                 link_f, glob, planar, target, tvel)
                u = (now + dt - rs_t0[s]) / rs_dur[s]
                if u >= 1.0:
                    for a in range(3):
                        box_p[s, a] = target[a]
                        box_v[s, a] = tvel[a]
                    rs_active[s] = False
                else:
                    u = max(0.0, u)
                    sj, dsj = 0.0, 0.0                  # min_jerk(u)
                    if u >= 1.0:
                        sj = 1.0
                    elif u > 0.0:
                        t2 = u * u
                        sj = t2 * u * (10.0 - 15.0 * u + 6.0 * t2)
                        dsj = 30.0 * t2 * (1.0 - 2.0 * u + t2)
                    ds = dsj / rs_dur[s]
                    for a in range(3):
                        x0a = rs_start[s, a]
                        box_p[s, a] = x0a + sj * (target[a] - x0a)
                        box_v[s, a] = ds * (target[a] - x0a) + sj * tvel[a]
                if planar:
                    box_v[s, 2] = 0.0
            elif has_box:
                # ---- _integrate_box (zoh_step)
                box_p[s, 0] = bp0 + (dt * bv0 + zh * nf0)
                box_p[s, 1] = bp1 + (dt * bv1 + zh * nf1)
                box_p[s, 2] = bp2 + (dt * bv2 + zh * nf2)
                box_v[s, 0] = bv0 + zg * nf0
                box_v[s, 1] = bv1 + zg * nf1
                box_v[s, 2] = bv2 + zg * nf2
                if planar:
                    box_v[s, 2] = 0.0
            # ---- _render
            i0 = i1 = i2 = 0.0
            if imp_left[s] > 0:
                imp_left[s] -= 1
                i0, i1, i2 = imp_f[s, 0], imp_f[s, 1], imp_f[s, 2]
            u0 = i0 - lf0
            u1 = i1 - lf1
            u2 = i2 - lf2
            if has_box:
                depth = wall_y - hp1
                fw = _wall_force(depth, hv1, kw, bw)
                touching = depth > 0.0
                if touching and not hip_wall[s]:
                    vc = max(0.0, -hv1)
                    if nc > 0 and vc > 0.0:
                        mag = site_f[s, SF_IMP_MASS] * vc / (dt * nc)
                        imp_f[s, 0] = 0.0 * mag
                        imp_f[s, 1] = 1.0 * mag
                        imp_f[s, 2] = 0.0 * mag
                        imp_left[s] = nc
                hip_wall[s] = touching
                u1 += fw
            mag = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            fmax = site_f[s, SF_FMAX]
            if mag > fmax:
                sc = fmax / mag
                u0 *= sc
                u1 *= sc
                u2 *= sc
            uf[s, 0], uf[s, 1], uf[s, 2] = u0, u1, u2
        # the hands: one period under the previous tick's command and device force
        for s in range(S):
            mh, ka, ba = site_f[s, SF_HAND_MASS], site_f[s, SF_ARM_K], site_f[s, SF_ARM_B]
            hh = 0.5 * dt * dt / mh
            hg = dt / mh
            for a in range(3):
                x, v = hand_p[s, a], hand_v[s, a]
                f = ka * (cmd[k, s, a] - x) + ba * (cmd[k, s, 3 + a] - v) \
                    + cmd[k, s, 6 + a] + prev_force[s, a]
                x = x + (dt * v + hh * f)
                v = v + hg * f
                hand_p[s, a] = x
                hand_v[s, a] = v
                prev_force[s, a] = uf[s, a]
                hip_p[s, a] = x
                hip_v[s, a] = v
        # the trace row (trace.py) at tick k + 1
        if rows < trace.shape[0]:
            row = trace[rows]
            row[0] = (k + 1) * dt
            for s in range(S):
                c = 1 + T_PER_SITE * s
                for a in range(3):
                    row[c + a] = box_p[s, a]
                    row[c + 3 + a] = hip_p[s, a]
                    row[c + 6 + a] = uf[s, a]
                row[c + 9] = 1.0 if contact[s] else 0.0
                row[c + 10] = 1.0 if wall_contact[s] else 0.0
            rows += 1
        if k % 100 == 0:                       # Simulator.diverged
            for s in range(S):
                bad = False
                for a in range(3):
                    if not (math.isfinite(box_p[s, a]) and math.isfinite(box_v[s, a])
                            and math.isfinite(hand_p[s, a]) and math.isfinite(hand_v[s, a])):
                        bad = True
                if bad:
                    abort, abort_site = ABORT_NONFINITE, s
                    break
                for a in range(3):
                    if abs(box_p[s, a]) > beyond:
                        bad = True
                if bad:
                    abort, abort_site = ABORT_BEYOND, s
                    break
            if abort != ABORT_NONE:
                break
    trips = np.zeros(S, dtype=np.int64)
    for s in range(S):
        for p in range(npeer[s]):
            trips[s] += lk_i[s, p, 3]
    return rows, abort, abort_site, trips, rs_count, sent, dropped, duplicated, pas_c, pas_u
