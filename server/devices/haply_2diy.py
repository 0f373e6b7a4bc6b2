"""Haply 2DIY (a 2-DOF pantograph, the device class of the thesis's experiments) through
Haply's own ``HaplyHAPI`` package: its Board speaks the board's serial protocol, its
Device and Pantograph do the forward kinematics (encoder angles -> end effector, metres)
and the torque calculation (force -> joint torques through the Jacobian).

One exchange per loop tick: ``device_write_torques`` sends the torques (the board takes
every torque message as a request too) and ``device_read_data`` reads the encoder angles
it answers with. ``Device.device_read_request`` is not used: in HaplyHAPI 1.0.1 it fails
with an IndexError on a device with actuators, and the torque message already asks.
Wiring and encoder constants are those of Haply's own 2DIY example.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from .adapter import AdapterCore, MissingDeviceSupport
from .device_config import DeviceConfig

__all__ = ["Haply2DIY", "HAPLY_HOME_M", "import_haply", "CW", "CCW", "ENCODER_RESOLUTION",
           "ENCODER_OFFSETS_DEG", "DEVICE_ID"]

CCW, CW = 0, 1
DEVICE_ID = 5                               # the id Haply's examples give the 2DIY
ENCODER_RESOLUTION = 10752                  # counts per revolution
ENCODER_OFFSETS_DEG = (241.0, -61.0)        # arm angles at the encoders' zero (Haply's example)
HAPLY_HOME_M = (0.0, 0.10, 0.0)             # mid-workspace, device frame: mapped onto the rest position
READ_TIMEOUT_S = 0.05                       # a board that stops answering is lost, not waited for


def import_haply() -> Any:
    """The ``HaplyHAPI`` module, or one line naming what to install."""
    try:
        import HaplyHAPI
    except ImportError:
        raise MissingDeviceSupport("haply-2diy needs Haply's HaplyHAPI package: "
                                   "pip install 'cohaptic[haply]'") from None
    return HaplyHAPI


class Haply2DIY(AdapterCore):
    """A 2DIY on ``path`` (its USB serial port). Positions are the Pantograph's (metres,
    device frame), forces go through its torque calculation; the device file maps both."""

    kind = "haply-2diy"
    pace = "command"

    def __init__(self, path: str, config: DeviceConfig, *, baudrate: int = 0, pantograph_version: int = 2,
                 **kw: Any) -> None:
        self._hapi = import_haply()
        super().__init__(path, config, **kw)
        self.baudrate = baudrate or config.baudrate
        self.pantograph_version = pantograph_version
        self._board: Any = None
        self._device: Any = None
        self._angles_deg: list[float] = [0.0, 0.0]
        self._torques: list[float] = [0.0, 0.0]
        self._short_reads = 0

    def _open(self) -> None:
        h = self._hapi
        if self._board is None:
            self._board = h.Board(self.kind, self.target, self.baudrate)     # opens, resets the board
            self._device = self._make_device(self._board)
        else:                   # a replug: same objects (Device keeps wiring state per class)
            port = self._port()
            if not port.is_open:
                port.open()
            self._board.transmit(0, 0, bytearray(0), [])                     # the board's reset
        port = self._port()
        port.timeout = READ_TIMEOUT_S
        port.reset_input_buffer()
        self._device.device_set_parameters()

    def _make_device(self, board: Any) -> Any:
        h = self._hapi
        dev = h.Device(DEVICE_ID, board)
        # HaplyHAPI keeps the port-to-actuator tables as *class* attributes that
        # add_actuator/add_encoder mutate in place, so a second Device in one process
        # would see the first's wiring and fail; give this one its own tables.
        dev._Device__actuatorPositions = bytearray(4)
        dev._Device__encoderPositions = bytearray(4)
        dev.set_mechanism(h.Pantograph(self.pantograph_version))
        dev.add_actuator(1, CCW, 2)
        dev.add_actuator(2, CW, 1)
        dev.add_encoder(1, CCW, ENCODER_OFFSETS_DEG[0], ENCODER_RESOLUTION, 2)
        dev.add_encoder(2, CW, ENCODER_OFFSETS_DEG[1], ENCODER_RESOLUTION, 1)
        return dev

    def _port(self) -> Any:
        # Board opens its pyserial port without a timeout; we need to set one (a silent
        # board must not hang the I/O thread) and to reopen it after an unplug.
        return self._board._Board__port

    def _exchange(self, force_device: Sequence[float]) -> tuple[Sequence[float], None] | None:
        dev = self._device
        self._torques = dev.set_device_torques([force_device[0], force_device[1]])
        dev.device_write_torques()
        try:
            dev.device_read_data()
        except IndexError:                   # short read: the board did not answer in time
            self._short_reads += 1
            self._port().reset_input_buffer()
            if self._short_reads % 20 == 0:
                raise ConnectionError(f"board silent for {self._short_reads} requests") from None
            return None
        self._short_reads = 0
        angles = dev.get_device_angles()
        self._angles_deg = [float(a) for a in angles]
        if not all(math.isfinite(a) for a in self._angles_deg):
            self._reject("non_finite")
            return None
        x, y = dev.get_device_position(angles)        # forward kinematics (also sets the Jacobian)
        return (x, y, 0.0), None

    def _close(self) -> None:
        if self._board is not None:
            port = self._port()
            if port.is_open:
                port.close()

    def _extra_status(self) -> dict[str, Any]:
        return {"angles_deg": [round(a, 3) for a in self._angles_deg],
                "torques_n_m": [round(float(t), 6) for t in self._torques]}
