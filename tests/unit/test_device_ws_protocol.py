"""The /ws/device messages: round trips, and each rejection reason on bad input."""

from __future__ import annotations

import json

import pytest

from cohaptic.devices import ws_protocol as W
from cohaptic.engine.errors import CohapticError

HELLO = dict(token="t0k", name="sim", dof=2, workspace_m=[[-0.1, -0.1, 0.0], [0.1, 0.1, 0.0]],
             max_force_n=8.0, rate_hz=1000.0)


def test_hello_round_trip():
    msg = W.parse_device_message(W.encode_hello(**HELLO))
    assert isinstance(msg, W.Hello)
    assert msg.dof == 2 and msg.token == "t0k" and msg.max_force_n == 8.0
    assert msg.workspace_m == ((-0.1, -0.1, 0.0), (0.1, 0.1, 0.0))


def test_sample_round_trip_with_and_without_velocity():
    a = W.parse_device_message(W.encode_sample(seq=7, t_s=1.25, position_m=(0.01, -0.02, 0)))
    assert a == W.Sample(seq=7, t_s=1.25, position_m=(0.01, -0.02, 0.0), velocity_m_per_s=None)
    b = W.parse_device_message(
        W.encode_sample(seq=8, t_s=1.5, position_m=(0, 0, 0), velocity_m_per_s=(0.1, 0, 0)))
    assert b.velocity_m_per_s == (0.1, 0.0, 0.0)


def test_site_messages_round_trip():
    w = W.parse_site_message(W.encode_welcome(site=2, control_period_s=1e-3, max_force_n=5.0))
    assert w == W.Welcome(site=2, control_period_s=1e-3, max_force_n=5.0)
    f = W.parse_site_message(W.encode_force(seq=3, t_s=0.5, force_n=(1.0, -2.0, 0.0)))
    assert f == W.Force(seq=3, t_s=0.5, force_n=(1.0, -2.0, 0.0))


def _sample(**over):
    obj = {"type": "sample", "seq": 1, "t_s": 0.0, "position_m": [0, 0, 0]}
    obj.update(over)
    return json.dumps(obj)


@pytest.mark.parametrize("text, reason", [
    ("{not json", "json"),
    (b"\xff\xfe", "json"),
    ("[1, 2]", "type"),
    ('{"type": "force", "seq": 1, "t_s": 0, "force_n": [0, 0, 0]}', "type"),
    ('{"type": "sample", "seq": 1, "t_s": 0}', "field"),
    (_sample(position_m=[0, 0]), "field"),
    (_sample(seq=True), "field"),
    (_sample(seq=-1), "range"),
    (_sample(positions_m=[0, 0, 0]), "field"),
    ('{"type":"sample","seq":1,"t_s":0,"position_m":[NaN,0,0]}', "non_finite"),
    ('{"type":"sample","seq":1,"t_s":0,"position_m":[1e999,0,0]}', "non_finite"),
    (_sample(position_m=[50.0, 0, 0]), "range"),
    (_sample(velocity_m_per_s=[0, 1e4, 0]), "range"),
    (" " * (W.MAX_FRAME_BYTES + 1), "size"),
    (json.dumps({**HELLO, "type": "hello", "dof": 6}), "range"),
    (json.dumps({**HELLO, "type": "hello", "rate_hz": 0}), "range"),
    (json.dumps({**HELLO, "type": "hello", "workspace_m": [[1, 0, 0], [0, 0, 0]]}), "range"),
    (json.dumps({**HELLO, "type": "hello", "token": 5}), "field"),
])
def test_rejections_carry_a_reason(text, reason):
    with pytest.raises(W.DeviceMessageError) as info:
        W.parse_device_message(text)
    assert info.value.reason == reason
    assert isinstance(info.value, CohapticError)


def test_encoders_refuse_nan_at_the_sender():
    with pytest.raises(W.DeviceMessageError) as info:
        W.encode_force(seq=0, t_s=0.0, force_n=(float("nan"), 0, 0))
    assert info.value.reason == "non_finite"
