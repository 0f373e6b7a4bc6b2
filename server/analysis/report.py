"""One trial's recordings from every site, aligned on one clock: the thesis's figures.

A site's recording is its trace CSV (``cohaptic.engine.trace``: its own box copy, hand
and user force per control period) and a JSON sidecar beside it (``NAME.json``: site,
session fingerprint, trial id, clock anchors at start and stop: a loop tick with the
host's monotonic and wall clocks then, and the measured offsets of the peers' monotonic
clocks). :func:`align` puts every site's rows on the first site's clock (the monotonic
clock when all were recorded on one host; across hosts each one's monotonic clock plus
its measured offset to the first site's, else the wall clocks, trusted to NTP) and
resamples them on one grid over the time all were recording. A trace holding several
sites' columns (``cohaptic simulate --out``, the demo) is aligned already.

:func:`summary` gives what Figs 7.4/7.5 and 8.6/8.7 show in numbers: the copy
discrepancy (largest distance between any two copies, RMS and peak) and each user's RMS
force; :func:`plot_report` draws every copy along the push axis (y), each user's force
and the discrepancy against time.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..engine.errors import CohapticError
from ..engine.metrics import discrepancy_series

__all__ = ["Recording", "Aligned", "ReportError", "load_recording", "align", "summary",
           "plot_report", "write_summary", "find_recordings"]

PUSH_AXIS = 1                       # y: the push axis of Figs 7.4/7.5 and 8.6/8.7
_BOX = re.compile(r"^box(\d+)_x_m$")


class ReportError(CohapticError):
    """Recordings that cannot make one report (names the files)."""


@dataclass
class Recording:
    """One recording: its table, the sites whose columns it holds, and its sidecar."""

    path: Path
    columns: list[str]
    table: np.ndarray
    site_ids: list[int]
    meta: dict[str, Any] = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        return self.table[:, self.columns.index(name)]

    def vec(self, stem: str, site: int, unit: str) -> np.ndarray:
        """(rows, 3) of ``{stem}{site}_{x,y,z}_{unit}``."""
        return np.column_stack([self.column(f"{stem}{site}_{a}_{unit}") for a in "xyz"])


@dataclass
class Aligned:
    """Every site's copy and user force on one time grid (s since the common start)."""

    t_s: np.ndarray
    box_m: dict[int, np.ndarray]
    force_n: dict[int, np.ndarray]
    trial: str | None
    clock: str
    files: list[str]


def find_recordings(paths: Sequence[str | Path]) -> list[Path]:
    """The CSV files named, or inside the folders named (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(p.glob("*.csv"))
        elif p.is_file():
            out.append(p)
        else:
            raise ReportError(f"{p}: no such file or folder")
    if not out:
        raise ReportError(f"no recording (*.csv) in {', '.join(map(str, paths))}")
    return out


def load_recording(path: str | Path) -> Recording:
    """A trace CSV and its sidecar (if any); one line naming the file if it is not one."""
    p = Path(path)
    try:
        with p.open(encoding="utf-8") as fh:
            header = fh.readline().strip().split(",")
        table = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ReportError(f"{p}: not a readable trace CSV ({exc})") from None
    sites = [int(m.group(1)) for c in header if (m := _BOX.match(c))]
    if "t_s" not in header or not sites or table.shape[1:] != (len(header),):
        raise ReportError(f"{p}: not a cohaptic trace (needs t_s and box<i>_x_m columns)")
    if table.shape[0] < 2:
        raise ReportError(f"{p}: fewer than two rows")
    meta: dict[str, Any] = {}
    side = p.with_suffix(".json")
    if side.exists():
        try:
            meta = json.loads(side.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ReportError(f"{side}: unreadable sidecar ({exc})") from None
    return Recording(p, header, table, sites, meta)


def _check_one_trial(recs: Sequence[Recording]) -> None:
    for key, what in (("fingerprint", "session"), ("trial", "trial")):
        values = {str(r.meta.get(key)) for r in recs}
        if len(values) > 1:
            listing = "; ".join(f"{r.path} ({what} {r.meta.get(key)})" for r in recs)
            raise ReportError(f"the recordings are of different {what}s: {listing}")
    seen: dict[int, Path] = {}
    for r in recs:
        for s in r.site_ids:
            if s in seen:
                raise ReportError(f"site {s} is in both {seen[s]} and {r.path}")
            seen[s] = r.path


def _row_times(rec: Recording, clock: str, reference: int) -> np.ndarray:
    """Each row's time on the common clock: the loop time mapped through the anchors
    (linearly between the start and the stop anchor, if both), plus, across hosts, the
    measured offset of the reference site's monotonic clock (see the module docstring)."""
    t = rec.column("t_s")
    anchors = [a for a in (rec.meta.get("anchor"), rec.meta.get("anchor_stop")) if a]
    if clock == "trace" or not anchors:
        return t
    key = "wall_s" if clock == "wall" else "monotonic_s"
    if len(anchors) == 2 and anchors[1]["t_s"] > anchors[0]["t_s"]:
        a, b = anchors
        rate = (b[key] - a[key]) / (b["t_s"] - a["t_s"])
    else:
        a, rate = anchors[0], 1.0
    offset = 0.0
    if clock == "offsets" and rec.site_ids[0] != reference:
        offset = float(rec.meta["clock_offsets_s"][str(reference)])
    return a[key] + (t - a["t_s"]) * rate + offset


