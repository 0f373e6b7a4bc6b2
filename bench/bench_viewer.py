"""Does the browser viewer slow the haptic loop? Loop lateness with 0, 1 and 5 viewers.

One site (``SiteRuntime``, its loop in its own process, a simulated user) and its
``SiteViewer`` run in this process. Conditions: no viewer; the viewer with 0 clients;
1 and 5 raw websocket clients on the viser port (they announce a camera, so viser counts
them as viewers, and receive every update without rendering: the server side of a
viewer, as when the browsers run on the users' own machines); and 1 headless Chromium
page (Debian's chromium, SwiftShader WebGL) rendering the scene on this machine's CPU
(five software-rendering browsers do not fit on a 2-core machine); then the viewer as
``cohaptic site`` runs it, in a process of its own (``ViewerProcess``), with 1 and 5 raw
clients. In each, the loop's lateness p99 over its last 1000 ticks is sampled once a
second, this process's event-loop lag is probed (the site's main process: what the peer
bridge waits for), and the viewer's achieved scene update rate is read from its stats. The thesis ran graphics at 32 frames/s (Ch 7.1.4); the viewer
aims at 50 updates/s and must reach at least 30 with clients connected.

    .venv/bin/python -m bench.bench_viewer [--seconds 8] [--realtime]
    .venv/bin/python -m bench.bench_viewer --frame-cost [--frames 2000]

``--frame-cost`` measures instead, in this process, the CPU time of the viewer's thread
for one frame in which every node moves and for one push of the plots, through viser's
public setters ("before") and with the direct writes (``cohaptic.viewer.direct_writes``,
"after"), and prints the ratio (one raw client connected, so frames are drawn; the CPU of
viser's event-loop thread that sends them is not in these numbers).

On a shared 2-core machine the absolute lateness mostly reflects the other load; what
matters is the difference between conditions.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import time
from typing import Any

from bench.common import percentiles, write_report

MAX_FRAMES = 1_000_000

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _sample(runtime: Any, viewer: Any, seconds: float) -> dict[str, Any]:
    """Once a second: the loop's lateness p99 (last 1000 ticks) and the viewer's rate; and
    this process's event-loop lag over the condition (the site's main process: the
    bridge's loop, which an in-process viewer shares the GIL with)."""
    from cohaptic.site.api.lag_probe import LagProbe

    p99, p50, rates, clients = [], [], [], []
    end = time.monotonic() + seconds
    await asyncio.sleep(1.0)                       # let the previous condition's window pass
    probe = LagProbe()
    probe.start()
    while time.monotonic() < end:
        await asyncio.sleep(1.0)
        st = runtime.loop_stats()
        p99.append(st["lateness_p99_ms"])
        p50.append(st["lateness_p50_ms"])
        if viewer is not None:
            vs = viewer.stats()
            rates.append(vs["update_hz"])
            clients.append(vs["clients"])
    probe.stop()
    lag = probe.summary()
    out: dict[str, Any] = {
        "event_loop_lag_p99_ms": lag["lag_p99_ms"], "event_loop_lag_max_ms": lag["lag_max_ms"],
        "lateness_p99_ms_median": statistics.median(p99),
        "lateness_p99_ms_worst": max(p99),
        "lateness_p50_ms_median": statistics.median(p50),
        "samples": len(p99),
    }
    if viewer is not None:
        out["viewer_update_hz_median"] = statistics.median(rates)
        out["viewer_update_hz_min"] = min(rates)
        out["clients"] = max(clients)
    return out


