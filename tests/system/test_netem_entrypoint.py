"""The compose netem entrypoint, run for real with stand-in ``tc`` and ``ip``.

This machine has neither a Docker engine nor netem, so the script's kernel calls are what
can be checked: the stand-ins record their arguments, and the stand-in ``ip route get``
answers with interfaces the test chooses (deliberately out of eth0/eth1 order), so the
test sees whether each peer's interface is found by its address. The commands and
environment are the ones in ``docker-compose.yml``, and the delays must be the session's.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from cohaptic.engine import load_session

# The compose file's reader lives beside this test; found under any pytest import mode.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_compose_topology import (  # noqa: E402
    TOKEN_FILE, link_rtt_var, load_compose, peers, resolve, site_id,
)

ROOT = Path(__file__).resolve().parents[2]
ENTRYPOINT = ROOT / "docker" / "netem-entrypoint.sh"
SESSION = load_session("three-user")
# The tools the script needs besides tc and ip; the test's PATH holds only these, so a
# real tc elsewhere on the machine cannot stand in for a missing one.
TOOLS = ("bash", "awk", "id", "getent", "test")

# Stand-ins. Each logs its argv (one call a line) to $FAKE_LOG. The stand-in tc fails with
# $FAKE_TC_ERROR every call containing $FAKE_TC_FAIL_ON (all calls when that is empty),
# as this machine's kernel refuses `prio` and `netem`.
FAKE_TC = r"""#!/bin/sh
echo "tc $*" >> "$FAKE_LOG"
case "$*" in
  *"$FAKE_TC_FAIL_ON"*) if [ -n "$FAKE_TC_ERROR" ]; then echo "$FAKE_TC_ERROR" >&2; exit 2; fi ;;
esac
"""
# `ip -o route get ADDR`: the device for ADDR comes from $FAKE_ROUTES ("ADDR DEV" lines).
FAKE_IP = r"""#!/bin/sh
echo "ip $*" >> "$FAKE_LOG"
[ "$1 $2 $3" = "-o route get" ] || { echo "fake ip: unexpected $*" >&2; exit 9; }
dev=$(awk -v a="$4" '$1 == a { print $2 }' "$FAKE_ROUTES")
[ -n "$dev" ] || { echo "RTNETLINK answers: Network is unreachable" >&2; exit 2; }
echo "$4 dev $dev src 10.0.0.99 uid 0 \    cache "
"""
# The command the entrypoint execs: records that it ran, its argv and its uid.
FAKE_SITE = r"""#!/bin/sh
echo "ran uid=$(id -u) $*" >> "$FAKE_LOG"
"""
# setpriv: records the call, then runs the command after `--` (as this same user).
FAKE_SETPRIV = r"""#!/bin/sh
echo "setpriv $*" >> "$FAKE_LOG"
while [ "$1" != "--" ]; do shift; done
shift
exec "$@"
"""


def _script(path: Path, text: str) -> None:
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)


class Box:
    """A bin directory of stand-ins and the tools the script needs, and a way to run it."""

    def __init__(self, tmp_path: Path) -> None:
        self.bin = tmp_path / "bin"
        self.bin.mkdir()
        for tool in TOOLS:
            real = shutil.which(tool)
            assert real, f"{tool} is needed to run the entrypoint"
            (self.bin / tool).symlink_to(real)
        _script(self.bin / "tc", FAKE_TC)
        _script(self.bin / "ip", FAKE_IP)
        _script(self.bin / "fake-site", FAKE_SITE)
        self.log = tmp_path / "calls.log"
        self.routes = tmp_path / "routes"
        self.routes.write_text("")
        self.token = tmp_path / "token.txt"
        self.token.write_text("s3cret\n")

    def route(self, addr: str, dev: str) -> None:
        with self.routes.open("a") as f:
            f.write(f"{addr} {dev}\n")

    def run(self, args: list[str], preexec_fn: Any = None, **env: str) -> subprocess.CompletedProcess:
        self.log.write_text("")
        full_env = {"PATH": str(self.bin), "FAKE_LOG": str(self.log),
                    "FAKE_ROUTES": str(self.routes), "FAKE_TC_ERROR": "", "FAKE_TC_FAIL_ON": "",
                    **env}
        return subprocess.run(["/usr/bin/env", "bash", str(ENTRYPOINT), *args], env=full_env,
                              capture_output=True, text=True, timeout=30, preexec_fn=preexec_fn)

    def calls(self, tool: str) -> list[str]:
        return [ln for ln in self.log.read_text().splitlines() if ln.split(" ", 1)[0] == tool]


@pytest.fixture
def box(tmp_path) -> Box:
    return Box(tmp_path)


def compose_site(name: str, box: Box) -> tuple[list[str], dict[str, str]]:
    """Site ``name``'s compose command (run by the fake site, token file in the box) and
    its environment with compose's defaults."""
    svc = load_compose()["services"][name]
    command = ["fake-site" if a == "cohaptic" else str(box.token) if a == TOKEN_FILE else a
               for a in svc["command"]]
    env = {k: resolve(v) for k, v in svc["environment"].items()}
    return command, env


