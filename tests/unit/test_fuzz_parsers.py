"""Property-based fuzzing (hypothesis) of every parser at the project's edges: peer frames
and the handshake, device messages and sample checks, serial frames, session TOML, device
files, REST bodies and the IPC. The property is the same everywhere: whatever comes in,
nothing escapes but the parser's documented error type (which carries a countable reason),
and what is accepted is within the documented bounds.
"""

from __future__ import annotations

import json
import math
import struct

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cohaptic.bridge.frames import HEADER_SIZE, decode_packet_frame, encode_packet_frame
from cohaptic.bridge.handshake import Refusal, check_accept, check_hello, encode_hello, parse_control
from cohaptic.devices.device_config import DeviceConfigError, parse_device_config
from cohaptic.devices.serial_protocol import BinaryDecoder, TextDecoder, encode_frame
from cohaptic.devices.ws_protocol import (MAX_ABS_POSITION_M, DeviceMessageError, Sample, SampleGate,
                                          parse_device_message, parse_site_message)
from cohaptic.engine import load_session
from cohaptic.engine.errors import PacketError, SessionError
from cohaptic.engine.limits import limits_for, packet_violation
from cohaptic.engine.packet import PACKET_SIZE, PeerPacket
from cohaptic.engine.session import parse_session
from cohaptic.site import ipc
from cohaptic.site.api.http_limits import MAX_JSON_INT, huge_number_path
from cohaptic.site.session_control import validate_gain_change, validate_scheme_change

SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SESSION = load_session("three-user")
FP = SESSION.fingerprint()

# JSON-like values with the nasty corners: huge integers, NaN/inf floats, deep nesting
scalars = (st.none() | st.booleans() | st.integers() | st.integers(min_value=10**300, max_value=10**400)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20))
json_values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=4)
                           | st.dictionaries(st.text(max_size=12), kids, max_size=5), max_leaves=20)


def _good_packet() -> PeerPacket:
    return PeerPacket(2, 7, 0.5, (0.0, 0.01, 0.0), (0.0, 0.0, 0.0), (0.001, 0.0, 0.0), (0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- peer frames
@SETTINGS
@given(st.binary(max_size=400))
def test_peer_frames_of_any_bytes_raise_only_packet_errors(data):
    try:
        header, payload = decode_packet_frame(data)
        PeerPacket.from_bytes(payload)
    except PacketError as exc:
        assert exc.reason in ("size", "kind", "version", "non_finite", "range", "magic")


@SETTINGS
@given(st.integers(0, 300), st.binary(min_size=1, max_size=8))
def test_a_valid_frame_with_any_bytes_overwritten_is_rejected_or_plausible(offset, patch):
    frame = bytearray(encode_packet_frame(3, 1.0, -1.0, 0.0, _good_packet().to_bytes(), 99))
    offset %= len(frame)
    frame[offset:offset + len(patch)] = patch[:len(frame) - offset]
    try:
        header, payload = decode_packet_frame(bytes(frame))
        pkt = PeerPacket.from_bytes(payload)
    except PacketError:
        return
    assert math.isfinite(header.send_time_s) and 0.0 <= header.echo_hold_s <= 60.0
    reason = packet_violation(pkt, limits_for(SESSION))       # never raises either
    assert reason is None or isinstance(reason, str)


@SETTINGS
@given(st.floats(allow_nan=False, allow_infinity=False), st.floats(allow_nan=False, allow_infinity=False))
def test_limits_refuse_any_copy_outside_the_workspace(x, v):
    lim = limits_for(SESSION)
    p = PeerPacket(2, 1, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (x, 0.0, 0.0), (v, 0.0, 0.0))
    inside = lim.workspace_min_m[0] <= x <= lim.workspace_max_m[0] and abs(v) <= lim.max_speed_m_per_s
    assert (packet_violation(p, lim) is None) == inside


# --------------------------------------------------------------------------- handshake
@SETTINGS
@given(st.text(max_size=300) | st.binary(max_size=100))
def test_control_frames_of_any_text_raise_only_refusals(text):
    try:
        msg = parse_control(text, 64 * 1024)
    except Refusal as exc:
        assert exc.reason == "malformed"
        return
    assert isinstance(msg, dict) and isinstance(msg["type"], str)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["type", "protocol", "site", "session", "token", "name",
                                        "epoch", "reason", "detail"]), json_values, max_size=9))
