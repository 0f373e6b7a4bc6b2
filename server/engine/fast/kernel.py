"""The fast engine's kernel: every site, link and hand of one run in one compiled loop.

A line-by-line port of one :class:`~cohaptic.engine.simulator.Simulator` tick (site.py's
steps 1–4, peer.py's receiver and sync guard, contact.py's couplers, predictor.py's
eq 5.5, the hands' ZOH of eq A.5), on flat float arrays, compiled by numba (no compiler
step: numba ships LLVM in its wheel). Every floating-point expression keeps the
reference's order of operations, so the two engines agree to the last bit in practice
and to 1e-9 by test. The channel is not here: packet fates do not depend on the state,
so :mod:`.layout` draws them beforehand with the reference's own channel objects.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Site parameters (rows of ``site_f``).
SF_HAS_BOX, SF_IS_HUB, SF_KII, SF_BII, SF_HAND_MASS, SF_ARM_K, SF_ARM_B, SF_FMAX, SF_IMP_MASS = range(9)
SF_OFF = 9                    # 3: grasp offset of this site's user
N_SF = 12
# Link parameters, at site s about its p-th peer (``link_f``, ``link_i``).
LF_PERIOD_S, LF_HORIZON_S, LF_KU, LF_BU, LF_KO, LF_BO, LF_MAX_EXTRAP, LF_SILENT, LF_FADE, \
    LF_GUARD_M, LF_GUARD_HOLD, LF_GUARD_FADE, LF_ENGAGE = range(13)
N_LF = 13
LI_PEER, LI_PERIOD_TICKS, LI_OUT_STREAM, LI_IN_STREAM = range(4)
N_LI = 4
# Global parameters (``glob``).
G_DT, G_MASS, G_HX, G_HY, G_HZ, G_BOX_B, G_WALL_Y, G_WALL_K, G_WALL_B, G_KFB, G_KFF, \
    G_PUSH, G_PREDICTIVE, G_PLANAR, G_NC, G_RUN_SPEED, G_RUN_RADIUS, G_X0, G_Y0, G_Z0, \
    G_WORKSPACE, G_VMAX, G_FMAX, G_STALE_RESET, G_SPLIT_AFTER = range(25)
G_LO, G_HI = 25, 28           # 3 each: the plausible workspace (limits.py)
N_G = 31
# A packet as stored in flight and as held by a receiver.
P_HIP, P_HIPV, P_COPY, P_COPYV, P_IF, P_UF, P_CONTACT = 0, 3, 6, 9, 12, 15, 18
N_P = 19
# Trace columns per site (trace.py's order).
T_PER_SITE = 11

ABORT_NONE, ABORT_NONFINITE, ABORT_BEYOND, ABORT_RECOVERY = 0, 1, 2, 3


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
def _face_update(st_i, st_f, rel0, rel1, rel2, hx, hy, hz):
    """FaceContact.update: st_i = [axis, has_prev], st_f = [side, prev0, prev1, prev2]."""
    has_prev = st_i[1]
    p0, p1, p2 = st_f[1], st_f[2], st_f[3]
    st_f[1], st_f[2], st_f[3] = rel0, rel1, rel2
    st_i[1] = 1
    if not (-hx < rel0 < hx and -hy < rel1 < hy and -hz < rel2 < hz):
        st_i[0] = -1
        return False
    if st_i[0] >= 0:
        return False
    if has_prev == 1:
        r0, r1, r2 = p0, p1, p2
    else:
        r0, r1, r2 = rel0, rel1, rel2
    best, best_score = 0, -1.0
    score = abs(r0) / hx
    if score > best_score:
        best, best_score = 0, score
    score = abs(r1) / hy
    if score > best_score:
        best, best_score = 1, score
    score = abs(r2) / hz
    if score > best_score:
        best, best_score = 2, score
    st_i[0] = best
    rb = r0 if best == 0 else (r1 if best == 1 else r2)
    st_f[0] = 1.0 if rb >= 0.0 else -1.0
    return True


@njit(cache=True, error_model="numpy")
def _box_face_force(st_i, st_f, hip, hipv, bp, bv, half, k, b, out):
    """box_face_force: push-mode coupler into ``out``; returns (onset, v_c)."""
    rel0, rel1, rel2 = hip[0] - bp[0], hip[1] - bp[1], hip[2] - bp[2]
    onset = _face_update(st_i, st_f, rel0, rel1, rel2, half[0], half[1], half[2])
    out[0] = 0.0
    out[1] = 0.0
    out[2] = 0.0
    a = st_i[0]
    if a < 0:
        return False, 0.0
    side = st_f[0]
    rel_a = rel0 if a == 0 else (rel1 if a == 1 else rel2)
    depth = half[a] - side * rel_a
    v_out = side * (hipv[a] - bv[a])
    mag = k * depth - b * v_out
    if mag > 0.0:
        out[a] = -side * mag
    return onset, (-v_out if v_out < 0.0 else 0.0)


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
def _trip(lk_f, lk_i, now, hold_s):
    """PeerLink.trip: lk_f[3] = hold until, lk_f[4] = engaged reference (< 0: none),
    lk_i[3] = trips."""
    if now < lk_f[3]:
        return
    lk_f[3] = now + hold_s
    lk_i[3] += 1
    lk_f[4] = -1.0


@njit(cache=True, error_model="numpy")
def run_kernel(n_ticks, glob, site_f, npeer, link_f, link_i, ev_off, ev_tick, ev_seq, ring,
               seeds, cmd, trace):
    """Run ``n_ticks`` control periods; fill ``trace``; return (rows, abort code, site,
    guard trips per site, packets sent per stream)."""
    S = site_f.shape[0]
    P = link_f.shape[1]
    NS = ev_off.shape[0] - 1
    dt = glob[G_DT]
    mass = glob[G_MASS]
    half = np.array([glob[G_HX], glob[G_HY], glob[G_HZ]])
    b0 = glob[G_BOX_B]
    wall_y, kw, bw = glob[G_WALL_Y], glob[G_WALL_K], glob[G_WALL_B]
    kfb, kff = glob[G_KFB], glob[G_KFF]
    push = glob[G_PUSH] != 0.0
    predictive = glob[G_PREDICTIVE] != 0.0
    planar = glob[G_PLANAR] != 0.0
    nc = int(glob[G_NC])
    run_speed2 = glob[G_RUN_SPEED] ** 2
    run_radius2 = glob[G_RUN_RADIUS] ** 2
    x0 = np.array([glob[G_X0], glob[G_Y0], glob[G_Z0]])
    beyond = glob[G_WORKSPACE]
    stale_reset = int(glob[G_STALE_RESET])
    split_after = glob[G_SPLIT_AFTER]
    away_since = np.full(S, -1.0)        # SiteVE._away_since_s (< 0: None)
    zh = 0.5 * dt * dt / mass            # zoh_step's h and g for the box
    zg = dt / mass

    # ---- site state
    box_p = np.empty((S, 3))
    box_v = np.zeros((S, 3))
    hip_p = np.empty((S, 3))
    hip_v = np.zeros((S, 3))
    hand_p = np.empty((S, 3))
    hand_v = np.zeros((S, 3))
    hand_f = np.zeros(3)
    prev_force = np.zeros((S, 3))
    lf = np.zeros((S, 3))                # local_force
    uf = np.zeros((S, 3))                # user_force
    fex = np.zeros(3)
    damp = np.empty(3)
    sf = np.zeros(3)
    tmp = np.zeros(3)
    contact = np.zeros(S, dtype=np.bool_)
    wall_contact = np.zeros(S, dtype=np.bool_)
    hip_wall = np.zeros(S, dtype=np.bool_)
    lc_i = np.zeros((S, 2), dtype=np.int64)      # local FaceContact
    lc_f = np.zeros((S, 4))
    lc_i[:, 0] = -1
    imp_left = np.zeros(S, dtype=np.int64)
    imp_f = np.zeros((S, 3))
    seq_out = np.zeros((S, P), dtype=np.int64)
    for s in range(S):
        for a in range(3):
            box_p[s, a] = x0[a]
            hip_p[s, a] = cmd[0, s, a]
            hand_p[s, a] = cmd[0, s, a]
    # ---- link state (site s about its p-th peer)
    lk_f = np.zeros((S, P, 5))      # arrival, ramp, weight, hold until, engaged reference
    lk_i = np.zeros((S, P, 4), dtype=np.int64)   # held seq, stale run, -, guard trips
    lk_pkt = np.zeros((S, P, N_P))  # the held packet
    lk_val = np.zeros((S, P, 18))   # hip, hipv, copy, copyv, interaction force, user force (held/extrapolated)
    rc_i = np.zeros((S, P, 2), dtype=np.int64)   # remote users' FaceContact
    rc_f = np.zeros((S, P, 4))
    hub_uf = np.zeros((S, P, 3))
    pk = np.zeros(N_P)
    ev_ptr = ev_off[:-1].copy()
    sent = np.zeros(NS, dtype=np.int64)
    W = ring.shape[1]
    for s in range(S):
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
            rc_i[s, p, 0] = -1
    ncol = 1 + T_PER_SITE * S
    rows = 0
    abort, abort_site = ABORT_NONE, -1

    for k in range(n_ticks):
        now = k * dt
        # 1. packets due at k (in the channel heap's order per link direction)
        for r in range(S):
            for q in range(npeer[r]):
                st = link_i[r, q, LI_IN_STREAM]
                e = ev_ptr[st]
                end = ev_off[st + 1]
                while e < end and ev_tick[e] <= k:
                    seq = ev_seq[e]
                    e += 1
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
                ev_ptr[st] = e
        # 2-4. every site steps
        for s in range(S):
            has_box = site_f[s, SF_HAS_BOX] != 0.0
            is_hub = site_f[s, SF_IS_HUB] != 0.0
            bp, bv, hp, hv = box_p[s], box_v[s], hip_p[s], hip_v[s]
            lfs, ufs = lf[s], uf[s]
            # refresh every link (PeerLink.refresh)
            for p in range(npeer[s]):
                per = link_f[s, p, LF_PERIOD_S]
                L = lk_f[s, p]
                age = now - L[0]
                overdue = age - per
                if overdue > 0.5 * per:
                    extra = min(overdue, link_f[s, p, LF_MAX_EXTRAP])
                    for a in range(3):
                        lk_val[s, p, P_HIP + a] = lk_pkt[s, p, P_HIP + a] + lk_pkt[s, p, P_HIPV + a] * extra
                        lk_val[s, p, P_COPY + a] = lk_pkt[s, p, P_COPY + a] + lk_pkt[s, p, P_COPYV + a] * extra
                fade = link_f[s, p, LF_FADE]
                step = dt / fade if fade > 0 else 1.0
                ramp = L[1]
                held = now < L[3]
                if held or age > link_f[s, p, LF_SILENT]:
                    if ramp > 0.0:
                        gf = link_f[s, p, LF_GUARD_FADE]
                        down = dt / gf if held and gf > 0 else step
                        L[1] = max(0.0, ramp - down)
                        L[2] = _smoothstep(L[1])
                elif ramp < 1.0:
                    L[1] = min(1.0, ramp + step)
                    L[2] = _smoothstep(L[1])
            if has_box:
                # ---- _watch_recovery: the kernel does not re-synchronise; it stops so
                # that the run goes to the reference engine (fast/run.py)
                begin = False
                if not _in_box(bp[0], bp[1], bp[2], glob, False):
                    begin = True
                elif k % 8 == 0:
                    dx, dy, dz = bp[0] - x0[0], bp[1] - x0[1], bp[2] - x0[2]
                    far = dx * dx + dy * dy + dz * dz > run_radius2
                    split = False
                    if not far:
                        usable = 0
                        split = True
                        for p in range(npeer[s]):
                            V = lk_val[s, p]
                            if not (now - lk_f[s, p, 0] <= link_f[s, p, LF_SILENT]):
                                continue
                            c0, c1, c2 = V[P_COPY], V[P_COPY + 1], V[P_COPY + 2]
                            if not _in_box(c0, c1, c2, glob, False):
                                continue
                            ex, ey, ez = c0 - x0[0], c1 - x0[1], c2 - x0[2]
                            if not (ex * ex + ey * ey + ez * ez <= run_radius2):
                                continue
                            usable += 1
                            d2 = (c0 - bp[0]) ** 2 + (c1 - bp[1]) ** 2 + (c2 - bp[2]) ** 2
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
                if begin:
                    abort, abort_site = ABORT_RECOVERY, s
                    break
                # ---- _box_forces
                if push:
                    onset, vc = _box_face_force(lc_i[s], lc_f[s], hp, hv, bp, bv, half,
                                                site_f[s, SF_KII], site_f[s, SF_BII], lfs)
                    if onset and nc > 0 and vc > 0.0:      # OnsetImpulse.trigger along n
                        mag = site_f[s, SF_IMP_MASS] * vc / (dt * nc)
                        for a in range(3):
                            na = lc_f[s, 0] if a == lc_i[s, 0] else 0.0
                            imp_f[s, a] = na * mag
                        imp_left[s] = nc
                    contact[s] = lc_i[s, 0] >= 0
                else:
                    kii, bii = site_f[s, SF_KII], site_f[s, SF_BII]
                    for a in range(3):
                        lfs[a] = kii * (hp[a] - bp[a] - site_f[s, SF_OFF + a]) + bii * (hv[a] - bv[a])
                    contact[s] = True
                sf[0] = sf[1] = sf[2] = 0.0
                # runaway guard
                dx, dy, dz = bp[0] - x0[0], bp[1] - x0[1], bp[2] - x0[2]
                speed2 = bv[0] * bv[0] + bv[1] * bv[1] + bv[2] * bv[2]
                if speed2 > run_speed2 or dx * dx + dy * dy + dz * dz > run_radius2:
                    for p in range(npeer[s]):
                        if lk_f[s, p, 2] > 0.0:
                            _trip(lk_f[s, p], lk_i[s, p], now, link_f[s, p, LF_GUARD_HOLD])
                for p in range(npeer[s]):
                    L = lk_f[s, p]
                    w = L[2]
                    if w == 0.0:
                        continue
                    V = lk_val[s, p]
                    dx = V[P_COPY] - bp[0]
                    dy = V[P_COPY + 1] - bp[1]
                    dz = V[P_COPY + 2] - bp[2]
                    disc = math.sqrt(dx * dx + dy * dy + dz * dz)
                    # check_guard
                    if L[4] < 0.0:
                        if disc > link_f[s, p, LF_ENGAGE]:
                            _trip(L, lk_i[s, p], now, link_f[s, p, LF_GUARD_HOLD])
                        else:
                            L[4] = disc
                    if L[4] >= 0.0 and disc > max(link_f[s, p, LF_GUARD_M], 2.0 * L[4]):
                        _trip(L, lk_i[s, p], now, link_f[s, p, LF_GUARD_HOLD])
                    ku, bu = link_f[s, p, LF_KU], link_f[s, p, LF_BU]
                    j = link_i[s, p, LI_PEER]
                    if push:
                        _box_face_force(rc_i[s, p], rc_f[s, p], V[P_HIP:P_HIP + 3],
                                        V[P_HIPV:P_HIPV + 3], bp, bv, half, ku, bu, tmp)
                    else:
                        for a in range(3):
                            tmp[a] = ku * (V[P_HIP + a] - bp[a] - site_f[j, SF_OFF + a]) \
                                + bu * (V[P_HIPV + a] - bv[a])
                    if is_hub:
                        for a in range(3):
                            hub_uf[s, p, a] = -tmp[a]
                    ko, bo = link_f[s, p, LF_KO], link_f[s, p, LF_BO]
                    for a in range(3):
                        f = w * (kfb * tmp[a] + kff * V[P_IF + a] + ko * (V[P_COPY + a] - bp[a])
                                 + bo * (V[P_COPYV + a] - bv[a]))
                        sf[a] += f
                # wall
                depth = wall_y - (bp[1] - half[1])
                fw = _wall_force(depth, bv[1], kw, bw)
                wall_contact[s] = fw > 0.0
                fex[0] = lfs[0] + sf[0]
                fex[1] = lfs[1] + sf[1]
                fex[2] = lfs[2] + sf[2]
                by = b0
                if wall_contact[s]:
                    fex[1] += kw * depth
                    by = b0 + bw
                damp[0], damp[1], damp[2] = b0, by, b0
                nf0 = fex[0] - b0 * bv[0]
                nf1 = fex[1] - by * bv[1]
                nf2 = fex[2] - b0 * bv[2]
                if planar:
                    nf2 = 0.0
                    fex[2] = 0.0
            else:
                # ---- _client_view (centralized client): the hub's box and force
                V = lk_val[s, 0]
                w = lk_f[s, 0, 2]
                for a in range(3):
                    bp[a] = V[P_COPY + a]
                    bv[a] = V[P_COPYV + a]
                    lfs[a] = -V[P_UF + a] * w
                contact[s] = lk_pkt[s, 0, P_CONTACT] != 0.0
            # ---- packets due at k (make_packet)
            for p in range(npeer[s]):
                if k % link_i[s, p, LI_PERIOD_TICKS]:
                    continue
                for a in range(3):
                    pk[P_HIP + a] = hp[a]
                    pk[P_HIPV + a] = hv[a]
                    pk[P_IF + a] = lfs[a]
                    pk[P_UF + a] = hub_uf[s, p, a] if is_hub else 0.0
                if predictive and has_box:
                    _predict(bp, bv, fex, mass, damp, link_f[s, p, LF_HORIZON_S], pk)
                else:
                    for a in range(3):
                        pk[P_COPY + a] = bp[a]
                        pk[P_COPYV + a] = bv[a]
                pk[P_CONTACT] = 1.0 if contact[s] else 0.0
                seq_out[s, p] += 1
                st = link_i[s, p, LI_OUT_STREAM]
                slot = seq_out[s, p] % W
                for c in range(N_P):
                    ring[st, slot, c] = pk[c]
                sent[st] += 1
            if has_box:
                # ---- _integrate_box (zoh_step)
                bp[0] += dt * bv[0] + zh * nf0
                bp[1] += dt * bv[1] + zh * nf1
                bp[2] += dt * bv[2] + zh * nf2
                bv[0] += zg * nf0
                bv[1] += zg * nf1
                bv[2] += zg * nf2
                if planar:
                    bv[2] = 0.0
            # ---- _render
            i0 = i1 = i2 = 0.0
            if imp_left[s] > 0:
                imp_left[s] -= 1
                i0, i1, i2 = imp_f[s, 0], imp_f[s, 1], imp_f[s, 2]
            ufs[0] = i0 - lfs[0]
            ufs[1] = i1 - lfs[1]
            ufs[2] = i2 - lfs[2]
            if has_box:
                depth = wall_y - hp[1]
                fw = _wall_force(depth, hv[1], kw, bw)
                touching = depth > 0.0
                if touching and not hip_wall[s]:
                    vc = max(0.0, -hv[1])
                    if nc > 0 and vc > 0.0:
                        mag = site_f[s, SF_IMP_MASS] * vc / (dt * nc)
                        imp_f[s, 0] = 0.0 * mag
                        imp_f[s, 1] = 1.0 * mag
                        imp_f[s, 2] = 0.0 * mag
                        imp_left[s] = nc
                hip_wall[s] = touching
                ufs[1] += fw
            mag = math.sqrt(ufs[0] * ufs[0] + ufs[1] * ufs[1] + ufs[2] * ufs[2])
            fmax = site_f[s, SF_FMAX]
            if mag > fmax:
                sc = fmax / mag
                ufs[0] *= sc
                ufs[1] *= sc
                ufs[2] *= sc
        if abort == ABORT_RECOVERY:
            break
        # the hands: one period under the previous tick's command and device force
        for s in range(S):
            mh, ka, ba = site_f[s, SF_HAND_MASS], site_f[s, SF_ARM_K], site_f[s, SF_ARM_B]
            x, v = hand_p[s], hand_v[s]
            for a in range(3):
                hand_f[a] = ka * (cmd[k, s, a] - x[a]) + ba * (cmd[k, s, 3 + a] - v[a]) \
                    + cmd[k, s, 6 + a] + prev_force[s, a]
            hh = 0.5 * dt * dt / mh
            hg = dt / mh
            for a in range(3):
                x[a] += dt * v[a] + hh * hand_f[a]
            for a in range(3):
                v[a] += hg * hand_f[a]
            for a in range(3):
                prev_force[s, a] = uf[s, a]
                hip_p[s, a] = x[a]
                hip_v[s, a] = v[a]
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
    return rows, abort, abort_site, trips, sent
