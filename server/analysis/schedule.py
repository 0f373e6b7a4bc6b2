"""Gain schedules: which scheme and gains to run at which round trip (gain scheduling).

A design holds near one delay (docs/beyond.md §5). A schedule splits the round trip into
bands and gives each the candidate design that scores best (eq 6.1) among those the
linear model calls stable there (every checked radius < δ, Ch 6 B). Candidates are whole
designs (presets, or gains re-optimised per delay). Band edges sit on the model's grid
(whole packet periods each way), and every row's design is stable by the model at both
its edges; each row also carries how far past its edges it may be *held* (hysteresis,
never beyond where the model checked it stable). Where no candidate is stable the row
says ``backstop``: the passivity backstop with the coupled predictor, not a guess.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from ..engine.errors import CohapticError
from ..engine.session import PairGains, Session
from .optimize import objective_of
from .stability import DEFAULT_DELTA, is_stable

__all__ = [
    "DEFAULT_HYSTERESIS_S",
    "Candidate",
    "Schedule",
    "ScheduleError",
    "ScheduleRow",
    "apply_gains",
    "build_schedule",
    "candidate_of",
    "check_rows",
    "describe",
    "gains_of",
    "grid_rtts_s",
    "model_check",
    "OBJECTIVES",
    "session_key",
]

DEFAULT_HYSTERESIS_S = 0.016   # one grid step of the model at 8 ms packets (8 ms each way)
_EDGE_TOL_S = 1e-9


class ScheduleError(CohapticError):
    """A schedule that cannot be used: the reason names the rows or the session."""


# --------------------------------------------------------------------------- gains
Gains = dict[str, list[list[float]]]


def gains_of(session: Session) -> Gains:
    """Every gain of ``session``: ``local`` rows [site, k_ii, b_ii] and ``pairs`` rows
    [i, j, ko_ij, bo_ij, k_ij, b_ij] (at site i for remote j; Ch 3.3, 8.1)."""
    local = [[s.site_id, s.local_stiffness_n_per_m, s.local_damping_n_s_per_m]
             for s in session.sites]
    pairs = []
    for ln in session.links:
        for i, g in ((ln.a, ln.gains_at_a), (ln.b, ln.gains_at_b)):
            pairs.append([i, ln.other(i), g.copy_stiffness_n_per_m, g.copy_damping_n_s_per_m,
                          g.user_stiffness_n_per_m, g.user_damping_n_s_per_m])
    return {"local": local, "pairs": pairs}


def apply_gains(session: Session, scheme: str, gains: Mapping[str, Sequence[Sequence[float]]]) -> Session:
    """``session`` under ``scheme`` with every gain taken from ``gains`` (see :func:`gains_of`)."""
    local = {int(r[0]): (float(r[1]), float(r[2])) for r in gains["local"]}
    pairs = {(int(r[0]), int(r[1])): PairGains(float(r[4]), float(r[5]), float(r[2]), float(r[3]))
             for r in gains["pairs"]}
    missing = [s for s in session.site_ids if s not in local]
    if missing:
        raise ScheduleError(f"the gains name no local coupler for site {missing[0]}")
    sites = tuple(dataclasses.replace(s, local_stiffness_n_per_m=local[s.site_id][0],
                                      local_damping_n_s_per_m=local[s.site_id][1])
                  for s in session.sites)
    links = []
    for ln in session.links:
        for key in ((ln.a, ln.b), (ln.b, ln.a)):
            if key not in pairs:
                raise ScheduleError(f"the gains name no coupler at site {key[0]} for site {key[1]}")
        links.append(dataclasses.replace(ln, gains_at_a=pairs[(ln.a, ln.b)],
                                         gains_at_b=pairs[(ln.b, ln.a)]))
    return session.replace(scheme=scheme, sites=sites, links=tuple(links))


def session_key(session: Session) -> str:
    """What a schedule is tied to: the session's fingerprint without what a schedule
    changes (scheme and gains; delays are never in it). Two sessions with one key differ
    only in scheme and gains."""
    zero = PairGains(0.0, 0.0, 0.0, 0.0)
    sites = tuple(dataclasses.replace(s, local_stiffness_n_per_m=0.0, local_damping_n_s_per_m=0.0)
                  for s in session.sites)
    links = tuple(dataclasses.replace(ln, gains_at_a=zero, gains_at_b=zero) for ln in session.links)
    neutral = dataclasses.replace(session, scheme="distributed", sites=sites, links=links)
    return neutral.fingerprint()


# --------------------------------------------------------------------------- candidates
@dataclass(frozen=True)
class Candidate:
    """One design a schedule may choose: a label, a scheme and every gain."""

    label: str
    scheme: str
    gains: Gains = field(hash=False, compare=False)

    def session(self, base: Session) -> Session:
        """``base`` running this design."""
        return apply_gains(base, self.scheme, self.gains)

    def same_design(self, other: Candidate) -> bool:
        """Same scheme and gains (labels aside)."""
        return self.scheme == other.scheme and self.gains == other.gains


def candidate_of(session: Session, label: str | None = None) -> Candidate:
    """The design ``session`` runs, as a candidate."""
    return Candidate(label or session.name, session.scheme, gains_of(session))


# --------------------------------------------------------------------------- rows
@dataclass(frozen=True)
class ScheduleRow:
    """One band ``[rtt_lo_s, rtt_hi_s)`` of round trip and the design to run in it.

    ``hold_lo_s``/``hold_hi_s``: while this row is active it is kept from ``hold_lo_s``
    up to ``hold_hi_s`` (hysteresis), a range where the model found its design stable.
    ``backstop``: no candidate was stable here; run ``design`` with the passivity
    backstop and the coupled predictor. ``radius_lo``/``radius_hi``: the worst checked
    spectral radius at the band's two edges; ``objective``: eq 6.1 at the band's start.
    """

    rtt_lo_s: float
    rtt_hi_s: float
    design: Candidate
    backstop: bool = False
    hold_lo_s: float | None = None
    hold_hi_s: float | None = None
    objective: float = math.nan
    radius_lo: float = math.nan
    radius_hi: float = math.nan

    @property
    def hold_range_s(self) -> tuple[float, float]:
        """Where this row, once active, is kept."""
        lo = self.rtt_lo_s if self.hold_lo_s is None else self.hold_lo_s
        hi = self.rtt_hi_s if self.hold_hi_s is None else self.hold_hi_s
        return lo, hi

    def contains(self, rtt_s: float) -> bool:
        """``rtt_s`` falls in this row's band."""
        return self.rtt_lo_s <= rtt_s < self.rtt_hi_s

    def describe(self) -> str:
        """One line: the band and the design, for logs and ``/api/session``."""
        what = f"{self.design.label} ({self.design.scheme})"
        if self.backstop:
            what += " + backstop"
        return f"{self.rtt_lo_s * 1e3:g}-{self.rtt_hi_s * 1e3:g} ms: {what}"


