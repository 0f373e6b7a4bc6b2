"""API-level tests of one real ``cohaptic site`` process (loop process + FastAPI app),
talking to it only through HTTP and websockets on loopback."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from cohaptic.analysis import is_stable
from cohaptic.devices.ws_protocol import encode_hello, encode_sample, parse_site_message
from cohaptic.engine import load_session
from cohaptic.engine.trace import trace_columns
from cohaptic.site.session_control import validate_gain_change
from site_helpers import TOKEN, loop_clock, site_process, wait_until

SESSION = "two-user-prediction"
DEVICE_MAX_N = 2.0


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    with site_process(tmp_path_factory.mktemp("site"), session=SESSION, site=1, device="ws") as s:
        yield s


def _hello(token: str = TOKEN, max_force_n: float = DEVICE_MAX_N) -> str:
    return encode_hello(token=token, name="test device", dof=2,
                        workspace_m=((-0.2, -0.2, 0.0), (0.2, 0.2, 0.0)),
                        max_force_n=max_force_n, rate_hz=1000.0)


def _recv_json(ws, timeout: float = 5.0) -> dict:
    return json.loads(ws.recv(timeout=timeout))


def _forces_until(ws, predicate, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = _recv_json(ws, timeout=deadline - time.monotonic())
        if msg["type"] == "force" and predicate(msg):
            return msg
    raise AssertionError("no matching force message in time")


def test_health_names_the_site(site):
    assert site.get("/api/health") == {"status": "ok", "site": 1}


def _maps_scipy_linalg(pid: int) -> bool:
    """Whether process ``pid`` has scipy's LAPACK wrapper mapped (scipy.linalg imported)."""
    try:
        return "_flapack" in Path(f"/proc/{pid}/maps").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
def test_the_analysis_is_loaded_at_start_up_in_its_worker_and_never_in_the_main_process(site):
    """Before any live change, a child of the site has scipy's linear algebra mapped, so
    the first change waits for no import; the main process (bridge and API) never maps
    it, so no import of it holds the event loop's GIL."""
    def worker_loaded() -> bool:
        children = psutil.Process(site.proc.pid).children(recursive=True)
        return any(_maps_scipy_linalg(c.pid) for c in children)
    wait_until(worker_loaded, 120, f"no child process of the site loaded the analysis:\n{site.log()}", 0.5)
    assert not _maps_scipy_linalg(site.proc.pid)


def test_state_has_box_avatars_forces_and_every_peer(site):
    st = site.get("/api/state")
    session = load_session(SESSION)
    assert st["site"] == 1 and st["session"] == session.name
    assert st["fingerprint"] == session.fingerprint()
    assert st["scheme"] == session.scheme
    for key in ("box_pos", "box_vel", "hip_pos", "user_force", "sync_force", "predicted_pos"):
        assert len(st[key]) == 3 and all(math.isfinite(x) for x in st[key])
    assert [p["site_id"] for p in st["peers"]] == list(session.peers(1))
    assert {a["site"] for a in st["avatars"]} == set(session.site_ids)
    # no peer has spoken: its couplers are faded out entirely
    assert all(p["weight"] == 0.0 and p["age_s"] == -1.0 for p in st["peers"])


def test_loop_runs_at_1khz(site):
    """The loop keeps its rate: >= 990 Hz, from the loop's own tick counter."""
    a, ta = loop_clock(site)
    time.sleep(2.0)
    b, tb = loop_clock(site)
    rate = (b - a) / (tb - ta)
    assert rate >= 990.0, rate
    # fixed Tc on absolute deadlines: a free-running loop would be far faster; missed
    # ticks caught up after a stall can lift a 2 s window a little above 1 kHz
    assert rate <= 1100.0, rate


