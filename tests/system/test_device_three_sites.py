"""A three-site run (the three-user session, full mesh on loopback) in which every site's
user is a separate ``cohaptic-client`` process on that site's ``/ws/device``.

Asserted: every site gets its user's samples and its peers, every user gets forces within
the limit and moves the HIP, and everything exits cleanly. Not asserted: that the
copies stay together. That depends on the device round trip (the local coupler, 2000 N/m
on a 0.1 kg hand, needs a few milliseconds at most), and on a loaded machine the
round trip through the websocket can reach tens of milliseconds (docs/devices.md).
"""

from __future__ import annotations

import pytest

from cohaptic.engine import load_session
from site_helpers import free_port, start_site, wait_healthy
from test_device_site_ws import poll, start_client, stop_client

pytestmark = pytest.mark.timeout(240)


def test_three_sites_each_user_a_client_process(tmp_path):
    session = load_session("three-user")
    ids = session.site_ids
    ports = {i: free_port() for i in ids}
    sites, clients = {}, {}
    try:
        for i in ids:
            peers = {j: f"ws://127.0.0.1:{ports[j]}" for j in ids if j != i}
            sites[i] = start_site(tmp_path, session=session.name, site=i, device="ws",
                                  api_port=ports[i], peers=peers, wait=False)
        for sp in sites.values():
            wait_healthy(sp)
        for i in ids:
            clients[i] = start_client(tmp_path, ports[i], "--behavior", "push-together",
                                      "--session", session.name, "--name", f"user {i}")
        for i in ids:
            assert poll(lambda: sites[i].get("/api/state")["device"]["samples"] > 100), i
            assert poll(lambda: all(p["connected"] for p in sites[i].get("/api/peers"))), i
        hips = {i: [] for i in ids}

        def every_hip_moved() -> bool:
            for i in ids:
                hips[i].append(sites[i].get("/api/state")["hip_pos"][1])
            return all(max(h) - min(h) > 0.005 for h in hips.values())
        assert poll(every_hip_moved, timeout_s=60.0)
        for i in ids:
            m = stop_client(clients[i])
            assert int(m.group(1)) == i and int(m.group(4)) > 0
            assert float(m.group(6)) <= session.site(i).max_force_n + 1e-9
            assert sites[i].alive() and sites[i].get("/api/health")["status"] == "ok"
    finally:
        for p in clients.values():
            if p.poll() is None:
                p.kill()
        for sp in sites.values():
            sp.stop()
