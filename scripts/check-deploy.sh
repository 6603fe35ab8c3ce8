#!/usr/bin/env bash
# Quick check of deploy/: every example config is accepted by the agent, the Zenoh JSON5 file
# parses, install.sh --dry-run works for every example, the systemd unit verifies (where
# systemd-analyze exists) and the shell scripts parse. No root; builds nothing: it uses
# ${SWARM_AGENT:-${CARGO_TARGET_DIR:-target}/debug/swarm-agent}.
set -euo pipefail
cd "$(dirname "$0")/.."

agent="${SWARM_AGENT:-${CARGO_TARGET_DIR:-target}/debug/swarm-agent}"
if [ ! -x "$agent" ]; then
  echo "check-deploy: no agent binary at $agent: build it first, or set SWARM_AGENT" >&2
  exit 1
fi
failed=0
ok() { echo "ok    $*"; }
fail() { echo "FAIL  $*" >&2; failed=1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# `config` loads the file, applies the environment, validates every value and prints the
# resolved TOML; unknown keys and bad values exit non-zero with the reason on stderr.
for f in deploy/config/*.toml; do
  if err="$("$agent" config --config "$f" 2>&1 >/dev/null)"; then ok "$f"; else fail "$f: $err"; fi
done

# A Zenoh JSON5 file is read only when the session opens. Open one on loopback with its
# endpoints replaced and multicast off: once Zenoh has accepted the file, the run stops at
# "opening the session" (no TLS transport built in, or no certificates here); a bad file
# stops earlier, at "zenoh configuration: FILE: ...".
for f in deploy/config/*.json5; do
  err="$(NO_COLOR=1 timeout 20 "$agent" run --zenoh-config "$f" --no-multicast \
    --robot-id check-deploy --swarm check-deploy \
    --listen tls/127.0.0.1:0 --connect tls/127.0.0.1:1 2>&1 || true)"
  if grep -q "opening the session" <<<"$err"; then ok "$f"; else fail "$f: $(tail -n1 <<<"$err")"; fi
done

for name in deploy/config/*.toml; do
  name="$(basename "$name" .toml)"
  if err="$(deploy/install.sh --dry-run --binary "$agent" --config "$name" 2>&1)"; then
    ok "install.sh --dry-run --config $name"
  else
    fail "install.sh --dry-run --config $name: $(tail -n1 <<<"$err")"
  fi
done

if command -v systemd-analyze >/dev/null 2>&1; then
  # verify wants ExecStart's binary to exist: check a copy that runs the one under test.
  sed "s|/usr/local/bin/swarm-agent|$(realpath "$agent")|" deploy/systemd/swarm-agent.service \
    >"$tmp/swarm-agent.service"
  # Unknown keys are only warnings (exit 0): any line about our unit counts as a failure.
  if out="$(systemd-analyze verify "$tmp/swarm-agent.service" 2>&1)" && ! grep -q "swarm-agent.service" <<<"$out"; then
    ok "deploy/systemd/swarm-agent.service (systemd-analyze verify)"
  else
    fail "deploy/systemd/swarm-agent.service: $out"
  fi
else
  echo "skip  deploy/systemd/swarm-agent.service: no systemd-analyze here"
fi

for s in deploy/*.sh scripts/check-deploy.sh; do
  if err="$(bash -n "$s" 2>&1)"; then ok "$s (bash -n)"; else fail "$s: $err"; fi
done

if [ "$failed" -ne 0 ]; then
  echo "check-deploy: FAILED (see FAIL lines above)" >&2
  exit 1
fi
echo "check-deploy: all passed"
