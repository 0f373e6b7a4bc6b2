"""The compose demo's topology: one network per pair of sites, the session's delays.

Loads ``docker-compose.yml`` as data (no Docker engine here) and checks it against the
``three-user`` session, so that editing the delays or the mesh in one place without the
other fails. Where Debian's ``docker-compose`` is installed (CI installs it), the file is
also validated by that real compose implementation, which needs no daemon.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

from cohaptic.engine import load_session

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
PROFILES = ROOT / "docker" / "profiles"
SESSION = "three-user"
API_PORT, VIEWER_PORT = 8000, 8080          # inside each container
TOKEN_FILE = "/run/secrets/cohaptic_token"

# Thesis Table 2.1: round trip and jitter RMS, seconds.
NETWORK_PROFILES_S = {
    "bristol": (14.3e-3, 0.34e-3),
    "amsterdam": (27.6e-3, 4.54e-3),
    "north-carolina": (104e-3, 0.038e-3),
    "lan": (0.46e-3, 0.047e-3),
}

_VAR = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def resolve(value: object) -> str:
    """A compose value as compose resolves it with no variables set: ``${X:-d}`` -> d."""
    return _VAR.sub(lambda m: m.group(2) or "", str(value))


def load_compose(path: Path = COMPOSE) -> dict:
    return yaml.safe_load(path.read_text())


def site_id(service: str) -> int:
    return int(service.removeprefix("site"))


def options(command: list[str], name: str) -> list[str]:
    """Every value of ``--name V`` (and ``--name=V``) in a command list."""
    found = [b for a, b in zip(command, command[1:]) if a == name]
    return found + [a.split("=", 1)[1] for a in command if a.startswith(name + "=")]


def option(command: list[str], name: str) -> str:
    values = options(command, name)
    assert len(values) == 1, f"{name} given {len(values)} times in {command}"
    return values[0]


def link_rtt_var(a: int, b: int) -> str:
    """The entrypoint's variable for the round trip of link a-b."""
    lo, hi = sorted((a, b))
    return f"COHAPTIC_LINK_{lo}_{hi}_RTT_S"


def peers(command: list[str]) -> dict[int, tuple[str, int]]:
    """``--peer ID=ws://HOST:PORT`` -> {ID: (HOST, PORT)}."""
    out = {}
    for spec in options(command, "--peer"):
        peer, url = spec.split("=", 1)
        parts = urlsplit(url)
        assert parts.scheme == "ws" and parts.path in ("", "/"), spec
        out[int(peer)] = (parts.hostname, parts.port)
    return out


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


@pytest.fixture(scope="module")
def session():
    return load_session(SESSION)


# --------------------------------------------------------------------------- topology
def test_one_service_per_session_site(compose, session):
    assert sorted(compose["services"]) == [f"site{i}" for i in session.site_ids]


def test_every_pair_of_sites_shares_exactly_its_own_network(compose, session):
    services = compose["services"]
    nets_of = {site_id(name): set(svc["networks"]) for name, svc in services.items()}
    pairs = list(itertools.combinations(sorted(nets_of), 2))
    assert sorted(compose["networks"]) == sorted(f"link{a}{b}" for a, b in pairs)
    for a, b in pairs:
        assert nets_of[a] & nets_of[b] == {f"link{a}{b}"}, (a, b)
    for net in compose["networks"]:
        members = sorted(i for i, nets in nets_of.items() if net in nets)
        assert net == "link" + "".join(map(str, members)) and len(members) == 2, net
    # The session joins the same pairs: a full mesh.
    assert {frozenset((ln.a, ln.b)) for ln in session.links} == {frozenset(p) for p in pairs}


def test_fixed_addresses_lie_in_their_network_and_are_distinct(compose):
    import ipaddress

    seen = set()
    for name, svc in compose["services"].items():
        for net, cfg in svc["networks"].items():
            subnet = ipaddress.ip_network(compose["networks"][net]["ipam"]["config"][0]["subnet"])
            addr = ipaddress.ip_address(cfg["ipv4_address"])
            assert addr in subnet and addr not in (subnet.network_address, subnet.broadcast_address)
            assert addr != next(subnet.hosts()), f"{name} on {net} takes the gateway's address"
            assert addr not in seen
            seen.add(addr)


