"""Every device adapter against its device in software, with the one set of rules.

The adapters run their makers' real libraries, unpatched: HaplyHAPI against an emulated
2DIY board on a pseudo-terminal, websocket JSON against a stand-in Inverse Service,
pyOpenHaptics and forcedimension-core over ctypes against stand-in vendor libraries
compiled here with ``cc``. For each: the device file's mapping (axes, a flipped axis,
scale, offset) takes the handle to the right VE position; a VE force reaches the hand
as that force (through the pantograph's Jacobian, for the 2DIY); an excessive force is
clamped; a loop that stops commanding ramps the force to zero; an unplug is reported
and a replug resumes. Timing is never asserted: the machine is shared and noisy.
"""

from __future__ import annotations

import ctypes
import math
import os
import time
from dataclasses import dataclass
from typing import Callable

import pytest

from cohaptic.client_sim.haply_emulator import HaplyBoardEmulator
from cohaptic.client_sim.inverse_service_standin import InverseServiceStandIn
from cohaptic.client_sim.vendor_standins import StandinHand, build_libdrd, build_libhd
from cohaptic.devices.adapter import DeviceAdapter
from cohaptic.devices.device_config import DeviceConfig
from cohaptic.engine.users import SimulatedHand, hold

pytestmark = [
    pytest.mark.timeout(120),
    # pyOpenHaptics' error check raises KeyError inside its servo callback for error codes
    # it does not list (a lost device's HD_COMM_ERROR); ctypes reports it and the callback
    # ends, which is how the adapter sees the unplug.
    pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"),
]

Vec3 = tuple[float, float, float]


