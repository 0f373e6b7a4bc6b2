"""Three-site mesh under load: loop lateness, CPU per site, bridge latency over emulation.

Starts the three sites of ``cohaptic demo`` (three-user session, ``--emulate-links``,
``--device sim``) on free loopback ports, attaches a watching client to each site's
viewer (it announces a camera, so the viewer streams its scene at 50 Hz) when the viewer
is installed, sends 100 API requests/s (state, peers, metrics, round robin over the
sites) for ``--seconds`` (20 s), makes one live session change half-way, and runs the
bare reference loop (:mod:`bench.bare_loop`: the same scheduler doing no work) beside
them for the same seconds. It reports:

- loop lateness: p50/p99/p99.9/max of each 1-s window the loop publishes (the median
  window and the worst), and the share of ticks more than 1 ms late over the run (from
  the loop's own counters); targets p99 ≤ 0.5 ms, ≤ 1 % of ticks > 1 ms late;
- the bare loop's lateness in the same run, and each site's median-window p99 as a ratio
  to the bare loop's (``lateness_p99_ratio_to_bare``; target ≤ 1.5);
- CPU per site (site process and every child: loop, viewer, analysis worker, psutil),
  split by process; target ≤ 30 % of a core;
- each main process's event-loop lag (``/api/metrics`` ``event_loop``): the worst since
  the site started and during the run (target ≤ 20 ms), beside the same probe's on an
  idle asyncio loop in a process of its own (the machine's share of it);
- bridge latency added over the emulated delay, per link: every RTT sample of the run
  (the bridge keeps the last ~20 s) minus the emulated RTT, and half of it as the
  per-direction figure; targets p50 ≤ 0.5 ms, p99 ≤ 3 ms;
- API latency of the 100 req/s load.

``.venv/bin/python -m bench.bench_mesh [--seconds 20] [--realtime]``; the JSON goes to
``bench/results/mesh.json`` (``mesh_realtime.json`` with ``--realtime``: every site's loop
and the bare loop under SCHED_FIFO).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import importlib.util
import multiprocessing
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import psutil

from bench.bare_loop import BareEventLoop, BareLoop
from bench.common import percentiles, write_report
from cohaptic.commands.demo import ProcessGroupSupervisor, free_port_block, site_commands

IDS = (1, 2, 3)
API_RATE_HZ = 100.0
TOKEN = "bench-mesh-token-0123456789"


async def _wait_ready(client: httpx.AsyncClient, urls: list[str], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            peers = [(await client.get(u + "/api/peers", timeout=2.0)).json() for u in urls]
            if all(p["connected"] and p["rtt_median_ms"] is not None for ps in peers for p in ps):
                return
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        await asyncio.sleep(0.5)
    raise RuntimeError("the mesh did not come up")


async def _viewer_client(port: int, stop: asyncio.Event, counts: dict[int, int]) -> None:
    """A watching viewer client (a camera announced: viser streams it every update)."""
    from cohaptic.viewer.headless import raw_viewer_client

    try:
        counts[port] = await raw_viewer_client(port, stop)
    except Exception as exc:      # the viewer is optional; say what happened
        counts[port] = -1
        print(f"viewer client on {port}: {type(exc).__name__}: {exc}")


async def _api_load(client: httpx.AsyncClient, urls: list[str], stop: asyncio.Event,
                    latencies_ms: list[float], errors: list[str]) -> None:
    paths = ("/api/state", "/api/peers", "/api/metrics")
    k = 0
    t_next = time.monotonic()

    async def one(url: str) -> None:
        t0 = time.perf_counter()
        try:
            r = await client.get(url, timeout=5.0)
            r.raise_for_status()
            latencies_ms.append((time.perf_counter() - t0) * 1e3)
        except httpx.HTTPError as exc:
            errors.append(type(exc).__name__)

    pending: set[asyncio.Task[None]] = set()
    while not stop.is_set():
        url = urls[k % len(urls)] + paths[(k // len(urls)) % len(paths)]
        task = asyncio.create_task(one(url))
        pending.add(task)
        task.add_done_callback(pending.discard)
        k += 1
        t_next += 1.0 / API_RATE_HZ
        await asyncio.sleep(max(0.0, t_next - time.monotonic()))
    await asyncio.gather(*pending, return_exceptions=True)


async def _sample_loops(client: httpx.AsyncClient, urls: list[str], stop: asyncio.Event,
                        windows: dict[int, list[dict]], lags: dict[int, list[dict]]) -> None:
    """Each loop's last-1000-tick statistics, once a second (back-to-back windows), and
    each main process's event-loop lag."""
    while not stop.is_set():
        for i, u in zip(IDS, urls):
            try:
                m = (await client.get(u + "/api/metrics", timeout=2.0)).json()
                windows[i].append(m["loop"])
                if "event_loop" in m:
                    lags[i].append(m["event_loop"])
            except (httpx.HTTPError, ValueError, KeyError):
                pass
        await asyncio.sleep(1.0)


