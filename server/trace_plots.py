"""PNG plots of a simulator trace in the style of the thesis's Figs 7.4/7.5 and 8.6/8.7:
copy positions along the push axis (y) and user forces versus time, one line per site."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["SITE_COLOURS", "plot_trace"]

SITE_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def _plot_per_site(path: Path, t: np.ndarray, series: Sequence[tuple[int, np.ndarray]], *,
                   ylabel: str, title: str, label: str, resting_y_m: float | None = None) -> Path:
    """One line per site against time, in the sites' colours; written to ``path``."""
    fig, ax = plt.subplots(figsize=(8, 4), dpi=110)
    for k, (site_id, y) in enumerate(series):
        ax.plot(t, y, color=SITE_COLOURS[k % len(SITE_COLOURS)], label=label.format(i=site_id))
    if resting_y_m is not None:
        ax.axhline(1e3 * resting_y_m, color="k", linestyle="--", linewidth=1,
                   label="box centre resting on the wall")
    ax.set(xlabel="time (s)", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_trace(columns: Sequence[str], table: np.ndarray, site_ids: Sequence[int], out_dir: Path,
               *, title: str, resting_y_m: float | None = None) -> list[Path]:
    """Write ``positions.png`` and ``forces.png`` into ``out_dir``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t = table[:, columns.index("t_s")]
    col = columns.index
    return [
        _plot_per_site(out_dir / "positions.png", t,
                       [(i, 1e3 * table[:, col(f"box{i}_y_m")]) for i in site_ids],
                       ylabel="box centre y (mm)", title=f"{title}: box copies",
                       label="copy at site {i}", resting_y_m=resting_y_m),
        _plot_per_site(out_dir / "forces.png", t,
                       [(i, table[:, col(f"force{i}_y_n")]) for i in site_ids],
                       ylabel="force on user, y (N)", title=f"{title}: user forces",
                       label="user {i}"),
    ]