def align(recs: Sequence[Recording]) -> Aligned:
    """Every site's rows on one grid over the span all were recording."""
    if not recs:
        raise ReportError("no recording")
    _check_one_trial(recs)
    if len(recs) == 1:
        clock = "trace"
    elif any("anchor" not in r.meta for r in recs):
        missing = [str(r.path) for r in recs if "anchor" not in r.meta]
        raise ReportError(f"no clock anchor (sidecar JSON) for {', '.join(missing)}: "
                          "recordings of separate sites need one to be aligned")
    else:
        hosts = {r.meta.get("host") for r in recs}
        reference = recs[0].site_ids[0]
        measured = all(str(reference) in r.meta.get("clock_offsets_s", {})
                       for r in recs[1:])
        clock = ("monotonic" if len(hosts) == 1 and None not in hosts
                 else "offsets" if measured else "wall")
    reference = recs[0].site_ids[0]
    times = [_row_times(r, clock, reference) for r in recs]
    start, end = max(t[0] for t in times), min(t[-1] for t in times)
    if end <= start:
        raise ReportError("the recordings do not overlap in time: "
                          + ", ".join(f"{r.path} [{t[0]:.3f}, {t[-1]:.3f}] s"
                                      for r, t in zip(recs, times)))
    dt = float(np.median(np.diff(times[0])))
    grid = start + dt * np.arange(int(np.floor((end - start) / dt + 1e-6)) + 1)
    box, force = {}, {}
    for r, t in zip(recs, times):
        for s in r.site_ids:
            box[s] = np.column_stack([np.interp(grid, t, c) for c in r.vec("box", s, "m").T])
            force[s] = np.column_stack([np.interp(grid, t, c) for c in r.vec("force", s, "n").T])
    order = sorted(box)
    return Aligned(grid - start, {s: box[s] for s in order}, {s: force[s] for s in order},
                   recs[0].meta.get("trial"), clock, [str(r.path) for r in recs])


def summary(al: Aligned) -> dict[str, Any]:
    """RMS and peak copy discrepancy, and per site its RMS user force and its copy's RMS
    distance to the farthest other copy (m, N)."""
    sites = list(al.box_m)
    d = discrepancy_series([al.box_m[s] for s in sites])
    per_site = {}
    for s in sites:
        others = [np.linalg.norm(al.box_m[s] - al.box_m[o], axis=1) for o in sites if o != s]
        far = np.max(others, axis=0) if others else np.zeros_like(al.t_s)
        f = np.linalg.norm(al.force_n[s], axis=1)
        per_site[str(s)] = {"rms_user_force_n": float(np.sqrt(np.mean(f ** 2))),
                            "rms_discrepancy_m": float(np.sqrt(np.mean(far ** 2))),
                            "peak_discrepancy_m": float(far.max())}
    return {"trial": al.trial, "clock": al.clock, "files": al.files, "sites": sites,
            "duration_s": float(al.t_s[-1]), "rows": int(al.t_s.size),
            "rms_discrepancy_m": float(np.sqrt(np.mean(d ** 2))),
            "peak_discrepancy_m": float(d.max()), "per_site": per_site}


def write_summary(doc: dict[str, Any], out_dir: Path) -> list[Path]:
    """``summary.json`` and ``summary.csv`` (one row per site) in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / "summary.json"
    js.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    lines = ["site,rms_user_force_n,rms_discrepancy_m,peak_discrepancy_m"]
    lines += [f"{s},{v['rms_user_force_n']:.6g},{v['rms_discrepancy_m']:.6g},"
              f"{v['peak_discrepancy_m']:.6g}" for s, v in doc["per_site"].items()]
    lines.append(f"all,,{doc['rms_discrepancy_m']:.6g},{doc['peak_discrepancy_m']:.6g}")
    csv = out_dir / "summary.csv"
    csv.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return [js, csv]


def plot_report(al: Aligned, out_dir: Path, *, title: str) -> list[Path]:
    """``positions.png`` (every copy along y), ``forces.png`` (each user's force along y)
    and ``discrepancy.png`` in ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
    out_dir.mkdir(parents=True, exist_ok=True)
    d = discrepancy_series(list(al.box_m.values()))
    panels = [("positions.png", "box centre y (mm)", "box copies",
               [(f"copy at site {s}", 1e3 * b[:, PUSH_AXIS]) for s, b in al.box_m.items()]),
              ("forces.png", "force on user, y (N)", "user forces",
               [(f"user {s}", f[:, PUSH_AXIS]) for s, f in al.force_n.items()]),
              ("discrepancy.png", "copy discrepancy (mm)", "largest distance between copies",
               [("discrepancy", 1e3 * d)])]
    paths = []
    for name, ylabel, what, series in panels:
        fig, ax = plt.subplots(figsize=(8, 3.6), dpi=80)
        for k, (label, y) in enumerate(series):
            ax.plot(al.t_s, y, color=colours[k % len(colours)], label=label, linewidth=1.2)
        ax.set(xlabel="time (s)", ylabel=ylabel, title=f"{title}: {what}")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / name)
        plt.close(fig)
        paths.append(out_dir / name)
    return paths
