"""Serial wire formats for USB devices: ``binary`` frames and newline ``text`` lines.

Pure codecs, no I/O. Both protocols carry the same two messages in the device's own units
and axes (the adapter maps them to VE metres, :mod:`.device_config`): ``P`` position
(device → host: sequence number, 3 coordinates) and ``F`` force (host → device: the echoed
sequence number of the position it was computed from, 3 components). ``binary`` (default)
is a fixed 19-byte frame with a CRC-16; ``text`` one ASCII line per message. The decoders
keep partial frames and resynchronise after garbage, counting each rejection by reason
(:data:`REJECT_REASONS`), never raising. Byte layouts: ``docs/serial-protocol.md``.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field
from typing import Iterable, Protocol

__all__ = [
    "PROTOCOLS",
    "KINDS",
    "REJECT_REASONS",
    "START",
    "FRAME_BYTES",
    "MAX_LINE_BYTES",
    "Frame",
    "crc16",
    "Decoder",
    "BinaryDecoder",
    "TextDecoder",
    "encode_frame",
    "make_decoder",
]

PROTOCOLS = ("binary", "text")
KINDS = {"position": b"P", "force": b"F"}
REJECT_REASONS = ("garbage", "crc", "truncated", "kind", "format", "non_finite", "range",
                  "size")

START = b"\xa5\x5a"
_BODY = struct.Struct("<cH3f")            # kind, seq, 3 x float32
_CRC = struct.Struct("<H")
FRAME_BYTES = len(START) + _BODY.size + _CRC.size   # 19
MAX_LINE_BYTES = 96                       # 'P 65535 ' + 3 numbers of ~20 chars, with room
SEQ_MODULUS = 1 << 16
_FLOAT32_MAX = 3.4028234663852886e38


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded message: kind ``'P'`` or ``'F'``, seq (uint16) and 3 values."""

    kind: str
    seq: int
    values: tuple[float, float, float]


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value of b'123456789' is 0x29B1): a few lines on an
    Arduino, and ``binascii.crc_hqx`` computes it in C here."""
    return binascii.crc_hqx(data, 0xFFFF)


# --------------------------------------------------------------------------- encoding
def _kind_byte(kind: str) -> bytes:
    try:
        return KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown frame kind {kind!r}; expected one of {', '.join(KINDS)}") from None


def encode_binary(kind: str, seq: int, values: Iterable[float]) -> bytes:
    """One binary frame of ``kind`` with ``seq`` and three values (finite only)."""
    x, y, z = (float(v) for v in values)
    for v in (x, y, z):
        if not math.isfinite(v) or abs(v) > _FLOAT32_MAX:
            raise ValueError(f"cannot encode non-finite or float32-overflowing value {v!r}")
    body = _BODY.pack(_kind_byte(kind), seq % SEQ_MODULUS, x, y, z)
    return START + body + _CRC.pack(crc16(body))


def encode_text(kind: str, seq: int, values: Iterable[float]) -> bytes:
    """One text line of ``kind`` with ``seq`` and three values (finite only)."""
    x, y, z = (float(v) for v in values)
    for v in (x, y, z):
        if not math.isfinite(v):
            raise ValueError(f"cannot encode non-finite value {v!r}")
    tag = _kind_byte(kind).decode()
    return f"{tag} {seq % SEQ_MODULUS} {x:.7g} {y:.7g} {z:.7g}\n".encode()


def encode_frame(protocol: str, kind: str, seq: int, values: Iterable[float]) -> bytes:
    """One message in ``protocol`` (``binary`` or ``text``); non-finite values refuse."""
    if protocol == "binary":
        return encode_binary(kind, seq, values)
    if protocol == "text":
        return encode_text(kind, seq, values)
    raise ValueError(f"unknown serial protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")


# --------------------------------------------------------------------------- decoding
class Decoder(Protocol):
    """Incremental decoder: feed bytes, get the good frames of the expected kind."""

    rejected: dict[str, int]
    frames: int

    def feed(self, data: bytes) -> list[Frame]: ...

    def drop_partial(self) -> bool: ...


@dataclass
class _Counts:
    rejected: dict[str, int] = field(default_factory=lambda: {r: 0 for r in REJECT_REASONS})
    frames: int = 0
    garbage_bytes: int = 0

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1


class BinaryDecoder(_Counts):
    """Fixed-size frames behind a start marker; resynchronises by scanning for the marker.

    A CRC failure drops only the marker's first byte and scans again, so a good frame
    that follows a bad one (or starts inside a truncated one) is still found. A failed
    frame that contains another start marker is counted as ``truncated``, not ``crc``.
    """

    def __init__(self, expect: str) -> None:
        super().__init__()
        self._expect = _kind_byte(expect)
        self._buf = bytearray()
        self._resyncing = False   # bytes skipped right after a rejected frame are its rest

    def feed(self, data: bytes) -> list[Frame]:
        """The complete frames in ``data`` plus what was buffered; bad ones counted."""
        buf = self._buf
        buf += data
        out: list[Frame] = []
        while True:
            start = buf.find(START)
            if start < 0:
                # Keep a trailing 0xA5: it may be the first half of the next marker.
                keep = 1 if buf.endswith(START[:1]) else 0
                self._skip(len(buf) - keep)
                return out
            if start:
                self._skip(start)
            if len(buf) < FRAME_BYTES:
                return out
            frame = self._decode_one(bytes(buf[:FRAME_BYTES]))
            if frame is None:
                del buf[:1]              # resync: search again from the next byte
                self._resyncing = True
                continue
            del buf[:FRAME_BYTES]
            self._resyncing = False
            out.append(frame)

    def _skip(self, n: int) -> None:
        if n > 0:
            del self._buf[:n]
            self.garbage_bytes += n
            if not self._resyncing:
                self.reject("garbage")

    def _decode_one(self, raw: bytes) -> Frame | None:
        body = raw[2:2 + _BODY.size]
        (crc,) = _CRC.unpack_from(raw, 2 + _BODY.size)
        if crc16(body) != crc:
            self.reject("truncated" if raw.find(START, 1) > 0 else "crc")
            return None
        kind, seq, x, y, z = _BODY.unpack(body)
        if kind != self._expect:
            self.reject("kind")
            return None
        return _checked(self, kind.decode(), seq, (x, y, z))

    def drop_partial(self) -> bool:
        """Called when the line went quiet: a partial frame left in the buffer is a
        truncated frame (the device reset or the cable moved mid-frame)."""
        if len(self._buf) > 1 or (self._buf and self._buf[:1] != START[:1]):
            self._buf.clear()
            self.reject("truncated")
            return True
        self._buf.clear()
        return False


class TextDecoder(_Counts):
    """Newline-delimited lines; a line with a second tag inside is a truncated line
    followed by a good one, and the good tail is still decoded."""

    def __init__(self, expect: str) -> None:
        super().__init__()
        self._expect = _kind_byte(expect).decode()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Frame]:
        """The complete lines in ``data`` plus what was buffered; bad ones counted."""
        buf = self._buf
        buf += data
        out: list[Frame] = []
        while True:
            end = buf.find(b"\n")
            if end < 0:
                if len(buf) > MAX_LINE_BYTES:
                    # An endless line: drop it, but keep a tag near its end (a new line).
                    cut = buf.rfind(self._expect.encode())
                    del buf[:cut if cut > 0 else len(buf)]
                    self.reject("size")
                return out
            line = bytes(buf[:end])
            del buf[:end + 1]
            frame = self._decode_line(line)
            if frame is not None:
                out.append(frame)

    def _decode_line(self, line: bytes) -> Frame | None:
        line = line.strip(b"\r \t")
        if not line:
            return None
        if len(line) > MAX_LINE_BYTES:
            self.reject("size")
            return None
        tag = self._expect.encode()
        cut = line.rfind(tag)
        if cut > 0:
            # Something precedes the last tag: a line cut short (or noise) then a new line.
            self.reject("truncated" if line.find(tag) == 0 else "garbage")
            line = line[cut:]
        elif cut < 0:
            self.reject("kind" if line[:1] in (b"P", b"F") else "garbage")
            return None
        parts = line.split()
        if parts[0] != tag or len(parts) not in (4, 5):
            self.reject("format")
            return None
        try:
            seq = int(parts[1])
            nums = [float(p) for p in parts[2:]]
        except ValueError:
            self.reject("format")
            return None
        if not 0 <= seq < SEQ_MODULUS:
            self.reject("range")
            return None
        if len(nums) == 2:
            nums.append(0.0)
        return _checked(self, self._expect, seq, (nums[0], nums[1], nums[2]))

    def drop_partial(self) -> bool:
        """Drop a half-received line (after a gap); True if there was one."""
        had = bool(self._buf.strip())
        self._buf.clear()
        if had:
            self.reject("truncated")
        return had


def _checked(counts: _Counts, kind: str, seq: int, values: tuple[float, float, float]) -> Frame | None:
    if not all(math.isfinite(v) for v in values):
        counts.reject("non_finite")
        return None
    counts.frames += 1
    return Frame(kind, seq, values)


def make_decoder(protocol: str, expect: str) -> BinaryDecoder | TextDecoder:
    """A decoder of ``protocol`` for frames of kind ``expect`` (``position`` or ``force``)."""
    if protocol == "binary":
        return BinaryDecoder(expect)
    if protocol == "text":
        return TextDecoder(expect)
    raise ValueError(f"unknown serial protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
