#!/usr/bin/env bash
# Three robots that speak ROS 2 (rmw_zenoh's format) and three agents that read them with
# --ros2, on loopback: robot rI publishes its map of fixtures/cases/trio_freiburg as a latched
# /rI/map and its TF on /rI/tf (cargo example ros2_robot, a stand-in for a SLAM node); agent
# rI reads them in namespace /rI and publishes /rI/swarm/merged_map, /rI/swarm/teammates and
# /rI/tf_static (map -> <peer>/map).
#
# With ROUTER=tcp/127.0.0.1:7447 (a running `ros2 run rmw_zenoh_cpp rmw_zenohd`) everything
# joins that router, so RViz on rmw_zenoh can show /r0/swarm/merged_map (durability Transient
# Local). Without it, agent r0 is the hub on tcp/127.0.0.1:7450. Ends after SECONDS_TO_RUN
# (default 60) with each agent's merged map and status in target/ros2-demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
# BINS=target/debug runs what `cargo test` already built instead.
if [ -z "${BINS:-}" ]; then
  cargo build --release --locked -p agent --bin swarm-agent --example ros2_robot
fi
bins="${BINS:-${CARGO_TARGET_DIR:-target}/release}"
out=target/ros2-demo
rm -rf "$out"
mkdir -p "$out"
hub="${ROUTER:-tcp/127.0.0.1:7450}"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

maps=(map_2 map_1 map_0)
poses=("1,0.5,0" "-1,1,1.57" "0,-1,3.1")
for i in 0 1 2; do
  listen=()
  connect=(--connect "$hub")
  if [ -z "${ROUTER:-}" ] && [ "$i" = 0 ]; then listen=(--listen "$hub"); connect=(); fi
  "$bins/swarm-agent" run --robot-id "r$i" --swarm ros2demo --no-multicast "${listen[@]}" "${connect[@]}" \
    --ros2 --ros2-namespace "r$i" --output "$out/r$i" --output-interval-ms 1000 \
    2> "$out/agent_r$i.log" &
  pids+=($!)
  sleep 1
  "$bins/examples/ros2_robot" --map "fixtures/cases/trio_freiburg/${maps[$i]}.yaml" \
    --namespace "r$i" --connect "$hub" --pose "${poses[$i]}" 2> "$out/robot_r$i.log" &
  pids+=($!)
done

deadline=$((SECONDS + ${SECONDS_TO_RUN:-60}))
while [ $SECONDS -lt $deadline ]; do
  sleep 2
  merged=0
  for i in 0 1 2; do
    if [ -f "$out/r$i/status.json" ] && python3 -c "
import json, sys
s = json.load(open('$out/r$i/status.json'))
sys.exit(0 if s['peers'] and all(p['merged'] for p in s['peers']) and s['pose'] else 1)"; then
      merged=$((merged + 1))
    fi
  done
  echo "ros2-demo: $merged of 3 agents have placed all their teammates"
  [ $merged = 3 ] && break
done
for i in 0 1 2; do
  grep -h "ROS 2 map received" "$out/agent_r$i.log" | head -1 || true
done
echo "ros2-demo: merged maps and status in $out/r*/ (logs in $out/*.log)"
