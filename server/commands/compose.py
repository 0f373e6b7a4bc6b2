"""``cohaptic compose``: the docker compose file of any session's mesh.

One service per site (``cohaptic site`` with the simulated user), one network per link
joining exactly its two sites, and each link's round trip taken from the session, so the
compose entrypoint (``docker/netem-entrypoint.sh``) delays each link as the session says:
half the round trip at each end (Ch 2's delayed channel, here a real network). The
bundled ``docker-compose.yml`` is this command's output for ``three-user``.
"""

from __future__ import annotations

import argparse
import sys
from itertools import combinations
from pathlib import Path
from typing import Any

from ..engine.errors import CohapticError

__all__ = ["register", "compose_text", "link_pairs", "DEFAULT_BASE_IMAGE"]

DEFAULT_BASE_IMAGE = "python:3.11-slim-bookworm"
API_PORT, VIEWER_PORT = 8000, 8080        # inside each container
TOKEN_FILE = "/run/secrets/cohaptic_token"
REPO = Path(__file__).resolve().parents[2]


def register(subparsers: Any) -> None:
    """Add the ``compose`` subcommand and its options to the CLI."""
    p = subparsers.add_parser(
        "compose", help="write the docker compose file of a session's sites and links",
        description="Write a docker compose file running every site of SESSION in its own "
                    "container, one network per link, each link delayed by the session's "
                    "round trip (docs/docker.md).")
    p.add_argument("--session", required=True, metavar="NAME|FILE",
                   help="a preset (three-user, ...) or a session TOML file inside this tree")
    p.add_argument("--out", default=None, metavar="FILE", help="write here (default: stdout)")
    p.set_defaults(func=run)


def link_pairs(session: Any) -> list[tuple[int, int]]:
    """The site pairs that exchange packets (each once, low id first)."""
    return [(a, b) for a, b in combinations(sorted(session.site_ids), 2)
            if b in session.peers(a)]


def _seconds(x: float) -> str:
    """Millisecond figures as 0.080; anything finer exactly."""
    return f"{x:.3f}" if float(f"{x:.3f}") == x else repr(x)


def _uniform(session: Any, field: str) -> float:
    """A channel setting shared by every link direction (the entrypoint applies one value
    to all links), else 0 with a warning."""
    values = {getattr(ch, field) for ln in session.links for ch in (ln.forward, ln.reverse)}
    if len(values) == 1:
        return values.pop()
    print(f"cohaptic compose: warning: the links' {field} differ ({sorted(values)}); the "
          f"compose file sets one value for all links, 0 by default", file=sys.stderr)
    return 0.0


def _session_ref(text: str) -> str:
    """How the containers name the session: a preset by name, a file by its path in the
    image's copy of this tree."""
    path = Path(text)
    if not path.is_file():
        return text
    try:
        return path.resolve().relative_to(REPO).as_posix()
    except ValueError:
        raise CohapticError(f"--session {text}: the containers see only this source tree "
                            f"({REPO}); put the session file inside it") from None


