#!/usr/bin/env bash
# compose-test: `docker compose up` of the three-site demo in real containers, checked
# from the host (docs/docker.md, "The compose test"). `make compose-test`; a stage of .ci/run.
#
# Starts a private Docker daemon (temporary data and exec roots, its own socket, overlay2
# or else vfs, no iptables, no default bridge), builds a stand-in base image with debootstrap when the
# default one cannot be pulled, brings the compose file up (`up -d --build`) twice, with
# the delays in the sites (COHAPTIC_NETEM=app, the baseline) and then in the kernel's path
# (auto: netem, else the kernel-path delayer), waits each time until every site is
# healthy and runs docker/compose_check.py through the published ports, then
# `down --rmi local`, checks that nothing of the project is left, and stops the daemon:
# always, whatever failed (trap). Where no daemon can be started it says so and passes.
#
# Environment:
#   PY                    python with cohaptic installed, for the checks   [.venv/bin/python]
#   COHAPTIC_BASE_IMAGE   base image to build on; empty: pull the default, else stand-in
#   COHAPTIC_DOCKER_STORAGE  storage drivers to try, in order          [overlay2 vfs]
#   COHAPTIC_CACHE_DIR    where the stand-in base's root file system is kept between runs
#                         on one machine (optional: the test passes without it)
#                                                                  [/var/cache/cohaptic]
set -euo pipefail
cd "$(dirname "$0")/.."

me=compose-test
say() { echo "$me: $*"; }
t_start=$(date +%s)
elapsed() { echo "$(($(date +%s) - t_start)) s"; }
skipped=""
pass_without() { say "skipped, no Docker daemon here: $*"; skipped=1; exit 0; }

PY=${PY:-.venv/bin/python}
project=cohaptic-compose-test
default_base=python:3.11-slim-bookworm
cache_dir=${COHAPTIC_CACHE_DIR:-/var/cache/cohaptic}

[[ $(id -u) == 0 ]] || pass_without "starting a private dockerd needs root"
for tool in dockerd docker docker-compose; do
  command -v $tool >/dev/null || pass_without "$tool is not installed (Debian: apt-get install docker.io docker-compose)"
done
[[ -x $PY ]] || { say "error: $PY not found (make venv, or set PY)"; exit 1; }

# The compose file publishes these on 127.0.0.1; something else holding one would make
# `up` fail half-way (or the checks talk to the wrong server).
busy=$("$PY" - <<'PORTS'
import socket
for port in (8001, 8002, 8003, 8081, 8082, 8083):
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", port)) == 0:
            print(port, end=" ")
PORTS
)
[[ -z $busy ]] || { say "error: host ports $busy are in use; the compose file publishes 8001-8003 and 8081-8083 (cohaptic demo uses them too)"; exit 1; }

work=$(mktemp -d /tmp/cohaptic-compose.XXXXXX)
export DOCKER_HOST=unix://$work/docker.sock
# docker-compose v1 builds through the daemon's API (the classic builder), which honours
# the compose file's `build.network: host`.
export COMPOSE_DOCKER_CLI_BUILD=0 DOCKER_BUILDKIT=0 COMPOSE_PROJECT_NAME=$project
# vfs copies a whole image per build step and container: slow on a busy machine, so the
# client waits longer than docker-compose's default 60 s for each answer.
export COMPOSE_HTTP_TIMEOUT=600 DOCKER_CLIENT_TIMEOUT=600
created_token=""
created_wheels=""
daemon_pid=""
up_done=""
base_id=""

dc_cmd=(docker-compose -p "$project" -f docker-compose.yml)
dc() { "${dc_cmd[@]}" "$@"; }

