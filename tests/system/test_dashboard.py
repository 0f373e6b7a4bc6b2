"""The site dashboard (``static/``) in headless Chromium, served by two real sites.

Site 1 dials site 2; site 1's dashboard must fill its session tables from
``GET /api/session``, its link table from ``GET /api/peers`` (site 2 connected, with a
measured RTT) and its loop health from ``GET /api/metrics``, and link to site 2's
dashboard and to ``/docs``. The page must load nothing from anywhere but the site.
"""

from __future__ import annotations

import re

import pytest

from site_helpers import free_port, site_process
from viewer_browser import browser_page

pytestmark = pytest.mark.timeout(180)


def test_dashboard_fills_from_the_api(tmp_path):
    port2 = free_port()
    with site_process(tmp_path, session="two-user-prediction", site=2, device="ws",
                      api_port=port2) as site2, \
            site_process(tmp_path, session="two-user-prediction", site=1, device="ws",
                         peers={2: f"ws://127.0.0.1:{port2}"}) as site1, \
            browser_page(1100, 800) as page:
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(site1.base_url + "/")

        row = page.locator('#links-body tr[data-site="2"]')
        row.wait_for()
        # the link comes up and its RTT is measured (a number of milliseconds)
        page.wait_for_function(
            """() => { const r = document.querySelector('#links-body tr[data-site="2"]');
                       return r && r.children[1].textContent === 'yes'
                              && /\\d+\\.\\d ms/.test(r.querySelector('td.rtt').textContent); }""",
            timeout=60_000)
        rtt_ms = float(re.match(r"([\d.]+) ms", row.locator("td.rtt").inner_text()).group(1))
        assert 0.0 < rtt_ms < 1000.0

        session = page.locator("#session-summary").inner_text()
        api = site1.get("/api/session")
        assert api["session"]["scheme"] in session and api["fingerprint"] in session
        assert page.locator("#sites-body tr").count() == 2
        assert page.locator("#gains-body tr").count() == 2          # at 1 for 2, at 2 for 1
        gains = page.locator("#gains-body").inner_text()
        assert f"{api['session']['links'][0]['copy_stiffness_n_per_m']:.1f}" in gains

        page.wait_for_function(
            "() => /Hz/.test(document.querySelector('#loop-health').textContent)")
        health = page.locator("#loop-health").inner_text()
        assert "rate" in health and "lateness p99" in health

        peer_link = page.locator('#peer-links a[data-site="2"]')
        assert peer_link.get_attribute("href") == f"http://127.0.0.1:{site2.api_port}/"
        assert page.locator('nav a[href="/docs"]').count() == 1
        assert page.locator("#viewer-link").get_attribute("href").startswith("http")

        assert requests and all(u.startswith(site1.base_url) for u in requests), \
            [u for u in requests if not u.startswith(site1.base_url)]