def test_every_site_reaches_the_other_two_over_their_shared_network(compose):
    services = compose["services"]
    for name, svc in services.items():
        me = site_id(name)
        command = svc["command"]
        assert option(command, "--site") == str(me)
        reached = peers(command)
        others = {site_id(n) for n in services} - {me}
        assert set(reached) == others, name
        for peer, (host, port) in reached.items():
            # The peer's fixed address on the network that the two of them share, so the
            # packets leave through that link's interface (and its netem).
            shared = f"link{min(me, peer)}{max(me, peer)}"
            assert host == services[f"site{peer}"]["networks"][shared]["ipv4_address"], (name, peer)
            assert port == API_PORT


def test_sites_run_the_session_without_application_level_emulation(compose):
    for name, svc in compose["services"].items():
        command = svc["command"]
        assert command[:2] == ["cohaptic", "site"]
        assert option(command, "--session") == SESSION
        assert "--emulate-links" not in command, f"{name}: netem delays the links, not the app"
        assert option(command, "--device") == "sim"
        assert option(command, "--api-host") == option(command, "--viewer-host") == "0.0.0.0"
        assert option(command, "--api-port") == str(API_PORT)
        assert option(command, "--viewer-port") == str(VIEWER_PORT)


@pytest.mark.skipif(importlib.util.find_spec("cohaptic.commands.demo") is None,
                    reason="cohaptic demo is not built yet")
def test_compose_runs_the_mesh_that_cohaptic_demo_runs(compose):
    """Same session, sites, peers and device as `cohaptic demo`; only the emulation moves
    from the application (the demo's --emulate-links) to the kernel (netem)."""
    demo = importlib.import_module("cohaptic.commands.demo")
    local = {c.site_id: list(c.argv) for c in demo.site_commands(Path("token"), 8001, 8081)}
    assert sorted(local) == sorted(site_id(n) for n in compose["services"])
    for name, svc in compose["services"].items():
        ours, theirs = svc["command"], local[site_id(name)]
        for opt in ("--session", "--site", "--device"):
            assert option(ours, opt) == option(theirs, opt), (name, opt)
        assert set(peers(ours)) == set(peers(theirs)), name
        assert "--emulate-links" in theirs and "--emulate-links" not in ours


@pytest.mark.skipif(importlib.util.find_spec("cohaptic.commands.site") is None,
                    reason="the site command is not built yet")
def test_the_site_command_accepts_each_compose_command(compose, tmp_path):
    from cohaptic.cli import build_parser

    token = tmp_path / "token.txt"  # the secret as mounted, in case the parser opens it
    token.write_text("s3cret\n")
    parser = build_parser()
    for name, svc in compose["services"].items():
        argv = [str(token) if a == TOKEN_FILE else a for a in svc["command"][1:]]
        args = parser.parse_args(argv)  # an unknown option or bad value exits here
        assert args.command == "site" and not getattr(args, "emulate_links", False), name


def test_ports_capabilities_health_and_token(compose):
    secrets = compose["secrets"]
    for name, svc in compose["services"].items():
        n = site_id(name)
        published = sorted(resolve(p).split(":", 1)[1] for p in svc["ports"])
        assert published == [f"{8000 + n}:{API_PORT}", f"{8080 + n}:{VIEWER_PORT}"]
        assert "NET_ADMIN" in svc["cap_add"] and "SYS_NICE" in svc["cap_add"]   # tc; nice -10
        probe = " ".join(svc["healthcheck"]["test"])
        assert f"127.0.0.1:{API_PORT}/api/health" in probe
        # The token comes from a compose secret, mounted where the command reads it.
        (secret,) = svc["secrets"]
        assert secret in secrets and option(svc["command"], "--token-file") == TOKEN_FILE
        assert TOKEN_FILE == f"/run/secrets/{secret}"


@pytest.mark.parametrize("reply, healthy", [({"status": "ok", "site": 1}, True),
                                            ({"status": "starting"}, False), (None, False)])
