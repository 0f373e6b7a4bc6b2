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


def plot_trace(columns: Sequence[str], table: np.ndarray, site_ids: Sequence[int], out_dir: Path,
               *, title: str, resting_y_m: float | None = None) -> list[Path]:
    """Write ``positions.png`` and ``forces.png`` into ``out_dir``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t = table[:, columns.index("t_s")]
    paths = []
    fig, ax = plt.subplots(figsize=(8, 4), dpi=110)
    for k, i in enumerate(site_ids):
        ax.plot(t, 1e3 * table[:, columns.index(f"box{i}_y_m")], color=SITE_COLOURS[k % 8],
                label=f"copy at site {i}")
    if resting_y_m is not None:
        ax.axhline(1e3 * resting_y_m, color="k", linestyle="--", linewidth=1,
                   label="box centre resting on the wall")
    ax.set(xlabel="time (s)", ylabel="box centre y (mm)", title=f"{title}: box copies")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "positions.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4), dpi=110)
    for k, i in enumerate(site_ids):
        ax.plot(t, table[:, columns.index(f"force{i}_y_n")], color=SITE_COLOURS[k % 8],
                label=f"user {i}")
    ax.set(xlabel="time (s)", ylabel="force on user, y (N)", title=f"{title}: user forces")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "forces.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths
