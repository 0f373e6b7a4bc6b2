"""One run laid out as flat arrays for the kernel: parameters, commands, packet fates.

Everything is read from a freshly built reference :class:`Simulator` (its sites, links,
hands and channels), so both engines start from one object graph and one Session. What
does not depend on the state is computed here, once, in order: the simulated people's
commands (scenarios.py's minimum-jerk keyframes, vectorised over ticks with numpy in the
reference's operation order) and every transmit's fate (the reference's own seeded
:class:`Channel` objects, called in transmit order: loss, jitter, duplicates; thesis 9.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import defaults as D
from ..metrics import WORKSPACE_LIMIT_M
from ..min_jerk import min_jerk_array
from ..peer import _STALE_RESET_PACKETS
from ..recovery import blend_duration_s
from ..scenarios import Keyframes, ScriptedBehaviour
from ..simulator import Simulator
from . import kernel as K

__all__ = ["Params", "Schedule", "params_of", "commands_of", "schedule_of"]


@dataclass
class Params:
    """The state-independent parameters of one session's sites and links."""

    glob: np.ndarray
    site_f: np.ndarray
    npeer: np.ndarray
    link_f: np.ndarray
    link_i: np.ndarray
    seeds: np.ndarray
    streams: list[tuple[int, int]]      # (sender id, receiver id) per stream, -1 if unused


@dataclass
class Schedule:
    """Per stream, the fate of its m-th transmit (offsets into the flat arrays)."""

    offsets: np.ndarray
    dropped: np.ndarray
    delay_ticks: np.ndarray
    duplicated: np.ndarray
    in_flight: int                      # most packets of one stream in flight at once


