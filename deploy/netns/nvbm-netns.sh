#!/usr/bin/env bash
# Three "hosts" on one machine: network namespaces uav, rover and ground joined by veth links,
# with addresses that exist only inside them (needs root and iproute2; nftables for `loss`).
#
#   uav  10.77.1.2 ── veth ── 10.77.1.1  rover  10.77.2.1 ── veth ── 10.77.2.2  ground
#
# The rover's router listens on tcp/0.0.0.0:7447 inside its namespace; the UAV and the ground
# station connect to it over their own link. Each namespace has its own loopback (the UAV's
# same-host bus for raw events lives there and nowhere else).
#
# Usage (NVBM_NS_PREFIX, default "nvbm-", names the namespaces: ${P}uav ${P}rover ${P}ground):
#   nvbm-netns.sh up                      create the namespaces and links
#   nvbm-netns.sh down                    delete them (idempotent)
#   nvbm-netns.sh exec ROLE CMD...        run CMD inside uav|rover|ground
#   nvbm-netns.sh link-down | link-up     cut / restore the uav-rover link (on both ends)
#   nvbm-netns.sh loss PCT | loss-clear   drop PCT % of packets on the uav-rover link (nft numgen)
#   nvbm-netns.sh where                   the Zenoh configs' folder and the Python the nodes run with
#   nvbm-netns.sh pki DIR                 a throwaway PKI for the namespaces in DIR (nvbm pki: the rover's
#                                         certificate names its link addresses and 127.0.0.1; rover-smoother,
#                                         uav, ground)
#   nvbm-netns.sh demo RECORDING OUT [RATE]
#                                         up, run backend + smoother (rover), station (ground), frontend
#                                         and play (uav), wait for the player, stop all, down
#                                         (SCHED_RR priorities: NVBM_REALTIME, default 10, and
#                                         NVBM_SMOOTHER_REALTIME, default 5; 0: normal class;
#                                         NVBM_PKI=DIR: secure links, every node with --pki DIR)
set -euo pipefail

P="${NVBM_NS_PREFIX:-nvbm-}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# the Zenoh configs beside this script's folder: deploy/ of a checkout, nvbm/deploy of an install
# (`nvbm deploy-dir` prints it; run the script as `bash "$(nvbm deploy-dir)/netns/nvbm-netns.sh" ...`)
DEPLOY="$(cd "$HERE/.." && pwd)"
# the Python whose nvbm is this one: NVBM_PYTHON, else the first of a checkout's .venv, the venv this
# folder is installed in (site-packages/nvbm/deploy), the interpreter of `nvbm` on PATH (its #! line)
# and python3 that imports this very nvbm.deploy
find_python() {
  if [[ -n "${NVBM_PYTHON:-}" ]]; then echo "$NVBM_PYTHON"; return; fi
  local cands=("$DEPLOY/../.venv/bin/python" "$DEPLOY/../../../../../bin/python") nvbm py
  nvbm="$(command -v nvbm || true)"
  if [[ -n "$nvbm" ]] && [[ "$(head -c 2 "$nvbm")" == '#!' ]]; then
    cands+=("$(head -n 1 "$nvbm" | sed 's/^#![[:space:]]*//; s/[[:space:]].*$//')")
  fi
  cands+=("$(command -v python3 || true)")
  for py in "${cands[@]}"; do
    [[ -n "$py" && -x "$py" ]] || continue
    if "$py" -c 'import pathlib, sys, nvbm.deploy as d
sys.exit(pathlib.Path(d.__file__).resolve().parent != pathlib.Path(sys.argv[1]).resolve())' "$DEPLOY" 2>/dev/null; then
      echo "$py"; return
    fi
  done
  echo python3  # none imports it: the nodes will say "No module named nvbm"
}
PY="$(find_python)"
UAV_IP=10.77.1.2
ROVER_UAV_IP=10.77.1.1
ROVER_GROUND_IP=10.77.2.1
GROUND_IP=10.77.2.2
PORT=7447

ns() { echo "${P}$1"; }

up() {
  down >/dev/null 2>&1 || true
  for r in uav rover ground; do
    ip netns add "$(ns $r)"
    ip -n "$(ns $r)" link set lo up
  done
  ip link add "${P}u0" type veth peer name "${P}r0"
  ip link set "${P}u0" netns "$(ns uav)"
  ip link set "${P}r0" netns "$(ns rover)"
  ip link add "${P}r1" type veth peer name "${P}g0"
  ip link set "${P}r1" netns "$(ns rover)"
  ip link set "${P}g0" netns "$(ns ground)"
  ip -n "$(ns uav)" addr add "$UAV_IP/24" dev "${P}u0"
  ip -n "$(ns rover)" addr add "$ROVER_UAV_IP/24" dev "${P}r0"
  ip -n "$(ns rover)" addr add "$ROVER_GROUND_IP/24" dev "${P}r1"
  ip -n "$(ns ground)" addr add "$GROUND_IP/24" dev "${P}g0"
  ip -n "$(ns uav)" link set "${P}u0" up
  ip -n "$(ns rover)" link set "${P}r0" up
  ip -n "$(ns rover)" link set "${P}r1" up
  ip -n "$(ns ground)" link set "${P}g0" up
}

down() {
  for r in uav rover ground; do
    ip netns del "$(ns $r)" 2>/dev/null || true   # deleting a namespace removes its veth ends
  done
}

