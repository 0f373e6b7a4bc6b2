"""The site's parts, pure and in one process: IPC, the snapshot layout, lateness statistics,
force safety in the loop, scheme-change validation, tokens, the simulated user."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct

import numpy as np
import pytest

from cohaptic.engine import SessionError, load_session
from cohaptic.engine.scenarios import DEFAULT_DURATION_S, SCENARIOS
from cohaptic.engine.environment import SiteVE
from cohaptic.site import ipc
from cohaptic.site.loop.haptic_loop import RAMP_S, STALE_AFTER_S, HapticLoop, LatenessStats, LoopConfig
from cohaptic.site.session_control import (
    validate_gain_change,
    validate_scheme_change,
)
from cohaptic.site.loop.sim_user import SimUser
from cohaptic.security.tokens import TokenError, bearer_token, load_token, token_matches


# ------------------------------------------------------------------ IPC
_HEADER = struct.Struct("<Q")      # the block's sequence number, before the payload


def _held_block(payload: tuple[float, ...]) -> tuple[ipc.SeqlockBlock, struct.Struct]:
    """A block with a first payload published, then a second write begun (seq odd)."""
    st = struct.Struct(f"<{len(payload)}d")
    block = ipc.SeqlockBlock(st.size)
    block.write(st.pack_into, *([0.0] * len(payload)))       # seq 2: published
    _HEADER.pack_into(block.buf, 0, 3)                       # seq 3: a write begins
    st.pack_into(block.buf, _HEADER.size, *payload)
    return block, st


def test_read_async_gives_the_event_loop_back_until_the_write_in_progress_ends():
    steps = 40
    block, st = _held_block((2.0, 2.0, 2.0))

    async def main() -> tuple[bytes | None, int, list[str]]:
        done, order = 0, []

        async def writer() -> None:          # ends its write after `steps` loop steps
            nonlocal done
            for _ in range(steps):
                await asyncio.sleep(0)
                done += 1
            _HEADER.pack_into(block.buf, 0, 4)
            order.append("write ended")

        task = asyncio.ensure_future(writer())
        data = await block.read_async(attempts=3, patience_s=3600.0)   # no clock in play
        order.append("read")
        await task
        return data, done, order

    try:
        data, done, order = asyncio.run(main())
        assert data is not None and st.unpack(data) == (2.0, 2.0, 2.0)
        assert done == steps and order == ["write ended", "read"]
    finally:
        block.close()


def test_a_write_that_never_ends_gives_none_once_the_patience_is_spent():
    block, _ = _held_block((1.0,))
    try:
        assert block.read(attempts=2, patience_s=0.0) is None
        assert asyncio.run(block.read_async(attempts=2, patience_s=0.0)) is None
        _HEADER.pack_into(block.buf, 0, 4)                   # the write ends
        assert block.read(patience_s=0.0) == asyncio.run(block.read_async(patience_s=0.0)) \
            == struct.pack("<d", 1.0)
    finally:
        block.close()


def test_the_session_fingerprint_and_document_are_built_once_per_session_object(monkeypatch):
    from cohaptic.engine.session import Session
    from cohaptic.site.runtime import SiteRuntime
    real = Session.fingerprint
    calls: list[str] = []

    def counted(self: Session) -> str:
        calls.append(self.scheme)
        return real(self)

    monkeypatch.setattr(Session, "fingerprint", counted)
    session = load_session("two-user-prediction")
    rt = SiteRuntime(session, 1)
    assert rt.fingerprint == rt.fingerprint == real(session)
    assert rt.session_document() == session.to_dict()
    assert calls == ["predictive"]
    changed = validate_scheme_change(session, "ff-predictive")
    rt.apply_session_change(changed)                  # (no loop: the post is only counted)
    assert rt.fingerprint == real(changed) != real(session)
    assert rt.session_document()["scheme"] == "ff-predictive"
    assert calls == ["predictive", "ff-predictive"]


def test_channel_never_blocks_and_counts_what_it_drops():
    a, b = ipc.channel_pair()
    ca, cb = ipc.Channel(a), ipc.Channel(b)
    assert cb.recv() is None
    sent = sum(ca.send(b"x" * 1000) for _ in range(100_000))   # far beyond the buffer
    assert sent < 100_000 and ca.dropped == 100_000 - sent
    assert cb.recv() == b"x" * 1000                             # boundaries kept
    ca.close()
    while cb.recv() is not None:
        pass
    assert cb.closed                                            # EOF seen, not an error
    cb.close()


def test_snapshot_layout_decodes_exactly_what_the_engine_snapshot_says():
    session = load_session("three-user")
    site = SiteVE(session, 1, hip_pos=(0.0, -0.03, 0.0))
    other = SiteVE(session, 2, hip_pos=(0.0, 0.03, 0.0))
    for _ in range(30):
        for dest, pkt in other.step():
            if dest == 1:
                site.receive(pkt)
        site.set_hip((0.001, -0.019, 0.0), (0.0, 0.01, 0.0))
        site.step()
    layout = ipc.SnapshotLayout(1, session.peers(1))
    stats = [float(k) for k in range(len(ipc.STAT_NAMES))]
    import struct
    data = struct.pack(f"<{layout.n}d", *layout.values(site, stats))
    snap, got_stats = layout.decode(data)
    assert snap == site.snapshot()
    assert list(got_stats.values()) == stats


def test_trace_ring_reports_overrun_and_returns_rows_in_order():
    ring = ipc.TraceRing(1, capacity=8)
    for k in range(20):
        ring.append([float(k)] * ring.width)
    rows, pos, lost = ring.read_since(0)
    assert pos == 20 and lost == 12
    assert [r[0] for r in rows] == [float(k) for k in range(12, 20)]
    ring.close()


# ------------------------------------------------------------------ timing statistics
def test_lateness_percentiles_match_numpy():
    rng = np.random.default_rng(1)
    stats = LatenessStats(warmup_windows=0)
    samples = rng.exponential(1e-4, 1000)
    samples[::100] = 2e-3                               # ten late ticks
    for x in samples:
        done = stats.add(float(x), 1e-5)
    assert done
    s = stats.summarise(stats.window_started + 1.0)
    assert s["rate_hz"] == pytest.approx(1000.0)
    assert s["late_ticks"] == 10 == s["total_late_ticks"]
    srt = np.sort(samples)
    assert s["lateness_p50_ms"] == pytest.approx(srt[500] * 1e3)
    assert s["lateness_p99_ms"] == pytest.approx(srt[990] * 1e3)
    assert s["lateness_max_ms"] == pytest.approx(samples.max() * 1e3)
    # since-start histogram: 10 µs bins, upper edge
    assert abs(s["total_p50_ms"] - np.percentile(samples, 50) * 1e3) <= 0.011


# ------------------------------------------------------------------ the loop's device output
@pytest.fixture
def ws_loop():
    session = load_session("two-user-prediction")
    layout = ipc.SnapshotLayout(1, session.peers(1))
    block = ipc.SeqlockBlock(layout.size)
    ring = ipc.TraceRing(1, 64)
    main_end, loop_end = ipc.channel_pair()
    cfg = LoopConfig(session=session, site_id=1, device="ws", snapshot_name=block.name,
                     trace_name=ring.name, trace_capacity=64)
    loop = HapticLoop(cfg, loop_end)
    yield loop, ipc.Channel(main_end), session
    loop.shutdown()
    block.close()
    ring.close()


def _forces(ch: ipc.Channel) -> list[tuple]:
    out = []
    while (msg := ch.recv()) is not None:
        m = ipc.decode(msg)
        if isinstance(m, ipc.DeviceForce):
            out.append((m.seq, m.t_s, m.force_n))
    return out


@pytest.mark.parametrize("age_s,scale", [(0.0, 1.0), (STALE_AFTER_S, 1.0),
                                         (STALE_AFTER_S + RAMP_S / 2, 0.5),
                                         (STALE_AFTER_S + RAMP_S, 0.0), (1.0, 0.0)])
def test_device_force_is_clamped_then_ramped_by_data_age(ws_loop, age_s, scale):
    """A hand 2 cm deep in the -y face: k11·0.02 ≈ 40 N on the site; the 2 N device gets
    2 N while data is fresh, then a linear ramp to zero from 20 ms to 40 ms of age."""
    import time
    loop, main, session = ws_loop
    limit = 2.0
    loop.handle(ipc.encode(ipc.DeviceLink(True, limit)))
    hy = session.box.half_extents_m[1]
    now = time.monotonic()
    loop.handle(ipc.encode(ipc.DeviceSample(7, 0.5, (0.0, -hy + 0.02, 0.0), (0.0, 0.0, 0.0),
                                            now - age_s)))
    loop.site.set_hip((0.0, -hy + 0.02, 0.0), (0.0, 0.0, 0.0))
    loop.hip.sample_rx_s = now - age_s
    loop.tick()
    expected_site = session.site(1).local_stiffness_n_per_m * 0.02
    assert math.hypot(*loop.site.user_force) == pytest.approx(min(expected_site, session.site(1).max_force_n), rel=0.05)
    seq, t_s, f = _forces(main)[-1]
    assert (seq, t_s) == (7, 0.5)                         # echo of the newest sample
    assert math.hypot(*f) == pytest.approx(limit * scale, abs=0.05)


def test_device_velocity_is_differentiated_when_the_device_sends_none(ws_loop):
    loop, _, _ = ws_loop
    for k in range(200):                                   # 0.1 m/s along x, 1 kHz samples
        loop.handle(ipc.encode(ipc.DeviceSample(k, k * 1e-3, (1e-4 * k, 0.0, 0.0), None, 0.0)))
    assert loop.hip.sample_vel[0] == pytest.approx(0.1, rel=1e-3)
    assert loop.hip.sample_vel[1] == 0.0


def test_loop_survives_garbage_messages(ws_loop):
    loop, main, _ = ws_loop
    for junk in (b"P" + b"\x00" * 10, b"S\x01", b"Z", b"C not a pickle"):
        main.send(junk)
    loop.drain()
    assert loop.counters["ipc_bad"] == 4
    loop.tick()                                            # and still steps


def test_peer_packets_reach_the_engine(ws_loop):
    loop, main, session = ws_loop
    pkt = SiteVE(session, 2, hip_pos=(0.0, 0.05, 0.0)).initial_packet()
    main.post(ipc.PeerPacketIn(dataclasses.replace(pkt, seq=1).to_bytes()))
    loop.drain()
    assert loop.counters["peer_packets"] == 1
    assert loop.site.links[2].packet is not None and loop.site.links[2].packet.seq == 1


# ------------------------------------------------------------------ live changes
def test_scheme_change_validation():
    s = load_session("two-user-prediction")
    assert validate_scheme_change(s, "ff-predictive").scheme == "ff-predictive"
    with pytest.raises(SessionError) as err:
        validate_scheme_change(s, "centralized")
    assert err.value.field == "scheme"
    with pytest.raises(SessionError):
        validate_scheme_change(s, 3)


@pytest.mark.parametrize("change,field", [
    ({"peer": 2, "user_stiffness_n_per_m": 1.0}, "site"),
    ({"site": 1, "user_stiffness_n_per_m": 1.0}, "peer"),
    ({"site": 1, "peer": 1, "user_stiffness_n_per_m": 1.0}, "peer"),
    ({"site": 1, "peer": 2, "user_stiffness_n_per_m": -1.0}, "user_stiffness_n_per_m"),
    ({"site": 1, "peer": 2, "user_stiffness_n_per_m": float("nan")}, "user_stiffness_n_per_m"),
    ({"site": 1, "peer": 2, "user_stiffness_n_per_m": True}, "user_stiffness_n_per_m"),
    ({"site": 1, "peer": 2, "stiffness": 1.0}, "stiffness"),
    ({"site": 1}, "body"),
    ({"pairs": {"1-9": {"copy_stiffness_n_per_m": 1.0}}}, "pairs.1-9"),
])
def test_bad_gain_changes_name_their_field(change, field):
    with pytest.raises(SessionError) as err:
        validate_gain_change(load_session("two-user-prediction"), change, False)
    assert err.value.field == field


# ------------------------------------------------------------------ tokens
def test_a_token_file_gives_its_first_line_and_no_file_a_fresh_random_token(tmp_path):
    f = tmp_path / "t"
    f.write_text("secret-token-1\nignored\n")
    assert load_token(f) == ("secret-token-1", False)
    tok, generated = load_token(None)
    assert generated and len(tok) >= 20 and tok != load_token(None)[0]


def test_a_short_or_missing_token_file_is_refused(tmp_path):
    f = tmp_path / "t"
    f.write_text("short\n")
    with pytest.raises(TokenError):
        load_token(f)
    with pytest.raises(TokenError):
        load_token(tmp_path / "missing")


def test_tokens_match_only_the_same_string():
    assert token_matches("abc", "abc") and not token_matches("abc", "abd")
    assert not token_matches("abc", None) and not token_matches("abc", 3)  # type: ignore[arg-type]


def test_only_a_non_empty_bearer_header_gives_a_token():
    assert bearer_token("Bearer xyz") == "xyz" and bearer_token("Basic xyz") is None
    assert bearer_token(None) is None and bearer_token("Bearer ") is None


# ------------------------------------------------------------------ the simulated user
def test_sim_user_cycles_through_the_scenarios_by_wall_clock():
    session = load_session("two-user-prediction")
    clock = [0.0]
    user = SimUser(session, 1, clock=lambda: clock[0])
    cycle = sum(DEFAULT_DURATION_S[n] for n in SCENARIOS)
    seen = []
    t = 0.0
    while t < cycle:
        clock[0] = t
        user.step((0.0, 0.0, 0.0))
        if not seen or seen[-1] != user.scenario:
            seen.append(user.scenario)
        t += 0.05
    assert seen == list(SCENARIOS)
    clock[0] = cycle + 0.01                               # and round again
    user.step((0.0, 0.0, 0.0))
    assert user.scenario == SCENARIOS[0]


@pytest.mark.parametrize("k", range(len(SCENARIOS)))
def test_sim_user_goes_round_the_box_between_scenarios_without_jumps(k):
    """Across each switch (e.g. the −y face of push-together to the top of push-to-wall)
    the hand moves continuously and, between backing off and coming in, stays out of the
    box, which moves under the hand's own pushes (one site's VE, the engine's physics)."""
    session = load_session("two-user-prediction")
    switch = sum(DEFAULT_DURATION_S[n] for n in SCENARIOS[:k + 1])
    clock = [switch - 4.0]
    user = SimUser(session, 1, clock=lambda: clock[0])
    site = SiteVE(session, 1, hip_pos=user.position)
    half = session.box.half_extents_m
    prev, force = list(user.position), (0.0, 0.0, 0.0)
    biggest, depths = 0.0, []
    for _ in range(6000):                                  # 6 s at 1 kHz across the switch
        clock[0] += 1e-3
        site.set_hip(user.position, user.velocity)
        site.step()
        user.step(force, site.box_pos)
        force = tuple(site.user_force)
        biggest = max(biggest, math.dist(prev, user.position))
        prev = list(user.position)
        if user.moving_between:                            # depth of the intent in the box
            p, b = user._cmd.intent_position_m, site.box_pos
            depths.append(min(half[a] - abs(p[a] - b[a]) for a in range(2)))
    assert biggest < 3e-3                                  # < 3 m/s: no teleport
    assert depths, "no transition planned"
    n = len(depths)
    assert max(depths[n // 4: 3 * n // 4]) < 0.0           # never through the box


def test_json_out_writes_non_finite_numbers_as_null():
    import json

    from cohaptic.site.api.json_out import json_response
    r = json_response({"box_pos": [1.0, float("nan"), float("inf")], "peers": [{"w": -float("inf")}]})
    assert json.loads(r.body) == {"box_pos": [1.0, None, None], "peers": [{"w": None}]}