def compose_text(session: Any, session_ref: str) -> str:
    """The compose file (YAML with its comments) for ``session``, named ``session_ref``
    in the site commands."""
    ids = sorted(session.site_ids)
    if ids[0] < 1 or ids[-1] > 9:
        raise CohapticError(f"session {session.name!r}: compose numbers addresses, networks "
                            f"and ports by site id, 1 to 9; this session has {ids}")
    pairs = link_pairs(session)
    rtts = ", ".join(f"{round(session.link(a, b).rtt_s * 1e3, 3):g} ms for {a}-{b}" for a, b in pairs)
    jitter_s, loss = _uniform(session, "jitter_s"), _uniform(session, "loss")

    def addr(site: int, a: int, b: int) -> str:
        return f"10.101.{a}{b}.1{site}"

    out = [
        "# The multi-site demo as it runs across real networks (docs/docker.md).",
        f"# Written by `cohaptic compose --session {session_ref}`: change the session, then",
        "# write this file again, rather than editing it.",
        "#",
        f"# {len(ids)} containers, one site each, with the in-process simulated user (--device sim).",
        f"# Each pair of linked sites has a network of its own ({', '.join(f'link{a}{b}' for a, b in pairs)})",
        "# with fixed addresses, and each site's entrypoint (docker/netem-entrypoint.sh) delays",
        "# its packets to each peer by half that link's round trip: with `tc netem` where the",
        "# kernel has it, else with the kernel-path delayer (NFQUEUE), else in the site itself",
        "# (COHAPTIC_NETEM=auto). Round trips of the",
        f"# {session.name} session: {rtts}.",
        "#",
        "#   mkdir -p docker/secrets && (umask 022; python3 -c 'import secrets; print(secrets.token_urlsafe(32))' > docker/secrets/token.txt)",
        "#   docker compose up --build",
        "#   docker compose down --rmi local",
        "#",
        "# Site n serves its API on host port 800n and its viewer on 808n.",
        "",
        "x-site: &site",
        "  build:",
        "    context: .",
        "    network: host            # the build reaches the package index as the host does",
        "    args:",
        f"      BASE_IMAGE: ${{COHAPTIC_BASE_IMAGE:-{DEFAULT_BASE_IMAGE}}}",
        "  # no fixed image name: `down --rmi local` removes the image too",
        "  init: true                 # a real PID 1 reaps and forwards signals: `down` is quick",
        "  cap_add: [NET_ADMIN, SYS_NICE]  # tc needs NET_ADMIN; the entrypoint then drops to an",
        "                                 # unprivileged user keeping only SYS_NICE (the loop's nice -10)",
        "  secrets: [cohaptic_token]  # mounted at /run/secrets/cohaptic_token, never in the image",
        "  environment:",
        f"    # Round trip of each link, seconds (the `{session.name}` session's; tests check they agree).",
    ]
    for a, b in pairs:
        var = f"COHAPTIC_LINK_{a}_{b}_RTT_S"
        out.append(f"    {var}: ${{{var}:-{_seconds(session.link(a, b).rtt_s)}}}")
    out += [
        "    # The same on every link and direction: jitter (std dev, s), loss (0..1), rate (bit/s, 0 = none).",
        f"    COHAPTIC_NETEM_JITTER_S: ${{COHAPTIC_NETEM_JITTER_S:-{jitter_s:g}}}",
        f"    COHAPTIC_NETEM_LOSS: ${{COHAPTIC_NETEM_LOSS:-{loss:g}}}",
        "    COHAPTIC_NETEM_RATE_BIT_S: ${COHAPTIC_NETEM_RATE_BIT_S:-0}",
        "    # Who delays the links: auto (netem, else the kernel-path delayer, else the site",
        "    # itself), netem, kernel, app or off; /api/peers shows it as each link's emulation.",
        "    COHAPTIC_NETEM: ${COHAPTIC_NETEM:-auto}",
        "    # How peer packets travel: auto (datagrams while they flow both ways, else the",
        "    # websocket), udp or ws (docs/bridge.md); /api/peers shows each link's transport.",
        "    COHAPTIC_TRANSPORT: ${COHAPTIC_TRANSPORT:-auto}",
        "  healthcheck:",
        "    test: [\"CMD\", \"python\", \"-c\", \"import json, sys, urllib.request as u; "
        f"r = json.load(u.urlopen('http://127.0.0.1:{API_PORT}/api/health', timeout=3)); "
        "sys.exit(r.get('status') != 'ok')\"]",
        "    interval: 5s",
        "    timeout: 4s",
        "    retries: 3",
        "    start_period: 30s",
        "",
        "services:",
    ]
    for i in ids:
        linked = [(a, b) for a, b in pairs if i in (a, b)]
        peer_args = ", ".join(
            f'--peer, "{b if a == i else a}=ws://{addr(b if a == i else a, a, b)}:{API_PORT}"'
            for a, b in linked)
        out += [
            f"  site{i}:",
            "    <<: *site",
            f"    command: [cohaptic, site, --session, {session_ref}, --site, \"{i}\",",
            f"              --api-host, 0.0.0.0, --api-port, \"{API_PORT}\", --viewer-host, 0.0.0.0, "
            f"--viewer-port, \"{VIEWER_PORT}\",",
            f"              --device, sim, --token-file, {TOKEN_FILE},",
            f"              {peer_args}]",
            "    networks:",
        ]
        out += [f"      link{a}{b}: {{ipv4_address: {addr(i, a, b)}}}" for a, b in linked]
        out += [
            "    ports:",
            f"      - \"${{COHAPTIC_PUBLISH_HOST:-127.0.0.1}}:{8000 + i}:{API_PORT}\"",
            f"      - \"${{COHAPTIC_PUBLISH_HOST:-127.0.0.1}}:{8080 + i}:{VIEWER_PORT}\"",
            "",
        ]
    out += [
        "# One network per linked pair of sites; site n is .1n on each of its networks. No",
        "# volumes and no external networks: `docker compose down` removes everything `up` made.",
        "networks:",
    ]
    for a, b in pairs:
        out += [f"  link{a}{b}:", "    ipam:", f"      config: [{{subnet: 10.101.{a}{b}.0/24}}]"]
    out += [
        "",
        "secrets:",
        "  cohaptic_token:",
        "    file: ./docker/secrets/token.txt   # git-ignored; docker/secrets/token.example shows the form",
    ]
    return "\n".join(out) + "\n"


def run(args: argparse.Namespace) -> int:
    """Run ``cohaptic compose`` with the parsed ``args``; the exit status."""
    from ..engine import load_session

    from .site import check_servable

    session = load_session(args.session)
    check_servable(session)
    text = compose_text(session, _session_ref(args.session))
    if args.out is None:
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}: {len(session.site_ids)} sites, {len(link_pairs(session))} "
              f"links (session {session.name!r})", file=sys.stderr)
    return 0