in_ns() { local r="$1"; shift; ip netns exec "$(ns "$r")" "$@"; }

link() {  # link-down / link-up: both ends of the uav-rover veth
  ip -n "$(ns uav)" link set "${P}u0" "$1"
  ip -n "$(ns rover)" link set "${P}r0" "$1"
}

loss() {
  # each end drops PCT % of what it sends on the link, so each direction loses PCT % (dropping on input
  # as well would lose 1 - (1 - PCT/100)^2 each way: 36 % for 20)
  loss_clear
  for side in "uav ${P}u0" "rover ${P}r0"; do
    set -- $side
    in_ns "$1" nft -f - <<EOF
table inet nvbm_loss {
  chain out { type filter hook output priority 0; oifname "$2" numgen random mod 100 < $PCT drop; }
}
EOF
  done
}

loss_clear() {
  for r in uav rover; do in_ns "$r" nft delete table inet nvbm_loss 2>/dev/null || true; done
}

make_pki() {
  local dir="$1"
  "$PY" -m nvbm.cli pki init "$dir"
  "$PY" -m nvbm.cli pki issue "$dir" --role rover --name rover --host "$ROVER_UAV_IP" --host "$ROVER_GROUND_IP" \
    --host 127.0.0.1
  "$PY" -m nvbm.cli pki issue "$dir" --role rover --name rover-smoother
  "$PY" -m nvbm.cli pki issue "$dir" --role uav --name uav
  "$PY" -m nvbm.cli pki issue "$dir" --role ground --name ground
}

demo() {
  local rec="$1" out="$2" rate="${3:-1}"
  local rig="$rec/rig.toml" node=("$PY" -m nvbm.distributed) pids=()
  local sec=()
  if [[ -n "${NVBM_PKI:-}" ]]; then sec=(--pki "$NVBM_PKI"); fi
  local RT="${NVBM_REALTIME:-10}" RT_SMOOTHER="${NVBM_SMOOTHER_REALTIME:-5}"
  mkdir -p "$out/logs"
  up
  # `ip netns exec` execs the node, so $! is the node itself; SIGTERM (background jobs of a
  # script ignore SIGINT) makes each close its session and exit
  trap 'kill -TERM "${pids[@]}" 2>/dev/null || true; sleep 3; kill -KILL "${pids[@]}" 2>/dev/null || true; down' EXIT
  ip netns exec "$(ns rover)" "${node[@]}" backend --zenoh "$DEPLOY/rover.json5" --rig "$rig" --estimators tdkf \
    --realtime "$RT" "${sec[@]}" >"$out/logs/backend.log" 2>&1 &
  pids+=($!)
  sleep 3
  # the smoother in its own process (a GTSAM update holds the GIL), a client of the rover's hub,
  # real-time below the filter's path (as `nvbm up` runs it)
  ip netns exec "$(ns rover)" "${node[@]}" backend --zenoh "$DEPLOY/rover.json5" --mode client --listen "" \
    --connect "tcp/127.0.0.1:$PORT" --rig "$rig" --estimators smoother --name rover-smoother \
    --realtime "$RT_SMOOTHER" "${sec[@]}" >"$out/logs/smoother.log" 2>&1 &
  pids+=($!)
  ip netns exec "$(ns ground)" "${node[@]}" station --zenoh "$DEPLOY/ground.json5" \
    --connect "tcp/$ROVER_GROUND_IP:$PORT" --out "$out/station" --view none --realtime "$RT" "${sec[@]}" >"$out/logs/station.log" 2>&1 &
  pids+=($!)
  ip netns exec "$(ns uav)" "${node[@]}" frontend --zenoh "$DEPLOY/uav.json5" --connect "tcp/$ROVER_UAV_IP:$PORT" \
    --rig "$rig" --realtime "$RT" "${sec[@]}" >"$out/logs/frontend.log" 2>&1 &
  pids+=($!)
  ip netns exec "$(ns uav)" "${node[@]}" play "$rec" --rate "$rate" --zenoh "$DEPLOY/uav.json5" \
    --connect "tcp/$ROVER_UAV_IP:$PORT" --wait-for frontend,backend,station "${sec[@]}" >"$out/logs/play.log" 2>&1
  sleep 1
  for i in 3 0 1 2; do  # frontend, backend, smoother, then the station (it writes its report on the way out)
    kill -TERM "${pids[$i]}" 2>/dev/null || true
    wait "${pids[$i]}" || true
  done
  trap - EXIT
  down
  "$PY" -c 'import json,sys; r=json.load(open(sys.argv[1])); print(json.dumps({k: r.get(k) for k in ("estimates","latency_ms")}, indent=1))' \
    "$out/station/report.json"
}

cmd="${1:-}"; shift || true
case "$cmd" in
  up) up ;;
  down) down ;;
  exec) r="$1"; shift; in_ns "$r" "$@" ;;
  link-down) link down ;;
  link-up) link up ;;
  loss) PCT="$1"; loss ;;
  loss-clear) loss_clear ;;
  where) echo "deploy=$DEPLOY python=$PY" ;;
  pki) make_pki "$1" ;;
  addresses) echo "uav=$UAV_IP rover_uav=$ROVER_UAV_IP rover_ground=$ROVER_GROUND_IP ground=$GROUND_IP port=$PORT" ;;
  demo) demo "$@" ;;
  *) sed -n '2,22p' "$0"; exit 2 ;;
esac
