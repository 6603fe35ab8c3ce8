#!/usr/bin/env bash
# The main job on built-in defaults. For now: load a bundled real map, re-save it as map_saver
# would, and print what it holds.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

cargo build --release --locked -p agent --bin swarm-agent
out=target/demo
mkdir -p "$out"
./target/release/swarm-agent map convert fixtures/maps/freiburg_079_corrected.yaml --output "$out/freiburg_079.pgm"
echo "demo: wrote $out/freiburg_079.yaml and $out/freiburg_079.pgm"
