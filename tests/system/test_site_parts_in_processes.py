"""The site's parts that need a second process but no server: the seqlock against a writer
in another process, live gain changes checked by the analysis worker process, and a
recording drained from the loop's thread."""

from __future__ import annotations


import numpy as np
import pytest

from cohaptic.analysis import is_stable
from cohaptic.engine import load_session
from cohaptic.site import ipc
from cohaptic.site.session_control import (
    UnstableChange,
    validate_gain_change,
)


# ------------------------------------------------------------------ IPC
def test_seqlock_never_returns_a_torn_copy_of_a_concurrent_writer_in_another_process():
    import multiprocessing
    import struct
    import time
    from site_helpers import SEQLOCK_FLOATS, seqlock_writer
    st = struct.Struct(f"<{SEQLOCK_FLOATS}d")
    block = ipc.SeqlockBlock(st.size)
    assert block.read() is None                       # nothing published yet
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    writer = ctx.Process(target=seqlock_writer, args=(block.name, stop))
    writer.start()
    try:
        good, seen = 0, set()
        deadline = time.monotonic() + 20
        while (good < 500 or len(seen) < 20) and time.monotonic() < deadline:
            data = block.read()
            if data is not None:
                values = st.unpack(data)
                assert len(set(values)) == 1          # one write, never a mix of two
                good += 1
                seen.add(values[0])
        assert good >= 500 and len(seen) >= 20       # read often, while it kept writing
    finally:
        stop.set()
        writer.join(10)
        block.close()


# ------------------------------------------------------------------ live changes
def test_gain_change_touches_only_the_named_direction_and_site():
    s = load_session("three-user")
    new = validate_gain_change(s, {"site": 2, "peer": 3, "copy_damping_n_s_per_m": 1.5}, False)
    assert new.gains(2, 3).copy_damping_n_s_per_m == 1.5
    assert new.gains(3, 2) == s.gains(3, 2) and new.gains(1, 2) == s.gains(1, 2)
    new = validate_gain_change(s, {"site": 3, "local_stiffness_n_per_m": 600.0,
                                   "local_damping_n_s_per_m": 10.0}, False)
    assert (new.site(3).local_stiffness_n_per_m, new.site(3).local_damping_n_s_per_m) == (600.0, 10.0)
    assert new.site(1) == s.site(1)


def test_unstable_gains_are_refused_with_the_analysis_radius_unless_forced():
    s = load_session("two-user-prediction")
    change = {"site": 1, "peer": 2, "copy_stiffness_n_per_m": 50000.0}
    with pytest.raises(UnstableChange) as err:
        validate_gain_change(s, change, False)
    forced = validate_gain_change(s, change, True)
    ok, radius = is_stable(forced)
    assert not ok and err.value.spectral_radius == pytest.approx(radius) and radius >= 0.99


def test_grouped_gain_changes_apply_together():
    s = load_session("three-user")
    new = validate_gain_change(s, {"sites": {"1": {"local_damping_n_s_per_m": 20.0}},
                                   "pairs": {"1-3": {"user_damping_n_s_per_m": 1.1}}}, False)
    assert new.site(1).local_damping_n_s_per_m == 20.0
    assert new.gains(1, 3).user_damping_n_s_per_m == 1.1


# ------------------------------------------------------------------ recording
def test_recording_from_another_thread_while_the_loop_thread_drains(tmp_path):
    """The viewer starts and stops recordings from its own threads."""
    import asyncio
    import threading

    from cohaptic.site.runtime import SiteRuntime

    async def scenario() -> dict:
        rt = SiteRuntime(load_session("two-user-prediction"), 1, device="sim")
        await rt.start()
        try:
            out: dict = {}
            t = threading.Thread(target=lambda: rt.recording_start(str(tmp_path / "t.csv")))
            t.start()
            t.join()
            await asyncio.sleep(0.4)
            t = threading.Thread(target=lambda: out.update(rt.recording_stop()))
            t.start()
            while t.is_alive():
                await asyncio.sleep(0.01)
            return out
        finally:
            await rt.stop()

    info = asyncio.run(scenario())
    data = np.genfromtxt(info["path"], delimiter=",", names=True)
    assert data.shape[0] == info["rows"] >= 200
    assert np.allclose(np.diff(data["t_s"]), 1e-3)


