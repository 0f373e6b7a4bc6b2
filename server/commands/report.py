"""``cohaptic report DIR... --out DIR``: one trial's recordings from every site aligned on
one clock, drawn as the thesis's figures (every copy along the push axis, each user's
force, the copy discrepancy: Figs 7.4/7.5, 8.6/8.7), with a summary as CSV and JSON."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``report`` subcommand."""
    p = subparsers.add_parser(
        "report", help="align the sites' recordings of one trial and draw the thesis's figures",
        description="Align the recordings (trace CSV + JSON sidecar) of one trial from every "
                    "site and write positions.png, forces.png, discrepancy.png, summary.csv "
                    "and summary.json.")
    p.add_argument("inputs", nargs="+", metavar="DIR|CSV",
                   help="recording files, or folders holding them (every *.csv)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.add_argument("--title", default=None, help="the figures' title (default: the trial id)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..analysis.report import align, find_recordings, load_recording, plot_report, \
        summary, write_summary

    recs = [load_recording(p) for p in find_recordings(args.inputs)]
    aligned = align(recs)
    doc = summary(aligned)
    title = args.title or (f"trial {aligned.trial}" if aligned.trial else recs[0].path.stem)
    files = plot_report(aligned, args.out, title=title) + write_summary(doc, args.out)
    print(f"{len(recs)} recording(s), sites {', '.join(map(str, doc['sites']))}, "
          f"{doc['duration_s']:.2f} s aligned on the {doc['clock']} clock")
    print(f"copy discrepancy: RMS {doc['rms_discrepancy_m'] * 1e3:.2f} mm, "
          f"peak {doc['peak_discrepancy_m'] * 1e3:.2f} mm")
    for s, v in doc["per_site"].items():
        print(f"  site {s}: RMS user force {v['rms_user_force_n']:.3f} N, "
              f"RMS distance to the farthest copy {v['rms_discrepancy_m'] * 1e3:.2f} mm")
    for f in files:
        print(f"wrote {f}")
    return 0