async def _run(seconds: float, realtime: bool) -> dict[str, Any]:
    from playwright.async_api import async_playwright

    from cohaptic.engine import load_session
    from cohaptic.site.runtime import SiteRuntime
    from cohaptic.viewer import SiteViewer
    from cohaptic.site.session_control import SessionControl
    from cohaptic.viewer.headless import launch_options, raw_viewer_client
    from cohaptic.viewer.process import ViewerProcess

    session = load_session("two-user-prediction")
    runtime = SiteRuntime(session, 1, device="sim", realtime=realtime)
    await runtime.start()
    results: dict[str, Any] = {"session": session.name, "seconds_per_condition": seconds,
                               "realtime_requested": realtime}
    viewer = None
    try:
        results["realtime_granted"] = bool(runtime.loop_stats().get("realtime"))
        results["no_viewer"] = await _sample(runtime, None, seconds)
        print("no viewer:", results["no_viewer"], flush=True)
        viewer = SiteViewer(runtime, port=_free_port())
        viewer.start()
        results["viewer_0_clients"] = await _sample(runtime, viewer, seconds)
        print("viewer, 0 clients:", results["viewer_0_clients"], flush=True)
        for n in (1, 5):
            stop = asyncio.Event()
            raw = [asyncio.create_task(raw_viewer_client(viewer.port, stop)) for _ in range(n)]
            key = f"viewer_{n}_raw_client" + ("s" if n > 1 else "")
            results[key] = await _sample(runtime, viewer, seconds)
            stop.set()
            results[key]["raw_messages_received"] = await asyncio.gather(*raw)
            print(f"viewer, {n} raw websocket client(s):", results[key], flush=True)
        async with async_playwright() as p:
            browser = await p.chromium.launch(**launch_options())
            page = await browser.new_page(viewport={"width": 800, "height": 520})
            await page.goto(viewer.url)
            await page.get_by_text("Links", exact=True).first.wait_for(timeout=120_000)
            results["viewer_1_chromium"] = await _sample(runtime, viewer, seconds)
            print("viewer, 1 chromium page:", results["viewer_1_chromium"], flush=True)
            await browser.close()
        viewer.stop()
        viewer = None
        # as cohaptic site runs it: the viewer in a process of its own
        proc = ViewerProcess(runtime, port=_free_port(), token="bench-viewer-token-0123",
                             session_control=SessionControl(runtime, lambda: None))
        await proc.start()
        try:
            for n in (1, 5):
                stop = asyncio.Event()
                raw = [asyncio.create_task(raw_viewer_client(proc.port, stop)) for _ in range(n)]
                key = f"viewer_process_{n}_raw_client" + ("s" if n > 1 else "")
                results[key] = await _sample(runtime, proc, seconds)
                stop.set()
                results[key]["raw_messages_received"] = await asyncio.gather(*raw)
                print(f"viewer process, {n} raw websocket client(s):", results[key], flush=True)
        finally:
            await proc.stop()
    finally:
        if viewer is not None:
            viewer.stop()
        await runtime.stop()
    return results


def frame_count(text: str) -> int:
    """``--frames``: an integer 1 .. 1e6 (argparse turns the ValueError into a usage error)."""
    try:
        n = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 1 <= n <= MAX_FRAMES:
        raise argparse.ArgumentTypeError(f"must be 1 .. {MAX_FRAMES}, got {n}")
    return n