@dataclass(frozen=True)
class Schedule:
    """Rows over contiguous bands, tied to one session by :func:`session_key`."""

    session_name: str
    key: str
    rows: tuple[ScheduleRow, ...]
    delta: float = DEFAULT_DELTA
    hysteresis_s: float = DEFAULT_HYSTERESIS_S

    def __post_init__(self) -> None:
        check_rows(self.rows)

    @property
    def range_s(self) -> tuple[float, float]:
        """The round trips the schedule covers, ``[lo, hi)``."""
        return self.rows[0].rtt_lo_s, self.rows[-1].rtt_hi_s

    def row_index(self, rtt_s: float) -> int | None:
        """The row whose band holds ``rtt_s`` (the last row includes its upper edge, the
        last round trip checked); None past the schedule's range (never an extrapolated
        row)."""
        for k, row in enumerate(self.rows):
            if row.contains(rtt_s):
                return k
        if abs(rtt_s - self.rows[-1].rtt_hi_s) <= _EDGE_TOL_S:
            return len(self.rows) - 1
        return None

    def check_session(self, session: Session) -> None:
        """Refuse a session this schedule was not made for, with the reason."""
        key = session_key(session)
        if key != self.key:
            raise ScheduleError(
                f"schedule for session {self.session_name!r} (key {self.key}) does not fit "
                f"session {session.name!r} (key {key}): masses, periods, sites or topology differ")

    @property
    def switches_possible(self) -> int:
        """Row boundaries where the design or the backstop changes."""
        return sum(1 for a, b in zip(self.rows, self.rows[1:])
                   if not a.design.same_design(b.design) or a.backstop != b.backstop)


