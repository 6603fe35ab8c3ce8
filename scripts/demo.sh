#!/usr/bin/env bash
# The main job on built-in defaults: merge the bundled robot submaps (cut from a real building's
# map, in unknown relative poses) into one map, and report where each robot's map went.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

cargo build --release --locked -p agent --bin swarm-agent
out=target/demo
case=fixtures/cases/swarm_freiburg
mkdir -p "$out"
./target/release/swarm-agent merge \
  --output "$out/merged.pgm" --report "$out/report.json" \
  "$case"/map_0.yaml "$case"/map_1.yaml "$case"/map_2.yaml
./target/release/swarm-agent map info "$out/merged.yaml"
echo "demo: merged map in $out/merged.yaml + merged.pgm, report in $out/report.json"
echo "demo: map 2 of this case does not overlap the others; refusing to place it is the right answer"
