"""Device settings: axis/unit mapping both ways, force safety helpers, TOML loading."""

from __future__ import annotations

import math

import pytest

from cohaptic.devices.device_config import DeviceConfig, DeviceConfigError, load_device_config
from cohaptic.devices.force_safety import clamp_force, safe_force, stale_force_scale


def test_mapping_swaps_flips_scales_and_offsets():
    c = DeviceConfig(dof=2, axes=(1, 0, -1), scale=(0.001, -0.001, 1.0), offset_m=(0.0, 0.01, 0.02))
    ve = c.to_ve((10.0, 20.0, 99.0))          # device mm; device z ignored (2-DOF)
    assert ve == pytest.approx((0.02, 0.01 - 0.01, 0.02))
    assert c.to_device(ve)[:2] == pytest.approx((10.0, 20.0))
    # A force along VE +y must push along device x, flipped because scale[1] < 0.
    assert c.force_to_device((0.0, 2.0, 5.0)) == pytest.approx((-2.0, 0.0, 0.0))
    assert c.force_to_ve(c.force_to_device((1.0, 2.0, 0.0))) == pytest.approx((1.0, 2.0, 0.0))


def test_range_check_uses_workspace_and_margin():
    c = DeviceConfig(workspace_m=((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1)), workspace_margin_m=0.05)
    assert c.in_range((0.14, 0.0, 0.0)) and not c.in_range((0.16, 0.0, 0.0))


@pytest.mark.parametrize("kwargs, field", [
    (dict(dof=4), "dof"),
    (dict(protocol="morse"), "protocol"),
    (dict(dof=2, axes=(0, 2, -1)), "axes"),
    (dict(axes=(0, 0, 1), dof=3), "axes"),
    (dict(scale=(0.0, 1.0, 1.0)), "scale"),
    (dict(max_force_n=0.0), "max_force_n"),
    (dict(rate_hz=math.nan), "rate_hz"),
    (dict(workspace_m=((1, 0, 0), (0, 0, 0))), "workspace_m"),
])
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(DeviceConfigError) as info:
        DeviceConfig(**kwargs)
    assert info.value.field == field


def test_load_device_file(tmp_path):
    p = tmp_path / "haply.toml"
    p.write_text('[device]\nname = "2DIY"\nprotocol = "text"\ndof = 2\nscale = [0.001, 0.001, 1]\n'
                 'offset_m = [0, -0.1, 0]\nmax_force_n = 4\nrate_hz = 500\n')
    c = load_device_config(p)
    assert (c.name, c.protocol, c.dof, c.max_force_n, c.rate_hz) == ("2DIY", "text", 2, 4.0, 500.0)
    assert c.to_ve((100.0, 100.0, 0.0)) == pytest.approx((0.1, 0.0, 0.0))
    p.write_text("[device]\nmax_froce_n = 4\n")
    with pytest.raises(DeviceConfigError, match="max_froce_n"):
        load_device_config(p)
    with pytest.raises(DeviceConfigError, match="no device file"):
        load_device_config(tmp_path / "missing.toml")


def test_clamp_keeps_direction_and_zeroes_non_finite():
    f = clamp_force((30.0, 40.0, 0.0), 5.0)
    assert f == pytest.approx((3.0, 4.0, 0.0))
    assert clamp_force((1.0, 2.0, 0.0), 5.0) == (1.0, 2.0, 0.0)
    assert clamp_force((math.nan, 1.0, 0.0), 5.0) == (0.0, 0.0, 0.0)
    assert clamp_force((math.inf, 1.0, 0.0), 5.0) == (0.0, 0.0, 0.0)


def test_stale_ramp():
    k = lambda age: stale_force_scale(age, stale_after_s=0.02, ramp_s=0.02)  # noqa: E731
    assert k(0.0) == 1.0 and k(0.02) == 1.0
    assert k(0.03) == pytest.approx(0.5)
    assert k(0.04) == 0.0 and k(10.0) == 0.0 and k(math.inf) == 0.0 and k(math.nan) == 0.0
    assert safe_force((0.0, 10.0, 0.0), 4.0, 0.03) == pytest.approx((0.0, 2.0, 0.0))