def check_rows(rows: Sequence[ScheduleRow]) -> None:
    """Bands must be non-empty, ordered, and meet edge to edge: an overlap or a gap is an
    error naming both rows (1-based, as in the file)."""
    if not rows:
        raise ScheduleError("a schedule needs at least one [[schedule]] row")
    for k, r in enumerate(rows, 1):
        if not (math.isfinite(r.rtt_lo_s) and math.isfinite(r.rtt_hi_s)) or r.rtt_lo_s < 0:
            raise ScheduleError(f"row {k}: band must be finite round trips >= 0, got "
                                f"{r.rtt_lo_s!r}..{r.rtt_hi_s!r}")
        if r.rtt_hi_s <= r.rtt_lo_s:
            raise ScheduleError(f"row {k}: band {r.rtt_lo_s * 1e3:g}-{r.rtt_hi_s * 1e3:g} ms is empty")
        lo, hi = r.hold_range_s
        if lo > r.rtt_lo_s + _EDGE_TOL_S or hi < r.rtt_hi_s - _EDGE_TOL_S:
            raise ScheduleError(f"row {k}: hold range {lo * 1e3:g}-{hi * 1e3:g} ms must "
                                f"contain its band")
    for k, (a, b) in enumerate(zip(rows, rows[1:]), 1):
        if b.rtt_lo_s < a.rtt_hi_s - _EDGE_TOL_S:
            raise ScheduleError(f"rows {k} and {k + 1} overlap: {a.rtt_hi_s * 1e3:g} ms > "
                                f"{b.rtt_lo_s * 1e3:g} ms")
        if b.rtt_lo_s > a.rtt_hi_s + _EDGE_TOL_S:
            raise ScheduleError(f"rows {k} and {k + 1} leave a gap: {a.rtt_hi_s * 1e3:g} to "
                                f"{b.rtt_lo_s * 1e3:g} ms is in no row")


# --------------------------------------------------------------------------- building
def grid_rtts_s(session: Session, lo_ms: float, hi_ms: float, step_ms: float) -> list[float]:
    """Round trips the model can represent (whole packet periods each way, at least one)
    from ``lo_ms`` to ``hi_ms``; ``step_ms`` is rounded to whole 2·Tt."""
    tt = session.links[0].packet_period_s
    for name, v in (("lo", lo_ms), ("hi", hi_ms), ("step", step_ms)):
        if not math.isfinite(v) or v < 0:
            raise CohapticError(f"--rtt-ms: {name} must be a finite number of ms >= 0, got {v!r}")
    if hi_ms < lo_ms:
        raise CohapticError(f"--rtt-ms: the range {lo_ms:g}:{hi_ms:g} runs backwards")
    grid_s = 2 * tt
    step = max(1, round(step_ms / 1e3 / grid_s))
    first = math.ceil(lo_ms / 1e3 / grid_s - 1e-9)
    last = math.floor(hi_ms / 1e3 / grid_s + 1e-9)
    out = [round(n * grid_s, 9) for n in range(first, last + 1, step) if n >= 1]
    if len(out) < 2:
        raise CohapticError(f"--rtt-ms {lo_ms:g}:{hi_ms:g}:{step_ms:g}: a schedule needs two "
                            f"round trips the model can represent (multiples of "
                            f"{grid_s * 1e3:g} ms)")
    return out


Checker = Callable[[Session], tuple[bool, float, float]]


OBJECTIVES = ("thesis", "squeeze-aware")