def test_the_healthcheck_probe_passes_only_on_an_ok_health(compose, reply, healthy):
    """The probe run as written, against a stand-in /api/health on a free loopback port."""
    import http.server
    import threading

    class Health(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (the handler's required name)
            body = json.dumps(reply).encode()
            self.send_response(200 if self.path == "/api/health" else 404)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Health)
    port = server.server_address[1]
    if reply is None:
        server.server_close()  # nothing listens: the site is down
    else:
        threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        cmd, *probe = compose["services"]["site1"]["healthcheck"]["test"]
        assert cmd == "CMD" and probe[0] == "python"
        probe = [sys.executable] + [a.replace(f":{API_PORT}/", f":{port}/") for a in probe[1:]]
        result = subprocess.run(probe, capture_output=True, timeout=30)
        assert (result.returncode == 0) == healthy, result.stderr
    finally:
        if reply is not None:
            server.shutdown()
            server.server_close()


def test_the_token_stays_out_of_git_and_the_image(compose):
    token = compose["secrets"]["cohaptic_token"]["file"]
    token_path = (ROOT / token).resolve().relative_to(ROOT)
    if (ROOT / ".git").exists():
        ignored = subprocess.run(["git", "check-ignore", "-q", str(token_path)], cwd=ROOT)
        assert ignored.returncode == 0, f"{token_path} is not git-ignored"
    dockerignore = (ROOT / ".dockerignore").read_text().split()
    assert str(token_path.parent) in dockerignore
    assert (ROOT / token_path.parent / "token.example").is_file()


def test_down_leaves_nothing_behind(compose):
    # No named volumes, no external networks, no fixed container names: everything that
    # `up` makes belongs to the project, and `down` removes it.
    assert "volumes" not in compose
    assert not any(net.get("external") for net in compose["networks"].values())
    for svc in compose["services"].values():
        assert "volumes" not in svc and "container_name" not in svc
        # No fixed image name either, so `down --rmi local` removes the built image.
        assert "image" not in svc and svc["build"]["context"] == "."
        # Built with the host's network (the daemon may have no default bridge), from a
        # base image that a stand-in can replace.
        assert svc["build"]["network"] == "host"
        assert resolve(svc["build"]["args"]["BASE_IMAGE"]) == "python:3.11-slim-bookworm"


def test_the_image_runs_the_entrypoint_from_the_source_tree():
    dockerfile = (ROOT / "Dockerfile").read_text()
    lines = [ln.split(None, 1) for ln in dockerfile.splitlines() if ln and not ln.startswith("#")]
    instr = {}
    for words in lines:
        if words[0].isupper() and len(words) == 2:
            instr.setdefault(words[0], []).append(words[1])
    # The base is a build argument defaulting to the slim Python image.
    assert instr["ARG"][0] == "BASE_IMAGE=python:3.11-slim-bookworm"
    assert instr["FROM"] == ["${BASE_IMAGE}"]
    assert "iproute2" in dockerfile
    (workdir,) = instr["WORKDIR"]
    (entrypoint,) = json.loads(instr["ENTRYPOINT"][0])
    script = ROOT / Path(entrypoint).relative_to(workdir)
    assert script.is_file() and os.access(script, os.X_OK), script
    assert str(script.relative_to(ROOT).parent) not in (ROOT / ".dockerignore").read_text().split()
    # Run as the user the image creates, not as root.
    (run_as,) = re.findall(r"COHAPTIC_RUN_AS=(\S+)", dockerfile)
    assert re.search(rf"useradd .*\b{run_as}\b", dockerfile)


# --------------------------------------------------------------------------- delays
def test_compose_delays_equal_the_sessions(compose, session):
    for name, svc in compose["services"].items():
        env = {k: resolve(v) for k, v in svc["environment"].items()}
        for ln in session.links:
            # netem delays each end's packets by half the round trip: that is the session
            # only if its two directions are equal.
            assert ln.forward.one_way_delay_s == pytest.approx(ln.reverse.one_way_delay_s)
            rtt_s = float(env[link_rtt_var(ln.a, ln.b)])
            assert rtt_s == pytest.approx(ln.rtt_s, abs=1e-12), (name, ln.a, ln.b)
            assert rtt_s / 2 == pytest.approx(ln.forward.one_way_delay_s, abs=1e-12)
        # Impairments default to none, like the session's channels; the entrypoint picks
        # netem or the site's own emulation.
        assert env["COHAPTIC_NETEM"] == "auto"
        assert float(env["COHAPTIC_NETEM_JITTER_S"]) == 0.0
        assert float(env["COHAPTIC_NETEM_LOSS"]) == 0.0
        assert float(env["COHAPTIC_NETEM_RATE_BIT_S"]) == 0.0


@pytest.mark.parametrize("profile", sorted(NETWORK_PROFILES_S))
def test_network_profiles_set_the_thesis_figures_on_every_link(compose, profile):
    rtt_s, jitter_s = NETWORK_PROFILES_S[profile]
    override = load_compose(PROFILES / f"{profile}.yml")
    assert sorted(override["services"]) == sorted(compose["services"])
    for svc in override["services"].values():
        assert set(svc) == {"environment"}, "a profile changes the network, nothing else"
        env = svc["environment"]
        links = itertools.combinations(range(1, 4), 2)
        assert {link_rtt_var(a, b): pytest.approx(rtt_s) for a, b in links}.items() <= {
            k: float(v) for k, v in env.items()}.items()
        assert float(env["COHAPTIC_NETEM_JITTER_S"]) == pytest.approx(jitter_s)


def test_every_profile_file_is_tested():
    assert sorted(p.stem for p in PROFILES.glob("*.yml")) == sorted(NETWORK_PROFILES_S)


# --------------------------------------------------------------------------- real compose
needs_compose = pytest.mark.skipif(
    shutil.which("docker-compose") is None, reason="Debian's docker-compose is not installed")


def _fresh_clone(tmp_path: Path) -> Path:
    """The compose files as a fresh clone has them: no token file."""
    shutil.copy(COMPOSE, tmp_path / COMPOSE.name)
    shutil.copytree(PROFILES, tmp_path / "docker" / "profiles")
    return tmp_path


def _config(where: Path, *files: str) -> subprocess.CompletedProcess:
    args = ["docker-compose"] + [a for f in files for a in ("-f", f)] + ["config"]
    env = {"PATH": "/usr/bin:/bin", "HOME": str(where)}  # no COHAPTIC_* from the caller
    return subprocess.run(args, cwd=where, env=env, capture_output=True, text=True, timeout=60)


@needs_compose
def test_docker_compose_accepts_the_file_on_a_fresh_clone(tmp_path):
    where = _fresh_clone(tmp_path)
    result = _config(where, COMPOSE.name)
    assert result.returncode == 0, result.stderr
    # The real implementation resolves the file as this test's reader does.
    resolved = yaml.safe_load(result.stdout)
    ours = load_compose()
    for name, svc in resolved["services"].items():
        assert svc["command"] == ours["services"][name]["command"]
        assert svc["environment"] == {
            k: resolve(v) for k, v in ours["services"][name]["environment"].items()}


@needs_compose
def test_docker_compose_accepts_every_profile(tmp_path):
    # docker-compose checks each -f file as it loads it, so one call checks them all
    # (a docker-compose run costs seconds); the last file's values win.
    where = _fresh_clone(tmp_path)
    profiles = sorted(NETWORK_PROFILES_S)
    result = _config(where, COMPOSE.name, *(f"docker/profiles/{p}.yml" for p in profiles))
    assert result.returncode == 0, result.stderr
    env = yaml.safe_load(result.stdout)["services"]["site2"]["environment"]
    rtt_s, jitter_s = NETWORK_PROFILES_S[profiles[-1]]
    assert float(env["COHAPTIC_LINK_1_3_RTT_S"]) == pytest.approx(rtt_s)
    assert float(env["COHAPTIC_NETEM_JITTER_S"]) == pytest.approx(jitter_s)


@needs_compose
def test_docker_compose_rejects_an_invalid_file(tmp_path):
    where = _fresh_clone(tmp_path)
    broken = load_compose()
    broken["services"]["site1"]["cap_add"] = "NET_ADMIN"  # must be a list
    (where / COMPOSE.name).write_text(yaml.safe_dump(broken))
    result = _config(where, COMPOSE.name)
    assert result.returncode != 0
    assert "cap_add" in result.stderr


# --------------------------------------------------------------------------- the generator
def test_the_bundled_file_is_cohaptic_compose_for_three_user(tmp_path):
    out = tmp_path / "compose.yml"
    result = subprocess.run([sys.executable, "-m", "cohaptic.cli", "compose", "--session",
                             SESSION, "--out", str(out)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert out.read_text() == COMPOSE.read_text(), (
        "docker-compose.yml drifted: cohaptic compose --session three-user --out docker-compose.yml")


def _mesh_session(tmp_path: Path, n: int):
    """An n-site full mesh derived from three-user: link a-b at (100 + 10 a + b) ms RTT."""
    import dataclasses

    base = load_session(SESSION)
    site, link = base.sites[0], base.links[0]
    sites = tuple(dataclasses.replace(site, site_id=i) for i in range(1, n + 1))
    links = tuple(
        dataclasses.replace(link, a=a, b=b,
                            forward=dataclasses.replace(link.forward, one_way_delay_s=(100 + 10 * a + b) / 2e3),
                            reverse=dataclasses.replace(link.reverse, one_way_delay_s=(100 + 10 * a + b) / 2e3))
        for a, b in itertools.combinations(range(1, n + 1), 2))
    return dataclasses.replace(base, name=f"mesh{n}", sites=sites, links=links)


@pytest.mark.parametrize("n", [4, 8])
def test_compose_writes_any_mesh_with_one_network_per_link(tmp_path, n):
    """What the three-user tests above check of the bundled file, for a generated one."""
    from cohaptic.commands.compose import compose_text

    session = _mesh_session(tmp_path, n)
    doc = yaml.safe_load(compose_text(session, "sessions/mesh.toml"))
    services = doc["services"]
    assert sorted(services) == [f"site{i}" for i in range(1, n + 1)]
    assert len(doc["networks"]) == n * (n - 1) // 2
    test_every_pair_of_sites_shares_exactly_its_own_network(doc, session)
    test_fixed_addresses_lie_in_their_network_and_are_distinct(doc)
    test_every_site_reaches_the_other_two_over_their_shared_network(doc)
    for name, svc in services.items():
        env = {k: resolve(v) for k, v in svc["environment"].items()}
        for ln in session.links:
            assert float(env[link_rtt_var(ln.a, ln.b)]) == pytest.approx(ln.rtt_s, abs=1e-12)
        assert option(svc["command"], "--session") == "sessions/mesh.toml"
        published = sorted(resolve(p).split(":", 1)[1] for p in svc["ports"])
        assert published == [f"{8000 + site_id(name)}:{API_PORT}", f"{8080 + site_id(name)}:{VIEWER_PORT}"]


@needs_compose
def test_docker_compose_accepts_a_generated_eight_site_file(tmp_path):
    from cohaptic.commands.compose import compose_text

    (tmp_path / COMPOSE.name).write_text(compose_text(_mesh_session(tmp_path, 8), "mesh8.toml"))
    result = _config(tmp_path, COMPOSE.name)
    assert result.returncode == 0, result.stderr
    assert len(yaml.safe_load(result.stdout)["networks"]) == 28


def test_compose_refuses_site_ids_it_cannot_number(tmp_path):
    import dataclasses

    from cohaptic.commands.compose import compose_text
    from cohaptic.engine.errors import CohapticError

    session = _mesh_session(tmp_path, 3)
    sites = tuple(dataclasses.replace(s, site_id=s.site_id + 9 if s.site_id == 3 else s.site_id)
                  for s in session.sites)
    links = tuple(dataclasses.replace(ln, b=12 if ln.b == 3 else ln.b) for ln in session.links)
    with pytest.raises(CohapticError, match="1 to 9"):
        compose_text(dataclasses.replace(session, sites=sites, links=links), "x.toml")
