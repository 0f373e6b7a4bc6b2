"""Serial codecs: round trips, and resynchronisation/rejection on every kind of bad input."""

from __future__ import annotations

import struct

import pytest

from cohaptic.devices import serial_protocol as S


def frames(protocol, kind, n, start=0):
    return [S.encode_frame(protocol, kind, start + k, (0.001 * k, -0.5 * k, 2.0)) for k in range(n)]


def test_crc_is_ccitt_false():
    assert S.crc16(b"123456789") == 0x29B1


def test_binary_frame_layout():
    raw = S.encode_frame("binary", "position", 258, (1.0, -2.0, 0.5))
    assert len(raw) == S.FRAME_BYTES == 19
    assert raw[:2] == b"\xa5\x5a" and raw[2:3] == b"P"
    assert struct.unpack_from("<H3f", raw, 3) == (258, 1.0, -2.0, 0.5)
    assert struct.unpack_from("<H", raw, 17)[0] == S.crc16(raw[2:17])


@pytest.mark.parametrize("protocol", S.PROTOCOLS)
@pytest.mark.parametrize("kind", ["position", "force"])
def test_round_trip_byte_by_byte(protocol, kind):
    dec = S.make_decoder(protocol, kind)
    out = []
    for b in b"".join(frames(protocol, kind, 20)):
        out += dec.feed(bytes([b]))
    assert [f.seq for f in out] == list(range(20))
    assert out[3].values == pytest.approx((0.003, -1.5, 2.0), rel=1e-6)
    assert out[3].kind == S.KINDS[kind].decode()
    assert sum(dec.rejected.values()) == 0


def test_text_accepts_two_values_and_crlf():
    dec = S.make_decoder("text", "position")
    (f,) = dec.feed(b"P 7 0.25 -0.5\r\n")
    assert f.seq == 7 and f.values == (0.25, -0.5, 0.0)


@pytest.mark.parametrize("protocol", S.PROTOCOLS)
def test_resync_after_garbage(protocol):
    dec = S.make_decoder(protocol, "position")
    good = frames(protocol, "position", 4)
    junk = bytes(range(0x00, 0xA0, 3)) + b"\xa5\x00\xa5"    # includes half markers
    out = dec.feed(junk + good[0] + junk + good[1] + b"\n\n" + good[2] + good[3])
    assert [f.seq for f in out] == [0, 1, 2, 3]
    assert dec.rejected["garbage"] >= 2


def test_binary_bad_crc_burst_is_counted_and_next_frame_survives():
    dec = S.make_decoder("binary", "position")
    bad = []
    for raw in frames("binary", "position", 5):
        bad.append(raw[:-1] + bytes([raw[-1] ^ 0xFF]))
    out = dec.feed(b"".join(bad) + frames("binary", "position", 1, start=9)[0])
    assert [f.seq for f in out] == [9]
    assert dec.rejected["crc"] == 5


@pytest.mark.parametrize("protocol", S.PROTOCOLS)
def test_truncated_frame_then_good_frame(protocol):
    dec = S.make_decoder(protocol, "position")
    a, b = frames(protocol, "position", 2)
    out = dec.feed(a[: len(a) // 2] + b)
    assert [f.seq for f in out] == [1]
    assert dec.rejected["truncated"] == 1


@pytest.mark.parametrize("protocol", S.PROTOCOLS)
def test_partial_frame_dropped_when_line_goes_quiet(protocol):
    dec = S.make_decoder(protocol, "position")
    a = frames(protocol, "position", 1)[0]
    assert dec.feed(a[:7]) == []
    assert dec.drop_partial() is True
    assert dec.rejected["truncated"] == 1
    assert [f.seq for f in dec.feed(a)] == [0]


def test_binary_nan_payload_with_valid_crc_is_rejected():
    body = struct.pack("<cH3f", b"P", 3, float("nan"), 0.0, 0.0)
    raw = S.START + body + struct.pack("<H", S.crc16(body))
    dec = S.make_decoder("binary", "position")
    assert dec.feed(raw) == []
    assert dec.rejected["non_finite"] == 1


@pytest.mark.parametrize("line, reason", [
    (b"P 1 nan 0 0\n", "non_finite"),
    (b"P 1 inf 0\n", "non_finite"),
    (b"P 1 0.1\n", "format"),
    (b"P x 0.1 0.2\n", "format"),
    (b"P 1 0.1 0.2 0.3 0.4\n", "format"),
    (b"P 70000 0.1 0.2\n", "range"),
    (b"F 1 0 0 0\n", "kind"),
    (b"hello world\n", "garbage"),
    (b"P" * 200, "size"),
])
def test_text_rejections(line, reason):
    dec = S.make_decoder("text", "position")
    assert dec.feed(line) == []
    assert dec.rejected[reason] == 1


def test_binary_wrong_kind_is_rejected():
    dec = S.make_decoder("binary", "position")
    assert dec.feed(frames("binary", "force", 1)[0]) == []
    assert dec.rejected["kind"] == 1


def test_seq_wraps_and_encoders_refuse_nan():
    raw = S.encode_frame("binary", "force", 65536 + 5, (0, 0, 0))
    assert S.make_decoder("binary", "force").feed(raw)[0].seq == 5
    for protocol in S.PROTOCOLS:
        with pytest.raises(ValueError):
            S.encode_frame(protocol, "force", 0, (float("nan"), 0, 0))
    with pytest.raises(ValueError):
        S.encode_frame("morse", "force", 0, (0, 0, 0))