def model_check(delta: float = DEFAULT_DELTA, objective: str = "thesis") -> Checker:
    """(stable, worst radius, objective) of a session by the linear model: eq 6.1, or
    eq 6.1 plus the squeeze measure free and in contact (``squeeze-aware``, which ranks
    the published designs as push-together does; docs/beyond.md §4)."""
    from .evaluate import evaluate

    if objective not in OBJECTIVES:
        raise CohapticError(f"unknown objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")

    def check(session: Session) -> tuple[bool, float, float]:
        ok, radius = is_stable(session, delta)
        if not ok:
            return ok, radius, math.inf
        ev = evaluate(session)
        if objective == "squeeze-aware":
            from .squeeze import squeeze_measures
            ev["squeeze"] = squeeze_measures(session)
        return ok, radius, objective_of(ev)

    return check


@dataclass
class _Point:
    rtt_s: float
    scores: dict[int, tuple[bool, float, float]]   # candidate index -> (stable, radius, objective)
    choice: int | None = None


def build_schedule(base: Session, candidates: Sequence[Candidate] | Callable[[float], Sequence[Candidate]],
                   rtts_s: Sequence[float], *, delta: float = DEFAULT_DELTA,
                   hysteresis_s: float = DEFAULT_HYSTERESIS_S,
                   objective: str = "thesis",
                   check: Checker | None = None,
                   evaluate_points: Callable[[list[Callable[[], object]]], list[object]] | None = None,
                   ) -> Schedule:
    """The schedule of ``candidates`` over the grid ``rtts_s`` (ascending).

    ``candidates``: one list for every delay (designs fixed), or a function of the round
    trip (re-optimised designs). At each grid point the stable candidate with the lowest
    eq 6.1 objective wins; equal neighbouring choices merge into one band. A boundary
    between two designs goes at the grid point where both are stable (the lower
    design's last stable point, else the upper's first); each row's hold range extends
    up to ``hysteresis_s`` past its edges where its design stays stable.
    ``evaluate_points``: runs a list of independent jobs (e.g. on a Dask cluster);
    default in order.
    """
    if hysteresis_s < 0 or not math.isfinite(hysteresis_s):
        raise CohapticError(f"--hysteresis-ms must be finite and >= 0, got {hysteresis_s * 1e3!r}")
    check = check or model_check(delta, objective)
    rtts = sorted(float(r) for r in rtts_s)
    per_point = [list(candidates(r)) if callable(candidates) else list(candidates) for r in rtts]
    # every candidate is scored at its own point and both neighbours (for edges and holds)
    pool: list[Candidate] = []
    index: dict[tuple[int, int], int] = {}
    for k, cands in enumerate(per_point):
        for c, cand in enumerate(cands):
            for n, other in enumerate(pool):
                if other.same_design(cand):
                    index[(k, c)] = n
                    break
            else:
                index[(k, c)] = len(pool)
                pool.append(cand)
    jobs: list[tuple[int, int]] = []
    for k in range(len(rtts)):
        near = {index[(m, c)] for m in (k - 1, k, k + 1) if 0 <= m < len(rtts)
                for c in range(len(per_point[m]))}
        jobs += [(k, n) for n in sorted(near)]
    thunks = [(lambda k=k, n=n: check(pool[n].session(base).with_rtt(rtts[k]))) for k, n in jobs]
    results = evaluate_points(thunks) if evaluate_points else [t() for t in thunks]
    points = [_Point(r, {}) for r in rtts]
    for (k, n), res in zip(jobs, results):
        points[k].scores[n] = res  # type: ignore[assignment]
    for k, p in enumerate(points):
        mine = [index[(k, c)] for c in range(len(per_point[k]))]
        stable = [n for n in mine if p.scores[n][0]]
        p.choice = min(stable, key=lambda n: (p.scores[n][2], n)) if stable else None
    rows = _rows(points, pool, per_point, index, hysteresis_s)
    return Schedule(base.name, session_key(base), tuple(rows), delta, hysteresis_s)


