"""``python -m cohaptic.viewer``: watch a simulated session in the browser, no network needed.

Runs one scenario of a session through the engine's simulator at real time (every site,
the session's delays) and serves the viewer of one site on loopback::

    .venv/bin/python -m cohaptic.viewer --session two-user-prediction --scenario push-to-wall
    # then open http://127.0.0.1:8081/

Scheme and gain changes from the GUI are validated by ``cohaptic.site.session_control``
as on a real site.
"""

from __future__ import annotations

import argparse
import sys
import time

from ..engine import load_session
from ..engine.errors import CohapticError
from ..engine.scenarios import SCENARIOS
from .sim_runtime import SimulatedRuntime
from .viewer import SiteViewer


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cohaptic.viewer", description=__doc__.split("\n")[0])
    ap.add_argument("--session", default="two-user-prediction", help="preset name or TOML path")
    ap.add_argument("--scenario", default="push-together", choices=SCENARIOS)
    ap.add_argument("--site", type=int, default=1, help="the site whose view is shown")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=None, help="default 8080 + site id")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: run)")
    args = ap.parse_args(argv)
    try:
        session = load_session(args.session)
        runtime = SimulatedRuntime(session, args.site, scenario=args.scenario)
    except (CohapticError, ValueError) as exc:
        print(f"python -m cohaptic.viewer: error: {exc}", file=sys.stderr)
        return 2
    viewer = SiteViewer(runtime, host=args.host, port=args.port or 8080 + args.site)
    runtime.start()
    viewer.start()
    print(f"viewer of site {args.site} ({args.scenario}, {session.name}): {viewer.url}   "
          f"(read-only until unlocked with the viewer key {viewer.key})", flush=True)
    try:
        end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
        while time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
        runtime.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
