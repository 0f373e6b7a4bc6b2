"""``cohaptic sweep``: transparency against delay, the figure the thesis lacks (Ch 6, 9.2).

For every round trip of ``--rtt-ms START:STOP:STEP`` and every scheme: the linear model's
spectral radii and f1–f3 (free motion and contact) and a simulated run's RMS discrepancy
and user force, with the session's gains (or, with ``--reoptimize``, gains re-optimised
for that delay by SLSQP). Writes ``sweep.csv`` and ``sweep.png`` into ``--out``. The linear
model needs whole packet periods each way, so every round trip is rounded to a multiple
of two packet periods (16 ms) and the rounded value is the one reported and simulated;
below one period each way the analysis columns are empty. Each design's delay margin (its
own gains at its own delay, every user coupled) is printed and shaded on the radius panel.

    cohaptic sweep --session two-user-ff-prediction --rtt-ms 0:640:32 \\
        --schemes distributed,predictive,ff-predictive --out out/sweep
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
from typing import Any, Callable

from ..engine.errors import CohapticError, SessionError

__all__ = ["register", "parse_range", "sweep_rows", "COLUMNS"]

COLUMNS = ("session", "scheme", "rtt_ms", "rho_free_all", "rho_free_forcing", "rho_contact_all",
           "rho_contact_forcing", "f1_free", "f2_free", "f3_free", "f1_contact", "f2_contact",
           "f3_contact", "sim_rms_discrepancy_m", "sim_peak_discrepancy_m", "sim_rms_user_force_n",
           "sim_stable", "guard_trips")


def register(sub: Any) -> None:
    """Add the ``sweep`` subcommand and its options to the CLI."""
    p = sub.add_parser("sweep", help="transparency and stability against delay (CSV + PNG)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--session", required=True,
                   help="preset name(s) or session TOML file(s), comma-separated")
    p.add_argument("--rtt-ms", required=True, metavar="START:STOP:STEP",
                   help="round trips in ms, STOP included")
    p.add_argument("--schemes", default=None,
                   help="comma-separated schemes (default: each session's own)")
    p.add_argument("--reoptimize", action="store_true",
                   help="re-optimise the gains at every delay (SLSQP from the session's gains)")
    p.add_argument("--passivity", choices=("on", "off"), default=None,
                   help="passivity backstop in the simulated runs (docs/beyond.md)")
    p.add_argument("--force-predictor", choices=("constant", "linear", "coupled"), default=None,
                   help="the predictor's force over the horizon in the simulated runs")
    p.add_argument("--scenario", default="push-together", help="simulated scenario")
    p.add_argument("--duration-s", type=float, default=6.0, help="simulated time per point")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--engine", choices=("fast", "reference"), default="fast",
                   help="simulation engine (the fast one hands what it cannot model to the reference)")
    p.add_argument("--out", default="out/sweep", help="directory for sweep.csv and sweep.png")
    p.set_defaults(func=run)


def parse_range(text: str) -> list[float]:
    """``START:STOP:STEP`` (ms) with STOP included, else a one-line error."""
    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise CohapticError(f"--rtt-ms {text!r}: expected START:STOP:STEP") from None
    if not all(math.isfinite(x) for x in (start, stop, step)) or start < 0 or step <= 0 or stop < start:
        raise CohapticError(f"--rtt-ms {text!r}: need 0 <= START <= STOP and STEP > 0")
    n = int(math.floor((stop - start) / step + 1e-9))
    return [start + k * step for k in range(n + 1)]


def _rounded_rtt_s(session, rtt_ms: float) -> float:
    """The round trip as a whole number of packet periods each way."""
    tt = max(ln.packet_period_s for ln in session.links)
    return 2.0 * round(rtt_ms / 2e3 / tt) * tt


def _analysis(session) -> dict[str, float]:
    from ..analysis import evaluate

    try:
        ev = evaluate(session)
    except SessionError:
        return {}
    fr, co = ev["free"], ev["contact"]
    return {"rho_free_all": fr["spectral_radius"]["all_users"],
            "rho_free_forcing": fr["spectral_radius"]["forcing_user"],
            "rho_contact_all": co["spectral_radius"]["all_users"],
            "rho_contact_forcing": co["spectral_radius"]["forcing_user"],
            "f1_free": fr["f1"], "f2_free": fr["f2"], "f3_free": fr["f3"],
            "f1_contact": co["f1"], "f2_contact": co["f2"], "f3_contact": co["f3"]}


def sweep_rows(session, schemes: list[str], rtts_ms: list[float], *, scenario: str,
               duration_s: float, seed: int = 0, reoptimize: bool = False,
               passivity: bool | None = None, engine: str = "fast",
               force_predictor: str | None = None,
               on_row: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """One row per (scheme, delay): analysis and simulation side by side; ``on_row`` is
    called with each row as it is done (progress)."""
    import dataclasses

    from ..engine.fast import run_batch

    rows = []
    for scheme in schemes:
        base = session.with_scheme(scheme)
        if passivity is not None:
            base = base.replace(passivity=dataclasses.replace(base.passivity, enabled=passivity))
        if force_predictor is not None:
            base = base.replace(force_predictor=force_predictor)
        for rtt_ms in rtts_ms:
            s = base.with_rtt(_rounded_rtt_s(base, rtt_ms))
            if reoptimize and s.links[0].forward.one_way_delay_s > 0:
                from ..analysis.optimize import optimize_gains
                try:
                    s = optimize_gains(s, method="slsqp").session
                except SessionError:
                    pass
            row: dict[str, Any] = {"session": session.name, "scheme": scheme,
                                   "rtt_ms": round(s.links[0].rtt_s * 1e3, 6), **_analysis(s)}
            r = run_batch(s, scenario, seeds=[seed], engine=engine, duration_s=duration_s)[0][0]
            m = r.metrics
            row.update(sim_rms_discrepancy_m=m.rms_discrepancy_m,
                       sim_peak_discrepancy_m=m.peak_discrepancy_m,
                       sim_rms_user_force_n=m.rms_user_force_n, sim_stable=m.stable,
                       guard_trips=sum(r.guard_trips.values()))
            rows.append(row)
            if on_row is not None:
                on_row(row)
    return rows


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write the sweep's rows as CSV (one row per run, the fixed columns)."""
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, restval="")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def margins(session, schemes: list[str]) -> dict[tuple[str, str], Any]:
    """(session, scheme) -> the delay margin (every user coupled) of its own gains at its
    own delay (:mod:`cohaptic.analysis.margins`); schemes the model cannot take are left out."""
    from ..analysis.margins import delay_margin

    out = {}
    for scheme in schemes:
        try:
            out[(session.name, scheme)] = delay_margin(session.with_scheme(scheme), "all_users")
        except SessionError:
            pass
    return out


