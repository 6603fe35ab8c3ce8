#!/usr/bin/env bash
# Installs what the build needs on Debian. Idempotent, and quick when everything is present.
set -euo pipefail

# opencv crate: OpenCV headers and libraries, found by pkg-config; clang for its binding
# generator. openssl: deploy/tls-certs.sh, which the TLS tests (agent/tests/zenoh_tls.rs) run.
packages=(libopencv-dev clang libclang-dev pkg-config openssl)
# The fault harness (tests/tests/faults_netns.rs): network namespaces, veths and tbf (iproute2),
# loss, duplication and partitions (nftables), the delay queue (iptables' NFQUEUE target).
packages+=(iproute2 nftables iptables)

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -ne 0 ] && sudo=sudo
  echo "setup: installing ${missing[*]}" >&2
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install Rust with rustup (https://rustup.rs) first" >&2
  exit 1
fi
for component in clippy rustfmt; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
    rustup component add "$component"
  fi
done
