"""A network profile file: a measured path written as TOML, read by site, simulate, optimize.

The ``[profile]`` table holds the path's round trip and jitter in seconds (what the
link emulation and the designs need: thesis Table 2.1's columns) and its loss; the
``[measured]`` table keeps the probe's full statistics for the record. A site given
``--link-profile FILE`` emulates half the round trip each way with the jitter;
``simulate`` and ``optimize`` take the round trip as their ``--rtt-ms``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError
from .stats import PathStats

__all__ = ["PathProfile", "PathProfileError", "load_path_profile", "write_path_profile",
           "profile_from_stats", "looks_like_profile_file", "through_mirror"]


class PathProfileError(CohapticError):
    """A network profile file that cannot be read or holds impossible values."""


@dataclass(frozen=True)
class PathProfile:
    """A path's round trip, jitter and loss (SI units), and where it was measured."""

    name: str
    rtt_s: float
    jitter_rms_s: float
    loss: float = 0.0
    packet_rate_hz: float = 125.0

    def __post_init__(self) -> None:
        for field in ("rtt_s", "jitter_rms_s", "packet_rate_hz"):
            v = getattr(self, field)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise PathProfileError(f"profile {self.name!r}: {field} must be a finite "
                                       f"number >= 0, got {v!r}")
        if not (isinstance(self.loss, (int, float)) and 0.0 <= self.loss < 1.0):
            raise PathProfileError(f"profile {self.name!r}: loss must be in [0, 1), "
                                   f"got {self.loss!r}")


def looks_like_profile_file(text: str) -> bool:
    """A ``--link-profile`` value naming a file rather than a built-in profile."""
    return text.endswith(".toml") or "/" in text


def profile_from_stats(name: str, stats: PathStats, rate_hz: float) -> PathProfile:
    """The profile of a probed path: its mean round trip, RFC 3550 jitter and loss."""
    if stats.received == 0:
        raise PathProfileError(f"profile {name!r}: no probe came back; nothing to write")
    return PathProfile(name, stats.rtt_mean_s, stats.jitter_s, min(stats.loss, 0.999), rate_hz)


def through_mirror(profile: PathProfile) -> PathProfile:
    """The link between two sites that are each ``profile`` away from one mirror: both
    round trips, independent jitters (sqrt 2) and two paths' loss."""
    return PathProfile(f"{profile.name} (site - mirror - site)", 2.0 * profile.rtt_s,
                       math.sqrt(2.0) * profile.jitter_rms_s,
                       1.0 - (1.0 - profile.loss) ** 2, profile.packet_rate_hz)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def write_path_profile(path: str | Path, profile: PathProfile,
                       measured: dict[str, Any] | None = None) -> Path:
    """Write ``profile`` (and the probe's statistics under ``[measured]``) to ``path``."""
    p = Path(path)
    lines = ["# cohaptic network profile (cohaptic probe); seconds, probabilities", "[profile]"]
    for key in ("name", "rtt_s", "jitter_rms_s", "loss", "packet_rate_hz"):
        lines.append(f"{key} = {_toml_value(getattr(profile, key))}")
    if measured:
        lines += ["", "[measured]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in measured.items()]
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def load_path_profile(path: str | Path) -> PathProfile:
    """The ``[profile]`` of a network profile file (one clear line if it is not one)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise PathProfileError(f"network profile {p}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PathProfileError(f"network profile {p}: not TOML ({exc})") from None
    table = data.get("profile")
    if not isinstance(table, dict):
        raise PathProfileError(f"network profile {p}: no [profile] table")
    try:
        return PathProfile(str(table.get("name", p.stem)), table["rtt_s"],
                           table["jitter_rms_s"], table.get("loss", 0.0),
                           table.get("packet_rate_hz", 125.0))
    except KeyError as exc:
        raise PathProfileError(f"network profile {p}: [profile] needs {exc.args[0]}") from None
    except PathProfileError as exc:
        raise PathProfileError(f"network profile {p}: {exc}") from None