def route_peers(box: Box, command: list[str], dev: str | None = None) -> None:
    """Route each peer of ``command`` to ``dev``, or each to an interface of its own."""
    for k, (addr, _port) in enumerate(peers(command).values()):
        box.route(addr, dev or f"eth{k}")


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:g}ms"


def shaping(dev: str, addr: str, netem: str, band: int = 4, bands: int = 4) -> list[str]:
    """The tc calls that delay packets to ``addr`` on ``dev`` (netem in its own band)."""
    return [
        f"tc qdisc del dev {dev} root",
        f"tc qdisc add dev {dev} root handle 1: prio bands {bands}",
        f"tc qdisc add dev {dev} parent 1:{band:x} handle {band:x}0: netem {netem}",
        f"tc filter add dev {dev} parent 1: protocol ip prio 1 u32 match ip dst {addr}/32 "
        f"flowid 1:{band:x}",
    ]


# --------------------------------------------------------------------------- each site
@pytest.mark.parametrize("name", ["site1", "site2", "site3"])
def test_each_site_delays_each_peer_by_half_the_links_round_trip(box, name):
    command, env = compose_site(name, box)
    me = site_id(name)
    # Interfaces named against their order, so a script that assumed eth0/eth1 fails.
    devs = {}
    for k, (peer, (addr, _port)) in enumerate(sorted(peers(command).items())):
        devs[peer] = f"eth{7 - 3 * k}"
        box.route(addr, devs[peer])
    result = box.run(command, **env)
    assert result.returncode == 0, result.stderr
    expected = []
    for peer, (addr, _port) in peers(command).items():
        one_way_s = SESSION.link(me, peer).rtt_s / 2
        expected += shaping(devs[peer], addr, f"delay {ms(one_way_s)}")
    assert box.calls("tc") == expected
    # ...and then the site command itself, told that netem shapes its links.
    assert box.calls("ran") == [f"ran uid={os.getuid()} " + " ".join(command[1:]) + " --netem-links"]


def test_both_ends_of_every_link_add_up_to_the_sessions_round_trip(box):
    applied_ms = {}   # (from site, to site) -> one-way delay set by the sender's netem
    for name in ("site1", "site2", "site3"):
        command, env = compose_site(name, box)
        box.routes.write_text("")
        for peer, (addr, _port) in peers(command).items():
            box.route(addr, f"if{peer}")
        assert box.run(command, **env).returncode == 0
        for call in box.calls("tc"):
            if " netem delay " in call:
                peer = int(call.split(" dev if", 1)[1].split()[0])
                applied_ms[(site_id(name), peer)] = float(call.split(" delay ")[1].removesuffix("ms"))
    assert len(applied_ms) == 2 * len(SESSION.links)
    for ln in SESSION.links:
        there, back = applied_ms[(ln.a, ln.b)], applied_ms[(ln.b, ln.a)]
        assert there == back
        assert (there + back) / 1e3 == pytest.approx(ln.rtt_s)


def test_jitter_loss_and_rate_from_the_environment(box):
    command, env = compose_site("site3", box)
    route_peers(box, command, "eth1")  # both peers behind one interface: one prio, two bands
    env.update(COHAPTIC_NETEM_JITTER_S="0.00454", COHAPTIC_NETEM_LOSS="0.005",
               COHAPTIC_NETEM_RATE_BIT_S="2e6")
    result = box.run(command, **env)
    assert result.returncode == 0, result.stderr
    (a1, _), (a2, _) = peers(command)[1], peers(command)[2]
    extra = "4.54ms distribution normal loss 0.5% rate 2000000bit"
    to1, to2 = shaping("eth1", a1, f"delay 40ms {extra}", 4, 5), shaping("eth1", a2, f"delay 56ms {extra}", 5, 5)
    assert box.calls("tc") == to1 + to2[2:]


