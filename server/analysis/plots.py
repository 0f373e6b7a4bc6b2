"""Bode-style plots of h, g_i and d_i against their ideals (Figs 6.1–6.3, 8.2–8.4).

Why: the measures f1–f3 condense these curves into numbers; the curves show *where* in
frequency a design departs from the ideal object. One PNG per response, free motion on
the left and contact on the right, magnitude over phase, with the band the measures
average over shaded. Matplotlib's Agg backend: no display needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..engine.session import Session
from .measures import DEFAULT_BAND, Band, Responses, responses
from .model import ENVIRONMENTS

__all__ = ["plot_responses", "plot_comparison"]


def _bode(ax_mag, ax_ph, om: np.ndarray, curves: list[tuple[str, np.ndarray, str]]) -> None:
    for label, values, style in curves:
        ax_mag.semilogx(om, 20 * np.log10(np.abs(values)), style, label=label)
        ax_ph.semilogx(om, np.degrees(np.unwrap(np.angle(values))), style, label=label)
    ax_mag.set_ylabel("magnitude (dB)")
    ax_ph.set_ylabel("phase (deg)")
    ax_ph.set_xlabel("Ω (rad/s)")
    ax_mag.grid(True, which="both", alpha=0.3)
    ax_ph.grid(True, which="both", alpha=0.3)


def plot_responses(session: Session, out_dir: str | Path, *, forcing_site: int | None = None,
                   band: Band = DEFAULT_BAND, points: int = 400) -> list[Path]:
    """Write ``h.png``, ``g.png``, ``d.png`` into ``out_dir``; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    nyquist = np.pi / session.links[0].packet_period_s
    log_om = np.logspace(-1, np.log10(nyquist * 0.999), points)
    resp: dict[str, Responses] = {
        env: responses(session, env, forcing_site=forcing_site, omegas=log_om)
        for env in ENVIRONMENTS
    }
    u = resp["free"].forcing_site
    figures = {
        "h": (f"perceived admittance h{u} = v_h{u}/f_h{u}",
              lambda r: [(f"h{u}", r.h, "-"), ("h ideal", r.h_ideal, "k--")]),
        "g": (f"copy positions g_i = x_oi/f_h{u} (only user {u} coupled)",
              lambda r: [*((f"g{i}", g, "-") for i, g in r.g.items()), ("g ideal", r.g_ideal, "k--")]),
        "d": (f"disturbance on copy {u}: d_i = x_oi/f_d (no user coupled)",
              lambda r: [(f"d{i}", d, "-") for i, d in r.d.items()]),
    }
    paths = []
    for key, (title, curves) in figures.items():
        fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
        for col, env in enumerate(ENVIRONMENTS):
            _bode(axes[0, col], axes[1, col], log_om, curves(resp[env]))
            for ax in axes[:, col]:
                ax.axvspan(max(band.lo_rad_s, log_om[0]), band.hi_rad_s, color="0.9", zorder=0)
            axes[0, col].set_title("free motion" if env == "free" else "contact")
        axes[0, 0].legend(loc="best", fontsize="small")
        fig.suptitle(f"{session.name}: {title}; shaded: band of the measures")
        fig.tight_layout()
        path = out / f"{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_comparison(sessions: list[Session], out_dir: str | Path, *,
                    forcing_site: int | None = None, band: Band = DEFAULT_BAND,
                    points: int = 300) -> list[Path]:
    """``compare_h.png``, ``compare_g.png``, ``compare_d.png``: several sessions' (or
    schemes') responses overlaid, as Figs 6.1–6.3 and 8.2–8.4 overlay the three schemes.
    h: the forcing user's admittance; g and d: the forcing side's copy (solid) and the
    mean of the other copies (dashed), one colour per session."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from .model import build_model

    nyquist = min(np.pi / build_model(s, coupled=[]).period_s for s in sessions)
    log_om = np.logspace(-1, np.log10(nyquist * 0.999), points)
    resp = [{env: responses(s, env, forcing_site=forcing_site, omegas=log_om) for env in ENVIRONMENTS}
            for s in sessions]
    colours = [f"C{k}" for k in range(len(sessions))]

    def others(d: dict[int, np.ndarray], u: int) -> np.ndarray:
        return np.mean([v for i, v in d.items() if i != u], axis=0)

    def curves(key: str, r: Responses, name: str, c: str) -> list[tuple[str, np.ndarray, str]]:
        u = r.forcing_site
        if key == "h":
            return [(name, r.h, "-" + c)]
        d = r.g if key == "g" else r.d
        return [(f"{name}: {key}{u}", d[u], "-" + c), (f"{name}: others", others(d, u), "--" + c)]

    titles = {"h": "perceived admittance h = v_h/f_h of the forcing user",
              "g": "copy positions g = x_o/f_h (only the forcing user coupled)",
              "d": "disturbance on the forcing side's copy: d = x_o/f_d (no user coupled)"}
    paths = []
    for key, title in titles.items():
        fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
        for col, env in enumerate(ENVIRONMENTS):
            cs = [cv for s, r, c in zip(sessions, resp, colours)
                  for cv in curves(key, r[env], f"{s.name} ({s.scheme})", c)]
            if key in ("h", "g"):
                ideal = resp[0][env].h_ideal if key == "h" else resp[0][env].g_ideal
                cs.append(("ideal", ideal, "k:"))
            _bode(axes[0, col], axes[1, col], log_om, cs)
            for ax in axes[:, col]:
                ax.axvspan(max(band.lo_rad_s, log_om[0]), band.hi_rad_s, color="0.9", zorder=0)
            axes[0, col].set_title("free motion" if env == "free" else "contact")
        axes[0, 0].legend(loc="best", fontsize="x-small")
        fig.suptitle(f"{title}; shaded: band of the measures")
        fig.tight_layout()
        path = out / f"compare_{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