def poll(pred: Callable[[], bool], timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


@dataclass
class Rig:
    """A device in software and the adapter driving it, seen from the VE frame."""

    config: DeviceConfig
    make: Callable[[], DeviceAdapter]
    place: Callable[[Vec3], None]            # hold the handle at a VE position
    felt: Callable[[], Vec3]                 # the force the hand feels, VE newtons
    unplug: Callable[[], None]
    replug: Callable[[], None]
    a: Vec3 = (0.0, 0.0, 0.0)               # two VE points the handle can reach
    b: Vec3 = (0.0, 0.0, 0.0)
    tol_m: float = 1e-5                      # position resolution (encoder counts, mm floats)
    compliance_m_per_n: float = 0.0          # how far the hand yields per newton (stand-ins)


def _hand(pos: Vec3) -> SimulatedHand:
    """A firm grip: stiff, well damped arm (stable at 1 kHz: ω·Tc ≈ 0.7)."""
    return SimulatedHand(position_m=pos, stiffness_n_per_m=5000.0, damping_n_s_per_m=40.0)


# --------------------------------------------------------------------------- rigs
def haply_rig(tmp_path) -> Rig:
    # the 2DIY's plane is x-y; here its y points the VE's -y, millimetre offsets ...
    cfg = DeviceConfig(dof=2, axes=(0, 1, -1), scale=(1.0, -1.0, 1.0), offset_m=(0.01, 0.12, 0.004),
                       max_force_n=3.0, name="2DIY under test")
    link = str(tmp_path / "ttyHAPLY")
    start = cfg.to_ve((0.02, 0.10, 0.0))
    state: dict = {}

    def board(pos: Vec3) -> HaplyBoardEmulator:
        hand = _hand(pos)
        return HaplyBoardEmulator(config=cfg, hand=hand, behaviour=hold(pos), link=link).start()

    state["emu"] = board(start)

    def place(pos: Vec3) -> None:
        emu = state["emu"]
        emu.behaviour = hold(pos)
        emu.hand.position[:] = pos
        emu.hand.velocity[:] = [0.0, 0.0, 0.0]

    def make() -> DeviceAdapter:
        from cohaptic.devices.haply_2diy import Haply2DIY
        return Haply2DIY(link, cfg)

    def replug() -> None:
        state["emu"] = board(start)

    rig = Rig(cfg, make, place, lambda: state["emu"].force_n, lambda: state["emu"].stop(), replug,
              a=cfg.to_ve((0.015, 0.09, 0.0)), b=cfg.to_ve((-0.02, 0.11, 0.0)), tol_m=2e-4)
    rig.state = state  # type: ignore[attr-defined]
    return rig


def inverse3_rig(tmp_path) -> Rig:
    cfg = DeviceConfig(dof=3, axes=(0, 2, 1), scale=(1.0, 1.0, -1.0), offset_m=(0.0, -0.05, 0.02),
                       max_force_n=3.0, name="Inverse3 under test")
    start = cfg.to_ve((0.01, -0.12, 0.03))
    state: dict = {}

    def service(port: int = 0) -> InverseServiceStandIn:
        return InverseServiceStandIn(config=cfg, hand=_hand(start), behaviour=hold(start), port=port).start()

    state["svc"] = service()
    port = state["svc"].port

    def place(pos: Vec3) -> None:
        svc = state["svc"]
        with svc._lock:
            svc.behaviour = hold(pos)
            svc.hand.position[:] = pos
            svc.hand.velocity[:] = [0.0, 0.0, 0.0]

    def make() -> DeviceAdapter:
        from cohaptic.devices.inverse3 import Inverse3
        return Inverse3(f"ws://127.0.0.1:{port}", cfg)

    def replug() -> None:
        state["svc"] = service(port)

    return Rig(cfg, make, place, lambda: state["svc"].force_n, lambda: state["svc"].stop(), replug,
               a=cfg.to_ve((0.012, -0.1, 0.02)), b=cfg.to_ve((-0.03, -0.14, 0.05)), tol_m=1e-6)


@pytest.fixture(scope="module")
def standins(tmp_path_factory):
    """The stand-in libraries, built once; the wrappers then find them as they would
    the vendors' (libHD.so by its name, libdrd through FDSDK)."""
    d = tmp_path_factory.mktemp("standins")
    hd = build_libhd(d / "openhaptics")
    sdk = build_libdrd(d / "fdsdk")
    hand = StandinHand.in_folder(d)
    env = {**hand.env(), "FDSDK": str(sdk)}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    # libHD.so is opened by name when pyOpenHaptics is imported; the loader takes an
    # already-loaded library of that soname, so load the stand-in first.
    ctypes.CDLL(str(hd / "libHD.so"), mode=ctypes.RTLD_GLOBAL)
    yield hand
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _standin_rig(hand: StandinHand, cfg: DeviceConfig, make: Callable[[], DeviceAdapter],
                 units_per_m: float, hand_n_per_unit: float) -> Rig:
    unplugged = {"v": False}

    def place(pos: Vec3) -> None:
        hand.set(tuple(v * 1.0 for v in cfg.to_device(pos)), unplugged["v"])  # type: ignore[arg-type]
        hand.last = pos  # type: ignore[attr-defined]

    def felt() -> Vec3:
        got = hand.read()
        return cfg.force_to_ve(got[1]) if got else (0.0, 0.0, 0.0)

    def set_plug(u: bool) -> None:
        unplugged["v"] = u
        place(getattr(hand, "last", cfg.to_ve((0.0, 0.0, 0.0))))

    return Rig(cfg, make, place, felt, lambda: set_plug(True), lambda: set_plug(False),
               a=(0.012, -0.031, 0.007), b=(-0.01, -0.02, -0.004), tol_m=1e-6,
               compliance_m_per_n=1.0 / (hand_n_per_unit * units_per_m))


def touch_rig(standins) -> Rig:
    cfg = DeviceConfig(dof=3, axes=(0, 1, 2), scale=(0.001, 0.001, -0.001), offset_m=(0.0, -0.04, 0.0),
                       max_force_n=2.5, name="Touch under test", workspace_m=((-0.3,) * 3, (0.3,) * 3))

    def make() -> DeviceAdapter:
        from cohaptic.devices.openhaptics import GeomagicTouch
        return GeomagicTouch("Default Device", cfg)

    return _standin_rig(standins, cfg, make, 1000.0, 0.2)


def forcedimension_rig(standins) -> Rig:
    cfg = DeviceConfig(dof=3, axes=(1, 0, 2), scale=(-1.0, 1.0, 1.0), offset_m=(0.0, -0.03, 0.01),
                       max_force_n=4.0, name="delta under test")

    def make() -> DeviceAdapter:
        from cohaptic.devices.forcedimension import ForceDimension
        return ForceDimension("", cfg)

    return _standin_rig(standins, cfg, make, 1.0, 200.0)


ALL = ["haply-2diy", "inverse3", "touch", "forcedimension"]


@pytest.fixture
def rig(request, tmp_path):
    if request.param == "haply-2diy":
        r = haply_rig(tmp_path)
    elif request.param == "inverse3":
        r = inverse3_rig(tmp_path)
    else:
        hand = request.getfixturevalue("standins")
        hand.set((0.0, 0.0, 0.0))
        r = touch_rig(hand) if request.param == "touch" else forcedimension_rig(hand)
    yield r
    r.unplug()


def _near(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b))


