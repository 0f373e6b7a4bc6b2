"""The trace: every copy, HIP and user force at the control rate, in one table.

Format (``docs/engine.md``): a CSV file with one header line and one row per control
period. Columns: ``t_s``, then for each site ``i`` in session order
``box{i}_x_m box{i}_y_m box{i}_z_m hip{i}_x_m hip{i}_y_m hip{i}_z_m
force{i}_x_n force{i}_y_n force{i}_z_n contact{i} wall{i}`` (force = rendered to user i;
contact = user i touches copy i; wall = copy i touches the wall). Loading::

    numpy:  np.genfromtxt(path, delimiter=",", names=True)
    pandas: pd.read_csv(path)

This module only builds the table (numpy, no I/O); :func:`write_csv` is the one writer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["TraceRecorder", "trace_columns", "trace_row", "write_csv", "read_csv"]

_PER_SITE = ("box{i}_x_m", "box{i}_y_m", "box{i}_z_m", "hip{i}_x_m", "hip{i}_y_m", "hip{i}_z_m",
             "force{i}_x_n", "force{i}_y_n", "force{i}_z_n", "contact{i}", "wall{i}")


def trace_columns(site_ids: Sequence[int]) -> list[str]:
    """The trace's column names for ``site_ids`` in that order (see the module docstring)."""
    return ["t_s"] + [c.format(i=i) for i in site_ids for c in _PER_SITE]


def trace_row(t_s: float, sites: Sequence) -> list[float]:
    """One row at ``t_s`` from ``sites`` (objects with box_pos, hip_pos, user_force,
    contact, wall_contact), in :func:`trace_columns` order."""
    row = [t_s]
    for s in sites:
        row += s.box_pos
        row += s.hip_pos
        row += s.user_force
        row.append(1.0 if s.contact else 0.0)
        row.append(1.0 if s.wall_contact else 0.0)
    return row


class TraceRecorder:
    """Preallocated rows, filled once per tick from the sites' state."""

    def __init__(self, site_ids: Sequence[int], n_ticks: int) -> None:
        self.site_ids = list(site_ids)
        self.columns = trace_columns(self.site_ids)
        self.data = np.zeros((n_ticks, len(self.columns)))
        self.rows = 0

    def record(self, t_s: float, sites: Sequence) -> None:
        """One row from ``sites`` (objects with box_pos, hip_pos, user_force, contact,
        wall_contact), in ``site_ids`` order."""
        if self.rows >= self.data.shape[0]:
            return
        self.data[self.rows] = trace_row(t_s, sites)
        self.rows += 1

    @property
    def table(self) -> np.ndarray:
        """The rows recorded so far, shape (rows, columns)."""
        return self.data[: self.rows]

    def column(self, name: str) -> np.ndarray:
        """One column of :attr:`table` by name."""
        return self.table[:, self.columns.index(name)]

    def positions(self, kind: str, site_id: int) -> np.ndarray:
        """(rows, 3) array of ``kind`` = "box" | "hip" | "force" for one site."""
        k = self.columns.index(f"{kind}{site_id}_x_{'n' if kind == 'force' else 'm'}")
        return self.table[:, k:k + 3]


def write_csv(path: str | Path, columns: Sequence[str], table: np.ndarray) -> Path:
    """Write ``table`` under a header of ``columns`` (the trace format); returns the path."""
    path = Path(path)
    np.savetxt(path, table, delimiter=",", header=",".join(columns), comments="", fmt="%.9g")
    return path


def read_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """(columns, table) of a trace CSV written by :func:`write_csv`."""
    path = Path(path)
    with path.open() as fh:
        columns = fh.readline().strip().split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return columns, table