def _wait_for(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(what)
        time.sleep(0.02)


def _cost_us(call: Any, n: int) -> list[float]:
    """The viewer thread's CPU time (µs) of each of ``n`` calls of ``call(k)``."""
    out = []
    clock = time.thread_time_ns
    for k in range(n):
        t0 = clock()
        call(k)
        out.append((clock() - t0) / 1e3)
    return out


def _frame_cost_of(direct: bool, frames: int) -> dict[str, Any]:
    """Per-frame and per-plot-push CPU (µs) of a thread-less viewer, one raw client."""
    from cohaptic.engine import load_session
    from cohaptic.viewer import SiteViewer
    from cohaptic.viewer.headless import RawViewerClients
    from cohaptic.viewer.scripted import ScriptedRuntime, moving_snapshot

    session = load_session("three-user")           # the most nodes: two peers
    runtime = ScriptedRuntime(session, 1)
    viewer = SiteViewer(runtime, port=_free_port(), direct_writes=direct)
    viewer.start(thread=False)
    try:
        with RawViewerClients(viewer.port, 1):
            _wait_for(lambda: viewer.server.get_clients(), 60.0, "the raw client did not connect")
            warm = min(200, frames)
            state = {"k": 0}

            def one_frame(_: int) -> None:
                state["k"] += 1
                runtime.publish(moving_snapshot(session, 1, state["k"]))
                viewer.frame(state["k"] - 1)

            _cost_us(one_frame, warm + viewer.panel.history.capacity)   # warm, fill the plots
            frame_us = _cost_us(one_frame, frames)
            plot_us = _cost_us(lambda _: viewer.panel.refresh_plots(), max(1, frames // 5))
        w = viewer.writes
        return {"direct": w.direct, "frame_us": percentiles(frame_us),
                "plot_push_us": percentiles(plot_us), "positions_sent": w.sent,
                "positions_held": w.held}
    finally:
        viewer.stop()


def frame_cost(frames: int) -> dict[str, Any]:
    """Public setters (before) against direct writes (after); ratios of the medians."""
    before = _frame_cost_of(False, frames)
    after = _frame_cost_of(True, frames)
    ratio = after["frame_us"]["p50"] / before["frame_us"]["p50"]
    plot_ratio = after["plot_push_us"]["p50"] / before["plot_push_us"]["p50"]
    return {"frames": frames, "session": "three-user", "public_setters": before,
            "direct_writes": after, "frame_cost_ratio": ratio, "plot_push_ratio": plot_ratio}


def _print_frame_cost(r: dict[str, Any]) -> None:
    for key in ("public_setters", "direct_writes"):
        f, p = r[key]["frame_us"], r[key]["plot_push_us"]
        print(f"{key:>15}: frame p50 {f['p50']:7.1f} µs p99 {f['p99']:7.1f} µs; "
              f"plot push p50 {p['p50']:7.1f} µs p99 {p['p99']:7.1f} µs")
    print(f"direct / public: frame {r['frame_cost_ratio']:.2f}x, plot push "
          f"{r['plot_push_ratio']:.2f}x")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="measurement time per condition")
    ap.add_argument("--realtime", action="store_true",
                    help="run the loop under SCHED_FIFO (as cohaptic site --realtime)")
    ap.add_argument("--frame-cost", action="store_true",
                    help="measure the CPU of one frame (every node moving) and one plot push, "
                         "public setters against direct writes, in this process")
    ap.add_argument("--frames", type=frame_count, default=2000,
                    help=f"frames measured by --frame-cost (1 .. {MAX_FRAMES})")
    args = ap.parse_args(argv)
    if args.frame_cost:
        r = frame_cost(args.frames)
        _print_frame_cost(r)
        write_report("viewer-frame-cost", r)
        return 0
    results = asyncio.run(_run(args.seconds, args.realtime))
    for key in ("no_viewer", "viewer_0_clients", "viewer_1_raw_client", "viewer_5_raw_clients",
                "viewer_1_chromium", "viewer_process_1_raw_client",
                "viewer_process_5_raw_clients"):
        r = results.get(key, {})
        rate = r.get("viewer_update_hz_median")
        print(f"{key:>28}: loop lateness p99 {r.get('lateness_p99_ms_median', float('nan')):7.3f} ms "
              f"(worst {r.get('lateness_p99_ms_worst', float('nan')):7.3f}); this event loop's "
              f"lag p99 {r.get('event_loop_lag_p99_ms') or float('nan'):6.1f} max "
              f"{r.get('event_loop_lag_max_ms') or float('nan'):6.1f} ms"
              + (f", viewer {rate:5.1f} updates/s" if rate is not None else ""))
    write_report("viewer-realtime" if args.realtime else "viewer", results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
