"""The one validated path for live scheme and gain changes (REST, viewer and peers alike).

A change is checked field by field (a bad value names its field: HTTP 422), then the new
session's spectral radius (the packet-rate closed loop, thesis Ch 6 B / 8.2) is taken in
every configuration: each user coupled alone, every user, none, in free motion and in
contact (:func:`stability_problem`); unstable gains are refused with that radius (HTTP 409)
unless the local caller forces them. With peers, the change is then agreed
(:mod:`cohaptic.bridge.agreement`): every site runs the same checks and votes, and all
apply it at one announced tick, or none does (HTTP 503 while a link is down).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import math
import secrets
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Mapping, Protocol

from ..bridge.agreement import (APPLY_LEAD_S, VOTE_TIMEOUT_S, ChangeAgreement, ChangeRefused,
                                Proposal, apply_tick, live_change, tick_time_unix_s)
from ..engine.errors import CohapticError, SessionError
from ..engine.session import SCHEMES, Session
from .analysis_worker import AnalysisWorker

if TYPE_CHECKING:
    from .runtime import SiteRuntime


class SessionBroadcaster(Protocol):
    """What an agreed change needs of the peer bridge: its frames and its links."""

    on_agreement: Callable[[int, dict[str, Any]], None] | None
    on_link_down: Callable[[int], None] | None

    def send_control(self, text: str, *, exclude: int | None = None) -> int:
        """Queue a control frame to every connected peer but ``exclude``."""

    def links_down(self) -> list[int]:
        """The session peers with no open link."""

__all__ = [
    "UnstableChange", "ChangeRefused", "PAIR_KEYS", "LOCAL_KEYS", "validate_scheme_change",
    "validate_gain_change", "validate_remote_change", "stability", "stability_problem",
    "check_stability", "preload_analysis", "analysis_worker", "SessionControl",
]

log = logging.getLogger("cohaptic.site")

PAIR_KEYS = ("user_stiffness_n_per_m", "user_damping_n_s_per_m",
             "copy_stiffness_n_per_m", "copy_damping_n_s_per_m")
LOCAL_KEYS = ("local_stiffness_n_per_m", "local_damping_n_s_per_m")
MAX_GAIN = 1e6          # N/m or N·s/m: far beyond any device, catches unit slips


class UnstableChange(CohapticError):
    """The analysis finds the changed session unstable (``spectral_radius`` ≥ δ)."""

    def __init__(self, spectral_radius: float, delta: float, configuration: str | None = None,
                 limit: float | None = None) -> None:
        self.spectral_radius = spectral_radius
        self.delta = delta
        self.configuration = configuration
        where = f" with {configuration}" if configuration else ""
        super().__init__(f"the new gains are unstable{where}: spectral radius "
                         f"{spectral_radius:.6g} >= {delta if limit is None else limit:g} "
                         "(send force: true to apply them anyway)")


# ---------------------------------------------------------------- the analysis, in its worker
# ``cohaptic.analysis`` pulls in scipy. Imported in the site's main process (on the first
# live change, later in a background thread), it held the GIL for hundreds of ms at a
# time and the event loop carrying the peer links stalled with it. So it lives in one
# worker process per site process (:mod:`cohaptic.site.analysis_worker`), started by
# :func:`preload_analysis` when the site starts; every validation asks it and waits.
_worker = AnalysisWorker()


def preload_analysis() -> AnalysisWorker:
    """Start the analysis worker (once per process) and its import; returns at once."""
    _worker.start()
    return _worker


def analysis_worker() -> AnalysisWorker:
    """This process's analysis worker (for status and shutdown)."""
    return _worker


def stability(session: Session) -> tuple[bool | None, float | None]:
    """(stable, worst spectral radius); (None, None) when the analysis does not cover
    the scheme (``centralized``) or is not installed. Blocks the calling thread (never
    call it on the event loop) until the worker answers."""
    return _worker.stability(session)


def _delta() -> float:
    _worker.wait_ready()
    return _worker.delta


GROWTH_LIMIT = 1.01       # other configurations: a mode growing faster than this is refused
PAST_ONE_SLACK = 1e-3     # a configuration already past that may not get this much worse
_radii_cache: dict[str, dict[str, float] | None] = {}