def plot(path: Path, rows: list[dict[str, Any]], title: str,
         spans: dict[tuple[str, str], Any] | None = None) -> None:
    """Four panels against RTT: spectral radius, f2 + f3, RMS discrepancy, user force;
    ``spans``: each design's delay margin, shaded on the radius panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    keys = sorted({(r["session"], r["scheme"]) for r in rows}, key=lambda k: (k[0], k[1]))
    for key in keys:
        rs = [r for r in rows if (r["session"], r["scheme"]) == key]
        label = key[1] if len({k[0] for k in keys}) == 1 else f"{key[0]} ({key[1]})"
        x = [r["rtt_ms"] for r in rs]

        def col(name: str) -> list[float]:
            return [r.get(name, math.nan) if r.get(name, "") != "" else math.nan for r in rs]

        line, = axes[0, 0].plot(x, col("rho_free_forcing"), "-o", ms=3, label=label)
        axes[0, 0].plot(x, col("rho_free_all"), ":", color=line.get_color())
        m = (spans or {}).get(key)
        if m is not None and m.min_rtt_ms is not None:
            axes[0, 0].axvspan(m.min_rtt_ms, m.max_rtt_ms, color=line.get_color(), alpha=0.08)
        f23 = [a + b for a, b in zip(col("f2_free"), col("f3_free"))]
        f23c = [a + b for a, b in zip(col("f2_contact"), col("f3_contact"))]
        axes[0, 1].plot(x, f23, "-o", ms=3, color=line.get_color(), label=f"{label}, free")
        axes[0, 1].plot(x, f23c, "--", color=line.get_color(), label=f"{label}, contact")
        d = [v * 1e3 for v in col("sim_rms_discrepancy_m")]
        axes[1, 0].semilogy(x, d, "-o", ms=3, color=line.get_color(), label=label)
        bad = [(xx, dd) for xx, dd, r in zip(x, d, rs) if not r["sim_stable"]]
        if bad:
            axes[1, 0].plot(*zip(*bad), "x", color="k", ms=7)
        axes[1, 1].plot(x, col("sim_rms_user_force_n"), "-o", ms=3, color=line.get_color(), label=label)
    axes[0, 0].axhline(1.0, color="k", lw=0.8)
    axes[0, 0].set_ylabel("spectral radius (solid: forcing user, dotted: all)")
    axes[0, 1].set_ylabel("f2 + f3 (linear model)")
    axes[1, 0].set_ylabel("simulated RMS discrepancy (mm); x: unstable")
    axes[1, 1].set_ylabel("simulated RMS user force (N)")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("round-trip delay (ms)")
    axes[0, 0].legend(fontsize=8)
    axes[0, 1].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_row(r: dict[str, Any]) -> None:
    print(f"{r['session']:>24} {r['scheme']:>14} {r['rtt_ms']:7.0f} ms  "
          f"rho {r.get('rho_free_forcing', math.nan):.4f}  "
          f"rms {r['sim_rms_discrepancy_m'] * 1e3:8.2f} mm  "
          f"{'stable' if r['sim_stable'] else 'UNSTABLE'}", flush=True)


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic sweep`` with the parsed ``args``; the exit status."""
    from ..engine.scenarios import SCENARIOS
    from ..engine.session import SCHEMES, load_session

    if args.scenario not in SCENARIOS:
        raise CohapticError(f"--scenario: unknown {args.scenario!r}; choose one of {', '.join(SCENARIOS)}")
    if not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise CohapticError(f"--duration-s: must be > 0, got {args.duration_s}")
    rtts = parse_range(args.rtt_ms)
    schemes = [x.strip() for x in args.schemes.split(",")] if args.schemes else None
    for sc in schemes or []:
        if sc not in SCHEMES or sc == "centralized":
            raise CohapticError(f"--schemes: {sc!r} is not one of distributed, predictive, ff-predictive")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    spans: dict[tuple[str, str], Any] = {}
    passivity = None if args.passivity is None else args.passivity == "on"
    for name in (x.strip() for x in args.session.split(",")):
        session = load_session(name)
        spans.update(margins(session, schemes or [session.scheme]))
        for (sname, scheme), m in spans.items():
            if sname == session.name:
                print(f"{sname:>24} {scheme:>14} stable (model, every user coupled): {m.text()}",
                      flush=True)
        rows += sweep_rows(session, schemes or [session.scheme], rtts, scenario=args.scenario,
                           duration_s=args.duration_s, seed=args.seed,
                           reoptimize=args.reoptimize, passivity=passivity, engine=args.engine,
                           force_predictor=args.force_predictor, on_row=_print_row)
    write_csv(out / "sweep.csv", rows)
    title = (f"{args.session}: {args.scenario}, {args.duration_s:g} s"
             + (", gains re-optimised per delay" if args.reoptimize else ", gains fixed")
             + (f", passivity {args.passivity}" if args.passivity else "")
             + (f", {args.force_predictor} force predictor" if args.force_predictor else ""))
    plot(out / "sweep.png", rows, title, spans)
    print(f"wrote {out / 'sweep.csv'} and {out / 'sweep.png'}")
    return 0