def test_hellos_and_accepts_of_any_shape_raise_only_refusals(fields):
    msg = dict(fields)
    for kind in ("hello", "accept", "refuse"):
        msg["type"] = kind
        try:
            hello = check_hello(msg, my_site=2, peers=SESSION.peers(2), fingerprint=FP, token="secret-token")
            assert hello.site_id == 1 and 0 <= hello.epoch < 2**32
        except Refusal:
            pass
        try:
            epoch = check_accept(msg, expected_site=2, fingerprint=FP)
            assert 0 <= epoch < 2**32
        except Refusal:
            pass


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_the_epoch_survives_the_handshake_and_the_frame_header(epoch):
    hello = check_hello(parse_control(encode_hello(1, FP, "secret-token", "x", epoch), 4096),
                        my_site=2, peers=SESSION.peers(2), fingerprint=FP, token="secret-token")
    header, _ = decode_packet_frame(encode_packet_frame(1, 0.0, -1.0, 0.0, _good_packet().to_bytes(), epoch))
    assert hello.epoch == header.epoch == epoch


# --------------------------------------------------------------------------- device messages
device_fields = st.dictionaries(
    st.sampled_from(["type", "seq", "t_s", "position_m", "velocity_m_per_s", "token", "name", "dof",
                     "workspace_m", "max_force_n", "rate_hz", "site", "control_period_s", "force_n"]),
    json_values, max_size=8)


@SETTINGS
@given(device_fields, st.sampled_from(["hello", "sample", "welcome", "force", None]))
def test_device_messages_of_any_shape_raise_only_device_errors(fields, kind):
    obj = dict(fields)
    if kind is not None:
        obj["type"] = kind
    try:
        text = json.dumps(obj)
    except (ValueError, OverflowError):
        return
    for parse in (parse_device_message, parse_site_message):
        try:
            msg = parse(text)
        except DeviceMessageError:
            continue
        if isinstance(msg, Sample):
            assert all(abs(c) <= MAX_ABS_POSITION_M for c in msg.position_m)
            assert 0 <= msg.seq < 2**63


@SETTINGS
@given(st.text(max_size=200) | st.binary(max_size=200))
def test_device_frames_of_any_text_raise_only_device_errors(text):
    try:
        parse_device_message(text)
    except DeviceMessageError:
        pass


@SETTINGS
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1.0, 1.0), st.floats(0.0, 1e-2)),
                min_size=2, max_size=30))
def test_the_sample_gate_passes_only_plausible_motion(steps):
    """Whatever the stream, every accepted sample is inside the workspace and reachable
    from the last accepted one at the plausible speed, unless it ends a run of samples
    that agree with each other (a re-homed device), which is counted."""
    gate = SampleGate(((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3)), 5.0)
    last = None
    t = rx = 0.0
    for k, (dt_dev, x, dt_rx) in enumerate(steps):
        t += dt_dev * 1e-3
        rx += dt_rx
        before = gate.reanchors
        try:
            gate.check(Sample(k, t, (x, 0.0, 0.0)), rx)
        except DeviceMessageError as exc:
            assert exc.reason in ("workspace", "jump")
            continue
        assert -0.305 <= x <= 0.305
        if last is not None and gate.reanchors == before:
            (pt, prx, px) = last
            allowed = 5.0 * max(0.0, min(t - pt, rx - prx + 0.1)) + 0.002
            assert abs(x - px) <= allowed + 1e-12
        last = (t, rx, x)


def test_a_device_alternating_between_two_places_never_gets_a_jump_through():
    gate = SampleGate(((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3)), 5.0)
    accepted = []
    for k in range(200):
        x = 0.25 if k % 2 else -0.25
        try:
            gate.check(Sample(k, k * 1e-3, (x, 0.0, 0.0)), k * 1e-3)
            accepted.append(x)
        except DeviceMessageError as exc:
            assert exc.reason == "jump"
    assert set(accepted) == {accepted[0]} and gate.reanchors == 0


def test_a_re_homed_device_is_followed_after_a_few_samples():
    gate = SampleGate(((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3)), 5.0)
    fates = []
    for k in range(20):
        x = 0.0 if k < 10 else 0.2 + 1e-4 * k
        try:
            gate.check(Sample(k, k * 1e-3, (x, 0.0, 0.0)), k * 1e-3)
            fates.append(True)
        except DeviceMessageError:
            fates.append(False)
    assert fates[:10] == [True] * 10 and fates[10:13] == [False] * 3 and all(fates[13:])


