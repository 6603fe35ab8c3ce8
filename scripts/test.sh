#!/usr/bin/env bash
# Runs every check a change must pass: formatting, lints, crate invariants, all tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

cargo fmt --all --check
cargo clippy --workspace --all-targets --locked -- -D warnings
scripts/check-invariants.sh
cargo test --workspace --locked
# The deploy examples against the binary the tests just built.
scripts/check-deploy.sh