async def _live_change(client: httpx.AsyncClient, url: str, token: str, after_s: float,
                       out: dict[str, Any]) -> None:
    """Half-way: a live scheme change through the API (the scheme it already has, so the
    physics stay the same; validation, the analysis worker, the loop and the broadcast
    all run)."""
    await asyncio.sleep(after_s)
    scheme = (await client.get(url + "/api/session")).json()["session"]["scheme"]
    t = time.perf_counter()
    r = await client.put(url + "/api/session/scheme", json={"scheme": scheme}, timeout=60.0,
                         headers={"Authorization": f"Bearer {token}"})
    out.update({"status": r.status_code, "scheme": scheme, "at_s": after_s,
                "response_ms": (time.perf_counter() - t) * 1e3})


def _api_load_process(urls: list[str], seconds: float, out: Any) -> None:
    """The 100 req/s API load, in its own process so it competes as a client would."""
    async def go() -> None:
        stop = asyncio.Event()
        ms: list[float] = []
        errors: list[str] = []
        async with httpx.AsyncClient(limits=httpx.Limits(max_connections=64)) as client:
            task = asyncio.create_task(_api_load(client, urls, stop, ms, errors))
            await asyncio.sleep(seconds)
            stop.set()
            await task
        out.put((ms, errors))

    asyncio.run(go())


def _cpu_seconds(pid: int, roles: dict[int, str] | None = None) -> dict[str, float]:
    """CPU seconds of a site's process tree by role (``main``, ``loop``, ``viewer``,
    ``other``: the analysis worker, the resource tracker), and ``site``, their sum."""
    roles = roles or {}
    try:
        proc = psutil.Process(pid)
        procs = [proc] + proc.children(recursive=True)
    except psutil.Error:
        return {"site": 0.0}
    out: dict[str, float] = {"site": 0.0}
    for p in procs:
        try:
            t = p.cpu_times()
        except psutil.Error:
            continue
        role = "main" if p.pid == pid else roles.get(p.pid, "other")
        out[role] = out.get(role, 0.0) + t.user + t.system
        out["site"] += t.user + t.system
    return out


def _host_jiffies() -> list[int]:
    """The machine's CPU time by state, summed over its cores (/proc/stat's ``cpu`` line:
    user nice system idle iowait irq softirq steal ...), in clock ticks."""
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:9]]


def host_cpu(before: list[int], after: list[int]) -> dict[str, float]:
    """How busy the whole machine was between two :func:`_host_jiffies` readings: the
    share of its cores' time not idle (iowait counts idle) and the share stolen by the
    hypervisor, %. A saturated host explains lateness no loop can help."""
    d = [b - a for a, b in zip(before, after)]
    total = sum(d)
    if total <= 0:
        return {"busy_percent": float("nan"), "steal_percent": float("nan")}
    idle = d[3] + d[4]
    return {"busy_percent": 100.0 * (total - idle) / total, "steal_percent": 100.0 * d[7] / total}