def _hold_force(dev: DeviceAdapter, f: Vec3, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        dev.command_force(f)
        time.sleep(0.001)


# --------------------------------------------------------------------------- the rules
@pytest.mark.parametrize("rig", ALL, indirect=True)
def test_mapping_force_clamp_stale_ramp_unplug_replug(rig: Rig):
    cfg = rig.config
    target = rig.a
    rig.place(target)
    dev = rig.make().start()
    try:
        assert dev.wait_connected(10.0), dev.status()
        # the mapping: the handle at `target` reads as `target` in the VE frame
        assert poll(lambda: dev.latest() is not None and _near(dev.latest().position_m, target, rig.tol_m)), \
            (dev.latest(), target)
        st = dev.status()
        assert st["state"] == "connected" and st["connected"] and st["kind"] == dev.kind
        # a VE force reaches the hand as that force (device axes, signs and units undone)
        push = (0.8, -0.5, 0.3) if cfg.dof == 3 else (0.8, -0.5, 0.0)
        _hold_force(dev, push, 0.3)
        assert poll(lambda: (dev.command_force(push) or True) and _near(rig.felt(), push, 0.01)), rig.felt()
        if rig.compliance_m_per_n:      # and the hand yields to it, which the device reads back
            moved = tuple(t + rig.compliance_m_per_n * p for t, p in zip(target, push))
            assert poll(lambda: (dev.command_force(push) or True) and _near(dev.latest().position_m, moved, 1e-4))
        # an excessive force is clamped to the limit, direction kept
        big = (40.0, 30.0, 0.0)
        _hold_force(dev, big, 0.2)
        assert poll(lambda: (dev.command_force(big) or True)
                    and abs(math.hypot(*rig.felt()) - cfg.max_force_n) < 0.02), rig.felt()
        f = rig.felt()
        assert abs(f[0] / f[1] - 4.0 / 3.0) < 0.02
        # the loop stops commanding: the force ramps to zero (stale after 20 ms, 20 ms ramp)
        t0 = time.monotonic()
        # (the device's felt force and the adapter's reported one: under load the device may
        # drop the force on a lost connection before the adapter's thread has run again)
        assert poll(lambda: math.hypot(*rig.felt()) < 1e-6
                    and dev.status()["force_n"] == [0.0, 0.0, 0.0]), (rig.felt(), dev.status())
        assert time.monotonic() - t0 < 5.0
        # unplug: reported, and the adapter keeps trying
        rig.unplug()
        assert poll(lambda: dev.status()["state"] == "unplugged"), dev.status()
        st = dev.status()
        assert not st["connected"] and st["unplugs"] == 1 and st["last_error"]
        # replug: found again, readings resume at the new place
        rig.replug()
        again = rig.b
        rig.place(again)
        assert poll(lambda: dev.status()["state"] == "connected"), dev.status()
        assert poll(lambda: _near(dev.latest().position_m, again, rig.tol_m)), (dev.latest(), again)
        assert dev.status()["connects"] == 2
    finally:
        dev.stop()
    assert dev.status()["state"] == "stopped"


# (a pantograph's handle cannot leave the linkage's reach, so the 2DIY is not in this one)
@pytest.mark.parametrize("rig", ["inverse3", "touch", "forcedimension"], indirect=True)
def test_out_of_workspace_readings_are_rejected_and_counted(rig: Rig):
    cfg = rig.config
    inside = rig.a
    rig.place(inside)
    dev = rig.make().start()
    try:
        assert dev.wait_connected(10.0)
        assert poll(lambda: dev.latest() is not None)
        far = tuple(v + (0.5 if a == 0 else 0.0) for a, v in enumerate(inside))  # 50 cm off in x
        rig.place(far)      # type: ignore[arg-type]
        assert poll(lambda: dev.status()["rejected"].get("range", 0) > 0), dev.status()
        assert cfg.in_range(dev.latest().position_m)
    finally:
        dev.stop()


@pytest.mark.parametrize("kind,needs", [
    ("forcedimension", "Force Dimension SDK's libdrd"),
    ("touch", "OpenHaptics' libHD.so"),
])
def test_missing_vendor_library_is_one_line(kind, needs):
    """The Python wrapper installed but not the vendor's library: one line naming it
    (in a fresh interpreter: the wrappers load their library once, on import)."""
    import os
    import subprocess
    import sys
    env = dict(os.environ, FDSDK="/nonexistent", HOME="/nonexistent", LD_LIBRARY_PATH="")
    code = ("from cohaptic.devices.registry import check_support\n"
            "from cohaptic.devices.adapter import MissingDeviceSupport\n"
            "try:\n    check_support(%r)\nexcept MissingDeviceSupport as e:\n    print('MISSING', e)\n" % kind)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60).stdout
    lines = [ln for ln in out.splitlines() if ln.startswith("MISSING")]
    assert len(lines) == 1 and needs in lines[0], out