def test_a_peer_named_by_host_is_resolved_to_its_address(box):
    _script(box.bin / "getent", '#!/bin/sh\n[ "$1 $2" = "ahostsv4 peer-two" ] && '
            'echo "10.9.8.7       STREAM peer-two"\n')
    box.route("10.9.8.7", "eth5")
    result = box.run(["fake-site", "--site", "1", "--peer", "2=ws://peer-two:8000"],
                     COHAPTIC_LINK_1_2_RTT_S="0.2")
    assert result.returncode == 0, result.stderr
    assert box.calls("tc") == shaping("eth5", "10.9.8.7", "delay 100ms")


# --------------------------------------------------------------------------- failures
def _fails(result: subprocess.CompletedProcess, box: Box, *words: str) -> None:
    assert result.returncode != 0
    for w in words:
        assert w in result.stderr, result.stderr
    assert box.calls("ran") == [], "the site must not start on a failed setup"


def test_no_tc_on_path_is_a_clear_error(box):
    (box.bin / "tc").unlink()
    command, env = compose_site("site1", box)
    _fails(box.run(command, **{**env, "COHAPTIC_NETEM": "netem"}), box, "tc not found", "iproute2")


def test_operation_not_permitted_asks_for_net_admin(box):
    command, env = compose_site("site2", box)
    route_peers(box, command)
    result = box.run(command, FAKE_TC_ERROR="RTNETLINK answers: Operation not permitted",
                     **{**env, "COHAPTIC_NETEM": "netem"})
    _fails(result, box, "CAP_NET_ADMIN", "cap_add: [NET_ADMIN]")


def test_a_kernel_without_netem_says_which_modules(box):
    command, env = compose_site("site2", box)
    route_peers(box, command)
    result = box.run(command, FAKE_TC_ERROR="Error: Specified qdisc kind is unknown.",
                     **{**env, "COHAPTIC_NETEM": "netem"})
    _fails(result, box, "sch_netem")


def test_a_missing_round_trip_names_its_variable(box):
    command, env = compose_site("site1", box)
    route_peers(box, command)
    del env[link_rtt_var(1, 3)]
    _fails(box.run(command, **env), box, "COHAPTIC_LINK_1_3_RTT_S is not set")


def test_a_peer_without_a_route_is_named(box):
    command, env = compose_site("site1", box)  # no routes at all
    _fails(box.run(command, **env), box, "peer 2: no route to 10.101.12.12")


@pytest.mark.parametrize("var, value, words", [
    ("COHAPTIC_NETEM_LOSS", "1.5", "probability"),
    ("COHAPTIC_NETEM_JITTER_S", "-0.001", "must be a number >= 0"),
    ("COHAPTIC_NETEM_RATE_BIT_S", "fast", "must be a number >= 0"),
    ("COHAPTIC_NETEM", "on", "auto, netem, kernel, app or off"),
])
def test_bad_settings_name_the_variable(box, var, value, words):
    command, env = compose_site("site1", box)
    route_peers(box, command)
    _fails(box.run(command, **{**env, var: value}), box, var, words)


@pytest.mark.parametrize("content", [None, ""])
def test_a_missing_or_empty_token_file_says_how_to_make_one(box, content):
    command, env = compose_site("site1", box)
    if content is None:
        box.token.unlink()
    else:
        box.token.write_text(content)
    _fails(box.run(command, **env), box, "token file", "docker/secrets/token.txt")


# --------------------------------------------------------------------------- switches
def test_netem_off_runs_the_site_without_touching_qdiscs(box):
    (box.bin / "tc").unlink()  # not even needed
    command, env = compose_site("site1", box)
    result = box.run(command, **{**env, "COHAPTIC_NETEM": "off"})
    assert result.returncode == 0, result.stderr
    assert box.calls("tc") == [] and len(box.calls("ran")) == 1


CAP_SYS_NICE = 23


