"""The schedule as a TOML table a session loads: ``[[schedule]]`` rows under one key.

The file names the session it was made for and its :func:`~.schedule.session_key`; a
site refuses a schedule whose key is not its session's. Each row is a band of round
trip, its hold range (hysteresis), the design's scheme and every gain::

    session = "two-user-prediction"
    session_key = "1f0c…"
    delta = 0.99
    hysteresis_s = 0.016

    [[schedule]]
    rtt_lo_s = 0.0
    rtt_hi_s = 0.128
    design = "two-user-prediction"
    scheme = "predictive"
    local = [[1, 2000.0, 29.8], [2, 2000.0, 29.8]]
    pairs = [[1, 2, 47.1, 1.9, 105.7, 9.1], [2, 1, 47.1, 1.9, 105.7, 9.1]]
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..engine.session import SCHEMES
from .schedule import Candidate, Schedule, ScheduleError, ScheduleRow

__all__ = ["load_schedule", "parse_schedule", "schedule_to_doc", "schedule_to_toml"]

_TOP = {"session", "session_key", "delta", "hysteresis_s", "schedule"}
_ROW = {"rtt_lo_s", "rtt_hi_s", "hold_lo_s", "hold_hi_s", "design", "scheme", "backstop",
        "local", "pairs", "objective", "radius_lo", "radius_hi"}


def _finite_or_absent(row: dict[str, Any], key: str, value: float) -> None:
    if math.isfinite(value):
        row[key] = float(value)


def schedule_to_doc(schedule: Schedule) -> dict[str, Any]:
    """The schedule as a TOML document (NaN figures are left out)."""
    rows = []
    for r in schedule.rows:
        lo, hi = r.hold_range_s
        row: dict[str, Any] = {"rtt_lo_s": r.rtt_lo_s, "rtt_hi_s": r.rtt_hi_s,
                               "hold_lo_s": lo, "hold_hi_s": hi,
                               "design": r.design.label, "scheme": r.design.scheme,
                               "backstop": r.backstop}
        for key, v in (("objective", r.objective), ("radius_lo", r.radius_lo),
                       ("radius_hi", r.radius_hi)):
            _finite_or_absent(row, key, v)
        row["local"] = [[int(x[0]), float(x[1]), float(x[2])] for x in r.design.gains["local"]]
        row["pairs"] = [[int(x[0]), int(x[1]), *map(float, x[2:])] for x in r.design.gains["pairs"]]
        rows.append(row)
    return {"session": schedule.session_name, "session_key": schedule.key,
            "delta": schedule.delta, "hysteresis_s": schedule.hysteresis_s, "schedule": rows}


def schedule_to_toml(schedule: Schedule) -> str:
    """TOML text that :func:`parse_schedule` reads back into an equal schedule."""
    import tomli_w

    return tomli_w.dumps(schedule_to_doc(schedule))


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ScheduleError(f"{where}: must be a finite number, got {v!r}")
    return float(v)


def _gain_rows(where: str, v: Any, width: int, ints: int) -> list[list[float]]:
    if not isinstance(v, list) or not v:
        raise ScheduleError(f"{where}: must be a non-empty list of rows")
    out = []
    for k, r in enumerate(v):
        if not isinstance(r, list) or len(r) != width:
            raise ScheduleError(f"{where}[{k}]: must be {width} numbers, got {r!r}")
        vals = []
        for m, x in enumerate(r):
            if m < ints:
                if isinstance(x, bool) or not isinstance(x, int):
                    raise ScheduleError(f"{where}[{k}][{m}]: must be a site id, got {x!r}")
                vals.append(x)
            else:
                g = _num(f"{where}[{k}][{m}]", x)
                if g < 0:
                    raise ScheduleError(f"{where}[{k}][{m}]: a gain must be >= 0, got {x!r}")
                vals.append(g)
        out.append(vals)
    return out


def _parse_row(k: int, t: Any) -> ScheduleRow:
    where = f"row {k}"
    if not isinstance(t, Mapping):
        raise ScheduleError(f"{where}: must be a [[schedule]] table")
    extra = sorted(set(t) - _ROW)
    if extra:
        raise ScheduleError(f"{where}: unknown field {extra[0]!r}")
    for key in ("rtt_lo_s", "rtt_hi_s", "scheme", "local", "pairs"):
        if key not in t:
            raise ScheduleError(f"{where}: {key} missing")
    scheme = t["scheme"]
    if scheme not in SCHEMES:
        raise ScheduleError(f"{where}: unknown scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
    backstop = t.get("backstop", False)
    if not isinstance(backstop, bool):
        raise ScheduleError(f"{where}: backstop must be true or false, got {backstop!r}")
    gains = {"local": _gain_rows(f"{where}: local", t["local"], 3, 1),
             "pairs": _gain_rows(f"{where}: pairs", t["pairs"], 6, 2)}
    opt = {key: _num(f"{where}: {key}", t[key]) for key in
           ("hold_lo_s", "hold_hi_s", "objective", "radius_lo", "radius_hi") if key in t}
    return ScheduleRow(rtt_lo_s=_num(f"{where}: rtt_lo_s", t["rtt_lo_s"]),
                       rtt_hi_s=_num(f"{where}: rtt_hi_s", t["rtt_hi_s"]),
                       design=Candidate(str(t.get("design", scheme)), scheme, gains),
                       backstop=backstop, **opt)


def parse_schedule(doc: Mapping[str, Any]) -> Schedule:
    """A :class:`Schedule` from a parsed document; every fault is one line naming it."""
    extra = sorted(set(doc) - _TOP)
    if extra:
        raise ScheduleError(f"unknown field {extra[0]!r}")
    for key in ("session", "session_key", "schedule"):
        if key not in doc:
            raise ScheduleError(f"{key} missing")
    rows_t = doc["schedule"]
    if not isinstance(rows_t, list):
        raise ScheduleError("schedule: must be a list of [[schedule]] rows")
    rows = tuple(_parse_row(k, t) for k, t in enumerate(rows_t, 1))
    kw = {key: _num(key, doc[key]) for key in ("delta", "hysteresis_s") if key in doc}
    return Schedule(str(doc["session"]), str(doc["session_key"]), rows, **kw)


def load_schedule(path: str | Path) -> Schedule:
    """Read a schedule file (``cohaptic schedule --out``)."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ScheduleError(f"no schedule file {str(p)!r}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScheduleError(f"{p}: invalid TOML: {exc}") from None
    return parse_schedule(doc)
