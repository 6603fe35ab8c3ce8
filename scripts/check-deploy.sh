#!/usr/bin/env bash
# Quick check of deploy/: every example config is accepted by the agent, the Zenoh JSON5
# files parse, install.sh --dry-run works for every example, the Debian package's unit passes
# `systemd-analyze verify` and its default config parses, tls-certs.sh makes certificates that
# verify, and the shell scripts parse (and pass shellcheck). Builds nothing: it uses
# ${SWARM_AGENT:-${CARGO_TARGET_DIR:-target}/debug/swarm-agent}. As root it installs what it
# lacks (systemd, openssl, shellcheck) with apt-get; otherwise it skips those checks, except
# with CI=true, where a skip is a failure.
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
skip() {
  if [ "${CI:-}" = true ]; then fail "$* (CI=true: a skip is a failure)"; else echo "skip  $*"; fi
}
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# The tools the checks below use, installed when missing if we may.
tools=(systemd-analyze:systemd openssl:openssl shellcheck:shellcheck)
missing=()
for t in "${tools[@]}"; do
  command -v "${t%%:*}" >/dev/null 2>&1 || missing+=("${t#*:}")
done
if [ ${#missing[@]} -gt 0 ] && [ "$(id -u)" -eq 0 ]; then
  echo "check-deploy: installing ${missing[*]}" >&2
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# `config` loads the file, applies the environment, validates every value and prints the
# resolved TOML; unknown keys and bad values exit non-zero with the reason on stderr.
# tls.toml names certificates in /etc/swarm-agent/tls/ and leaves robot_id to each robot: it is
# checked with fresh certificates from tls-certs.sh in their place, as tb3-0 of its roster.
for f in deploy/config/*.toml; do
  env=()
  if [ "$(basename "$f")" = tls.toml ]; then
    if ! command -v openssl >/dev/null 2>&1; then
      skip "$f: no openssl here to make its certificates"
      continue
    fi
    deploy/tls-certs.sh "$tmp/tls-toml" ca >/dev/null 2>&1
    deploy/tls-certs.sh "$tmp/tls-toml" cert tb3-0 >/dev/null 2>&1
    env=(SWARM_ROBOT_ID=tb3-0 SWARM_TLS_CA="$tmp/tls-toml/tb3-0/ca.pem"
      SWARM_TLS_CERT="$tmp/tls-toml/tb3-0/robot.pem" SWARM_TLS_KEY="$tmp/tls-toml/tb3-0/robot-key.pem")
  fi
  if err="$(env "${env[@]}" "$agent" config --config "$f" 2>&1 >/dev/null)"; then ok "$f"; else fail "$f: $err"; fi
done

# A Zenoh JSON5 file is read only when the session opens. Open one on loopback with its
# endpoints replaced and multicast off: once Zenoh has accepted the file, the run stops at
# "opening the session" (no certificates here); a bad file stops earlier, at
# "zenoh configuration: FILE: ...".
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

# What the Debian package installs (agent/Cargo.toml, [package.metadata.deb]): the default
# config's source and the unit's folder.
default_config="$(sed -n 's|^ *\["\.\./\(deploy/config/[a-z-]*\.toml\)", "etc/swarm-agent/agent.toml".*|\1|p' agent/Cargo.toml)"
unit_dir="$(sed -n 's|^systemd-units = .*unit-scripts = "\.\./\([^"]*\)".*|\1|p' agent/Cargo.toml)"
unit="$unit_dir/swarm-agent.service"
if [ -f "$default_config" ] && err="$("$agent" config --config "$default_config" 2>&1 >/dev/null)"; then
  ok "package: /etc/swarm-agent/agent.toml ($default_config) parses"
else
  fail "package: default config '${default_config:-none in agent/Cargo.toml}': ${err:-missing}"
fi
# Every key the default config leaves at its default is shown, commented, in the file.
if [ -f "$default_config" ] && grep -q '^# robot_id' "$default_config" && grep -q '^# addr' "$default_config"; then
  ok "package: the default config comments robot_id and the HTTP address"
else
  fail "package: the default config should show robot_id and [http] addr commented out"
fi

if command -v systemd-analyze >/dev/null 2>&1 && [ -f "$unit" ]; then
  # verify wants ExecStart's binary to exist: check a copy that runs the one under test.
  grep -q '^ExecStart=/usr/bin/swarm-agent run --config /etc/swarm-agent/agent.toml$' "$unit" ||
    fail "$unit: ExecStart should run the package's /usr/bin/swarm-agent with /etc/swarm-agent/agent.toml"
  sed "s|/usr/bin/swarm-agent|$(realpath "$agent")|" "$unit" >"$tmp/swarm-agent.service"
  # Unknown keys are only warnings (exit 0): any line about our unit counts as a failure.
  if out="$(systemd-analyze verify "$tmp/swarm-agent.service" 2>&1)" && ! grep -q "swarm-agent.service" <<<"$out"; then
    ok "$unit (systemd-analyze verify)"
  else
    fail "$unit: $out"
  fi
  # The hardening stays: exposure at most 4.0 of 10 ("OK"; 3.3 today).
  if out="$(systemd-analyze security --offline=true --threshold=40 "$tmp/swarm-agent.service" 2>&1)"; then
    ok "$unit (systemd-analyze security: $(grep -o 'Overall exposure level.*' <<<"$out" | sed 's/\x1b\[[0-9;]*m//g'))"
  else
    fail "$unit: systemd-analyze security above 4.0: $(tail -n1 <<<"$out")"
  fi
  for key in 'After=network-online.target' 'Wants=network-online.target' 'User=swarm-agent' \
    'StateDirectory=swarm-agent' 'Restart=on-failure' 'KillSignal=SIGTERM'; do
    grep -qx "$key" "$unit" || fail "$unit: no $key"
  done
else
  skip "${unit:-the unit}: no systemd-analyze here (or no unit named in agent/Cargo.toml)"
fi

if command -v openssl >/dev/null 2>&1; then
  # A CA and a robot certificate; tls-certs.sh itself verifies it for server and client use.
  if err="$(deploy/tls-certs.sh "$tmp/tls" ca 2>&1 && deploy/tls-certs.sh "$tmp/tls" cert robot-1 2>&1)" &&
    openssl verify -CAfile "$tmp/tls/robot-1/ca.pem" "$tmp/tls/robot-1/robot.pem" >/dev/null 2>&1 &&
    ! deploy/tls-certs.sh "$tmp/tls" ca >/dev/null 2>&1; then
    ok "deploy/tls-certs.sh (CA, robot certificate, refuses to replace the CA)"
  else
    fail "deploy/tls-certs.sh: $err"
  fi
else
  skip "deploy/tls-certs.sh: no openssl here"
fi

for s in deploy/debian/postinst deploy/debian/postrm; do
  # cargo-deb puts its systemd snippets wherever the token appears, comments included: once.
  if err="$(sh -n "$s" 2>&1)" && [ "$(grep -c '#DEBHELPER#' "$s")" = 1 ] && grep -q '^#DEBHELPER#$' "$s"; then
    ok "$s (sh -n, one #DEBHELPER# line)"
  else
    fail "$s: ${err:-the #DEBHELPER# token should be on one line of its own, once}"
  fi
done

scripts=(deploy/*.sh scripts/check-deploy.sh)
for s in "${scripts[@]}"; do
  if err="$(bash -n "$s" 2>&1)"; then ok "$s (bash -n)"; else fail "$s: $err"; fi
done
if command -v shellcheck >/dev/null 2>&1; then
  if err="$(shellcheck "${scripts[@]}" deploy/debian/postinst deploy/debian/postrm 2>&1)"; then
    ok "shellcheck ${scripts[*]} deploy/debian/*"
  else
    fail "shellcheck: $err"
  fi
else
  skip "shellcheck: not installed"
fi

if [ "$failed" -ne 0 ]; then
  echo "check-deploy: FAILED (see FAIL lines above)" >&2
  exit 1
fi
echo "check-deploy: all passed"
