"""cohaptic-client against a tiny fake /ws/device site (real websockets on 127.0.0.1)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed

from cohaptic.client_sim.hand_client import ClientError, ClientOptions, HandClient
from cohaptic.devices import ws_protocol as W

TOKEN = "s3cret"
from test_serial_device import wait_until  # noqa: E402 - shared polling helper

TIMEOUT_S = 15.0
SPRING_TARGET_Y_M = 0.03
SPRING_N_PER_M = 200.0
SITE_LIMIT_N = 4.0


class FakeSite:
    """Accepts hello with the right token; answers every sample with a spring force toward
    y = 30 mm plus a deliberately excessive 50 N along x (the client must clamp it)."""

    def __init__(self, port: int = 0, *, mute_after: int | None = None) -> None:
        self.port = port
        self.mute_after = mute_after      # stop sending forces after this many samples
        self.hellos: list[W.Hello] = []
        self.samples: list[W.Sample] = []
        self.close_codes: list[int | None] = []
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Future | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> "FakeSite":
        self._thread.start()
        assert self._ready.wait(10)
        return self

    def stop(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set_result, None)
        self._thread.join(10)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._main())

    async def _main(self) -> None:
        self._stop = self._loop.create_future()
        async with serve(self._handler, "127.0.0.1", self.port) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop

    async def _handler(self, ws) -> None:
        hello = W.parse_device_message(await ws.recv())
        self.hellos.append(hello)
        if hello.token != TOKEN:
            await ws.close(W.CLOSE_POLICY_VIOLATION, "bad token")
            return
        await ws.send(W.encode_welcome(site=2, control_period_s=1e-3,
                                       max_force_n=min(hello.max_force_n, SITE_LIMIT_N)))
        try:
            async for raw in ws:
                s = W.parse_device_message(raw)
                self.samples.append(s)
                if self.mute_after is not None and len(self.samples) > self.mute_after:
                    continue
                fy = SPRING_N_PER_M * (SPRING_TARGET_Y_M - s.position_m[1])
                await ws.send(W.encode_force(seq=s.seq, t_s=s.t_s, force_n=(50.0, fy, 0.0)))
        except ConnectionClosed:
            pass
        finally:
            self.close_codes.append(ws.close_code)



class ClientThread:
    def __init__(self, opts: ClientOptions) -> None:
        self.client = HandClient(opts)
        self.error: BaseException | None = None
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.loop.run_until_complete(self.client.run())
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            self.error = exc

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.client.stop)
        self.thread.join(10)


def opts(port: int, **over) -> ClientOptions:
    kw = dict(site_url=f"ws://127.0.0.1:{port}/ws/device", token=TOKEN, behaviour="hold",
              rate_hz=500.0, max_force_n=8.0, initial_backoff_s=0.05, max_backoff_s=0.2)
    kw.update(over)
    return ClientOptions(**kw)


def test_streams_samples_and_renders_clamped_forces():
    site = FakeSite().start()
    c = ClientThread(opts(site.port))
    try:
        assert wait_until(lambda: len(site.samples) > 200)
        h = site.hellos[0]
        assert (h.dof, h.max_force_n, h.rate_hz) == (2, 8.0, 500.0)
        seqs = [s.seq for s in site.samples[:200]]
        assert all(b > a for a, b in zip(seqs, seqs[1:]))
        # Gaps only where flow control held samples back (the site was behind).
        assert seqs[-1] - seqs[0] + 1 - len(seqs) <= c.client.stats.samples_skipped
        assert all(s.position_m[2] == 0.0 and s.velocity_m_per_s is not None for s in site.samples)
        # The 50 N along x is clamped to the site's 4 N: the hand settles where the arm
        # (100 N/m) balances the clamped force, far short of what 50 N would do.
        assert wait_until(lambda: c.client.stats.forces_received > 200)
        assert c.client.stats.max_force_n == SITE_LIMIT_N
        assert c.client.stats.max_rendered_force_n <= SITE_LIMIT_N + 1e-9
        assert wait_until(lambda: c.client.hand.position[0] > 0.01)
        assert c.client.hand.position[0] < 0.045
        assert wait_until(lambda: c.client.hand.position[1] > 0.001)    # pulled toward +y
    finally:
        c.stop()
        site.stop()
    assert c.error is None


def test_forces_fade_to_zero_when_the_site_stops_sending_them():
    site = FakeSite(mute_after=300).start()
    c = ClientThread(opts(site.port))
    try:
        assert wait_until(lambda: c.client.stats.rendered_force_n[0] > 3.0)
        assert wait_until(lambda: c.client.stats.rendered_force_n == (0.0, 0.0, 0.0))
        assert len(site.samples) > 300        # still streaming: only the forces stopped
        # No echoes any more: flow control holds samples back and only probes go out.
        assert wait_until(lambda: c.client.stats.samples_skipped > 200)
        assert len(site.samples) - 300 < c.client.stats.samples_skipped
    finally:
        c.stop()
        site.stop()
    assert c.error is None


@pytest.mark.parametrize("dof", [2, 3])
def test_z_is_sent_by_3dof_devices_only(dof, tmp_path):
    script = tmp_path / "lift.toml"
    script.write_text('[[step]]\nkind = "reach"\nduration_s = 0.3\nby_m = [0.0, 0.0, 0.02]\n'
                      '[[step]]\nkind = "hold"\nduration_s = 10\n')
    site = FakeSite().start()
    c = ClientThread(opts(site.port, dof=dof, behaviour="script", script=str(script)))
    try:
        assert wait_until(lambda: len(site.samples) > 400)
        assert site.hellos[0].dof == dof
        top = max(s.position_m[2] for s in site.samples)
        assert (top > 0.01) if dof == 3 else (top == 0.0)
    finally:
        c.stop()
        site.stop()
    assert c.error is None


def test_bad_token_is_final():
    site = FakeSite().start()
    c = ClientThread(opts(site.port, token="wrong"))
    try:
        c.thread.join(TIMEOUT_S)
        assert isinstance(c.error, ClientError) and "bad token" in str(c.error)
        assert len(site.hellos) == 1
    finally:
        site.stop()


def test_reconnects_after_site_restart():
    site = FakeSite().start()
    port = site.port
    c = ClientThread(opts(port))
    try:
        assert wait_until(lambda: len(site.samples) > 50)
        site.stop()
        time.sleep(0.2)
        site2 = FakeSite(port).start()
        try:
            assert wait_until(lambda: len(site2.samples) > 50)
            assert c.client.stats.connects == 2
            # The person's clock and seq continue: no restart from zero.
            assert site2.samples[0].seq > site.samples[-1].seq - 5
        finally:
            c.stop()
            site2.stop()
    finally:
        if c.thread.is_alive():
            c.stop()
    assert c.error is None


def test_cli_process_exits_cleanly_on_sigint(tmp_path):
    site = FakeSite().start()
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "cohaptic.client_sim.cli", "--site", f"ws://127.0.0.1:{site.port}",
         "--token-file", str(token), "--behavior", "sine", "--rate-hz", "500", "--log-level", "WARNING"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=os.getcwd())
    try:
        assert wait_until(lambda: len(site.samples) > 100)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=TIMEOUT_S)
        assert proc.returncode == 0, err
        assert "samples sent" in out and "site 2" in out
        assert wait_until(lambda: site.close_codes == [1000])
        xs = [s.position_m[0] for s in site.samples]
        assert max(xs) - min(xs) > 0.005          # the sine behaviour moved the hand
    finally:
        if proc.poll() is None:
            proc.kill()
        site.stop()


def test_cli_rejects_bad_options(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cohaptic.client_sim.cli", "--site", "ws://127.0.0.1:1",
                        "--token-file", str(tmp_path / "none")], capture_output=True, text=True)
    assert r.returncode == 2 and "token-file" in r.stderr
    with pytest.raises(ClientError, match="ws://"):
        ClientOptions(site_url="http://x", token="t")
