#!/usr/bin/env bash
# cohaptic-netem: the container entrypoint of a compose site (docs/docker.md).
#
# Before it execs the site command, it delays this site's packets to each peer by half
# that link's round trip with `tc netem` in the kernel, so the other end adds the other
# half and the pair sees the whole round trip. The peers come from the command's own
# `--site ID` and `--peer ID=ws://HOST:PORT` arguments, so the compose file names each
# peer once. Each peer's interface is found by asking the kernel how it routes to the
# peer's address (`ip route get`), never by its name: docker does not keep eth0/eth1 in
# network order. Where netem cannot be had (COHAPTIC_NETEM=auto on a kernel without it)
# the same delays are given to the kernel-path delayer (`cohaptic netpath delay`: iptables
# queues each peer's packets to it, NFQUEUE, and it holds them), and where that cannot
# run either, the site is told to emulate the links itself (--emulate-links --link-rtt ...).
#
# Only packets *to the peer* are delayed (a prio qdisc, one band per peer, a u32 filter
# on the destination address): the host's browser and API calls, which docker may route
# through the same interface, stay undelayed.
#
# Environment (documented defaults):
#   COHAPTIC_LINK_<A>_<B>_RTT_S  round trip of link A-B (A < B), seconds; required per peer
#   COHAPTIC_NETEM_JITTER_S      jitter (normal, std dev) of each one-way delay, s     [0]
#   COHAPTIC_NETEM_LOSS          loss probability of each direction, 0..1              [0]
#   COHAPTIC_NETEM_RATE_BIT_S    rate limit of each direction, bit/s; 0 = none         [0]
#   COHAPTIC_NETEM               who delays the links                               [auto]
#                                  netem: the kernel, or fail saying why
#                                  kernel: the kernel-path delayer, or fail saying why
#                                  auto:  netem where it works, else the kernel-path
#                                         delayer, else the site itself
#                                  app:   the site itself (--emulate-links --link-rtt ...)
#                                  off:   nobody (sites on real, distinct networks)
#   COHAPTIC_RUN_AS              user the command runs as once shaping is done; empty
#                                keeps the current user (changing qdiscs needs root
#                                with CAP_NET_ADMIN, the command does not; it keeps
#                                only CAP_SYS_NICE, where the container has it)     [empty]
set -euo pipefail

me="cohaptic-netem"
say() { echo "$me: $*" >&2; }
die() { echo "$me: error: $*" >&2; exit 1; }

# A non-negative decimal number of seconds, bit/s or probability; the error names it.
number() {  # NAME VALUE
  [[ $2 =~ ^[0-9]+([.][0-9]*)?([eE][-+]?[0-9]+)?$ || $2 =~ ^[.][0-9]+$ ]] ||
    die "$1 must be a number >= 0, got '$2'"
}
# Whether this shell has capability number $1 in its effective set (/proc/PID/status).
CAP_SYS_NICE=23
has_cap() {
  local eff
  eff=$(awk '$1 == "CapEff:" { print $2 }' "/proc/$$/status" 2>/dev/null) || return 1
  [[ -n $eff ]] && (( (16#$eff >> $1) & 1 ))
}
# awk does the arithmetic (bash has only integers); %g keeps tc's numbers short (88, 0.34).
calc() { awk -v x="$1" "BEGIN { printf \"${3:-%g}\", ($2) }"; }  # X EXPR [FORMAT]
# A peer's IPv4 address: the host as given, or resolved; the error names the peer.
peer_addr() {  # PEER HOST
  local addr
  if [[ $2 =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ ]]; then
    echo "$2"
    return
  fi
  addr=$(getent ahostsv4 "$2" | awk 'NR == 1 { print $1 }') || true
  [[ -n $addr ]] || die "peer $1: cannot resolve '$2' to an IPv4 address"
  echo "$addr"
}

# ---------------------------------------------------------------- the command's arguments
site="" token_file="" peers=()
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
  a=${args[i]} next=${args[i + 1]:-}
  case $a in
    --site) site=$next ;;
    --site=*) site=${a#*=} ;;
    --peer) peers+=("$next") ;;
    --peer=*) peers+=("${a#*=}") ;;
    --token-file) token_file=$next ;;
    --token-file=*) token_file=${a#*=} ;;
  esac
done
[[ $# -gt 0 ]] || die "no command given (expected e.g. cohaptic site --site 1 --peer 2=ws://HOST:PORT ...)"

# The session token comes from a compose secret; a missing one is the usual first-run slip
# (docker may even mount a missing file as an empty directory).
if [[ -n $token_file && ( ! -f $token_file || ! -s $token_file ) ]]; then
  die "token file $token_file is missing or empty; create it on the host with:
  mkdir -p docker/secrets && (umask 022; python3 -c 'import secrets; print(secrets.token_urlsafe(32))' > docker/secrets/token.txt)"
fi

# ---------------------------------------------------------------- shaping
mode=${COHAPTIC_NETEM:-auto}
case $mode in
  auto | netem | kernel | app | off) ;;
  *) die "COHAPTIC_NETEM must be auto, netem, kernel, app or off, got '$mode'" ;;
esac
# Only a `cohaptic site` command can be told who shapes its links (--netem-links,
# --emulate-links --link-rtt ...); any other command runs as given.
is_site=0
[[ ${2:-} == site ]] && is_site=1

no_netem=""  # why netem cannot shape the links here (auto mode); empty: it can
no_kernel=""  # why the kernel-path delayer cannot (auto mode); empty: it can or was not tried

# Runs tc; turns the kernel's terse refusals into what to do about them. In auto mode a
# refusal meaning "no netem here" is kept in no_netem and the call returns 1.
tc_do() {
  local out why
  out=$(tc "$@" 2>&1) && return 0
  case $out in
    *"Operation not permitted"*)
      why="not permitted to change qdiscs (tc $*): the container needs CAP_NET_ADMIN (compose: cap_add: [NET_ADMIN]) and this entrypoint must run as root" ;;
    *"kind is unknown"* | *"kind does not exist"* | *"Unknown filter"*)
      why="the kernel lacks netem, prio or u32 (tc $*: $out); on a Linux host: sudo modprobe -a sch_netem sch_prio cls_u32" ;;
    *) die "tc $* failed: $out" ;;
  esac
  [[ $mode == auto ]] || die "$why"
  no_netem=$why
  return 1
}