# dockerd, then the containerd it started (it goes with dockerd; made sure of by its pid).
stop_daemon() {
  local containerd_pid
  [[ -n $daemon_pid ]] || return 0
  containerd_pid=$(cat "$work/exec/containerd/containerd.pid" 2>/dev/null || true)
  kill -TERM "$daemon_pid" 2>/dev/null || true
  for _ in $(seq 1 60); do kill -0 "$daemon_pid" 2>/dev/null || break; sleep 0.5; done
  if kill -0 "$daemon_pid" 2>/dev/null; then say "dockerd did not stop: killed"; kill -KILL "$daemon_pid" || true; fi
  wait "$daemon_pid" 2>/dev/null || true
  if [[ -n $containerd_pid ]] && kill -0 "$containerd_pid" 2>/dev/null; then
    sleep 2
    kill -KILL "$containerd_pid" 2>/dev/null || true
  fi
  daemon_pid=""
  # The daemon's mounts (network namespaces, overlays), should any outlive it.
  awk -v w="$work" 'index($2, w) == 1 { print $2 }' /proc/mounts | sort -r | xargs -r -n1 umount -l 2>/dev/null || true
}

# Everything this run made goes, in reverse order, whatever happened.
cleanup() {
  local rc=$? leftovers=""
  trap - EXIT INT TERM
  set +e
  if [[ -n $daemon_pid ]]; then
    if [[ -n $up_done ]]; then
      [[ $rc == 0 ]] || { say "logs of the failed run:"; dc logs --no-color --tail=40 2>&1 | sed 's/^/  /'; }
      timeout 180 "${dc_cmd[@]}" down --rmi local --volumes --remove-orphans -t 5 >"$work/down.log" 2>&1 ||
        { say "error: docker-compose down failed:"; tail -5 "$work/down.log"; rc=1; }
      leftovers=$( {
        docker ps -aq --filter "label=com.docker.compose.project=$project"
        docker network ls -q --filter "label=com.docker.compose.project=$project"
        docker images -a --format '{{.ID}} {{.Repository}}:{{.Tag}}' | grep -v "^$base_id " || true
      } 2>&1)
      if [[ -n $leftovers ]]; then
        say "error: down left these containers/networks/images of the project: $leftovers"
        rc=1
      else
        say "down --rmi local: no container, network or image of the project left"
      fi
    fi
  fi
  stop_daemon
  [[ -z $created_token ]] || rm -f "$created_token"
  [[ -z $created_wheels ]] || rm -rf docker/wheels
  rm -rf "$work"
  if [[ -n $skipped ]]; then :
  elif [[ $rc == 0 ]]; then say "passed in $(elapsed)"
  else say "FAILED (exit $rc) after $(elapsed)"; fi
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ------------------------------------------------------------------- a private daemon
# overlay2 where the file system under $work allows it; else vfs, which works everywhere
# but copies the whole image for every layer and container (gigabytes, slow to delete).
start_daemon() {  # STORAGE_DRIVER
  dockerd --storage-driver="$1" --iptables=false --ip6tables=false --bridge=none \
    --data-root "$work/data" --exec-root "$work/exec" --pidfile "$work/docker.pid" \
    -H "$DOCKER_HOST" >"$work/dockerd.log" 2>&1 &
  daemon_pid=$!
  for _ in $(seq 1 60); do
    docker version >/dev/null 2>&1 && return 0
    kill -0 "$daemon_pid" 2>/dev/null || break
    sleep 0.5
  done
  why=$(grep -v '^$' "$work/dockerd.log" | tail -1 | cut -c1-200)
  stop_daemon
  rm -rf "$work/data" "$work/exec"
  return 1
}
drivers=${COHAPTIC_DOCKER_STORAGE:-overlay2 vfs}
why="" driver=""
for d in $drivers; do
  if start_daemon "$d"; then driver=$d; break; fi
done
[[ -n $driver ]] || pass_without "dockerd did not start with storage driver(s) $drivers (${why:-no output})"
say "private dockerd up ($(docker version -f '{{.Server.Version}}'), $driver, $DOCKER_HOST)"

# ------------------------------------------------------------------- the base image
# A Debian bookworm root made by debootstrap from this machine's apt mirror, whose
# `python`/`pip` are a venv's (as python:slim's are), with this machine's CA bundle so
# that pip works behind a TLS-intercepting proxy as it does on the host.
host_ca_bundle() {
  local f
  for f in "${PIP_CERT:-}" "$(pip3 config get global.cert 2>/dev/null || true)" \
           "${SSL_CERT_FILE:-}" "${REQUESTS_CA_BUNDLE:-}" /etc/ssl/certs/ca-certificates.crt; do
    [[ -n $f && -f $f ]] && { echo "$f"; return; }
  done
}
apt_mirror() {
  local uri
  uri=$(awk '/^URIs:/ { print $2; exit }' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
  [[ -n $uri ]] || uri=$(awk '$1 == "deb" && $0 !~ /security/ { print $2; exit }' /etc/apt/sources.list 2>/dev/null || true)
  echo "${uri:-http://deb.debian.org/debian}"
}
standin_base() {
  local tag=cohaptic-standin-base:bookworm ca index key tarball root
  command -v debootstrap >/dev/null || { say "error: no base image and no debootstrap (apt-get install debootstrap)"; return 1; }
  ca=$(host_ca_bundle)
  index=${PIP_INDEX_URL:-$(pip3 config get global.index-url 2>/dev/null || true)}
  key=$( { declare -f standin_base; echo "$index"; cat "${ca:-/dev/null}"; } | sha256sum | cut -c1-12)
  tarball=$cache_dir/standin-base-bookworm-$key.tar
  if [[ ! -s $tarball ]]; then
    root=$work/rootfs
    say "building a stand-in base image with debootstrap (bookworm from $(apt_mirror); about a minute)"
    debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,iproute2,ca-certificates \
      bookworm "$root" "$(apt_mirror)" >"$work/debootstrap.log" 2>&1 ||
      { say "error: debootstrap failed:"; tail -5 "$work/debootstrap.log"; return 1; }
    chroot "$root" /usr/bin/python3 -m venv /opt/python
    # pip as the host has it: the CA bundle, and the host's package index if it names
    # one over the network (its local file:// extras and wheel folders stay behind).
    {
      echo "[global]"
      [[ -z $ca ]] || { cp "$ca" "$root/etc/ssl/certs/host-ca-bundle.crt"; echo "cert = /etc/ssl/certs/host-ca-bundle.crt"; }
      [[ $index != http* ]] || echo "index-url = $index"
    } >"$root/etc/pip.conf"
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tarball=$work/standin-base.tar
    tar -C "$root" -cf "$tarball" .
    rm -rf "$root"
    # Kept for the next run on this machine where the folder can be written; optional.
    if mkdir -p "$cache_dir" 2>/dev/null && cp "$tarball" "$cache_dir/.standin.$$" 2>/dev/null; then
      rm -f "$cache_dir"/standin-base-bookworm-*.tar  # an older recipe's
      mv "$cache_dir/.standin.$$" "$cache_dir/standin-base-bookworm-$key.tar"
    fi
  else
    say "stand-in base from the cache: $tarball"
  fi
  docker import \
    --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["python"]' "$tarball" "$tag" >/dev/null
  echo "$tag" >"$work/base"
}
if [[ -n ${COHAPTIC_BASE_IMAGE:-} ]]; then
  say "base image: $COHAPTIC_BASE_IMAGE (COHAPTIC_BASE_IMAGE)"
elif timeout 60 docker pull -q "$default_base" >"$work/pull.log" 2>&1; then
  export COHAPTIC_BASE_IMAGE=$default_base
  say "base image: $default_base (pulled)"
else
  say "cannot pull $default_base ($(tail -1 "$work/pull.log" | cut -c1-120)): stand-in base"
  standin_base
  COHAPTIC_BASE_IMAGE=$(cat "$work/base")
  export COHAPTIC_BASE_IMAGE
fi

base_id=$(docker image inspect -f '{{.Id}}' "$COHAPTIC_BASE_IMAGE" | cut -d: -f2 | cut -c1-12)

# ------------------------------------------------------------------- up, twice
# Run 1, the baseline: the sites delay their own links (COHAPTIC_NETEM=app). Run 2: auto,
# which here (a kernel without netem) is the kernel-path delayer; its copies may diverge
# at most 1.5x the baseline's, with the session's round trips (compose_check.py). Both on
# datagrams where the compose file passes COHAPTIC_TRANSPORT (default udp here).
if [[ ! -f docker/secrets/token.txt ]]; then
  mkdir -p docker/secrets
  (umask 022; "$PY" -c 'import secrets; print(secrets.token_urlsafe(32))' >docker/secrets/token.txt)
  created_token=docker/secrets/token.txt
fi
if grep -q COHAPTIC_TRANSPORT docker-compose.yml; then
  export COHAPTIC_TRANSPORT=${COHAPTIC_TRANSPORT:-udp}
  say "transport: $COHAPTIC_TRANSPORT (COHAPTIC_TRANSPORT)"
fi
# The kernel-path delayer's netfilterqueue, built here as a wheel for the image (no gcc
# in the image); without it the auto run is compared as netem or the application's.
kernel_run=""
if [[ -z $(ls docker/wheels/*.whl 2>/dev/null) ]]; then
  mkdir -p docker/wheels
  created_wheels=1
  if "$PY" -m pip wheel --quiet --no-deps --no-cache-dir -w docker/wheels 'netfilterqueue>=1.1' >"$work/wheel.log" 2>&1; then
    kernel_run=1
  else
    say "no netfilterqueue wheel (needs gcc and libnetfilter-queue-dev): $(tail -1 "$work/wheel.log" | cut -c1-160)"
  fi
else
  kernel_run=1
fi

services=""
up_and_healthy() {  # LABEL BUILD_FLAG (--build the first time, --no-build: the same image)
  say "$1: docker-compose up -d $2 ($(elapsed) so far)"
  up_done=1
  local up_rc=0 states id s deadline
  timeout 600 "${dc_cmd[@]}" up -d "$2" >"$work/up.log" 2>&1 || up_rc=$?
  if [[ $up_rc != 0 ]]; then
    say "error: docker-compose up failed (exit $up_rc):"
    grep -v -E '^ *(Collecting|Downloading|Using cached|Requirement already|Getting|Preparing|Building|Created|Stored|Removing|Installing|Successfully|Obtaining|Running in|---> )' "$work/up.log" | tail -25
    exit 1
  fi
  say "$1: built and started in $(elapsed); waiting for the sites to be healthy"
  services=$(dc config --services)
  deadline=$(($(date +%s) + 180))
  while :; do
    states=""
    for s in $services; do
      id=$(dc ps -q "$s")
      states+="$s=$(docker inspect -f '{{.State.Status}}/{{if .State.Health}}{{.State.Health.Status}}{{end}}' "$id") "
    done
    [[ $states == *exited* || $states == *dead* ]] && { say "error: a site stopped: $states"; exit 1; }
    [[ $(grep -o 'running/healthy' <<<"$states" | wc -l) == $(wc -w <<<"$services") ]] && break
    (($(date +%s) < deadline)) || { say "error: not healthy in time: $states"; exit 1; }
    sleep 2
  done
  say "$1: all healthy after $(elapsed): $states"
  for s in $services; do
    dc logs --no-color "$s" 2>&1 | grep -m4 'cohaptic-netem:' | sed "s/^/  /" || true
  done
}

# ------------------------------------------------------------------- checks
COHAPTIC_NETEM=app up_and_healthy "baseline (delays in the application)" --build
"$PY" docker/compose_check.py --token-file docker/secrets/token.txt --expect-emulation app \
  --json "$work/baseline.json"
timeout 180 "${dc_cmd[@]}" down --volumes --remove-orphans -t 5 >"$work/down.log" 2>&1 ||
  { say "error: docker-compose down between the runs failed:"; tail -5 "$work/down.log"; exit 1; }
expect=netem,kernel
[[ -n $kernel_run ]] || expect=netem,app
# The same image (a rebuild would leave the first one behind, and could differ from it).
COHAPTIC_NETEM=auto up_and_healthy "auto (netem, else the kernel-path delayer)" --no-build
"$PY" docker/compose_check.py --token-file docker/secrets/token.txt --expect-emulation "$expect" \
  --baseline-json "$work/baseline.json" --json "$work/check.json"
