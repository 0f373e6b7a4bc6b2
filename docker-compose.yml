# The multi-site demo as it runs across real networks (docs/docker.md).
# Written by `cohaptic compose --session three-user`: change the session, then
# write this file again, rather than editing it.
#
# 3 containers, one site each, with the in-process simulated user (--device sim).
# Each pair of linked sites has a network of its own (link12, link13, link23)
# with fixed addresses, and each site's entrypoint (docker/netem-entrypoint.sh) delays
# its packets to each peer by half that link's round trip: with `tc netem` where the
# kernel has it, else with the kernel-path delayer (NFQUEUE), else in the site itself
# (COHAPTIC_NETEM=auto). Round trips of the
# three-user session: 176 ms for 1-2, 80 ms for 1-3, 112 ms for 2-3.
#
#   mkdir -p docker/secrets && (umask 022; python3 -c 'import secrets; print(secrets.token_urlsafe(32))' > docker/secrets/token.txt)
#   docker compose up --build
#   docker compose down --rmi local
#
# Site n serves its API on host port 800n and its viewer on 808n.

x-site: &site
  build:
    context: .
    network: host            # the build reaches the package index as the host does
    args:
      BASE_IMAGE: ${COHAPTIC_BASE_IMAGE:-python:3.11-slim-bookworm}
  # no fixed image name: `down --rmi local` removes the image too
  init: true                 # a real PID 1 reaps and forwards signals: `down` is quick
  cap_add: [NET_ADMIN, SYS_NICE]  # tc needs NET_ADMIN; the entrypoint then drops to an
                                 # unprivileged user keeping only SYS_NICE (the loop's nice -10)
  secrets: [cohaptic_token]  # mounted at /run/secrets/cohaptic_token, never in the image
  environment:
    # Round trip of each link, seconds (the `three-user` session's; tests check they agree).
    COHAPTIC_LINK_1_2_RTT_S: ${COHAPTIC_LINK_1_2_RTT_S:-0.176}
    COHAPTIC_LINK_1_3_RTT_S: ${COHAPTIC_LINK_1_3_RTT_S:-0.080}
    COHAPTIC_LINK_2_3_RTT_S: ${COHAPTIC_LINK_2_3_RTT_S:-0.112}
    # The same on every link and direction: jitter (std dev, s), loss (0..1), rate (bit/s, 0 = none).
    COHAPTIC_NETEM_JITTER_S: ${COHAPTIC_NETEM_JITTER_S:-0}
    COHAPTIC_NETEM_LOSS: ${COHAPTIC_NETEM_LOSS:-0}
    COHAPTIC_NETEM_RATE_BIT_S: ${COHAPTIC_NETEM_RATE_BIT_S:-0}
    # Who delays the links: auto (netem, else the kernel-path delayer, else the site
    # itself), netem, kernel, app or off; /api/peers shows it as each link's emulation.
    COHAPTIC_NETEM: ${COHAPTIC_NETEM:-auto}
    # How peer packets travel: auto (datagrams while they flow both ways, else the
    # websocket), udp or ws (docs/bridge.md); /api/peers shows each link's transport.
    COHAPTIC_TRANSPORT: ${COHAPTIC_TRANSPORT:-auto}
  healthcheck:
    test: ["CMD", "python", "-c", "import json, sys, urllib.request as u; r = json.load(u.urlopen('http://127.0.0.1:8000/api/health', timeout=3)); sys.exit(r.get('status') != 'ok')"]
    interval: 5s
    timeout: 4s
    retries: 3
    start_period: 30s

services:
  site1:
    <<: *site
    command: [cohaptic, site, --session, three-user, --site, "1",
              --api-host, 0.0.0.0, --api-port, "8000", --viewer-host, 0.0.0.0, --viewer-port, "8080",
              --device, sim, --token-file, /run/secrets/cohaptic_token,
              --peer, "2=ws://10.101.12.12:8000", --peer, "3=ws://10.101.13.13:8000"]
    networks:
      link12: {ipv4_address: 10.101.12.11}
      link13: {ipv4_address: 10.101.13.11}
    ports:
      - "${COHAPTIC_PUBLISH_HOST:-127.0.0.1}:8001:8000"
      - "${COHAPTIC_PUBLISH_HOST:-127.0.0.1}:8081:8080"

  site2:
    <<: *site
    command: [cohaptic, site, --session, three-user, --site, "2",
              --api-host, 0.0.0.0, --api-port, "8000", --viewer-host, 0.0.0.0, --viewer-port, "8080",
              --device, sim, --token-file, /run/secrets/cohaptic_token,
              --peer, "1=ws://10.101.12.11:8000", --peer, "3=ws://10.101.23.13:8000"]
    networks:
      link12: {ipv4_address: 10.101.12.12}
      link23: {ipv4_address: 10.101.23.12}
    ports:
      - "${COHAPTIC_PUBLISH_HOST:-127.0.0.1}:8002:8000"
      - "${COHAPTIC_PUBLISH_HOST:-127.0.0.1}:8082:8080"

  site3:
    <<: *site
    command: [cohaptic, site, --session, three-user, --site, "3",
              --api-host, 0.0.0.0, --api-port, "8000", --viewer-host, 0.0.0.0, --viewer-port, "8080",
              --device, sim, --token-file, /run/secrets/cohaptic_token,
              --peer, "1=ws://10.101.13.11:8000", --peer, "2=ws://10.101.23.12:8000"]
    networks:
      link13: {ipv4_address: 10.101.13.13}
      link23: {ipv4_address: 10.101.23.13}
    ports:
      - "${COHAPTIC_PUBLISH_HOST:-127.0.0.1}:8003:8000"
      - "${COHAPTIC_PUBLISH_HOST:-127.0.0.1}:8083:8080"

# One network per linked pair of sites; site n is .1n on each of its networks. No
# volumes and no external networks: `docker compose down` removes everything `up` made.
networks:
  link12:
    ipam:
      config: [{subnet: 10.101.12.0/24}]
  link13:
    ipam:
      config: [{subnet: 10.101.13.0/24}]
  link23:
    ipam:
      config: [{subnet: 10.101.23.0/24}]

secrets:
  cohaptic_token:
    file: ./docker/secrets/token.txt   # git-ignored; docker/secrets/token.example shows the form