def _roles(metrics: dict[str, Any]) -> dict[int, str]:
    out = {}
    if metrics.get("loop", {}).get("loop_pid"):
        out[int(metrics["loop"]["loop_pid"])] = "loop"
    if (metrics.get("viewer") or {}).get("pid"):
        out[int(metrics["viewer"]["pid"])] = "viewer"
    return out


async def _run(seconds: float, realtime: bool = False,
               realtime_bridge: bool = False) -> dict[str, Any]:
    viewer = importlib.util.find_spec("cohaptic.viewer") is not None
    api_base = free_port_block()
    viewer_base = free_port_block() if viewer else None
    workdir = Path(tempfile.mkdtemp(prefix="cohaptic-bench-mesh-"))
    token_file = workdir / "token"
    token_file.write_text(TOKEN + "\n")
    sites = site_commands(token_file, api_base, viewer_base)
    if realtime:                     # every loop, the bare one too, under SCHED_FIFO
        sites = [dataclasses.replace(s, argv=(*s.argv, "--realtime")) for s in sites]
    if realtime_bridge:              # every main process (bridge + API) under SCHED_FIFO 10
        sites = [dataclasses.replace(s, argv=(*s.argv, "--realtime-bridge")) for s in sites]
    sup = ProcessGroupSupervisor()
    procs = [sup.spawn(f"site {s.site_id}", s.argv, workdir / f"site{s.site_id}.log") for s in sites]
    urls = [s.api_url for s in sites]
    try:
        async with httpx.AsyncClient(limits=httpx.Limits(max_connections=64)) as client:
            await _wait_ready(client, urls)
            await asyncio.sleep(3.0)           # let the horizons and RTT medians settle
            start_metrics = [(await client.get(u + "/api/metrics")).json() for u in urls]
            start_loop = [m["loop"] for m in start_metrics]
            roles = [_roles(m) for m in start_metrics]
            bare = BareLoop(seconds, realtime=realtime).start()
            bare_events = BareEventLoop(seconds, realtime=realtime_bridge).start()
            cpu0 = [_cpu_seconds(p.pid, r) for p, r in zip(procs, roles)]
            host0 = _host_jiffies()
            t0 = time.monotonic()
            stop = asyncio.Event()
            windows: dict[int, list[dict]] = {i: [] for i in IDS}
            lags: dict[int, list[dict]] = {i: [] for i in IDS}
            viewer_msgs: dict[int, int] = {}
            change: dict[str, Any] = {}
            ctx = multiprocessing.get_context("spawn")
            results_q = ctx.Queue()
            loader = ctx.Process(target=_api_load_process, args=(urls, seconds, results_q))
            loader.start()
            tasks = [asyncio.create_task(_sample_loops(client, urls, stop, windows, lags)),
                     asyncio.create_task(_live_change(client, urls[0], TOKEN, seconds / 2, change))]
            if viewer:
                tasks += [asyncio.create_task(_viewer_client(s.viewer_port, stop, viewer_msgs))
                          for s in sites if s.viewer_port is not None]
            await asyncio.sleep(seconds)
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
            wall = time.monotonic() - t0
            cpu1 = [_cpu_seconds(p.pid, r) for p, r in zip(procs, roles)]
            host = host_cpu(host0, _host_jiffies())
            end = [(await client.get(u + "/api/metrics")).json() for u in urls]
            bare_result = await asyncio.get_running_loop().run_in_executor(None, bare.result)
            bare_result["event_loop_lag_ms"] = await asyncio.get_running_loop().run_in_executor(
                None, bare_events.result)
            end_loop = [m["loop"] for m in end]
            bridges = [m.get("bridge", {}) for m in end]
            peers_end = [(await client.get(u + "/api/peers")).json() for u in urls]
            api_ms, api_errors = await asyncio.get_running_loop().run_in_executor(
                None, results_q.get, True, 60.0)
            loader.join(10)
    finally:
        sup.stop()
    out = _summarise(seconds, wall, viewer, viewer_msgs, start_loop, end_loop, windows,
                     cpu0, cpu1, bridges, api_ms, api_errors, peers_end)
    _add_bare_and_lag(out, bare_result, lags, [m.get("event_loop") for m in end], change)
    out["host_cpu"] = host
    return out