if [[ $mode == off ]]; then
  say "COHAPTIC_NETEM=off: no link emulation; the network's own delay applies"
elif [[ ${#peers[@]} -eq 0 ]]; then
  say "no --peer in the command: no links to shape"
else
  [[ $site =~ ^[0-9]+$ ]] || die "the command needs --site ID (a number) to name its links, got '$site'"
  jitter_s=${COHAPTIC_NETEM_JITTER_S:-0}
  loss=${COHAPTIC_NETEM_LOSS:-0}
  rate_bit_s=${COHAPTIC_NETEM_RATE_BIT_S:-0}
  number COHAPTIC_NETEM_JITTER_S "$jitter_s"
  number COHAPTIC_NETEM_LOSS "$loss"
  number COHAPTIC_NETEM_RATE_BIT_S "$rate_bit_s"
  [[ $(calc "$loss" 'x <= 1') == 1 ]] || die "COHAPTIC_NETEM_LOSS is a probability (0..1), got '$loss'"

  # Pass 1: each peer's id, host and round trip (netem and the application alike).
  id_of=() host_of=() rtt_of=()
  for spec in "${peers[@]}"; do
    peer=${spec%%=*} url=${spec#*=}
    [[ $spec == *=* && $peer =~ ^[0-9]+$ ]] || die "--peer must be ID=ws://HOST:PORT, got '$spec'"
    [[ $peer != "$site" ]] || die "site $site lists itself as a peer"
    host=${url#*://} host=${host%%/*}
    [[ $host != \[* ]] || die "peer $peer: IPv6 addresses are not supported here ($url)"
    lo=$((site < peer ? site : peer)) hi=$((site < peer ? peer : site))
    var=COHAPTIC_LINK_${lo}_${hi}_RTT_S
    rtt_s=${!var:-}
    [[ -n $rtt_s ]] || die "$var is not set: the round trip of link $lo-$hi in seconds (e.g. 0.176)"
    number "$var" "$rtt_s"
    id_of+=("$peer") host_of+=("${host%:*}") rtt_of+=("$rtt_s")
  done

  [[ $mode == kernel ]] && no_netem="COHAPTIC_NETEM=kernel"
  if [[ $mode == auto || $mode == netem ]]; then
    for tool in tc ip; do
      command -v $tool >/dev/null && continue
      why="$tool not found on PATH: the image needs iproute2"
      [[ $mode == auto ]] || die "$why (or set COHAPTIC_NETEM=app or off to run without kernel link emulation)"
      no_netem=$why
    done
  fi

  if [[ ( $mode == auto || $mode == netem ) && -z $no_netem ]]; then
    # Impairments shared by every link, appended to each link's delay.
    extra=()
    [[ $(calc "$jitter_s" 'x > 0') == 1 ]] && extra+=("$(calc "$jitter_s" 'x * 1000')ms" distribution normal)
    [[ $(calc "$loss" 'x > 0') == 1 ]] && extra+=(loss "$(calc "$loss" 'x * 100')%")
    [[ $(calc "$rate_bit_s" 'x > 0') == 1 ]] && extra+=(rate "$(calc "$rate_bit_s" 'x' '%.0f')bit")

    # Pass 2: each peer's address, interface and one-way delay.
    dev_of=() addr_of=() delay_of=() label_of=()
    for ((k = 0; k < ${#id_of[@]}; k++)); do
      peer=${id_of[k]} host=${host_of[k]} rtt_s=${rtt_of[k]}
      addr=$(peer_addr "$peer" "$host")
      route=$(ip -o route get "$addr" 2>&1) || die "peer $peer: no route to $addr: $route"
      [[ $route != local* ]] || die "peer $peer: $addr is this container's own address"
      dev=$(awk '{ for (i = 1; i < NF; i++) if ($i == "dev") { print $(i + 1); exit } }' <<<"$route")
      [[ -n $dev ]] || die "peer $peer: cannot find the interface in 'ip route get $addr': $route"
      dev_of+=("$dev") addr_of+=("$addr") delay_of+=("$(calc "$rtt_s" 'x * 500')ms")
      label_of+=("site $site -> site $peer ($addr) on $dev: half of the $rtt_s s round trip")
    done

    # Pass 3: per interface, a prio qdisc whose bands 1-3 carry everything else as usual
    # (the default priomap uses only those) and one extra band per peer, holding netem.
    declare -A done_dev=()
    shaped=()  # what to log once every link is shaped
    for ((k = 0; k < ${#dev_of[@]}; k++)); do
      dev=${dev_of[k]}
      [[ -z ${done_dev[$dev]:-} ]] || continue
      done_dev[$dev]=1
      on_dev=()
      for ((m = 0; m < ${#dev_of[@]}; m++)); do [[ ${dev_of[m]} == "$dev" ]] && on_dev+=("$m"); done
      tc qdisc del dev "$dev" root >/dev/null 2>&1 || true  # a restart may find ours; none is fine
      tc_do qdisc add dev "$dev" root handle 1: prio bands $((3 + ${#on_dev[@]})) || break
      band=3
      for m in "${on_dev[@]}"; do
        band=$((band + 1))
        hex=$(printf '%x' "$band")  # tc reads class and handle numbers as hex
        tc_do qdisc add dev "$dev" parent "1:$hex" handle "${hex}0:" netem delay "${delay_of[m]}" "${extra[@]}" || break 2
        tc_do filter add dev "$dev" parent 1: protocol ip prio 1 u32 match ip dst "${addr_of[m]}/32" flowid "1:$hex" || break 2
        shaped+=("${label_of[m]}: netem delay ${delay_of[m]} ${extra[*]}")
      done
    done
    if [[ -n $no_netem ]]; then  # auto: take back what was set before the refusal
      for dev in "${!done_dev[@]}"; do tc qdisc del dev "$dev" root >/dev/null 2>&1 || true; done
    else
      for line in "${shaped[@]}"; do say "$line"; done
      [[ $is_site == 1 ]] && set -- "$@" --netem-links
    fi
  fi

  if [[ -n $no_netem && $mode != app ]]; then
    # The kernel-path delayer: one process holding each peer's packets (its own NFQUEUE,
    # numbered by the peer's id) half the round trip; loss dropped on arrival from each
    # peer (iptables statistic), so that the other end's delayer delays what survives.
    if ! command -v iptables >/dev/null; then
      no_kernel="iptables not found on PATH"
    elif ! command -v cohaptic >/dev/null; then
      no_kernel="cohaptic not found on PATH"
    else
      qargs=()
      for ((k = 0; k < ${#id_of[@]}; k++)); do
        qargs+=(--queue "${id_of[k]}" --delay-ms "$(calc "${rtt_of[k]}" 'x * 500')")
      done
      netpath_log=$(mktemp /tmp/cohaptic-netpath.XXXXXX)
      cohaptic netpath delay "${qargs[@]}" --jitter-ms "$(calc "$jitter_s" 'x * 1000')" \
        </dev/null >"$netpath_log" 2>&1 &
      netpath_pid=$!
      for _ in $(seq 1 300); do
        grep -q 'cohaptic netpath: ready' "$netpath_log" && break
        kill -0 "$netpath_pid" 2>/dev/null || break
        sleep 0.1
      done
      if ! grep -q 'cohaptic netpath: ready' "$netpath_log"; then
        no_kernel="the delayer did not start: $(tail -1 "$netpath_log" | cut -c1-300)"
        kill "$netpath_pid" 2>/dev/null || true
      else
        kernel_lines=()
        for ((k = 0; k < ${#id_of[@]}; k++)); do
          peer=${id_of[k]}
          addr=$(peer_addr "$peer" "${host_of[k]}")
          out=$(iptables -w -A OUTPUT -d "$addr/32" -j NFQUEUE --queue-num "$peer" 2>&1) ||
            { no_kernel="iptables refused the NFQUEUE rule: $out"; break; }
          if [[ $(calc "$loss" 'x > 0') == 1 ]]; then
            out=$(iptables -w -A INPUT -s "$addr/32" -m statistic --mode random \
                  --probability "$loss" -j DROP 2>&1) ||
              { no_kernel="iptables refused the loss rule: $out"; break; }
          fi
          kernel_lines+=("site $site -> site $peer ($addr): kernel-path delay $(calc "${rtt_of[k]}" 'x * 500') ms, half of the ${rtt_of[k]} s round trip")
        done
        if [[ -n $no_kernel ]]; then  # take back what was set before the refusal
          for ((k = 0; k < ${#id_of[@]}; k++)); do
            addr=$(peer_addr "${id_of[k]}" "${host_of[k]}")
            iptables -w -D OUTPUT -d "$addr/32" -j NFQUEUE --queue-num "${id_of[k]}" 2>/dev/null || true
            iptables -w -D INPUT -s "$addr/32" -m statistic --mode random --probability "$loss" -j DROP 2>/dev/null || true
          done
          kill "$netpath_pid" 2>/dev/null || true
        else
          for line in "${kernel_lines[@]}"; do say "$line"; done
          say "$(grep -m1 'cohaptic netpath: ready' "$netpath_log")"
          [[ $(calc "$jitter_s" 'x > 0') == 1 ]] && say "jitter $jitter_s s (normal, no reordering); loss $loss"
          [[ $(calc "$rate_bit_s" 'x > 0') == 1 ]] && say "COHAPTIC_NETEM_RATE_BIT_S is not emulated by the kernel-path delayer"
          [[ $is_site == 1 ]] && set -- "$@" --kernel-links
        fi
      fi
    fi
    [[ -z $no_kernel || $mode != kernel ]] || die "COHAPTIC_NETEM=kernel: $no_kernel"
    [[ -z $no_kernel ]] && no_netem=""   # shaped: no application fallback
    [[ -n $no_kernel ]] && no_netem="$no_netem; no kernel-path delayer ($no_kernel)"
  fi

  if [[ $mode == app || -n $no_netem ]]; then
    # The site delays its own outgoing packets instead (its --emulate-links), by the same
    # round trips, jitter and loss; the peer's site does the same on its side.
    [[ $is_site == 1 ]] || die "application-level link emulation needs a 'cohaptic site' command"
    links=() flags=(--emulate-links)
    for ((k = 0; k < ${#id_of[@]}; k++)); do
      links+=("${id_of[k]}=${rtt_of[k]}")
      flags+=(--link-rtt "${id_of[k]}=${rtt_of[k]}")
    done
    flags+=(--link-jitter-s "$jitter_s" --link-loss "$loss")
    norate=""
    [[ $(calc "$rate_bit_s" 'x > 0') == 1 ]] && norate="; COHAPTIC_NETEM_RATE_BIT_S is not emulated there"
    if [[ $mode == app ]]; then
      why="COHAPTIC_NETEM=app"
    else
      why="COHAPTIC_NETEM=auto: no netem here ($no_netem), so"
    fi
    say "$why the site emulates its links in the application: round trips ${links[*]} s, jitter $jitter_s s, loss $loss$norate"
    set -- "$@" "${flags[@]}"
  fi
fi

# ---------------------------------------------------------------- run the command
run_as=${COHAPTIC_RUN_AS:-}
if [[ -n $run_as && $(id -u) == 0 ]]; then
  id "$run_as" >/dev/null 2>&1 || die "COHAPTIC_RUN_AS: no user '$run_as' in the image"
  # Every capability goes, except CAP_SYS_NICE where the container has it (compose:
  # cap_add: [SYS_NICE]): kept as an ambient capability, so that the site can put its loop
  # at nice -10 and its main process at -5 (docs/site.md, the priority ladder).
  if has_cap "$CAP_SYS_NICE"; then
    caps=(--inh-caps=-all,+sys_nice --ambient-caps=+sys_nice --bounding-set=-all,+sys_nice)
  else
    caps=(--inh-caps=-all --bounding-set=-all)
  fi
  drop=(setpriv --reuid="$(id -u "$run_as")" --regid="$(id -g "$run_as")" --init-groups
        "${caps[@]}" --)
  if [[ -n $token_file ]] && ! "${drop[@]}" test -r "$token_file"; then
    die "token file $token_file is not readable by user $run_as; on the host: chmod 644 docker/secrets/token.txt"
  fi
  # The user's own home (caches, matplotlib's config), not root's: from /etc/passwd,
  # where an image keeps its users.
  HOME=$(awk -F: -v u="$run_as" '$1 == u { print $6 }' /etc/passwd)
  export HOME=${HOME:-/}
  exec "${drop[@]}" "$@"
fi
exec "$@"