def _config_label(key: str) -> str:
    env, _, config = key.partition(":")
    who = (f"user {config[4:]} coupled alone" if config.startswith("user")
           else "every user coupled" if config == "all_users" else "no user coupled")
    return f"{who}, {'free motion' if env == 'free' else 'contact'}"


def stability_problem(new: dict[str, float], old: Callable[[], dict[str, float] | None],
                      delta: float, forcing_site: int) -> tuple[str, float, float] | None:
    """(configuration, ρ, limit) of the first configuration ``new`` fails, or None.

    The thesis's design check (Ch 6 B: the forcing user, the highest id, coupled alone,
    and no user coupled) must stay under δ; its worst radius is reported first, as
    ``cohaptic.analysis.is_stable`` gives it. Every other configuration (each other user
    coupled alone, every user coupled) must not grow: ρ < :data:`GROWTH_LIMIT` (1.01:
    the thesis's own two-user-no-prediction design sits at 1.0023 with every user coupled,
    a mode that the hands' damping, absent from pure-mass hands, holds), or no more than
    :data:`PAST_ONE_SLACK` worse than the session in force where that is already past it.
    ``old`` gives the session in force's radii, asked for only when one is needed.
    """
    strict = [k for k in new if k.endswith((f":user{forcing_site}", ":no_user"))]
    worst = max(strict, key=lambda k: new[k], default=None)
    if worst is not None and new[worst] >= delta:
        return _config_label(worst), new[worst], delta
    for key in sorted(new, key=lambda k: -new[k]):
        if key in strict:
            continue
        if new[key] < GROWTH_LIMIT:
            continue
        limit = max(GROWTH_LIMIT, (old() or {}).get(key, 0.0) + PAST_ONE_SLACK)
        if new[key] >= limit:
            return _config_label(key), new[key], limit
    return None


def _radii(session: Session) -> dict[str, float] | None:
    fp = session.fingerprint()
    if fp not in _radii_cache:
        if len(_radii_cache) > 64:
            _radii_cache.clear()
        _radii_cache[fp] = _worker.radii(session)
    return _radii_cache[fp]


def check_stability(old: Session, new: Session) -> None:
    """Raise :class:`UnstableChange` if ``new`` fails :func:`stability_problem` against
    the session in force ``old``. Blocks the calling thread (never the event loop)."""
    radii = _radii(new)
    if radii is None:
        return
    found = stability_problem(radii, lambda: _radii(old), _delta(), max(new.site_ids))
    if found is not None:
        config, radius, limit = found
        raise UnstableChange(radius, _delta(), config, limit)