def _rows(points: list[_Point], pool: list[Candidate], per_point: list[list[Candidate]],
          index: dict[tuple[int, int], int], hysteresis_s: float) -> list[ScheduleRow]:
    """Runs of one choice become rows; edges where both neighbours are stable."""
    # backstop points keep the design of the nearest stable point below (no switch to
    # engage it), else above, else the candidate with the lowest radius
    n_pts = len(points)
    chosen: list[tuple[int, bool]] = []
    for k, p in enumerate(points):
        if p.choice is not None:
            chosen.append((p.choice, False))
            continue
        below = next((points[m].choice for m in range(k - 1, -1, -1) if points[m].choice is not None), None)
        above = next((points[m].choice for m in range(k + 1, n_pts) if points[m].choice is not None), None)
        mine = [index[(k, c)] for c in range(len(per_point[k]))]
        fallback = below if below is not None else above
        if fallback is None:
            fallback = min(mine, key=lambda n: p.scores[n][1])
        chosen.append((fallback, True))
    runs: list[list[int]] = []        # lists of point indices
    for k in range(n_pts):
        if runs and chosen[runs[-1][-1]] == chosen[k]:
            runs[-1].append(k)
        else:
            runs.append([k])

    def stable(n: int, k: int) -> bool:
        s = points[k].scores.get(n)
        return bool(s and s[0])

    # edge between run r and r+1: a point index e; run r covers [e_prev, e], run r+1 from e
    edges = []
    for a, b in zip(runs, runs[1:]):
        (na, ba), (nb, bb) = chosen[a[-1]], chosen[b[0]]
        last_a, first_b = a[-1], b[0]
        if not ba and stable(na, first_b):
            edges.append(first_b)        # the lower design still holds at the switch
        elif bb or (not bb and stable(nb, last_a)):
            edges.append(last_a)         # the backstop, or an upper design that holds below
        else:
            edges.append(first_b)        # from a backstop; or neither holds at both
    rows = []
    for r, run in enumerate(runs):
        n, backstop = chosen[run[0]]
        lo_k = run[0] if r == 0 else edges[r - 1]
        hi_k = run[-1] if r == len(runs) - 1 else edges[r]
        lo_s = 0.0 if r == 0 else points[lo_k].rtt_s
        hi_s = points[hi_k].rtt_s
        hold_lo, hold_hi = lo_s, hi_s
        if not backstop:
            hold_lo = _hold(points, n, lo_k, -1, hysteresis_s, lo_s, stable) if r > 0 else lo_s
            hold_hi = (_hold(points, n, hi_k, +1, hysteresis_s, hi_s, stable)
                       if r < len(runs) - 1 else hi_s)
        first = points[run[0]].scores.get(n, (False, math.nan, math.nan))
        rows.append(ScheduleRow(
            rtt_lo_s=lo_s, rtt_hi_s=hi_s, design=pool[n], backstop=backstop,
            hold_lo_s=hold_lo, hold_hi_s=hold_hi,
            objective=first[2] if math.isfinite(first[2]) else math.nan,
            radius_lo=points[lo_k].scores.get(n, (False, math.nan))[1],
            radius_hi=points[hi_k].scores.get(n, (False, math.nan))[1]))
    return rows


def _hold(points: list[_Point], n: int, edge_k: int, direction: int, hysteresis_s: float,
          edge_s: float, stable: Callable[[int, int], bool]) -> float:
    """How far past its edge (grid point ``edge_k``) a row's design may be held: up to
    ``hysteresis_s``, and only as far as the neighbouring grid point where the model
    checked it stable (between two stable grid points the edge itself)."""
    m = edge_k + direction
    if hysteresis_s == 0 or not 0 <= m < len(points) or not stable(n, m):
        return edge_s
    reach = abs(points[m].rtt_s - points[edge_k].rtt_s)
    return round(edge_s + direction * min(hysteresis_s, reach), 9)


def describe(schedule: Schedule) -> Iterable[str]:
    """The rows, one line each."""
    for k, row in enumerate(schedule.rows, 1):
        yield f"{k}. {row.describe()}"