def _add_bare_and_lag(out: dict[str, Any], bare: dict[str, Any], lags: dict[int, list[dict]],
                      lag_end: list[dict | None], change: dict[str, Any]) -> None:
    """The bare loop, each site's p99 as a ratio to it, and the event-loop lag."""
    out["bare_loop"] = bare
    bare_p99 = (bare.get("lateness_window_median_ms") or {}).get("p99")
    for k, i in enumerate(IDS):
        s = out["sites"][str(i)]
        p99 = (s.get("lateness_window_median_ms") or {}).get("p99")
        s["lateness_p99_ratio_to_bare"] = (p99 / bare_p99 if p99 is not None and bare_p99
                                           else None)
        during = [x["lag_max_ms"] for x in lags[i] if x.get("lag_max_ms") is not None]
        end = lag_end[k] or {}
        s["event_loop_lag_ms"] = {
            "max_since_start": end.get("max_since_start_ms"),
            "max_since_start_at_s": end.get("max_at_s"),
            "max_during_run": max(during) if during else None,
            "p99_window_median": statistics.median(
                [x["lag_p99_ms"] for x in lags[i] if x.get("lag_p99_ms") is not None] or [0.0]),
            "stalls_over_20ms": end.get("stalls_over_20ms"),
            "busy_max_since_start": end.get("busy_max_ms"),        # of it, the process's own work
            "busy_max_at_s": end.get("busy_max_at_s"),
            "sched_fifo": end.get("sched_fifo"),
        }
    out["live_change"] = change


def _summarise(seconds, wall, viewer, viewer_msgs, start_loop, end_loop, windows, cpu0, cpu1,
               bridges, api_ms, api_errors, peers_end) -> dict[str, Any]:
    sites: dict[str, Any] = {}
    for k, i in enumerate(IDS):
        t0, t1 = start_loop[k]["total"], end_loop[k]["total"]
        ticks = end_loop[k]["ticks"] - start_loop[k]["ticks"]
        late = t1["late_ticks"] - t0["late_ticks"]
        w = windows[i]

        def col(key: str) -> list[float]:
            return [x[key] for x in w if key in x]

        sites[str(i)] = {
            "ticks": ticks, "rate_hz": ticks / wall,
            "share_late_over_1ms": late / ticks if ticks else None,
            "lateness_window_median_ms": {q: statistics.median(col(f"lateness_{q}_ms"))
                                          for q in ("p50", "p99", "p999")} if w else None,
            "lateness_window_worst_ms": {q: max(col(f"lateness_{q}_ms"))
                                         for q in ("p50", "p99", "p999", "max")} if w else None,
            "cpu_percent_of_a_core": 100.0 * (cpu1[k]["site"] - cpu0[k]["site"]) / wall,
            "cpu_percent_by_process": {role: 100.0 * (cpu1[k].get(role, 0.0) - cpu0[k].get(role, 0.0))
                                       / wall for role in cpu1[k] if role != "site"},
            "realtime": end_loop[k].get("realtime"),
            "resyncs": end_loop[k].get("resyncs", 0) - start_loop[k].get("resyncs", 0),
        }
    # every RTT sample of the last ~20 s (RTT_HISTORY_SAMPLES), per link, from the bridge
    links = {}
    for i, b in zip(IDS, bridges):
        for j, st in (b.get("peers") or {}).items():
            r, emu = st.get("rtt_recent_ms") or {}, st.get("emulated_rtt_ms")
            if r and emu is not None:
                links[f"{i}->{j}"] = {
                    "rtt_ms": r, "emulated_rtt_ms": emu,
                    "added_rtt_ms": {k: (v - emu if k != "n" else v) for k, v in r.items()},
                    "added_one_way_ms": {k: ((v - emu) / 2 if k != "n" else v)
                                         for k, v in r.items()},
                    "release_lateness_mean_ms": 1e3 * (st.get("emulation") or {}).get(
                        "mean_release_lateness_s", float("nan")),
                }
    one_way = [l["added_one_way_ms"] for l in links.values()]
    return {
        "seconds": seconds, "wall_s": wall, "load_average": os.getloadavg(),
        "cpus": os.cpu_count(), "viewer_clients": viewer, "viewer_messages": viewer_msgs,
        "sites": sites, "links": links,
        "bridge_added_one_way_ms": {
            "p50_median_link": statistics.median(x["p50"] for x in one_way),
            "p99_worst_link": max(x["p99"] for x in one_way)} if one_way else None,
        "api": {"requests": len(api_ms) + len(api_errors), "errors": len(api_errors),
                "rate_hz": (len(api_ms) + len(api_errors)) / wall,
                "latency_ms": percentiles(api_ms) if api_ms else None},
        "peers_at_end": peers_end,
    }


