"""Pure parts of the device layer: the 2DIY's kinematics (HaplyHAPI's Pantograph against
our independent inverse kinematics and virtual work), the Inverse Service's JSON as the
IsaacLab integration writes it, and the --device kinds with their default mappings."""

from __future__ import annotations

import json
import math

import pytest

from cohaptic.client_sim.haply_emulator import joint_force, pantograph_fk, pantograph_ik
from cohaptic.devices.device_config import DeviceConfig
from cohaptic.devices.inverse3 import encode_force_command, parse_state
from cohaptic.devices.registry import (default_config, effective_config, parse_device_spec)
from cohaptic.engine.errors import CohapticError

HaplyHAPI = pytest.importorskip("HaplyHAPI")

GRID = [(x, y) for x in (-0.06, -0.03, 0.0, 0.02, 0.05) for y in (0.05, 0.08, 0.11, 0.14)]


def _reachable(x: float, y: float, d_m: float = 0.0) -> bool:
    try:
        pantograph_ik(x, y, d_m)
    except ValueError:
        return False
    return True


def _above_elbows(x: float, y: float) -> bool:
    """The working region: the handle above both elbows. HaplyHAPI takes the distal links'
    angles from acos (0..π), so its Jacobian holds only there (docs/devices.md)."""
    th1, th2 = pantograph_ik(x, y)
    return y > 0.07 * max(math.sin(th1), math.sin(th2))


@pytest.mark.parametrize("version,d_m", [(2, 0.0), (3, 0.038)])
def test_haply_forward_kinematics_inverts_our_inverse_kinematics(version, d_m):
    panto = HaplyHAPI.Pantograph(version)
    for x, y in GRID:
        if not _reachable(x + d_m / 2, y, d_m):
            continue
        th1, th2 = pantograph_ik(x + d_m / 2, y, d_m)
        panto.forwardKinematics([math.degrees(th1), math.degrees(th2)])
        px, py = panto.get_coordinate()
        assert abs(px - (x + d_m / 2)) < 1e-9 and abs(py - y) < 1e-9
        assert pantograph_fk(th1, th2, d_m) == pytest.approx((px, py), abs=1e-9)


def test_rest_encoder_offsets_are_the_2diy_rest_pose():
    """Haply's example offsets (241°, -61°) are the arm angles with the handle nearest the motors."""
    th1, th2 = pantograph_ik(*pantograph_fk(math.radians(241.0), math.radians(-61.0)))
    assert math.degrees(th1) == pytest.approx(241.0, abs=1e-6)
    assert math.degrees(th2) == pytest.approx(-61.0, abs=1e-6)


def test_haply_torques_render_the_commanded_force_by_virtual_work():
    """τ = Jᵀf in HaplyHAPI; f = (∂θ/∂p)ᵀ τ from our kinematics gives the force back."""
    panto = HaplyHAPI.Pantograph()
    working = [(x, y) for x, y in GRID if _above_elbows(x, y)]
    assert len(working) >= 15
    for x, y in working:
        th1, th2 = pantograph_ik(x, y)
        panto.forwardKinematics([math.degrees(th1), math.degrees(th2)])
        for f in ((1.0, 0.0), (0.0, 1.0), (-0.7, 2.2)):
            panto.torqueCalculation(list(f))
            tau1, tau2 = panto.get_torque()
            assert joint_force(x, y, tau1, tau2) == pytest.approx(f, abs=1e-5)


def test_inverse_service_messages_follow_the_isaaclab_format():
    state = json.dumps({"inverse3": [{"device_id": "049D", "state": {
        "cursor_position": {"x": 0.01, "y": -0.12, "z": 0.2},
        "cursor_velocity": {"x": 0.0, "y": 0.5, "z": 0.0}}}],
        "wireless_verse_grip": [{"device_id": "A1", "state": {"buttons": {"a": True}}}]})
    assert parse_state(state) == ("049D", (0.01, -0.12, 0.2), (0.0, 0.5, 0.0))
    assert parse_state(json.dumps({"inverse3": []})) is None
    cmd = json.loads(encode_force_command("049D", (0.5, -1.0, 0.0)))
    assert cmd == {"inverse3": [{"device_id": "049D", "commands": {
        "set_cursor_force": {"values": {"x": 0.5, "y": -1.0, "z": 0.0}}}}]}
    with pytest.raises(ValueError):
        parse_state("{not json")


def test_a_device_spec_names_a_kind_and_a_target_and_a_bad_one_is_one_line():
    assert parse_device_spec("haply-2diy:/dev/ttyACM0").target == "/dev/ttyACM0"
    assert parse_device_spec("inverse3:ws://127.0.0.1:10001").kind == "inverse3"
    assert parse_device_spec("touch").target == ""
    assert parse_device_spec("forcedimension").kind == "forcedimension"
    for bad in ("haply-2diy", "falcon:x", "inverse3"):
        with pytest.raises(CohapticError) as err:
            parse_device_spec(bad)
        assert "\n" not in str(err.value)


@pytest.mark.parametrize("kind", ["haply-2diy", "inverse3", "touch", "forcedimension"])
def test_default_mapping_puts_the_device_home_on_the_rest_position(kind):
    from cohaptic.devices.registry import _home
    rest = (0.0, -0.045, 0.01)
    cfg = default_config(kind, rest)
    home, scale, dof, axes = _home(kind)
    assert cfg.dof == dof and cfg.mapped_axes == axes
    assert cfg.to_ve(home) == pytest.approx(rest)
    for a, m in enumerate(axes):        # 1 cm along the device axis feeding VE axis a moves a only
        if m < 0:
            continue
        moved = list(home)
        moved[m] += 0.01 / scale
        want = list(rest)
        want[a] += 0.01
        assert cfg.to_ve(moved) == pytest.approx(want)
    # a VE force comes back along the same device axes, in newtons
    f = cfg.force_to_device((1.0, 2.0, 3.0))
    assert all(f[m] == pytest.approx((1.0, 2.0, 3.0)[a]) for a, m in enumerate(axes) if m >= 0)
    # the limit is the smaller of the device's and the session's
    assert effective_config(kind, None, rest, 2.5).max_force_n == 2.5
    assert effective_config(kind, DeviceConfig(max_force_n=1.5), rest, 2.5).max_force_n == 1.5
