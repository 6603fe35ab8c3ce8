#!/usr/bin/env bash
# Fails when a crate depends on what ARCHITECTURE.md says it must not.
set -euo pipefail
cd "$(dirname "$0")/.."

status=0
forbid() {
  local crate=$1; shift
  local deps
  deps=$(cargo tree --locked -p "$crate" -e normal --prefix none --format '{p}' | awk '{print $1}' | sort -u)
  for bad in "$@"; do
    if grep -qx "$bad" <<<"$deps"; then
      echo "invariant broken: crate '$crate' depends on '$bad' (see ARCHITECTURE.md)" >&2
      status=1
    fi
  done
}

# The merge engine is pure: no async runtime, no network.
forbid engine tokio zenoh
# The wire protocol knows nothing of runtimes, sessions or image processing.
forbid protocol tokio zenoh opencv
# ROS 2's formats are pure: no runtime, no session, no engine.
forbid ros2 tokio zenoh zenoh-ext engine

[ $status -eq 0 ] && echo "crate invariants hold"
exit $status
