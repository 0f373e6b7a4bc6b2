"""A schedule drawn against round trip: each row's gains and objective, and its bands.

Why: the table says which design runs where; the plot shows how the gains step between
bands and where the backstop takes over (shaded). Matplotlib's Agg backend.
"""

from __future__ import annotations

from pathlib import Path

from .schedule import Schedule

__all__ = ["plot_schedule"]

_PAIR_NAMES = ("ko", "bo", "k12", "b12")


def plot_schedule(schedule: Schedule, path: str | Path) -> Path:
    """Write the plot to ``path`` (PNG) and return it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_k, ax_b, ax_j) = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for row in schedule.rows:
        lo, hi = row.rtt_lo_s * 1e3, row.rtt_hi_s * 1e3
        local = row.design.gains["local"][0]
        pair = row.design.gains["pairs"][0]
        ko, bo, k, b = pair[2:6]
        for ax, values in ((ax_k, (("k11", local[1] / 10), ("ko", ko), ("k12", k))),
                           (ax_b, (("b11", local[2]), ("bo", bo), ("b12", b)))):
            for (name, v), colour in zip(values, ("C0", "C1", "C2")):
                ax.hlines(v, lo, hi, colors=colour, label=name if row is schedule.rows[0] else None)
        if row.objective == row.objective:   # not NaN
            ax_j.hlines(row.objective, lo, hi, colors="k")
        ax_j.text((lo + hi) / 2, 0.02, row.design.label, rotation=90, fontsize=7,
                  transform=ax_j.get_xaxis_transform(), ha="center", va="bottom")
        for ax in (ax_k, ax_b, ax_j):
            ax.axvline(lo, color="0.8", lw=0.5)
            if row.backstop:
                ax.axvspan(lo, hi, color="C3", alpha=0.12)
    ax_k.set_ylabel("stiffness (N/m; k11/10)")
    ax_b.set_ylabel("damping (N·s/m)")
    ax_j.set_ylabel("eq 6.1 at band start")
    ax_j.set_xlabel("round trip (ms); shaded: passivity backstop")
    ax_k.legend(loc="upper right", fontsize=8)
    ax_b.legend(loc="upper right", fontsize=8)
    ax_k.set_title(f"schedule for {schedule.session_name}")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