def test_metrics_report_loop_timing_sync_and_rejections(site):
    m = site.get("/api/metrics")
    loop = m["loop"]
    for key in ("rate_hz", "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "late_ticks"):
        assert key in loop
    assert loop["lateness_p50_ms"] <= loop["lateness_p99_ms"] <= loop["lateness_max_ms"]
    assert set(m["sync"]["copy_discrepancy_m"]) == {"2"}
    assert isinstance(m["rejected"], dict)


def test_device_samples_move_the_hip_and_forces_come_back_clamped(site):
    session = load_session(SESSION)
    half = session.box.half_extents_m
    with connect(site.ws_url("/ws/device"), open_timeout=5) as ws:
        ws.send(_hello())
        welcome = parse_site_message(ws.recv(timeout=5))
        assert welcome.site == 1 and welcome.max_force_n == DEVICE_MAX_N
        # free space, beside the box (and above the wall): the HIP follows, no force
        free = (-half[0] - 0.03, 0.0, 0.0)
        for seq in range(1, 60):
            ws.send(encode_sample(seq=seq, t_s=seq * 1e-3, position_m=free, velocity_m_per_s=(0, 0, 0)))
            time.sleep(0.001)
        f = _forces_until(ws, lambda m: m["seq"] >= 50)
        assert f["force_n"] == [0.0, 0.0, 0.0]
        assert site.get("/api/state")["hip_pos"] == pytest.approx(list(free))
        # press the box from above onto the wall (y = -0.06) and hold the hand at the
        # box's rest height: the local coupler (2000 N/m) in series with the wall
        # (1000 N/m) carries 2000·hy/3 ≈ 13 N >> the device's 2 N, so the force is clamped
        wall_y = session.wall.surface_y_m
        top, inside = half[1] + 0.01, (0.0, wall_y + half[1], 0.0)
        seq = 100
        n_move = 300
        for k in range(n_move + 500):
            seq += 1
            y = top + (inside[1] - top) * min(1.0, k / n_move)
            ws.send(encode_sample(seq=seq, t_s=seq * 1e-3, position_m=(0.0, y, 0.0),
                                  velocity_m_per_s=(0, 0, 0)))
            time.sleep(0.001)
        f = _forces_until(ws, lambda m: m["seq"] >= seq - 5)
        norm = math.hypot(*f["force_n"])
        assert norm == pytest.approx(DEVICE_MAX_N, rel=1e-6)
        assert f["force_n"][1] > 0.0                        # pushed back up, out of the top face
        st = site.get("/api/state")
        assert st["device"]["attached"] and st["device"]["clamped_ticks"] > 0
        # stop sending: data older than 20 ms ramps the force to zero (HIP still inside)
        time.sleep(0.2)
        zero = _forces_until(ws, lambda m: m["force_n"] == [0.0, 0.0, 0.0], timeout=3.0)
        assert zero["seq"] == seq                            # echo of the newest sample
        st = site.get("/api/state")
        assert st["device"]["force_scale"] == 0.0
        assert st["hip_pos"] == pytest.approx(list(inside))  # held, not dropped
        assert math.hypot(*st["user_force"]) > 1.0           # the VE still pushes; the device not


def test_device_with_wrong_token_is_closed_with_1008(site):
    with connect(site.ws_url("/ws/device"), open_timeout=5) as ws:
        ws.send(_hello(token="wrong-token-000000"))
        with pytest.raises(ConnectionClosed) as err:
            ws.recv(timeout=5)
        assert err.value.rcvd.code == 1008


def test_garbage_frames_are_counted_by_reason_and_a_persistent_sender_is_dropped(site):
    before = site.get("/api/metrics")["rejected"]
    t0 = site.get("/api/state")["tick"]
    with connect(site.ws_url("/ws/device"), open_timeout=5) as ws:
        ws.send(_hello())
        assert parse_site_message(ws.recv(timeout=5)).type == "welcome"
        ws.send("{not json")
        ws.send('{"type":"sample","seq":1,"t_s":0.0,"position_m":[NaN,0,0]}')
        ws.send('{"type":"sample","seq":"one","t_s":0.0,"position_m":[0,0,0]}')
        ws.send(json.dumps({"type": "sample", "seq": 1, "t_s": 0.0, "position_m": [0, 0, 0],
                            "pad": "x" * 5000}))
        ws.send(b"\x00\xff binary junk")
        with pytest.raises(ConnectionClosed) as err:
            for _ in range(100):
                ws.send("garbage")
                time.sleep(0.002)
            while True:
                ws.recv(timeout=5)
        assert err.value.rcvd.code == 1008
    after = site.get("/api/metrics")["rejected"]
    for reason in ("device:json", "device:non_finite", "device:field", "device:size",
                   "device:disconnected"):
        assert after.get(reason, 0) > before.get(reason, 0), reason
    time.sleep(0.2)
    assert site.get("/api/health")["status"] == "ok"
    assert site.get("/api/state")["tick"] > t0 + 100        # the loop never stopped


@pytest.mark.parametrize("method,path,body", [
    ("PUT", "/api/session/scheme", {"scheme": "distributed"}),
    ("PUT", "/api/session/gains", {"site": 1, "peer": 2, "copy_stiffness_n_per_m": 10.0}),
    ("POST", "/api/recording/start", None),
    ("POST", "/api/recording/stop", None),
])
def test_write_endpoints_need_the_token(site, method, path, body):
    assert site.request(method, path, body, token=None).status_code == 401
    assert site.request(method, path, body, token="not-the-token-123").status_code == 401


def test_bad_gain_input_is_a_422_naming_the_field(site):
    r = site.put("/api/session/gains", {"site": 1, "peer": 2, "user_stiffness_n_per_m": "stiff"})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "user_stiffness_n_per_m"
    r = site.put("/api/session/gains", {"site": 9, "local_stiffness_n_per_m": 100.0})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "site"
    r = site.put("/api/session/scheme", {"scheme": "telepathy"})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "scheme"


def test_unstable_gains_are_refused_with_the_spectral_radius(site):
    change = {"site": 1, "peer": 2, "copy_stiffness_n_per_m": 50000.0}
    session = load_session(SESSION)
    stable, radius = is_stable(validate_gain_change(session, change, force=True))
    assert not stable                                    # the analysis says: unstable
    r = site.put("/api/session/gains", change)
    assert r.status_code == 409
    assert r.json()["detail"]["spectral_radius"] == pytest.approx(radius)
    assert site.get("/api/session")["fingerprint"] == session.fingerprint()   # unchanged


def test_a_change_with_the_peer_down_is_refused_and_nothing_applied(site):
    """Site 2 never runs here: a change could not reach it, and site 2 would come back
    on the old session and be refused for its fingerprint, so it is refused (503); the
    changes applied live at every site are in test_session_agreement.py."""
    before = site.get("/api/session")
    r = site.put("/api/session/gains", {"site": 1, "peer": 2, "copy_stiffness_n_per_m": 40.0})
    assert r.status_code == 503, r.text
    assert "site(s) 2 is down" in r.json()["detail"]["reason"]
    r = site.put("/api/session/scheme", {"scheme": "distributed"})
    assert r.status_code == 503, r.text
    assert site.get("/api/session")["fingerprint"] == before["fingerprint"]
    assert site.get("/api/state")["scheme"] == load_session(SESSION).scheme


def test_recording_writes_a_trace_csv_numpy_loads(site):
    r = site.post("/api/recording/start", {"name": "api-test.csv"})
    assert r.status_code == 200, r.text
    assert site.post("/api/recording/start", {"name": "again.csv"}).status_code == 409
    time.sleep(0.6)
    r = site.post("/api/recording/stop")
    assert r.status_code == 200, r.text
    info = r.json()
    data = np.genfromtxt(info["path"], delimiter=",", names=True)
    assert list(data.dtype.names) == trace_columns([1])
    assert data.shape[0] == info["rows"] and info["rows"] >= 400
    dt = np.diff(data["t_s"])
    assert np.allclose(dt, 1e-3, atol=1e-9)              # one row per tick, none missing
    assert site.post("/api/recording/stop").status_code == 409
    assert site.post("/api/recording/start", {"name": "../escape.csv"}).status_code == 422


def test_openapi_docs_and_the_dashboard_are_served(site):
    assert site.client.get("/docs").status_code == 200
    paths = site.get("/openapi.json")["paths"]
    for p in ("/api/health", "/api/state", "/api/peers", "/api/metrics", "/api/session",
              "/api/session/scheme", "/api/session/gains", "/api/recording/start"):
        assert p in paths, p
    from cohaptic.site.api.app import STATIC_DIR
    if (STATIC_DIR / "index.html").is_file():
        r = site.client.get("/")
        assert r.status_code == 200 and "html" in r.headers["content-type"]
