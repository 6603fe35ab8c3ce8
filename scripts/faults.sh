#!/usr/bin/env bash
# The fault harness's long profile by hand (needs root): three real agents in network
# namespaces for 30 minutes: link faults while two robots map for 10 minutes, a late joiner, a
# 60 s partition, SIGKILLs at seeded moments, 30 % loss with 30 % duplication, then a soak;
# peak RSS sampled every 5 s. The short profile runs in `make test`.
#
#   scripts/faults.sh [--seed N] [--connect all|lower] [--profile short|long] [--output DIR]
#
# Writes DIR/report.md (the table for docs/reliability.md), DIR/report.json (every figure and
# memory sample) and DIR/run/ (each agent's stderr, map and outputs). Exits non-zero if any
# stage did not converge within its bound, an agent panicked or a final check failed.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The agent is the product being measured: build it optimised, as a robot runs it.
cargo build --release --locked -p agent -p tests --bin swarm-agent --bin swarm-faults
args=("$@")
case " ${args[*]-} " in
  *" --profile "*) ;;
  *) args+=(--profile long) ;;
esac
case " ${args[*]-} " in
  *" --output "* | *" --out "*) ;;
  *) args+=(--output "target/faults/$(date -u +%Y%m%dT%H%M%SZ)") ;;
esac
exec "${CARGO_TARGET_DIR:-target}/release/swarm-faults" run "${args[@]}"
