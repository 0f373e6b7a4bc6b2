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


# ---------------------------------------------------------------- the intake's budgets
def _grants(bucket, times):
    return [t for t in times if bucket.take(t)]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_token_bucket_never_grants_more_than_rate_times_window_plus_burst(seed):
    """Over any window of length T: at most rate·T + burst grants (the loop's bound),
    for requests at random times, bursts and floods."""
    import random

    from cohaptic.site.api.device_endpoint import TokenBucket

    rng = random.Random(seed)
    t, times = 0.0, []
    for _ in range(5000):
        t += rng.choice([0.0, 1e-5, 2e-4, 1e-3, 3e-3]) * rng.random()
        times.append(t)
    rate, burst = 1000.0, 2
    got = _grants(TokenBucket(rate, burst, 0.0), times)
    for i, a in enumerate(got):
        for b in got[i:i + 50]:
            n = sum(1 for x in got[i:i + 50] if a <= x <= b)
            assert n <= rate * (b - a) + burst + 1e-6, (a, b, n)


def test_token_bucket_takes_a_sample_that_follows_a_late_one_at_once():
    """A 1 kHz device whose second sample is 0.3 ms late: the third, 0.7 ms after it, is
    granted at once (held for the rest of a period it would miss its tick and the force
    would come a millisecond late); a fourth 0.1 ms later waits for its token: (1 - 0.8)
    tokens at 1000 a second, 0.2 ms."""
    from cohaptic.site.api.device_endpoint import TokenBucket

    b = TokenBucket(1000.0, 2, 0.0)
    assert b.take(0.0) and b.take(0.0013) and b.take(0.0020)
    assert not b.take(0.0021)
    assert b.wait_s(0.0021) == pytest.approx(2e-4)
    assert not b.take(0.0022) and b.take(0.0021 + 2e-4)