def _without_sys_nice() -> None:
    """In the child, before exec: CAP_SYS_NICE out of the bounding, effective, permitted
    and inheritable sets (a root container started without ``cap_add: [SYS_NICE]``)."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(24, CAP_SYS_NICE, 0, 0, 0) != 0:            # PR_CAPBSET_DROP
        raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")
    header = (ctypes.c_uint32 * 2)(0x20080522, 0)          # _LINUX_CAPABILITY_VERSION_3, self
    data = (ctypes.c_uint32 * 6)()                         # {effective, permitted, inheritable} x 2
    if libc.capget(header, data) != 0:
        raise OSError(ctypes.get_errno(), "capget")
    for k in range(3):
        data[k] &= ~(1 << CAP_SYS_NICE)
    if libc.capset(header, data) != 0:
        raise OSError(ctypes.get_errno(), "capset")


@pytest.mark.skipif(os.geteuid() != 0, reason="the drop to a user happens only as root")
@pytest.mark.parametrize("sys_nice", [True, False])
def test_as_root_the_site_runs_as_the_unprivileged_user(box, sys_nice):
    """Every capability dropped, except CAP_SYS_NICE (kept ambient) when the container
    has it."""
    _script(box.bin / "setpriv", FAKE_SETPRIV)
    command, env = compose_site("site1", box)
    route_peers(box, command)
    uid = subprocess.run(["id", "-u", "nobody"], capture_output=True, text=True).stdout.strip()
    gid = subprocess.run(["id", "-g", "nobody"], capture_output=True, text=True).stdout.strip()
    result = box.run(command, COHAPTIC_RUN_AS="nobody",
                     preexec_fn=None if sys_nice else _without_sys_nice, **env)
    assert result.returncode == 0, result.stderr
    caps = ("--inh-caps=-all,+sys_nice --ambient-caps=+sys_nice --bounding-set=-all,+sys_nice"
            if sys_nice else "--inh-caps=-all --bounding-set=-all")
    drop = f"setpriv --reuid={uid} --regid={gid} --init-groups {caps} --"
    # First the token's readability as that user, then the site itself.
    assert box.calls("setpriv") == [f"{drop} test -r {box.token}",
                                    f"{drop} {' '.join(command)} --netem-links"]
    assert len(box.calls("ran")) == 1 and len(box.calls("tc")) == 8


_AS_USER = ("/usr/bin/grep -E '^Cap(Eff|Amb):' /proc/self/status; /usr/bin/id -u; "
            "/usr/bin/nice -n -10 /bin/sh -c 'echo nice $(/usr/bin/cut -d\" \" -f19 /proc/self/stat)'")


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="the drop to a user happens only as root, with util-linux's setpriv")
@pytest.mark.parametrize("sys_nice", [True, False])
def test_the_real_setpriv_leaves_the_user_sys_nice_alone(box, sys_nice):
    """The real ``setpriv``: the unprivileged user's only capability is CAP_SYS_NICE where
    the container has it (so the site can take nice -10), none where it has not."""
    (box.bin / "setpriv").symlink_to(shutil.which("setpriv"))
    result = box.run(["/bin/sh", "-c", _AS_USER], COHAPTIC_RUN_AS="nobody", COHAPTIC_NETEM="off",
                     preexec_fn=None if sys_nice else _without_sys_nice)
    assert result.returncode == 0, result.stderr
    lines = dict((ln.split(None, 1) + [""])[:2] for ln in result.stdout.splitlines())
    nobody = subprocess.run(["id", "-u", "nobody"], capture_output=True, text=True).stdout.strip()
    assert nobody in lines
    want = f"{1 << CAP_SYS_NICE:016x}" if sys_nice else f"{0:016x}"
    assert lines["CapEff:"].strip() == want and lines["CapAmb:"].strip() == want
    assert lines["nice"].strip() == ("-10" if sys_nice else "0")    # GNU nice: warns, runs at 0


def test_an_unknown_run_as_user_is_an_error(box):
    if os.geteuid() != 0:
        pytest.skip("the drop to a user happens only as root")
    command, env = compose_site("site1", box)
    route_peers(box, command)
    _fails(box.run(command, COHAPTIC_RUN_AS="no-such-user-here", **env), box, "no user")


# --------------------------------------------------------------------------- fallback
def site_args_of(ran_line: str) -> list[str]:
    """The `cohaptic site` arguments the entrypoint ran (after the fake's 'ran uid=N')."""
    return ran_line.split()[2:]


def emulated_links(argv: list[str]) -> dict[int, tuple[float, float, float, float]]:
    """What the real site makes of ``argv``: per peer (out delay, back delay, jitter, loss)."""
    from cohaptic.cli import build_parser
    from cohaptic.commands.link_shaping import link_shaping

    args = build_parser().parse_args(argv)
    assert args.emulate_links and not args.netem_links
    shaping, shaped_by = link_shaping(args, SESSION, args.site)
    assert shaped_by is None
    return {peer: (out.one_way_delay_s, back.one_way_delay_s, out.jitter_s, out.loss)
            for peer, (out, back) in shaping.items()}


@pytest.mark.parametrize("name", ["site1", "site2", "site3"])
def test_auto_without_netem_falls_back_to_the_site_at_the_same_delays(box, name):
    """This machine's kernel: `prio` is there in the stand-in, `netem` is refused. The
    prio qdisc already set is taken back, and the site emulates the session's delays."""
    command, env = compose_site(name, box)
    route_peers(box, command)
    result = box.run(command, FAKE_TC_FAIL_ON="netem",
                     FAKE_TC_ERROR="Error: Specified qdisc kind is unknown.", **env)
    assert result.returncode == 0, result.stderr
    tc = box.calls("tc")
    assert any(" netem " in c for c in tc) and tc[-1] == "tc qdisc del dev eth0 root"
    lines = [ln for ln in result.stderr.splitlines() if "emulates its links" in ln]
    assert len(lines) == 1 and "COHAPTIC_NETEM=auto" in lines[0] and "netem" in lines[0]
    (ran,) = box.calls("ran")
    me = site_id(name)
    links = emulated_links(site_args_of(ran))
    assert sorted(links) == sorted(SESSION.peers(me))
    for peer, (out_s, back_s, jitter_s, loss) in links.items():
        ln = SESSION.link(me, peer)
        assert out_s == pytest.approx(ln.channel_from(me).one_way_delay_s)
        assert back_s == pytest.approx(ln.channel_from(peer).one_way_delay_s)
        assert out_s + back_s == pytest.approx(ln.rtt_s) and jitter_s == loss == 0.0


def test_auto_without_tc_falls_back_too(box):
    (box.bin / "tc").unlink()
    command, env = compose_site("site2", box)
    result = box.run(command, **env)
    assert result.returncode == 0, result.stderr
    assert "tc not found" in result.stderr and "emulates its links" in result.stderr
    assert "--emulate-links" in box.calls("ran")[0]


def test_app_mode_needs_no_tc_and_carries_jitter_and_loss(box):
    for tool in ("tc", "ip"):
        (box.bin / tool).unlink()
    command, env = compose_site("site3", box)
    env.update(COHAPTIC_NETEM="app", COHAPTIC_LINK_1_3_RTT_S="0.3",
               COHAPTIC_NETEM_JITTER_S="0.002", COHAPTIC_NETEM_LOSS="0.01",
               COHAPTIC_NETEM_RATE_BIT_S="1e6")
    result = box.run(command, **env)
    assert result.returncode == 0, result.stderr
    assert "COHAPTIC_NETEM=app" in result.stderr and "RATE_BIT_S is not emulated" in result.stderr
    links = emulated_links(site_args_of(box.calls("ran")[0]))
    assert links[1] == pytest.approx((0.15, 0.15, 0.002, 0.01))
    assert links[2] == pytest.approx((0.056, 0.056, 0.002, 0.01))


def test_off_mode_leaves_the_command_as_it_is(box):
    command, env = compose_site("site2", box)
    route_peers(box, command)
    result = box.run(command, **{**env, "COHAPTIC_NETEM": "off"})
    assert result.returncode == 0, result.stderr
    assert box.calls("ran") == [f"ran uid={os.getuid()} " + " ".join(command[1:])]


def test_app_mode_needs_a_site_command(box):
    result = box.run(["fake-site", "simulate", "--site", "1", "--peer", "2=ws://10.0.0.2:8000"],
                     COHAPTIC_NETEM="app", COHAPTIC_LINK_1_2_RTT_S="0.1")
    _fails(result, box, "needs a 'cohaptic site' command")
