"""Delay margins: the range of round trips over which a design stays stable (beyond Ch 6 B).

A design is chosen for one delay, so the thesis's radius bound says nothing about a path
whose delay differs. Here every link's delay is shifted together on the packet grid (one
packet period each way a step: 16 ms of round trip at 125 Hz) until the linear model goes
unstable (ρ ≥ 1), and each edge is refined by one period on one direction only. Margins
are the longest link's round trip. The predictor's horizon follows the delay, as a site's
lag probe sets it. Two checks: the thesis's configurations (forcing user, no user) and
with every user coupled as well. ``docs/analysis.md`` (margins).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from ..engine.session import Session
from ._blas import one_blas_thread
from .model import ENVIRONMENTS, build_model, packet_ratio
from .stability import spectral_radius

__all__ = [
    "CHECKS",
    "DelayMargin",
    "delay_margin",
    "delay_margins",
    "design_packets",
    "with_packet_delays",
    "worst_radius",
]

CHECKS: dict[str, tuple[str, ...]] = {
    "thesis": ("forcing_user", "no_user"),
    "all_users": ("all_users", "forcing_user", "no_user"),
}
UPPER_FACTOR = 2     # scan up to twice the design's delay ...
UPPER_EXTRA = 8      # ... and at least this many packet periods each way beyond it


@dataclass(frozen=True)
class DelayMargin:
    """Stable round trips around the design's: [min_rtt_ms, max_rtt_ms] (None: unstable at
    its own delay). ``*_open``: still stable where the scan stopped (the shortest modelled
    delay, one packet period each way, or the upper end of the scan)."""

    check: str
    design_rtt_ms: float
    min_rtt_ms: float | None
    max_rtt_ms: float | None
    min_open: bool
    max_open: bool
    design_radius: float

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (``cohaptic analyze --json``)."""
        return dataclasses.asdict(self)

    def text(self) -> str:
        """``16-184 ms`` with ``≤``/``≥`` where the scan stopped still stable."""
        if self.min_rtt_ms is None or self.max_rtt_ms is None:
            return "unstable at its own delay"
        lo = f"≤{self.min_rtt_ms:g}" if self.min_open else f"{self.min_rtt_ms:g}"
        hi = f"≥{self.max_rtt_ms:g}" if self.max_open else f"{self.max_rtt_ms:g}"
        return f"{lo}-{hi} ms"


def design_packets(session: Session) -> dict[tuple[int, int], int]:
    """Each directed link's design delay in packet periods: (sender, receiver) -> n."""
    tt = session.links[0].packet_period_s
    out = {}
    for ln in session.links:
        out[(ln.a, ln.b)] = round(ln.forward.one_way_delay_s / tt)
        out[(ln.b, ln.a)] = round(ln.reverse.one_way_delay_s / tt)
    return out


def with_packet_delays(session: Session, shift_forward: int, shift_reverse: int) -> Session:
    """Every link's a→b delay ``shift_forward`` and b→a ``shift_reverse`` packet periods
    longer than designed (negative: shorter); each stays a whole number of periods."""
    packet_ratio(session)          # one packet period on every link, or a one-line error
    tt = session.links[0].packet_period_s
    n = design_packets(session)
    links = tuple(
        dataclasses.replace(
            ln,
            forward=dataclasses.replace(ln.forward, one_way_delay_s=(n[(ln.a, ln.b)] + shift_forward) * tt),
            reverse=dataclasses.replace(ln.reverse, one_way_delay_s=(n[(ln.b, ln.a)] + shift_reverse) * tt))
        for ln in session.links)
    return session.replace(links=links)


def _model_args(session: Session, configuration: str, forcing_site: int | None) -> dict:
    u = max(session.site_ids) if forcing_site is None else forcing_site
    return {"all_users": {}, "forcing_user": {"coupled": [u]},
            "no_user": {"coupled": []}}[configuration]


@one_blas_thread
def worst_radius(session: Session, configurations: Iterable[str] = CHECKS["thesis"], *,
                 forcing_site: int | None = None) -> float:
    """max ρ over free motion and contact and the given configurations."""
    return max(spectral_radius(build_model(session, environment=env,
                                           **_model_args(session, c, forcing_site)))
               for env in ENVIRONMENTS for c in configurations)


@one_blas_thread
def delay_margin(session: Session, check: str = "thesis", *, forcing_site: int | None = None,
                 max_shift: int | None = None) -> DelayMargin:
    """The contiguous stable range of round trips around the design's (see the module)."""
    configs = CHECKS[check]
    tt_ms = session.links[0].packet_period_s * 1e3
    n = design_packets(session)
    longest = max(n[(ln.a, ln.b)] + n[(ln.b, ln.a)] for ln in session.links)
    floor = 1 - min(n.values())          # the shortest shift: one period on the shortest link
    top = max_shift or max(longest // 2 * (UPPER_FACTOR - 1), UPPER_EXTRA)
    cache: dict[tuple[int, int], float] = {}

    def rho(sf: int, sr: int) -> float:
        if (sf, sr) not in cache:
            cache[(sf, sr)] = worst_radius(with_packet_delays(session, sf, sr), configs,
                                           forcing_site=forcing_site)
        return cache[(sf, sr)]

    r0 = rho(0, 0)
    if r0 >= 1.0:
        return DelayMargin(check, longest * tt_ms, None, None, False, False, r0)
    lo = 0
    while lo > floor and rho(lo - 1, lo - 1) < 1.0:
        lo -= 1
    lo_rtt = longest + 2 * lo - (1 if lo > floor and rho(lo - 1, lo) < 1.0 else 0)
    hi = 0
    while hi < top and rho(hi + 1, hi + 1) < 1.0:
        hi += 1
    hi_rtt = longest + 2 * hi + (1 if hi < top and rho(hi, hi + 1) < 1.0 else 0)
    return DelayMargin(check, longest * tt_ms, lo_rtt * tt_ms, hi_rtt * tt_ms,
                       lo == floor, hi >= top, r0)


def delay_margins(session: Session, *, forcing_site: int | None = None,
                  checks: Sequence[str] = tuple(CHECKS)) -> dict[str, DelayMargin]:
    """``{"thesis": …, "all_users": …}``: the margin under each check."""
    return {c: delay_margin(session, c, forcing_site=forcing_site) for c in checks}