# --------------------------------------------------------------------------- serial frames
@SETTINGS
@given(st.lists(st.binary(max_size=60), max_size=10), st.sampled_from(["position", "force"]))
def test_serial_decoders_never_raise_and_keep_a_good_frame_after_garbage(chunks, kind):
    for decoder, protocol in ((BinaryDecoder(kind), "binary"), (TextDecoder(kind), "text")):
        for c in chunks:
            decoder.feed(c)
        decoder.drop_partial()
        good = encode_frame(protocol, kind, 7, (0.25, -0.5, 0.0))
        frames = decoder.feed((b"\n" if protocol == "text" else b"") + good)
        assert frames and frames[-1].seq == 7


# --------------------------------------------------------------------------- session TOML
def _session_doc() -> dict:
    return SESSION.to_dict()


@SETTINGS
@given(st.lists(st.tuples(st.sampled_from(["scheme", "control_period_s", "feedback_gain", "box",
                                           "wall", "sites", "links", "hub", "planar", "name",
                                           "contact_impulse_samples", "topology", "interaction",
                                           "passivity", "deadband", "force_predictor"]),
                          json_values), max_size=4))
def test_sessions_with_any_field_replaced_raise_only_session_errors(replacements):
    doc = _session_doc()
    for key, value in replacements:
        doc[key] = value
    try:
        s = parse_session(doc)
    except SessionError:
        return
    assert s.fingerprint()


@SETTINGS
@given(st.integers(0, 2), st.sampled_from(["one_way_delay_s", "packet_period_s", "copy_stiffness_n_per_m",
                                          "jitter_s", "loss", "sites", "at_site"]), json_values)
def test_links_with_any_value_raise_only_session_errors(k, key, value):
    doc = _session_doc()
    doc["links"][k][key] = value
    try:
        parse_session(doc)
    except SessionError:
        pass


@SETTINGS
@given(st.text(max_size=300))
def test_session_files_of_any_text_raise_only_session_errors(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("s") / "s.toml"
    path.write_text(text)
    try:
        load_session(path)
    except SessionError:
        pass


@SETTINGS
@given(st.dictionaries(st.sampled_from(["name", "protocol", "baudrate", "rate_hz", "axes", "signs",
                                        "scale", "offset_m", "workspace_m", "max_force_n",
                                        "workspace_margin_m", "stale_after_s", "ramp_s", "dof",
                                        "units"]), json_values, max_size=6))
def test_device_files_of_any_shape_raise_only_device_config_errors(table):
    try:
        parse_device_config(table)
    except DeviceConfigError:
        pass


# --------------------------------------------------------------------------- REST bodies
@SETTINGS
@given(json_values)
def test_gain_bodies_of_any_shape_raise_only_session_errors(body):
    try:
        new = validate_gain_change(SESSION, body, True)   # force: the analysis is not fuzzed
    except SessionError:
        return
    assert new.fingerprint()


@SETTINGS
@given(json_values)
def test_scheme_bodies_of_any_value_raise_only_session_errors(value):
    try:
        validate_scheme_change(SESSION, value)
    except SessionError:
        pass


@SETTINGS
@given(json_values)
def test_huge_numbers_are_found_wherever_they_sit(doc):
    where = huge_number_path({"x": doc})
    flat = json.dumps(doc, default=str) if not isinstance(doc, float) or math.isfinite(doc) else ""

    def has_huge(v) -> bool:
        if isinstance(v, bool):
            return False
        if isinstance(v, int):
            return abs(v) > MAX_JSON_INT
        if isinstance(v, dict):
            return any(has_huge(x) for x in v.values())
        if isinstance(v, list):
            return any(has_huge(x) for x in v)
        return False

    assert (where is not None) == has_huge(doc)
    assert flat is not None


# --------------------------------------------------------------------------- IPC
@SETTINGS
@given(st.sampled_from([t for t in ipc.MESSAGES if ipc.MESSAGES[t].__name__ != "SessionChange"]),
       st.binary(max_size=300))
def test_ipc_messages_of_any_bytes_raise_only_ipc_errors(tag, payload):
    try:
        ipc.decode(bytes((tag,)) + payload)
    except ipc.IpcError:
        pass


@pytest.mark.parametrize("table", [{"max_force_n": 10**400}, {"scale": [1, 10**400, 1]},
                                   {"workspace_m": [[0, 0, 0], [10**400, 1, 1]]}])
def test_device_files_with_integers_of_hundreds_of_digits_name_the_field(table):
    """Found by the fuzzing above: an OverflowError escaped the device-file parser."""
    with pytest.raises(DeviceConfigError):
        parse_device_config(table)