def validate_scheme_change(session: Session, scheme: Any) -> Session:
    """The session under ``scheme``; a running site cannot move to or from centralized
    (that changes who owns the box), and the scheme must be known."""
    if not isinstance(scheme, str) or scheme not in SCHEMES:
        raise SessionError("scheme", f"unknown scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
    if (scheme == "centralized") != (session.scheme == "centralized"):
        raise SessionError("scheme", "a running session cannot switch to or from centralized "
                           "(the box changes owner); restart the sites with the new session")
    return session.with_scheme(scheme)


def _gain_value(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SessionError(key, f"must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:           # a JSON integer of hundreds of digits
        raise SessionError(key, f"must be in [0, {MAX_GAIN:g}], got an integer of "
                                f"{len(str(value))} digits") from None
    if not math.isfinite(x):
        raise SessionError(key, f"must be finite, got {value!r}")
    if not 0.0 <= x <= MAX_GAIN:
        raise SessionError(key, f"must be in [0, {MAX_GAIN:g}], got {x:g}")
    return x


def _site_id(session: Session, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SessionError(key, f"must be a site id (integer), got {value!r}")
    if value not in session.site_ids:
        raise SessionError(key, f"site {value} is not in the session (sites "
                           f"{', '.join(map(str, session.site_ids))})")
    return value


def _site_ref(session: Session, key: str, value: Any) -> int:
    """A site id given as an integer, or as a string of digits (JSON object keys)."""
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    return _site_id(session, key, value)


def _change_items(session: Session, changes: Mapping[str, Any]) -> list[tuple[int, int | None, dict[str, float]]]:
    """Normalise a change request to ``[(site, peer or None, {key: value})]``.

    Two spellings: the REST one, ``{"site": i, "peer": j, <PAIR_KEYS>, <LOCAL_KEYS>}``,
    and the grouped one (several at once, as the viewer sends them),
    ``{"sites": {"i": {<LOCAL_KEYS>}}, "pairs": {"i-j": {<PAIR_KEYS>}}}``.
    """
    if not isinstance(changes, Mapping):
        raise SessionError("body", "must be a JSON object")
    if "sites" in changes or "pairs" in changes:
        for key in changes:
            if key not in ("sites", "pairs", "force"):
                raise SessionError(str(key), "unknown field (grouped form: sites, pairs, force)")
        items: list[tuple[int, int | None, dict[str, float]]] = []
        for name, group, allowed in (("sites", changes.get("sites") or {}, LOCAL_KEYS),
                                     ("pairs", changes.get("pairs") or {}, PAIR_KEYS)):
            if not isinstance(group, Mapping):
                raise SessionError(name, "must be an object")
            for ref, values in group.items():
                where = f"{name}.{ref}"
                if not isinstance(values, Mapping):
                    raise SessionError(where, "must be an object of gains")
                for key in values:
                    if key not in allowed:
                        raise SessionError(f"{where}.{key}", "unknown field")
                vals = {k: _gain_value(f"{where}.{k}", v) for k, v in values.items()}
                if name == "sites":
                    items.append((_site_ref(session, where, ref), None, vals))
                else:
                    a, sep, b = str(ref).partition("-")
                    if not sep:
                        raise SessionError(where, "a pair is written 'i-j' (gains at site i for peer j)")
                    items.append((_site_ref(session, where, a), _site_ref(session, where, b), vals))
        return items
    known = {"site", "peer", "force", *PAIR_KEYS, *LOCAL_KEYS}
    for key in changes:
        if key not in known:
            raise SessionError(str(key), "unknown field")
    if "site" not in changes:
        raise SessionError("site", "missing")
    i = _site_id(session, "site", changes["site"])
    pair = {k: _gain_value(k, changes[k]) for k in PAIR_KEYS if k in changes}
    local = {k: _gain_value(k, changes[k]) for k in LOCAL_KEYS if k in changes}
    items = []
    if pair:
        if "peer" not in changes:
            raise SessionError("peer", f"missing: {', '.join(pair)} are gains for one remote site")
        items.append((i, _site_id(session, "peer", changes["peer"]), pair))
    elif "peer" in changes:
        _site_id(session, "peer", changes["peer"])
    if local:
        items.append((i, None, local))
    return items


def _with_pair_gains(session: Session, i: int, j: int, values: dict[str, float]) -> Session:
    if j == i or not session.has_link(i, j):
        raise SessionError("peer", f"site {i} has no link to site {j}")
    link = session.link(i, j)
    attr = "gains_at_a" if i == link.a else "gains_at_b"
    gains = dataclasses.replace(getattr(link, attr), **values)
    links = tuple(dataclasses.replace(ln, **{attr: gains}) if ln is link else ln
                  for ln in session.links)
    return session.replace(links=links)


def validate_gain_change(session: Session, changes: Mapping[str, Any], force: bool) -> Session:
    """The session with ``changes`` applied, checked for stability unless ``force``.

    ``changes`` (see :func:`_change_items` for the grouped form): ``{"site": i,
    "peer": j, <any of PAIR_KEYS>}`` for the gains used at site i for remote site j,
    and/or ``{"site": i, <any of LOCAL_KEYS>}`` for site i's local coupler.
    Raises :class:`SessionError` (field, problem) or :class:`UnstableChange`.
    """
    items = _change_items(session, changes)
    if not any(values for _, _, values in items):
        raise SessionError("body", f"no gain to change; give any of {', '.join(PAIR_KEYS + LOCAL_KEYS)}")
    new = session
    for i, j, values in items:
        if not values:
            continue
        if j is None:
            new = new.replace(sites=tuple(dataclasses.replace(s, **values) if s.site_id == i else s
                                          for s in new.sites))
        else:
            new = _with_pair_gains(new, i, j, values)
    if not force:
        check_stability(session, new)
    return new


def validate_remote_change(current: Session, proposed: Session) -> Session:
    """A peer's proposed session, as this site would run it: only the scheme and gains
    may differ from ``current`` (:func:`~cohaptic.bridge.agreement.live_change`), and it
    must pass the same stability check as a local change; ``force`` does not cross the
    mesh. Raises :class:`SessionError` or :class:`UnstableChange`."""
    if proposed.scheme != current.scheme:
        validate_scheme_change(current, proposed.scheme)
    new = live_change(current, proposed)
    if new.with_scheme(current.scheme).fingerprint() != current.fingerprint():
        check_stability(current, new)      # gains changed (a scheme alone is reported, not refused)
    return new


class SessionControl:
    """Validate a change, agree it with every peer, apply it at one tick; vote on peers'.

    ``change_scheme``/``change_gains`` are called from worker threads (the REST API's
    thread pool, the viewer's); they validate there (the analysis blocks) and wait for the
    agreement, which runs on the site's asyncio loop with every other agreement frame.
    """

    # the module's validators, for callers handed this object (the viewer)
    validate_scheme_change = staticmethod(validate_scheme_change)
    validate_gain_change = staticmethod(validate_gain_change)

    def __init__(self, runtime: "SiteRuntime",
                 bridge_getter: Callable[[], SessionBroadcaster | None],
                 vote_timeout_s: float = VOTE_TIMEOUT_S) -> None:
        self.runtime = runtime
        self._bridge = bridge_getter
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self.vote_timeout_s = vote_timeout_s
        self.changes = 0
        self.agreement = ChangeAgreement(runtime.site_id, tuple(runtime.session.site_ids),
                                         secrets.token_hex(4))
        self._waiting: dict[str, asyncio.Future[None]] = {}
        self._tasks: set[asyncio.Task[Any]] = set()
        self.last_applied: dict[str, Any] | None = None
        preload_analysis()            # before the first change, in its own process

    def bind_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        """The event loop that runs the agreements (set at start-up); hooks the bridge."""
        self._loop = loop
        bridge = self._bridge()
        if bridge is not None:
            bridge.on_agreement = self.on_agreement
            bridge.on_link_down = self.on_link_down

    # ---------------------------------------------------------------- proposing
    def change_scheme(self, scheme: Any) -> dict[str, Any]:
        """Validate, agree and apply a scheme change."""
        with self._lock:
            base = self.runtime.session
            return self._apply(base, validate_scheme_change(base, scheme))

    def change_gains(self, changes: Mapping[str, Any], force: bool = False) -> dict[str, Any]:
        """Validate, agree and apply gain changes."""
        with self._lock:
            base = self.runtime.session
            return self._apply(base, validate_gain_change(base, changes, bool(force)))

    def change_session(self, new: Session) -> dict[str, Any]:
        """Validate, agree and apply a whole design at once (scheme and every gain: a
        schedule's row), with the checks a peer's proposal gets."""
        with self._lock:
            base = self.runtime.session
            return self._apply(base, validate_remote_change(base, new))

    def change_session(self, new: Any) -> dict[str, Any]:
        """Validate, agree and apply a whole new session (the schedule follower's rows):
        only its scheme and gains may differ, checked as a peer's proposal is."""
        if not isinstance(new, Session):
            raise SessionError("session", "must be a Session")
        with self._lock:
            base = self.runtime.session
            return self._apply(base, validate_remote_change(base, new))

    def apply_remote(self, new: Session) -> None:
        """A plain ``session`` announcement from a peer: refused, since every change must
        be agreed (a ``propose`` frame) and pass this site's checks."""
        raise ChangeRefused(409, f"site {self.runtime.site_id} takes session changes only as "
                                 "agreed proposals, not as announcements")

    def _peers(self) -> tuple[int, ...]:
        return tuple(self.runtime.session.peers(self.runtime.site_id))

    def _apply(self, base: Session, new: Session) -> dict[str, Any]:
        bridge = self._bridge()
        agreed: dict[str, Any] = {"broadcast": False}
        if bridge is None or not self._peers():
            self._apply_here(new, None)
        else:
            down = bridge.links_down()
            if down:
                raise ChangeRefused(503, _link_down_reason(down))
            loop = self._loop
            if loop is None:
                raise ChangeRefused(503, "the site is not serving yet; nothing was changed")
            try:
                if asyncio.get_running_loop() is loop:
                    raise ChangeRefused(500, "a change cannot be agreed from the event loop")
            except RuntimeError:
                pass
            fut = asyncio.run_coroutine_threadsafe(self._agree(base, new), loop)
            try:
                p = fut.result(self.vote_timeout_s + APPLY_LEAD_S + 30.0)
            except concurrent.futures.TimeoutError:
                fut.cancel()
                raise ChangeRefused(503, "the agreement did not finish in time (the site's event "
                                         "loop is stalled); /api/metrics session_changes says "
                                         "whether it was applied") from None
            agreed = {"broadcast": True, "agreed_by": sorted(p.votes), "apply_tick": p.tick}
        ok, radius = stability(new)
        return {"scheme": new.scheme, "fingerprint": new.fingerprint(), "stable": ok,
                "spectral_radius": radius, **agreed}

    async def _agree(self, base: Session, new: Session) -> Proposal:
        bridge = self._bridge()
        ag = self.agreement
        assert bridge is not None
        ag.expire(time.monotonic())
        busy = ag.busy()
        if busy is not None:
            raise ChangeRefused(503, f"another change (from site {busy.origin}) is being agreed; "
                                     "nothing was changed, try again")
        down = bridge.links_down()
        if down:
            raise ChangeRefused(503, _link_down_reason(down))
        if self.runtime.session.fingerprint() != base.fingerprint():
            raise ChangeRefused(409, "the session changed while this change was checked; "
                                     "nothing was changed, try again")
        p, text = ag.propose(base, new, time.monotonic(), self.vote_timeout_s)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[p.pid] = fut
        bridge.send_control(text)
        try:
            await asyncio.wait_for(fut, self.vote_timeout_s)
        except (asyncio.TimeoutError, TimeoutError):
            missing = [s for s in ag.site_ids if s not in p.votes]
            bridge.send_control(ag.abort(p, f"no vote from site(s) {_ids(missing)} within "
                                            f"{self.vote_timeout_s:g} s"))
            raise ChangeRefused(503, f"{p.outcome}; nothing was changed") from None
        finally:
            self._waiting.pop(p.pid, None)
        if p.outcome is None and bridge.links_down():
            ag.abort(p, _link_down_reason(bridge.links_down()))
        if p.outcome is not None:
            bridge.send_control(ag.abort(p, p.outcome))
            status = 409 if "refused" in p.outcome and not p.unavailable else 503
            raise ChangeRefused(status, f"{p.outcome}; nothing was changed at any site")
        tick = apply_tick(time.time(), self.runtime.session.control_period_s)
        bridge.send_control(ag.commit(p, tick))
        await asyncio.shield(self._apply_at(p, new))     # committed: applied here whatever
        return p

    # ---------------------------------------------------------------- voting (event loop)
    def on_agreement(self, peer_id: int, msg: dict[str, Any]) -> None:
        """One agreement frame from ``peer_id`` (the bridge's callback, on the loop)."""
        ag, bridge = self.agreement, self._bridge()
        got = ag.receive(msg, self.runtime.session, time.monotonic())
        if got.reject is not None:
            self.runtime.rejected[f"peer:{got.reject}"] += 1
            return
        if got.forward is not None and bridge is not None:
            bridge.send_control(got.forward, exclude=peer_id)
        if got.vote_on is not None:
            self._spawn(self._vote(got.vote_on))
        if got.commit is not None:
            self._spawn(self._apply_at(got.commit, None))
        if got.aborted is not None:
            log.info("site %d: change %s aborted: %s", self.runtime.site_id, got.aborted.pid,
                     got.aborted.outcome)
        if got.decided is not None:
            fut = self._waiting.get(got.decided.pid)
            if fut is not None and not fut.done():
                fut.set_result(None)
        elif got.forward is not None and msg.get("type") == "vote":
            p = ag.pending.get(str(msg.get("id")))
            if p is not None and p.origin == self.runtime.site_id and ag.all_voted(p):
                fut = self._waiting.get(p.pid)
                if fut is not None and not fut.done():
                    fut.set_result(None)

    def on_link_down(self, peer_id: int) -> None:
        """A link went down: every change not yet committed is aborted everywhere."""
        bridge = self._bridge()
        for p in self.agreement.link_lost(peer_id):
            if bridge is not None:
                bridge.send_control(self.agreement.abort(p, str(p.outcome)))
            fut = self._waiting.get(p.pid)
            if fut is not None and not fut.done():
                fut.set_result(None)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("site %d: an agreement step failed", self.runtime.site_id,
                      exc_info=task.exception())

    async def _vote(self, p: Proposal) -> None:
        ag, bridge = self.agreement, self._bridge()
        current = self.runtime.session
        other = next((q for q in ag.pending.values() if q is not p and q.outcome is None), None)
        down = bridge.links_down() if bridge is not None else []
        problem: str | None = None
        unavailable = other is not None or bool(down)
        if other is not None:
            problem = f"another change (from site {other.origin}) is being agreed"
        elif down:
            problem = _link_down_reason(down)
        elif p.base != current.fingerprint():
            problem = (f"it replaces session {p.base}, but site {self.runtime.site_id} runs "
                       f"{current.fingerprint()}")
        else:
            try:
                await asyncio.to_thread(validate_remote_change, current, p.session)
            except CohapticError as exc:
                problem = str(exc).replace(" (send force: true to apply them anyway)", "")
                self.runtime.rejected["peer:session_refused"] += 1
        if problem is not None:
            log.warning("site %d: refused site %d's change: %s", self.runtime.site_id,
                        p.origin, problem)
        if bridge is not None:
            bridge.send_control(ag.vote(p, problem, unavailable))
        if problem is None and p.outcome is None and self._loop is not None:
            self._loop.call_later(max(0.0, p.deadline_s - time.monotonic()) + 0.1,
                                  self._expire)

    def _expire(self) -> None:
        bridge = self._bridge()
        for p in self.agreement.expire(time.monotonic()):
            if bridge is not None:
                bridge.send_control(self.agreement.abort(p, str(p.outcome)))

    # ---------------------------------------------------------------- applying
    async def _apply_at(self, p: Proposal, new: Session | None) -> None:
        """Apply ``p`` when its tick starts on the shared clock (``new``: as validated
        here; None for a peer's, rebuilt on this site's session)."""
        assert p.tick is not None
        period = self.runtime.session.control_period_s
        at = tick_time_unix_s(p.tick, period)
        delay = at - time.time()
        if delay > 0.0:
            await asyncio.sleep(delay)
        try:
            session = new if new is not None else live_change(self.runtime.session, p.session)
        except SessionError as exc:           # cannot happen after a yes vote; counted
            self.runtime.rejected["peer:session_refused"] += 1
            log.error("site %d: committed change %s not applicable: %s", self.runtime.site_id,
                      p.pid, exc)
            return
        self._apply_here(session, p)

    def _apply_here(self, new: Session, p: Proposal | None) -> None:
        self.runtime.apply_session_change(new)
        self.changes += 1
        if p is not None:
            late_ms = (time.time() - tick_time_unix_s(p.tick or 0,
                                                       new.control_period_s)) * 1e3
            self.last_applied = {"id": p.pid, "origin": p.origin, "tick": p.tick,
                                 "fingerprint": new.fingerprint(), "late_ms": round(late_ms, 3)}
            log.info("site %d: applied change %s from site %d at tick %s (%.1f ms late; "
                     "fingerprint %s)", self.runtime.site_id, p.pid, p.origin, p.tick,
                     late_ms, new.fingerprint())

    def status(self) -> dict[str, Any]:
        """Agreement counters and the last change applied (for ``/api/metrics``)."""
        return {**self.agreement.counts, "applied": self.changes,
                "last_applied": self.last_applied}


def _ids(ids: Any) -> str:
    return ", ".join(str(i) for i in ids)


def _link_down_reason(down: list[int]) -> str:
    return (f"the link to site(s) {_ids(down)} is down: a change must reach every site "
            "(nothing was changed)")
