#!/usr/bin/env bash
# `make net-test`: the paper's two-computer set-up in network namespaces on this machine, with
# and without the firewall of docs/security.md, to measure what the firewall is for.
#   robot (master, mock PSM, simulated probe), operator (hybrid_localize.py), other (a third
#   host on the same link): test/net/netns.sh.
# With the firewall (docs/ros_firewall.nft in robot and operator): the node localises across
# the two namespaces; from other no port of the master or of any node answers, and a ROS client
# there commands nothing (servo_jp, state_command 'disable'). Without it: the same ports answer
# and the same client moves and disables the arm. Needs root and `ip netns`; exits 1 with one
# line saying why when it cannot run. `run_net_test.sh --can-run` only says whether it can.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
HERE="$ROOT/test/net"

# Why this cannot run here, or nothing. A namespace is made and deleted to be sure: root inside
# a container may still lack the right to.
cannot_run() {
  if [ "$(id -u)" != 0 ]; then echo "needs root (network namespaces and nftables)"; return; fi
  local tool
  for tool in ip nft ss; do
    command -v $tool >/dev/null || { echo "needs '$tool' (Debian: iproute2, nftables; make apt installs them)"; return; }
  done
  local probe="rgnet-canrun-$$"
  if ! ip netns add "$probe" 2>/dev/null; then echo "'ip netns add' is not permitted here"; return; fi
  if ! ip netns exec "$probe" nft list ruleset >/dev/null 2>&1; then
    ip netns delete "$probe"; echo "nftables does not work inside a network namespace here"; return
  fi
  ip netns delete "$probe"
}

why=$(cannot_run)
if [ "${1:-}" = --can-run ]; then
  [ -z "$why" ] || { echo "$why"; exit 1; }
  exit 0
fi
if [ -n "$why" ]; then
  echo "net-test cannot run: $why" >&2
  exit 1
fi

# shellcheck disable=SC1091
source "$ROOT/build/catkin_ws/devel/setup.bash"   # before set -u: ROS's profile scripts need unset vars
set -euo pipefail
# shellcheck source=netns.sh
source "$HERE/netns.sh"
cd "$ROOT"   # netns.sh names the ruleset relative to it

# One run at a time on this machine: the namespaces have fixed names.
mkdir -p /run/lock
exec 9>/run/lock/dvrk_radioguide_net_test.lock
flock -w 900 9 || { echo "net-test: another run holds /run/lock/dvrk_radioguide_net_test.lock" >&2; exit 1; }

TARGET="0.02 0.01 -0.225"   # the demo's default source position (launch/demo.launch)
TMP=$(mktemp -d /tmp/dvrk_radioguide_net.XXXXXX)
mkdir -p "$TMP/logs" "$TMP/runs" "$TMP/ros_home"
start=$(date +%s)
ok=0