def params_of(sim: Simulator) -> Params:
    """Read every constant of ``sim`` into the kernel's arrays."""
    session = sim.session
    ids = list(session.site_ids)
    index = {sid: n for n, sid in enumerate(ids)}
    S = len(ids)
    P = max(1, max(len(sim.sites[i].peer_ids) for i in ids))
    first = sim.sites[ids[0]]
    kfbs = {(s.kfb if s.use_fb else 1.0) for s in sim.sites.values()}
    kffs = {s.kff for s in sim.sites.values()}
    if len(kfbs) != 1 or len(kffs) != 1:
        raise ValueError("the fast engine needs one kfb and one kff for all sites")
    g = np.zeros(K.N_G)
    g[K.G_DT] = sim.dt
    g[K.G_MASS] = first.mass
    g[K.G_HX], g[K.G_HY], g[K.G_HZ] = first.half
    g[K.G_BOX_B] = first.box_damping
    g[K.G_WALL_Y] = first.wall.surface_y_m
    g[K.G_WALL_K] = first.wall.stiffness_n_per_m
    g[K.G_WALL_B] = first.wall.damping_n_s_per_m
    g[K.G_KFB] = kfbs.pop()
    g[K.G_KFF] = kffs.pop()
    g[K.G_PUSH] = 1.0 if first.push else 0.0
    g[K.G_PREDICTIVE] = 1.0 if first.predictive else 0.0
    g[K.G_PLANAR] = 1.0 if first.planar else 0.0
    g[K.G_NC] = first._impulse.samples
    g[K.G_RUN_SPEED] = D.RUNAWAY_SPEED_M_PER_S
    g[K.G_RUN_RADIUS] = D.RUNAWAY_RADIUS_M
    g[K.G_X0], g[K.G_Y0], g[K.G_Z0] = first._start
    g[K.G_WORKSPACE] = 10 * WORKSPACE_LIMIT_M
    lim = first.limits
    if any(sim.sites[i].limits != lim for i in ids):
        raise ValueError("the fast engine needs one set of limits for all sites")
    g[K.G_VMAX] = lim.max_speed_m_per_s
    g[K.G_FMAX] = lim.max_force_n
    g[K.G_LO:K.G_LO + 3] = lim.workspace_min_m
    g[K.G_HI:K.G_HI + 3] = lim.workspace_max_m
    g[K.G_STALE_RESET] = _STALE_RESET_PACKETS
    g[K.G_SPLIT_AFTER] = D.SPLIT_AFTER_S
    g[K.G_REC_SPEED] = D.RECOVERY_SPEED_M_PER_S
    g[K.G_REC_MIN] = D.RECOVERY_MIN_S
    # blend_duration_s(d) = max(min_s, factor * d / speed): its factor, read off it
    g[K.G_REC_FACTOR] = blend_duration_s(1.0, max_speed_m_per_s=1.0, min_s=0.0)
    tdpa = [getattr(sim.sites[i], "passivity", None) for i in ids]   # passivity.py
    if any(t is not None for t in tdpa):
        if any(t is None or t.config != tdpa[0].config or t.dt != sim.dt for t in tdpa):
            raise ValueError("the fast engine needs one passivity setting for all sites")
        g[K.G_PASSIVE] = 1.0
        g[K.G_PAS_CAP] = tdpa[0].config.max_damping_n_s_per_m
        g[K.G_PAS_E0] = tdpa[0].config.initial_energy_j
    if getattr(session, "force_predictor", "constant") == "coupled":
        g[K.G_COUPLED] = 1.0
    g[K.G_HANDPRED] = {"none": 0.0, "velocity": 1.0, "coupled": 2.0}[
        getattr(session, "hand_predictor", "none")]
    trends = [getattr(sim.sites[i], "force_trend", None) for i in ids]   # force_predictor.py
    if any(t is not None for t in trends):
        if any(t is None or t.dt != sim.dt for t in trends):
            raise ValueError("the fast engine needs the linear force predictor at all sites or none")
        g[K.G_TREND] = 1.0
    senders = [getattr(sim.sites[i], "deadband", None) for i in ids]     # deadband.py
    if any(d is not None for d in senders):
        if any(d is None for d in senders):
            raise ValueError("the fast engine needs the deadband at all sites or none")
        db = next(iter(senders[0].values())).config
        g[K.G_DEADBAND] = 1.0
        g[K.G_DB_FRACTION] = db.fraction
        g[K.G_DB_ADAPTIVE] = 1.0 if db.velocity_adaptive else 0.0
        g[K.G_DB_VGAIN] = db.velocity_gain_s_per_m
        g[K.G_DB_FLOOR] = db.floor_n
        g[K.G_DB_MAXINT] = db.max_interval_s
        g[K.G_DB_HOLD] = 1.0 if db.receiver == "hold" else 0.0
        g[K.G_DB_MAXEXTRAP] = db.max_extrapolation_s
    site_f = np.zeros((S, K.N_SF))
    npeer = np.zeros(S, dtype=np.int64)
    link_f = np.zeros((S, P, K.N_LF))
    link_i = np.zeros((S, P, K.N_LI), dtype=np.int64)
    seeds = np.zeros((S, K.N_P))
    streams: list[tuple[int, int]] = [(-1, -1)] * (S * P)
    for s, i in enumerate(ids):
        site, hand = sim.sites[i], sim.hands[i]
        if site._impulse.period_s != sim.dt or site.mass != first.mass:
            raise ValueError("the fast engine needs one control period and box mass")
        row = site_f[s]
        row[K.SF_HAS_BOX] = 1.0 if site.has_box else 0.0
        row[K.SF_IS_HUB] = 1.0 if site.is_hub else 0.0
        row[K.SF_KII] = site.config.local_stiffness_n_per_m
        row[K.SF_BII] = site.config.local_damping_n_s_per_m
        row[K.SF_HAND_MASS] = hand.mass_kg
        row[K.SF_ARM_K] = hand.stiffness_n_per_m
        row[K.SF_ARM_B] = hand.damping_n_s_per_m
        row[K.SF_FMAX] = site.config.max_force_n
        row[K.SF_IMP_MASS] = site._impulse.mass_kg
        row[K.SF_OFF:K.SF_OFF + 3] = site._offset[i]
        trend = getattr(site, "force_trend", None)
        if trend is not None:
            row[K.SF_TREND_N] = trend.window
            row[K.SF_TREND_SXX] = trend._sxx
        init = site.initial_packet()
        seeds[s, K.P_HIP:K.P_HIP + 3] = init.hip_pos
        seeds[s, K.P_HIPV:K.P_HIPV + 3] = init.hip_vel
        seeds[s, K.P_COPY:K.P_COPY + 3] = init.copy_pos
        seeds[s, K.P_COPYV:K.P_COPYV + 3] = init.copy_vel
        seeds[s, K.P_IF:K.P_IF + 3] = init.interaction_force
        seeds[s, K.P_UF:K.P_UF + 3] = init.user_force
        seeds[s, K.P_CONTACT] = 1.0 if init.contact else 0.0
        npeer[s] = len(site.peer_ids)
        for p, j in enumerate(site.peer_ids):
            link, gains = site.links[j], site.gains[j]
            lf = link_f[s, p]
            lf[K.LF_PERIOD_S] = link.packet_period_s
            lf[K.LF_HORIZON_S] = site.horizon_s[j]
            lf[K.LF_KU] = gains.user_stiffness_n_per_m
            lf[K.LF_BU] = gains.user_damping_n_s_per_m
            lf[K.LF_KO] = gains.copy_stiffness_n_per_m
            lf[K.LF_BO] = gains.copy_damping_n_s_per_m
            lf[K.LF_MAX_EXTRAP] = link.max_extrapolation_s
            lf[K.LF_SILENT] = link.silent_after_s
            lf[K.LF_FADE] = link.fade_s
            lf[K.LF_GUARD_M] = link.guard_m
            lf[K.LF_GUARD_HOLD] = link.guard_hold_s
            lf[K.LF_GUARD_FADE] = link.guard_fade_s
            lf[K.LF_ENGAGE] = link.engage_limit_m
            sender = getattr(site, "deadband", None)
            if sender is not None:
                if sender[j].config != sender[site.peer_ids[0]].config:
                    raise ValueError("the fast engine needs one deadband setting")
                if (link.reconstruction is None) or link.reconstruction != sender[j].config:
                    raise ValueError("the fast engine needs the deadband's receiver rule on every link")
                lf[K.LF_DB:K.LF_DB + 5] = sender[j].gains
            li = link_i[s, p]
            li[K.LI_PEER] = index[j]
            li[K.LI_PERIOD_TICKS] = site.period_ticks[j]
            li[K.LI_OUT_STREAM] = s * P + p
            streams[s * P + p] = (i, j)
    for s, i in enumerate(ids):                 # where each receiver's packets come from
        for p, j in enumerate(sim.sites[i].peer_ids):
            back = sim.sites[j].peer_ids.index(i)
            link_i[s, p, K.LI_IN_STREAM] = index[j] * P + back
    return Params(g, site_f, npeer, link_f, link_i, seeds, streams)


