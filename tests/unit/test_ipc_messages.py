"""The loop's IPC messages: every declared message survives encode/decode unchanged, and
anything that is not a valid message is an ``IpcError`` (which the loop counts), never a
crash or a silently wrong value."""

from __future__ import annotations

import pytest

from cohaptic.engine import load_session
from cohaptic.site import ipc

SESSION = load_session("three-user")
EXAMPLES = [
    ipc.PeerPacketIn(bytes(range(180))),
    ipc.DeviceSample(3, 0.5, (1.0, -2.0, 3.5), None, 7.25),
    ipc.DeviceSample(4, 0.6, (1.0, -2.0, 3.5), (0.1, 0.2, -0.3), 7.5),
    ipc.SetHorizon(2, 0.0815),
    ipc.PeerRestarted(3),
    ipc.BrowserHand(None),
    ipc.BrowserHand((0.01, 0.02, -0.03)),
    ipc.DeviceLink(True, 3.3),
    ipc.SessionChange(SESSION),
    ipc.RecordStart(), ipc.RecordStop(), ipc.Quit(),
    ipc.PeerPacketOut(3, bytes(180)),
    ipc.DeviceForce(9, 0.125, (1.5, 0.0, -1.5)),
    ipc.LogLine("loop: héllo"),
    ipc.DeviceStatus({"connected": True, "rx_hz": 999.5}),
]


def test_every_message_kind_has_an_example():
    assert {type(m) for m in EXAMPLES} == set(ipc.MESSAGES.values())


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_decodes_to_what_was_encoded(msg):
    raw = ipc.encode(msg)
    assert raw[0] == msg.TAG
    got = ipc.decode(raw)
    assert got == msg and type(got) is type(msg)


def test_a_released_hand_is_not_the_origin():
    assert ipc.decode(ipc.encode(ipc.BrowserHand(None))).position_m is None
    assert ipc.decode(ipc.encode(ipc.BrowserHand((0.0, 0.0, 0.0)))).position_m == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("raw", [b"", b"Z", b"S\x01", ipc.encode(ipc.SetHorizon(1, 0.1)) + b"x",
                                 b"C not a pickle", b"V[1, 2]", b"V{not json"])
def test_garbage_is_an_ipc_error(raw):
    with pytest.raises(ipc.IpcError):
        ipc.decode(raw)


def test_long_log_lines_are_cut():
    got = ipc.decode(ipc.encode(ipc.LogLine("x" * 10_000)))
    assert got.text == "x" * ipc.MAX_TEXT_BYTES


def test_snapshot_reader_sees_what_the_loop_published():
    from cohaptic.engine.environment import SiteVE
    from cohaptic.site.shm import STAT_NAMES, SeqlockBlock, SnapshotLayout, SnapshotReader

    layout = SnapshotLayout(1, SESSION.peers(1))
    block = SeqlockBlock(layout.size)                      # the loop's side
    reader = SnapshotReader(block.name, 1, SESSION.peers(1))
    try:
        assert reader.read() is None                       # nothing published yet
        site = SiteVE(SESSION, 1, hip_pos=(0.0, -0.03, 0.0))
        for _ in range(25):
            site.step()
        stats = [float(k) for k in range(len(STAT_NAMES))]
        block.write(layout.struct.pack_into, *layout.values(site, stats))
        snap, got = reader.read()
        assert snap == site.snapshot() and got["rate_hz"] == 1.0
    finally:
        reader.close()
        block.close()


def test_a_snapshot_read_waits_out_a_writer_preempted_mid_write():
    """A loop descheduled half-way through a publish leaves the sequence odd for
    milliseconds on a loaded machine; the reader must wait for the finished snapshot,
    not give up and leave the API serving an old one."""
    import struct
    import threading
    import time

    block = ipc.SeqlockBlock(8)
    try:
        pack = struct.Struct("<d").pack_into
        block.write(pack, 1.0)
        started = threading.Event()

        def preempted_writer() -> None:
            block._seq += 1                              # the first bump of a write ...
            struct.pack_into("<Q", block.buf, 0, block._seq)
            started.set()
            time.sleep(0.002)                            # ... then 2 ms off the core
            pack(block.buf, 8, 2.0)
            block._seq += 1
            struct.pack_into("<Q", block.buf, 0, block._seq)

        t = threading.Thread(target=preempted_writer)
        t.start()
        started.wait(1.0)
        data = block.read()
        t.join()
        assert data is not None and struct.unpack("<d", data)[0] == 2.0
    finally:
        block.close()


# ---- the per-packet fast paths give exactly what the generic codec gives
def test_encode_peer_packet_in_is_the_generic_encoding():
    import random
    rng = random.Random(7)
    for n in (0, 1, 180, 212, 4000):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert ipc.encode_peer_packet_in(data) == ipc.encode(ipc.PeerPacketIn(data))


def test_peer_packet_out_fields_agree_with_decode_on_every_message():
    import random
    rng = random.Random(11)
    raws = [ipc.encode(m) for m in EXAMPLES]
    raws += [ipc.encode(ipc.PeerPacketOut(rng.randrange(-2**63, 2**63),
                                          bytes(rng.randrange(256) for _ in range(n))))
             for n in (0, 1, 212, 300)]
    raws += [b"", b"O", bytes((ipc.PeerPacketOut.TAG,)) + b"\x01" * 7]   # short: not one
    raws += [bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40))) for _ in range(500)]
    for raw in raws:
        fast = ipc.peer_packet_out_fields(raw)
        try:
            msg = ipc.decode(raw)
        except ipc.IpcError:
            msg = None
        if isinstance(msg, ipc.PeerPacketOut):
            assert fast == (msg.dest, msg.data), raw
        else:
            assert fast is None, raw
