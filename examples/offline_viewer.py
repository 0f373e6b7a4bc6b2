"""The offline viewer, headless: a whole simulated session in real time, served by viser.

Starts :class:`~cohaptic.viewer.sim_runtime.SimulatedRuntime` (every site, simulated
hands, the session's delays, in one thread) and the site's browser viewer on a loopback
port, checks that the page is served and that the scene follows the simulation for a few
seconds, then stops. Open the printed URL in a browser while it runs to watch it; the
interactive version is ``python -m cohaptic.viewer``.

    python examples/offline_viewer.py [--seconds S] [--port P]
"""

from __future__ import annotations

import argparse
import socket
import time
import urllib.request

from cohaptic.engine import load_session
from cohaptic.viewer.sim_runtime import SimulatedRuntime
from cohaptic.viewer.viewer import SiteViewer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--port", type=int, default=0, help="default: a free loopback port")
    args = ap.parse_args(argv)

    runtime = SimulatedRuntime(load_session("three-user"), 1, scenario="push-together")
    viewer = SiteViewer(runtime, host="127.0.0.1", port=args.port or _free_port())
    runtime.start()
    viewer.start()
    try:
        print(f"viewer at {viewer.url} for {args.seconds:g} s")
        with urllib.request.urlopen(viewer.url, timeout=10) as page:
            print(f"  page served: HTTP {page.status}, {len(page.read())} bytes")
        first = runtime.latest_snapshot()
        time.sleep(args.seconds)
        last = runtime.latest_snapshot()
        assert first is not None and last is not None
        print(f"  simulated {last.time_s - first.time_s:.2f} s in {args.seconds:g} s; "
              f"box at y = {last.box_pos[1] * 1e3:.1f} mm")
    finally:
        viewer.stop()
        runtime.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
