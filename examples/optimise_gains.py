"""Evaluate a two-user session's transparency, then redesign its gains for another delay.

Reads the transparency measures f1-f3 and the spectral radii of the linear multi-rate
model (thesis Ch 4, 6) for the ``two-user-ff-prediction`` preset (176 ms round trip),
moves the sites closer (144 ms; whole 8 ms packet periods each way, as the model needs)
and redesigns the gains there by goal programming (eq. 6.1 under the f1 targets and
spectral radius < 0.99), a few SLSQP iterations from the preset's gains. Writes the
resulting session as TOML, which ``cohaptic simulate`` and ``cohaptic site`` load as is.

    python examples/optimise_gains.py [OUT.toml] [--maxiter N]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cohaptic.analysis import evaluate, optimize_gains
from cohaptic.engine import load_session, session_to_toml


def _line(name: str, ev: dict) -> str:
    f, c = ev["free"], ev["contact"]
    return (f"{name}: free f1 {f['f1']:.3f} f2 {f['f2']:.3f} f3 {f['f3']:.3f}, "
            f"contact f1 {c['f1']:.3f} f2 {c['f2']:.3f} f3 {c['f3']:.3f}, "
            "spectral radii " + ", ".join(f"{k} {v:.4f}" for k, v in f["spectral_radius"].items()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", type=Path, default=Path("example-gains.toml"))
    ap.add_argument("--rtt-ms", type=float, default=144.0)
    ap.add_argument("--maxiter", type=int, default=8)
    args = ap.parse_args(argv)

    preset = load_session("two-user-ff-prediction")
    print(_line("preset gains, preset delay", evaluate(preset)))
    longer = preset.with_rtt(args.rtt_ms / 1e3)
    print(_line(f"preset gains, RTT {args.rtt_ms:g} ms", evaluate(longer)))

    result = optimize_gains(longer, method="slsqp", maxiter=args.maxiter)
    print(_line(f"designed gains, RTT {args.rtt_ms:g} ms", result.evaluation))
    print(f"objective {result.start_objective:.4f} -> {result.objective:.4f} "
          f"(feasible: {result.feasible}, {result.evaluations} evaluations, {result.wall_s:.1f} s)")
    for name, value in zip(result.names, result.gains):
        print(f"  {name} = {value:.4g}")
    args.out.write_text(session_to_toml(result.session))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