def _print(r: dict[str, Any]) -> None:
    h = r.get("host_cpu") or {}
    print(f"host CPU {h.get('busy_percent', float('nan')):.0f} % busy, "
          f"{h.get('steal_percent', float('nan')):.1f} % stolen")
    print(f"load average {r['load_average'][0]:.2f} on {r['cpus']} cores; "
          f"viewer clients: {r['viewer_clients']}; API {r['api']['rate_hz']:.0f} req/s, "
          f"{r['api']['errors']} errors")
    b = r.get("bare_loop")
    if b:
        med, tot = b["lateness_window_median_ms"], b["lateness_total_ms"]
        print(f"bare loop: lateness (median 1-s window) p50 {med['p50']:.3f} p99 {med['p99']:.3f} "
              f"p99.9 {med['p999']:.3f} ms, whole run p99 {tot['p99']:.2f} max {tot['max']:.2f} ms; "
              f"> 1 ms late {100 * (b['share_late_over_1ms'] or 0):.2f} % of ticks; "
              f"CPU {b.get('cpu_percent_of_a_core') or float('nan'):.1f} % of a core")
        e = b.get("event_loop_lag_ms") or {}
        if e:
            print(f"bare event loop: lag p99 {e.get('lag_p99_ms') or float('nan'):.1f} ms, max "
                  f"{e.get('max_since_start_ms') or float('nan'):.1f} ms, "
                  f"{e.get('stalls_over_20ms')} lags over 20 ms")
    for i, s in r["sites"].items():
        med, worst = s["lateness_window_median_ms"] or {}, s["lateness_window_worst_ms"] or {}
        print(f"site {i}: {s['rate_hz']:.1f} Hz, lateness (median 1-s window) p50 "
              f"{med.get('p50', float('nan')):.3f} p99 {med.get('p99', float('nan')):.3f} "
              f"p99.9 {med.get('p999', float('nan')):.3f} ms, worst window max "
              f"{worst.get('max', float('nan')):.2f} ms; > 1 ms late "
              f"{100 * (s['share_late_over_1ms'] or 0):.2f} % of ticks; "
              f"CPU {s['cpu_percent_of_a_core']:.1f} % of a core ("
              + ", ".join(f"{k} {v:.1f}" for k, v in sorted(s['cpu_percent_by_process'].items()))
              + ")")
        ratio, lag = s.get("lateness_p99_ratio_to_bare"), s.get("event_loop_lag_ms") or {}
        if ratio is not None:
            print(f"        p99 / bare loop p99 = {ratio:.2f} (target 1.5); event-loop lag max "
                  f"{lag.get('max_during_run') or float('nan'):.1f} ms during the run, "
                  f"{lag.get('max_since_start') or float('nan'):.1f} ms since start "
                  f"(at {lag.get('max_since_start_at_s') or float('nan'):.1f} s; of it the process's "
                  f"own work at most {lag.get('busy_max_since_start') or float('nan'):.1f} ms); "
                  "target 20 ms")
    for name, l in r["links"].items():
        a = l["added_rtt_ms"]
        print(f"link {name}: RTT over the emulated {l['emulated_rtt_ms']:.0f} ms: p50 "
              f"{a['p50']:.2f} ms, p99 {a['p99']:.2f} ms (n={a['n']}); emulator releases late "
              f"{l['release_lateness_mean_ms']:.2f} ms on average")
    if r.get("live_change"):
        c = r["live_change"]
        print(f"live change (scheme {c.get('scheme')}) at {c.get('at_s', 0):.0f} s: HTTP "
              f"{c.get('status')} in {c.get('response_ms', float('nan')):.0f} ms")
    if r["bridge_added_one_way_ms"]:
        a = r["bridge_added_one_way_ms"]
        print(f"bridge added latency per direction (half the RTT excess): p50 "
              f"{a['p50_median_link']:.2f} ms (median link), p99 {a['p99_worst_link']:.2f} ms "
              "(worst link); targets 0.5 / 3 ms")