def _keyframes(kf: Keyframes, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Keyframes.at` for every element of ``t``, in its operation order."""
    ts, vs = np.asarray(kf.times_s), np.asarray(kf.values)
    if len(ts) == 1:
        return np.full_like(t, vs[0]), np.zeros_like(t)
    if kf.period_s:
        t = np.fmod(t, kf.period_s)
    value = np.where(t <= ts[0], vs[0], vs[-1]).astype(float)
    rate = np.zeros_like(t)
    inside = (t > ts[0]) & (t < ts[-1])
    ti = t[inside]
    k = np.searchsorted(ts, ti, side="right")
    t_a, v_a = ts[k - 1], vs[k - 1]
    dv = vs[k] - v_a
    span = ts[k] - t_a
    tau = (ti - t_a) / span
    s, ds = min_jerk_array(tau)
    flat = dv == 0.0
    value[inside] = np.where(flat, v_a, v_a + s * dv)
    rate[inside] = np.where(flat, 0.0, ds * dv / span)
    return value, rate


def _scripted(b: ScriptedBehaviour, t: np.ndarray, out: np.ndarray) -> None:
    """:meth:`ScriptedBehaviour.command` for every element of ``t`` into out[:, 0:9]."""
    d, dd = _keyframes(b.box_path, t)
    push, _ = _keyframes(b.push_n, t)
    s, ds = _keyframes(b.standoff_m, t)
    n, c, x0 = b.contact.normal, b.contact.offset_m, b.start_m
    cols = np.empty((9, len(t)))                 # contiguous rows, then one strided copy
    for a in range(3):
        cols[a] = x0[a] + c[a] - n[a] * s
        cols[3 + a] = -n[a] * ds
        cols[6 + a] = n[a] * push
    cols[b.axis] += d
    cols[3 + b.axis] += dd
    out[:] = cols.T


def commands_of(sim: Simulator, n_ticks: int) -> np.ndarray:
    """cmd[k, s] = the command hand s steps under at tick k: its start at k = 0, then the
    person's command at (k − 1)·Tc (the simulator's one-tick lag, eq A.6–A.7)."""
    ids = list(sim.session.site_ids)
    cmd = np.zeros((max(n_ticks, 1), len(ids), 9))
    t = np.arange(max(n_ticks - 1, 0), dtype=float) * sim.dt
    for s, i in enumerate(ids):
        start = sim._prev_cmd[i]
        cmd[0, s, 0:3] = start.intent_position_m
        cmd[0, s, 3:6] = start.intent_velocity_m_per_s
        cmd[0, s, 6:9] = start.exogenous_force_n
        if n_ticks <= 1:
            continue
        b = sim.behaviours[i]
        if type(b) is ScriptedBehaviour:
            _scripted(b, t, cmd[1:, s])
        else:                                    # any other plan: ask it, tick by tick
            for k, tk in enumerate(t):
                c = b.command(float(tk))
                cmd[k + 1, s, 0:3] = c.intent_position_m
                cmd[k + 1, s, 3:6] = c.intent_velocity_m_per_s
                cmd[k + 1, s, 6:9] = c.exogenous_force_n
    return cmd


def schedule_of(sim: Simulator, params: Params, n_ticks: int) -> Schedule:
    """Every transmit's fate, drawn by the reference's channels in transmit order.

    A channel's draws depend only on how many packets it has been given, not on when
    (channel.py), so the m-th transmit's fate is known before the run even when a site
    stays silent for a while (re-synchronisation): it is lost, or it arrives
    ``delay[m]`` ticks after it is sent, and maybe once more a tick later.
    """
    P = params.link_f.shape[1]
    offs, drops, delays, dups = [0], [], [], []
    max_delay = 1
    for st, (i, j) in enumerate(params.streams):
        if i < 0:
            offs.append(offs[-1])
            continue
        period = int(params.link_i[st // P, st % P, K.LI_PERIOD_TICKS])
        m_max = len(range(0, n_ticks, period))         # at most one transmit per period
        ch = sim.channels[(i, j)]
        cfg = ch.config
        if cfg.jitter_s <= 0.0 and cfg.loss <= 0.0 and cfg.duplicate <= 0.0:
            drop = np.zeros(m_max, bool)                 # no draw at all
            delay = np.full(m_max, max(1, ch.base_ticks), dtype=np.int64)
            dup = np.zeros(m_max, bool)
        else:
            drop = np.zeros(m_max, bool)
            delay = np.zeros(m_max, dtype=np.int64)
            dup = np.zeros(m_max, bool)
            transmit = ch.transmit
            for m in range(m_max):
                got = transmit(0)                        # arrival ticks after a send at 0
                if not got:
                    drop[m] = True
                else:
                    delay[m] = got[0]
                    dup[m] = len(got) == 2
        if m_max:
            max_delay = max(max_delay, int(delay.max()) + 1)
        offs.append(offs[-1] + m_max)
        drops.append(drop), delays.append(delay), dups.append(dup)
    cat = (lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt))
    min_period = int(params.link_i[..., K.LI_PERIOD_TICKS][params.link_i[..., K.LI_PERIOD_TICKS] > 0].min())
    in_flight = max_delay // min_period + 3              # sends within one longest delay
    return Schedule(np.asarray(offs, dtype=np.int64), cat(drops, np.bool_),
                    cat(delays, np.int64), cat(dups, np.bool_), in_flight)
