"""Engine speed: the cost of one site's control step and the simulator's speed.

Targets (issue 2): ≤ 50 µs per step for a site with two peers; the three-site simulator
at ≥ 20× real time (stretch 100×). Run: ``.venv/bin/python -m bench.bench_engine``.
Timings are medians of repeated runs in CPU time of this process (``process_time``), so
that other load on the shared machine does not count against the engine; the wall-clock
factor is reported beside it, with the load average.
"""

from __future__ import annotations

import os
import statistics
import time

from bench.common import write_report
from cohaptic.engine import load_session
from cohaptic.engine.simulator import Simulator, run_scenario
from cohaptic.engine.scenarios import make_behaviours


def site_step_cost_us(repeats: int = 5, ticks: int = 4000) -> dict[str, float]:
    """Median µs per SiteVE.step() of site 1 of three-user (two live peers), timed inside a
    running simulation so that its links carry packets (a silent link costs less)."""
    session = load_session("three-user")
    sim = Simulator(session, make_behaviours("push-together", session))
    sim.run(1.0, record=False)                 # a realistic state: in contact, packets flowing
    site = sim.sites[1]
    step = site.step
    spent = [0.0]

    def timed_step():
        t0 = time.perf_counter()
        out = step()
        spent[0] += time.perf_counter() - t0
        return out

    site.step = timed_step                     # the simulator calls the instance attribute
    samples = []
    for _ in range(repeats):
        spent[0] = 0.0
        for _ in range(ticks):
            sim.step()
        samples.append(spent[0] / ticks * 1e6)
    return {"median_us": statistics.median(samples), "min_us": min(samples)}


def simulator_speed(scenario: str = "push-together", repeats: int = 3) -> dict[str, float]:
    session = load_session("three-user")
    factors, wall_factors = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        r = run_scenario(session, scenario, duration_s=6.0)
        factors.append(r.sim_seconds / (time.process_time() - c0))
        wall_factors.append(r.sim_seconds / (time.perf_counter() - w0))
    return {"median_realtime_factor": statistics.median(factors), "max_realtime_factor": max(factors),
            "median_wall_clock_factor": statistics.median(wall_factors)}


def main() -> int:
    load = os.getloadavg()[0]
    step = site_step_cost_us()
    speed = simulator_speed()
    print(f"load average (1 min): {load:.2f} on {os.cpu_count()} cores")
    print(f"site step, two peers: median {step['median_us']:.1f} us (min {step['min_us']:.1f}); target <= 50 us")
    print(f"three-site simulator: median {speed['median_realtime_factor']:.1f}x real time "
          f"(best {speed['max_realtime_factor']:.1f}x; wall clock {speed['median_wall_clock_factor']:.1f}x); "
          "target >= 20x, stretch 100x")
    write_report("engine", {
        "load_average_1min": load,
        "site_step_two_peers_us": step,
        "three_site_simulator": speed,
        "targets": {"site_step_us": 50, "realtime_factor": 20, "realtime_factor_stretch": 100},
        "meets": {"site_step": step["median_us"] <= 50,
                  "realtime_factor": speed["median_realtime_factor"] >= 20},
    })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
