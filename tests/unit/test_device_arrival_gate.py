"""The device gate's box rule (pure): a hand arrives outside the box or on it, and never
steps more than 10 mm deeper in one sample."""

from __future__ import annotations

import pytest

from cohaptic.devices.ws_protocol import (DeviceMessageError, Sample, SampleGate,
                                          inside_box_depth_m, parse_device_message)

BOX = ((0.0, 0.0, 0.0), (0.02, 0.02, 0.02))
WS = ((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3))


def _gate() -> SampleGate:
    return SampleGate(WS, 5.0)


@pytest.mark.parametrize("depth_mm,ok", [(0.0, True), (9.0, True), (11.0, False), (20.0, False)])
def test_a_first_sample_may_land_on_a_face_or_one_step_in(depth_mm, ok):
    p = (-0.02 + depth_mm * 1e-3, 0.0, 0.0)
    assert inside_box_depth_m(p, BOX) == pytest.approx(depth_mm * 1e-3)
    gate = _gate()
    if ok:
        gate.check(Sample(1, 0.0, p), 0.0, BOX)
    else:
        with pytest.raises(DeviceMessageError) as err:
            gate.check(Sample(1, 0.0, p), 0.0, BOX)
        assert err.value.reason == "inside_box"


def test_steps_into_the_box_are_bounded_and_a_re_homing_into_it_refused():
    gate = _gate()
    gate.check(Sample(1, 0.0, (-0.02, 0.0, 0.0)), 0.0, BOX)            # on the face
    gate.check(Sample(2, 0.002, (-0.012, 0.0, 0.0)), 0.002, BOX)       # 8 mm in: a push
    with pytest.raises(DeviceMessageError) as err:                      # 0.03 m/s... 12 mm more
        gate.check(Sample(3, 0.01, (0.0, 0.0, 0.0)), 0.01, BOX)
    assert err.value.reason == "inside_box"
    reasons = []
    for k in range(4, 12):                   # agreeing samples far inside: a re-homing
        try:
            gate.check(Sample(k, 0.01 + k * 1e-4, (0.0, 0.0, 0.0)), 0.01 + k * 1e-4, BOX)
            reasons.append("ok")
        except DeviceMessageError as exc:
            reasons.append(exc.reason)
    assert "ok" not in reasons
    gate.check(Sample(20, 0.02, (-0.0125, 0.0, 0.0)), 0.02, BOX)        # back where it was
    # the box's own motion does not count: the same hand, the box moved onto it
    moved = ((0.01, 0.0, 0.0), (0.02, 0.02, 0.02))
    gate.check(Sample(21, 0.021, (-0.0125, 0.0, 0.0)), 0.021, moved)


def test_null_is_refused_where_the_protocol_forbids_it():
    with pytest.raises(DeviceMessageError) as err:
        parse_device_message('{"type": "sample", "seq": 1, "t_s": 0.0, "position_m": [0, 0, 0],'
                             ' "velocity_m_per_s": null}')
    assert err.value.reason == "null"
