"""Following a gain schedule as the measured round trip drifts (pure decisions, and the
simulated run that uses them).

:class:`ScheduleFollower` turns a measured round trip into the row to run: the active
row is kept while the round trip stays in its hold range (hysteresis), otherwise the row
whose band holds it; past the schedule's range it is the passivity backstop on the
current design, never an extrapolated row. :func:`blend` gives the session part-way
through a change (gains and the feedforward gain interpolated), so a switch ramps the
couplers over :data:`BLEND_S` instead of stepping them. :func:`run_drift` simulates a
drifting run with a fixed design, the backstop alone, or a schedule followed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from ..engine.drift import DriftingRun, DriftProfile
from ..engine.errors import CohapticError
from ..engine.passivity import PassivityConfig
from ..engine.peer import smoothstep
from ..engine.session import Session
from .schedule import (
    Schedule,
    apply_gains,
    build_schedule,
    candidate_of,
    gains_of,
    grid_rtts_s,
)

__all__ = [
    "BACKSTOP_FORCE_PREDICTOR",
    "BLEND_S",
    "DRIFT_MODES",
    "Choice",
    "DriftResult",
    "ScheduleFollower",
    "auto_schedule",
    "blend",
    "run_drift",
    "with_backstop",
]

BLEND_S = 0.1                       # couplers ramp between designs over this long
BACKSTOP_FORCE_PREDICTOR = "coupled"   # the backstop holds with the coupled predictor (docs/beyond.md §1)
DRIFT_MODES = ("fixed", "backstop", "schedule")


def with_backstop(session: Session, on: bool, base: Session | None = None) -> Session:
    """``session`` with the passivity backstop and the coupled predictor engaged, or
    released back to ``base``'s (or the defaults') passivity and force predictor."""
    if on:
        return session.replace(passivity=dataclasses.replace(session.passivity, enabled=True),
                               force_predictor=BACKSTOP_FORCE_PREDICTOR)
    ref = base or session
    passivity = ref.passivity if not ref.passivity.enabled else PassivityConfig()
    fp = ref.force_predictor if not ref.passivity.enabled else "constant"
    return session.replace(passivity=passivity, force_predictor=fp)


@dataclass(frozen=True)
class Choice:
    """What to run: a row (None past the schedule's range), with the backstop or not."""

    row: int | None
    backstop: bool
    reason: str


class ScheduleFollower:
    """The row for a measured round trip, with hysteresis; pure (no clock)."""

    def __init__(self, schedule: Schedule, base: Session) -> None:
        schedule.check_session(base)
        self.schedule = schedule
        self.base = base
        self.active: Choice | None = None

    def choose(self, rtt_s: float) -> Choice:
        """The choice for ``rtt_s`` given the active one (kept inside its hold range)."""
        if not math.isfinite(rtt_s) or rtt_s < 0:
            raise ValueError(f"round trip must be finite and >= 0, got {rtt_s!r}")
        sch, cur = self.schedule, self.active
        ms = rtt_s * 1e3
        if cur is not None and cur.row is not None and cur.backstop == sch.rows[cur.row].backstop:
            lo, hi = sch.rows[cur.row].hold_range_s
            if lo <= rtt_s <= hi:
                return cur
        k = sch.row_index(rtt_s)
        if k is None:
            lo, hi = sch.range_s
            keep = cur.row if cur is not None else None
            return Choice(keep, True, f"round trip {ms:.0f} ms is past the schedule's "
                                      f"{lo * 1e3:g}-{hi * 1e3:g} ms: backstop")
        row = sch.rows[k]
        why = "no design is stable here: backstop" if row.backstop else "stable by the model here"
        return Choice(k, row.backstop, f"round trip {ms:.0f} ms in row {k + 1} "
                                       f"({row.describe()}); {why}")

    def session_for(self, choice: Choice, current: Session) -> Session:
        """The session a choice runs: the row's design (the current one past the range),
        with the backstop engaged or released."""
        if choice.row is None:
            design = current
        else:
            d = self.schedule.rows[choice.row].design
            design = apply_gains(current, d.scheme, d.gains)
        return with_backstop(design, choice.backstop, self.base)


def _kff(s: Session) -> float:
    return s.feedforward_gain if s.uses_feedforward else 0.0


def blend(old: Session, new: Session, u: float) -> Session:
    """The session a fraction ``u`` (0..1) of the way from ``old`` to ``new``.

    Every gain and the effective feedforward gain are interpolated; while either design
    feeds forward the blend runs ``ff-predictive`` with that gain; the backstop is
    engaged for the whole blend if either end has it. ``u = 1`` is ``new`` exactly.
    """
    if u >= 1.0:
        return new
    if u <= 0.0:
        return old
    ga, gb = gains_of(old), gains_of(new)
    mix: dict[str, list[list[float]]] = {}
    for key, ids in (("local", 1), ("pairs", 2)):
        rows_b = {tuple(r[:ids]): r for r in gb[key]}
        mix[key] = [[*ra[:ids], *((1 - u) * x + u * y for x, y in zip(ra[ids:], rows_b[tuple(ra[:ids])][ids:]))]
                    for ra in ga[key]]
    scheme = new.scheme
    kff = new.feedforward_gain
    if old.uses_feedforward or new.uses_feedforward:
        scheme = "ff-predictive"
        kff = (1 - u) * _kff(old) + u * _kff(new)
    s = apply_gains(new, scheme, mix).replace(feedforward_gain=kff)
    if old.passivity.enabled and not new.passivity.enabled:
        s = s.replace(passivity=old.passivity, force_predictor=old.force_predictor)
    return s


def auto_schedule(session: Session, hi_rtt_s: float) -> Schedule:
    """The safe default for a fixed design: the design itself wherever the model calls it
    stable, the backstop elsewhere, up to ``hi_rtt_s`` (grid of the model)."""
    from .stability import DEFAULT_DELTA, is_stable

    def check(s: Session) -> tuple[bool, float, float]:
        ok, radius = is_stable(s, DEFAULT_DELTA)     # one candidate: no objective to rank
        return ok, radius, 0.0 if ok else math.inf

    hi_ms = max(hi_rtt_s * 1e3, 32.0)
    return build_schedule(session, [candidate_of(session)], grid_rtts_s(session, 0, hi_ms + 16, 16),
                          check=check)


# --------------------------------------------------------------------------- simulated runs
@dataclass
class _Following:
    """The simulated mesh's side of following: every site changes at one tick."""

    follower: ScheduleFollower
    lead_ticks: int
    blend_ticks: int
    current: Session
    pending: tuple[int, Session, Choice] | None = None   # (apply at tick, target, choice)
    blending: tuple[int, Session, Session] | None = None  # (start tick, from, to)
    switches: int = 0
    backstop_ticks: int = 0
    log: list[dict[str, Any]] = field(default_factory=list)

    def __call__(self, run: DriftingRun, measured: dict[tuple[int, int], float]) -> None:
        tick = run.sim.tick
        if measured and self.pending is None and self.blending is None:
            rtt = max(measured.values())
            choice = self.follower.choose(rtt)
            if self.follower.active is None or choice != self.follower.active:
                target = self.follower.session_for(choice, self.current)
                if target.fingerprint() != self.current.fingerprint():
                    self.pending = (tick + self.lead_ticks, target, choice)
                else:
                    self.follower.active = choice
        if self.pending is not None and tick >= self.pending[0]:
            _, target, choice = self.pending
            self.pending = None
            self.blending = (tick, self.current, target)
            self.follower.active = choice
            self.switches += 1
            self.log.append({"t_s": run.time_s, "row": None if choice.row is None else choice.row + 1,
                             "backstop": choice.backstop, "reason": choice.reason})
        if self.blending is not None:
            start, frm, to = self.blending
            u = smoothstep((tick - start + 1) / self.blend_ticks)
            s = blend(frm, to, u)
            for site in run.sim.sites.values():
                site.apply_session(s)
            if u >= 1.0:
                self.current, self.blending = to, None
        if self.current.passivity.enabled:
            self.backstop_ticks += 1


@dataclass
class DriftResult:
    """A drifting run's figures (``cohaptic simulate --drift --json``)."""

    mode: str
    summary: dict[str, Any]
    switch_log: list[dict[str, Any]]
    trace: Any = None       # the run's TraceRecorder


def run_drift(session: Session, scenario: str, profile: DriftProfile, *, mode: str = "fixed",
              schedule: Schedule | None = None, duration_s: float, seed: int = 0,
              user_model: str = "impedance", lead_s: float = 0.05,
              blend_s: float = BLEND_S) -> DriftResult:
    """Simulate ``scenario`` with every link's round trip following ``profile``.

    ``mode``: ``fixed`` (the session's design throughout), ``backstop`` (the design with
    the backstop and coupled predictor throughout), ``schedule`` (``schedule`` followed;
    None: :func:`auto_schedule` of the design, the safe default). A change is applied
    at every site at one tick ``lead_s`` after it is chosen (the agreement's announced
    tick), then blended over ``blend_s``.
    """
    from ..engine.metrics import compute_metrics
    from ..engine.scenarios import face_contact, make_behaviours
    from ..engine.simulator import Simulator

    if mode not in DRIFT_MODES:
        raise CohapticError(f"unknown drift mode {mode!r}; choose one of {', '.join(DRIFT_MODES)}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise CohapticError(f"--duration-s: must be > 0, got {duration_s}")
    start = session.with_rtt(2 * max(1, round(profile.rtt_s(0.0) / 2 / session.control_period_s))
                             * session.control_period_s)
    follow = None
    if mode == "backstop":
        start = with_backstop(start, True)
    elif mode == "schedule":
        sch = schedule or auto_schedule(session, profile.peak_s)
        follower = ScheduleFollower(sch, session)
        first = follower.choose(profile.rtt_s(0.0))
        follower.active = first
        start = follower.session_for(first, start)
        tc = session.control_period_s
        follow = _Following(follower, max(1, round(lead_s / tc)), max(1, round(blend_s / tc)), start)
    behaviours = make_behaviours(scenario, start)
    offsets = {i: face_contact(start, i).offset_m for i in start.site_ids}
    sim = Simulator(start, behaviours, user_model=user_model, seed=seed, grasp_offsets=offsets)
    run = DriftingRun(sim, profile, controller=follow)
    trace = run.run(duration_s)
    ids = start.site_ids
    trips = sum(sum(ln.guard_trips for ln in site.links.values()) for site in sim.sites.values())
    m = compute_metrics([trace.positions("box", i) for i in ids],
                        [trace.positions("force", i) for i in ids],
                        mass_kg=start.box.mass_kg, dt_s=start.control_period_s,
                        aborted=sim.aborted, guard_trips=trips)
    measured = [r for _, _, r in run.rtt_trace if math.isfinite(r)]
    summary = {
        "session": session.name, "scheme": session.scheme, "scenario": scenario, "mode": mode,
        "drift_ms": [[t, r * 1e3] for t, r in zip(profile.times_s, profile.rtts_s)],
        "stable": m.stable, "stability_reason": m.reason, "guard_trips": trips,
        "rms_discrepancy_m": m.rms_discrepancy_m, "peak_discrepancy_m": m.peak_discrepancy_m,
        "rms_user_force_n": m.rms_user_force_n,
        "switches": follow.switches if follow else 0,
        "backstop_fraction": (follow.backstop_ticks / max(1, sim.tick) if follow
                              else (1.0 if mode == "backstop" else 0.0)),
        "measured_rtt_ms": {"min": min(measured) * 1e3, "max": max(measured) * 1e3} if measured else None,
        "sim_seconds": sim.tick * sim.dt, "seed": seed,
    }
    return DriftResult(mode, summary, follow.log if follow else [], trace)