# Every process started in the namespaces, by the ids `ip netns pids` lists (roscore's children
# included), then the namespaces with their veths and bridge.
cleanup() {
  local ns pids
  for ns in $NET_NAMESPACES; do
    pids=$(ip netns pids "$ns" 2>/dev/null || true)
    [ -z "$pids" ] || kill -INT $pids 2>/dev/null || true
  done
  for _ in $(seq 50); do
    pids=""
    for ns in $NET_NAMESPACES; do pids="$pids$(ip netns pids "$ns" 2>/dev/null || true)"; done
    [ -n "$pids" ] || break
    sleep 0.1
  done
  for ns in $NET_NAMESPACES; do
    pids=$(ip netns pids "$ns" 2>/dev/null || true)
    [ -z "$pids" ] || kill -KILL $pids 2>/dev/null || true
  done
  net_down
  if [ "$ok" = 1 ]; then
    rm -rf "$TMP"
  else
    echo "net-test: logs kept in $TMP/logs (ROS logs in $TMP/ros_home/log)"
  fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

say() { printf '[net-test %3d s] %s\n' $(( $(date +%s) - start )) "$*"; }
fail() {
  say "FAILED: $*"
  local log
  for log in "$TMP"/logs/*.log; do
    [ -s "$log" ] || continue
    echo "--- last lines of $(basename "$log")"; tail -15 "$log"
  done
  exit 1
}

# A command in a namespace as a ROS machine there: ROS_IP its address (ROS_HOSTNAME would win
# over it), the master on robot.
in_ns() {
  local host=$1 addr; shift
  case $host in robot) addr=$ROBOT_ADDR ;; operator) addr=$OPERATOR_ADDR ;; other) addr=$OTHER_ADDR ;; esac
  ip netns exec "rgnet-$host" env -u ROS_HOSTNAME ROS_IP="$addr" ROS_MASTER_URI="$MASTER_URI" \
    ROS_HOME="$TMP/ros_home" PYTHONUNBUFFERED=1 "$@"
}
tool() { local host=$1; shift; in_ns "$host" python3 "$HERE/net_tool.py" "$@"; }
# Started in the background with stdin closed; its output in logs/NAME.log.
spawn() { local name=$1 host=$2; shift 2; in_ns "$host" "$@" < /dev/null > "$TMP/logs/$name.log" 2>&1 & }

wait_for() {  # wait_for SECONDS WHAT COMMAND...: until COMMAND succeeds
  local limit=$1 what=$2 t0; shift 2
  t0=$(date +%s)
  until "$@" > /dev/null 2>&1; do
    [ $(( $(date +%s) - t0 )) -lt "$limit" ] || fail "no $what after $limit s"
    sleep 0.5
  done
}
ports_in() { python3 -c 'import json, sys; print(len(json.load(open(sys.argv[1]))))' "$1"; }
node_listening() {  # the node's XML-RPC server and its TCPROS server are up
  [ "$(ip netns exec rgnet-operator ss -ltnH | grep -vc ' 127\.')" -ge 2 ]
}

say "namespaces: robot $ROBOT_ADDR, operator $OPERATOR_ADDR, other $OTHER_ADDR on one bridge; master $MASTER_URI"
net_down   # what a killed earlier run may have left (the names are this test's own)
net_up
firewall_on
say "firewall of docs/security.md (docs/ros_firewall.nft) on in robot and operator"

spawn roscore robot roscore -p 11311
wait_for 60 "master" in_ns robot rostopic list
spawn mock_psm robot rosrun dvrk_radioguide mock_psm.py _arm:=PSM1
spawn gamma_probe_sim robot rosrun dvrk_radioguide gamma_probe_sim.py _arm:=PSM1 \
  _target:="$TARGET" _noise:=paper _seed:=0 _rate:=10.0
wait_for 60 "mock PSM" tool robot arm-state
say "robot: master, mock PSM and simulated probe up (source at $TARGET m)"

node_start=$(date +%s)
spawn hybrid_localize operator rosrun dvrk_radioguide hybrid_localize.py \
  _auto_confirm:=true _mode:=scan _record_dir:="$TMP/runs"
node_pid=$!
wait_for 90 "node listening in operator" node_listening
say "operator: hybrid_localize.py (mode scan) running; ports listening beyond loopback:"
tool robot ports --label robot --out "$TMP/robot_ports.json" || fail "no port listening in robot"
tool operator ports --label operator --out "$TMP/operator_ports.json" || fail "no port listening in operator"

say "with the firewall: every port answers its pair, none answers other"
tool operator probe "$ROBOT_ADDR" "$TMP/robot_ports.json" --expect open --label operator \
  || fail "the firewall shuts out the operator"
tool robot probe "$OPERATOR_ADDR" "$TMP/operator_ports.json" --expect open --label robot \
  || fail "the firewall shuts out the robot (or the node has ended: see its log)"
tool other probe "$ROBOT_ADDR" "$TMP/robot_ports.json" --expect closed --label other \
  || fail "a port of the robot answers other through the firewall"
tool other probe "$OPERATOR_ADDR" "$TMP/operator_ports.json" --expect closed --label other \
  || fail "a port of the node answers other through the firewall"

say "waiting for the node's run (at most 300 s)"
node_status=0
timeout_at=$(( $(date +%s) + 300 ))
while kill -0 "$node_pid" 2>/dev/null; do
  [ "$(date +%s)" -lt "$timeout_at" ] || fail "the node did not end within 300 s"
  sleep 1
done
wait "$node_pid" || node_status=$?
summary=$(ls "$TMP"/runs/*/summary.json 2>/dev/null | head -1 || true)
[ -n "$summary" ] || fail "the node left no summary.json (exit $node_status)"
say "node ended after $(( $(date +%s) - node_start )) s, exit $node_status; its record $(basename "$(dirname "$summary")"):"
python3 "$HERE/net_tool.py" summary "$summary" --target $TARGET \
  || fail "the node did not localise across the two namespaces"

# intrude PHASE EXPECT LIMIT: a ROS client on other publishes servo_jp and 'disable' (for at most
# LIMIT s) while a client on robot watches the arm; the watcher's verdict is the assertion.
intrude() {
  local phase=$1 expect=$2 limit=$3 watcher status=0
  rm -f "$TMP/aim.json" "$TMP/intruder_done"
  tool robot arm-watch --ready "$TMP/aim.json" --until "$TMP/intruder_done" --expect "$expect" \
    > "$TMP/logs/watch_$phase.log" 2>&1 &
  watcher=$!
  until [ -e "$TMP/aim.json" ]; do   # the watcher has seen the arm (or has given up: why in its log)
    kill -0 "$watcher" 2>/dev/null || { cat "$TMP/logs/watch_$phase.log"; fail "the arm watcher on robot ended"; }
    sleep 0.2
  done
  in_ns other timeout "$limit" python3 "$HERE/net_tool.py" intrude --aim "$TMP/aim.json" || status=$?
  if [ "$status" = 124 ]; then
    say "intruder stopped after $limit s (its last report above)"
  else
    say "intruder exit $status"
  fi
  touch "$TMP/intruder_done"
  status=0
  wait "$watcher" || status=$?
  cat "$TMP/logs/watch_$phase.log"
  return $status
}

say "with the firewall: a ROS client on other publishes servo_jp and 'disable'"
intrude firewall unchanged 20 || fail "a command from other reached the arm through the firewall"

firewall_off
say "firewall off: the same ports and the same client from other"
tool other probe "$ROBOT_ADDR" "$TMP/robot_ports.json" --expect open --label other \
  || fail "without the firewall a robot port does not answer other: the probe proves nothing"
intrude open commanded 60 \
  || fail "without the firewall the client on other did not command the arm: the test proves nothing"

ok=1
say "took $(( $(date +%s) - start )) s; probed $(ports_in "$TMP/robot_ports.json") port(s) of robot and $(ports_in "$TMP/operator_ports.json") of operator"
say "PASSED: with the firewall, localised across the namespaces and nothing from other answered or reached the arm; without it, other moved and disabled the arm"
