#!/usr/bin/env bash
# The main job on built-in defaults, in three parts:
#  1. a simulated swarm (`swarm-sim demo`): four robots explore a generated office, each with
#     the same agent a robot runs; every agent ends with a merged map, measured against the
#     truth in report.json;
#  2. merge the bundled robot submaps (cut from a real building's map, in unknown relative
#     poses) into one map, and report where each robot's map went;
#  3. run a live swarm of three agents (`swarm-agent run`, one process per robot) on loopback
#     over Zenoh, each with one robot's map: they find each other, exchange maps and each
#     writes its own merged map and status.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

cargo build --release --locked -p agent --bin swarm-agent -p sim_harness --bin swarm-sim
bins="${CARGO_TARGET_DIR:-target}/release"
bin="$bins/swarm-agent"
out=target/demo
rm -rf "$out"
mkdir -p "$out"

echo "== 1. a simulated swarm: 4 robots explore a generated office"
"$bins/swarm-sim" demo --out "$out/sim"
echo "demo: report $out/sim/report.json; merged maps $out/sim/merged_r*.pgm/.png; world.png, coverage.png, transform_error.png"

echo "== 2. merging map files"
case=fixtures/cases/swarm_freiburg
"$bin" merge --output "$out/merged.pgm" --report "$out/report.json" \
  "$case"/map_0.yaml "$case"/map_1.yaml "$case"/map_2.yaml
"$bin" map info "$out/merged.yaml"
echo "demo: merged map in $out/merged.yaml + merged.pgm, report in $out/report.json"
echo "demo: map 2 of this case does not overlap the others; refusing to place it is the right answer"

echo "== 3. a live swarm of three agents on loopback"
trio=fixtures/cases/trio_freiburg
swarm="demo$$"
pids=()
cleanup() { for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
port=$((20000 + $$ % 20000))
for i in 0 1 2; do
  args=(run --robot-id "robot$i" --swarm "$swarm" --map "$trio/map_$i.yaml" --no-multicast
        --listen "tcp/127.0.0.1:$((port + i))" --output "$out/robot$i" --output-interval-ms 500)
  [ "$i" = 0 ] && args+=(--http 127.0.0.1:$((port + 10)))
  [ "$i" != 0 ] && args+=(--connect "tcp/127.0.0.1:$port")
  RUST_LOG=${RUST_LOG:-warn} "$bin" "${args[@]}" 2>"$out/robot$i.log" &
  pids+=($!)
  [ "$i" = 0 ] && sleep 1
done
echo "demo: robot0's live view: http://127.0.0.1:$((port + 10))/ (while the demo runs)"
merged_peers() { grep -o '"merged": true' "$out/robot$1/status.json" 2>/dev/null | wc -l; }
for _ in $(seq 1 120); do
  done_count=0
  for i in 0 1 2; do [ "$(merged_peers $i)" -ge 2 ] && done_count=$((done_count + 1)); done
  [ "$done_count" = 3 ] && break
  sleep 0.5
done
cleanup
wait "${pids[@]}" 2>/dev/null || true
trap - EXIT
for i in 0 1 2; do
  echo "robot$i: $(merged_peers $i) of 2 peers merged; merged map $out/robot$i/merged.yaml, status $out/robot$i/status.json"
done
[ "$done_count" = 3 ] || { echo "demo: not every agent merged both peers (logs in $out/robot*.log)" >&2; exit 1; }
echo "demo: every agent placed both peers in its own map frame, with no master"