def frame_costs_us(n: int = 20000) -> dict[str, float]:
    """CPU per frame of the bridge's own work, in process (no network): wrapping a packet
    in its header, and checking + measuring a received frame (header, packet validation,
    link statistics and RTT sample). Best of three runs, microseconds."""
    from cohaptic.bridge.frames import decode_packet_frame, encode_packet_frame
    from cohaptic.bridge.link_stats import LinkStats
    from cohaptic.engine.packet import PeerPacket

    pkt = PeerPacket(site_id=1, seq=1, send_time_s=0.0, hip_pos=(0.0, 0.1, 0.0),
                     hip_vel=(0.0, 0.0, 0.0), copy_pos=(0.0, 0.0, 0.0),
                     copy_vel=(0.0, 0.0, 0.0)).to_bytes()

    def tx() -> float:
        t = time.perf_counter()
        for k in range(n):
            encode_packet_frame(k, 1.0, 0.5, 0.001, pkt)
        return (time.perf_counter() - t) / n * 1e6

    frames = [encode_packet_frame(k + 1, 0.008 * k, 0.5, 0.001, pkt) for k in range(n)]

    def rx() -> float:
        st = LinkStats()
        t = time.perf_counter()
        for k, f in enumerate(frames):
            h, payload = decode_packet_frame(f)
            PeerPacket.from_bytes(payload)
            st.on_frame(h.seq, h.send_time_s, 0.008 * k + 0.05)
            st.on_rtt(0.1)
        return (time.perf_counter() - t) / n * 1e6

    from cohaptic.site import ipc

    def per_call(f: Any) -> float:          # best of three, microseconds
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(n):
                f()
            best = min(best, (time.perf_counter() - t) / n * 1e6)
        return best

    out_msg = ipc.encode(ipc.PeerPacketOut(2, pkt))
    return {"encode_us": min(tx() for _ in range(3)), "receive_us": min(rx() for _ in range(3)),
            "loop_message_us": per_call(lambda: ipc.decode(out_msg)),
            "packet_check_us": per_call(lambda: PeerPacket.from_bytes(pkt)),
            "post_to_loop_us": per_call(lambda: ipc.encode(ipc.PeerPacketIn(pkt)))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--realtime", action="store_true",
                    help="sites and bare loop under SCHED_FIFO (report: mesh_realtime.json)")
    ap.add_argument("--realtime-bridge", action="store_true",
                    help="the sites' main processes under SCHED_FIFO 10 too (and the bare "
                         "event loop): the report's name gains _bridge")
    args = ap.parse_args(argv)
    costs = frame_costs_us()
    print(f"bridge CPU per frame: wrap {costs['encode_us']:.1f} us, check + measure "
          f"{costs['receive_us']:.1f} us (of it the packet check {costs['packet_check_us']:.1f} "
          f"us); the loop's message in {costs['loop_message_us']:.1f} us, the post to the loop "
          f"{costs['post_to_loop_us']:.1f} us")
    results = asyncio.run(_run(args.seconds, args.realtime, args.realtime_bridge))
    results["realtime_requested"] = args.realtime
    results["realtime_bridge_requested"] = args.realtime_bridge
    results["frame_costs_us"] = costs
    _print(results)
    write_report("mesh" + ("_realtime" if args.realtime else "")
                 + ("_bridge" if args.realtime_bridge else ""), results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
