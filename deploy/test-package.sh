#!/usr/bin/env bash
# Installs a swarm-agent .deb for this machine's architecture (amd64 here: `cargo deb -p agent`)
# in a fresh Debian bookworm container and checks it under a running systemd:
#   deploy/test-package.sh target/debian/swarm-agent_<version>-1_amd64.deb
# 1. `apt install ./swarm-agent_*.deb` in a bookworm minbase tree (debootstrap, made once in
#    $ROOT.base) pulls the runtime libraries; user, folders, conffile, enabled unit are there.
# 2. The tree boots under systemd-nspawn (own network namespace: loopback only); the service,
#    given a fixture map, runs as swarm-agent and writes its outputs; `systemctl stop` ends it
#    with exit 0; a broken config makes it fail with the reason in the journal.
# 3. `apt purge` removes the agent's outputs and config.
# Needs root and deb.debian.org; takes a few minutes the first time. Not part of `make test`.
set -euo pipefail
cd "$(dirname "$0")/.."

deb="${1:?usage: deploy/test-package.sh PATH.deb}"
[ -f "$deb" ] || { echo "test-package: no $deb" >&2; exit 1; }
[ "$(id -u)" -eq 0 ] || { echo "test-package: run as root" >&2; exit 1; }
ROOT="${ROOT:-/var/tmp/swarm-agent-pkgtest}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
for p in debootstrap systemd-container; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" ||
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$p" >/dev/null
done

failed=0
ok() { echo "ok    $*"; }
fail() { echo "FAIL  $*" >&2; failed=1; }
check() { # description, command...
  local what="$1"
  shift
  if "$@" >/dev/null 2>&1; then ok "$what"; else fail "$what"; fi
}

if [ ! -e "$ROOT.base/.ready" ]; then
  rm -rf "$ROOT.base"
  debootstrap --variant=minbase --include=systemd,systemd-sysv,dbus,ca-certificates \
    bookworm "$ROOT.base" "$MIRROR" >/dev/null
  touch "$ROOT.base/.ready"
fi
rm -rf "$ROOT"
cp -a "$ROOT.base" "$ROOT"
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
cp "$deb" "$ROOT/tmp/"
name="$(basename "$deb")"
in_root() { chroot "$ROOT" "$@"; }

echo "== 1. apt install ./$name"
in_root apt-get update -qq
if in_root env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "/tmp/$name" >"$ROOT/tmp/apt.log" 2>&1; then
  ok "apt install ./$name ($(grep -c '^Setting up' "$ROOT/tmp/apt.log") packages set up)"
else
  tail -n 20 "$ROOT/tmp/apt.log" >&2
  fail "apt install ./$name"
fi
for lib in libopencv-core406 libopencv-imgproc406 libopencv-features2d406 libopencv-flann406; do
  check "pulled $lib" in_root dpkg-query -W "$lib"
done
check "user swarm-agent" in_root getent passwd swarm-agent
check "/usr/bin/swarm-agent runs (libraries found)" in_root /usr/bin/swarm-agent --version
# shellcheck disable=SC2016 # ${Conffiles} is dpkg-query's, not the shell's
check "/etc/swarm-agent/agent.toml is a conffile" grep -qx ' */etc/swarm-agent/agent.toml [0-9a-f]*' \
  <(in_root dpkg-query -W -f='${Conffiles}\n' swarm-agent)
check "the default config parses" in_root /usr/bin/swarm-agent config --config /etc/swarm-agent/agent.toml
check "enabled (multi-user.target.wants)" test -L "$ROOT/etc/systemd/system/multi-user.target.wants/swarm-agent.service"
check "/var/lib/swarm-agent/map is setgid, group-writable, owned by swarm-agent" \
  test "$(in_root stat -c '%a %U %G' /var/lib/swarm-agent/map)" = "2775 swarm-agent swarm-agent"

# A map where the default config looks, written as a map saver in group swarm-agent would.
cp fixtures/cases/pair_freiburg/map_0.yaml fixtures/cases/pair_freiburg/map_0.pgm "$ROOT/var/lib/swarm-agent/map/"
sed -i 's/map_0\.pgm/map.pgm/' "$ROOT/var/lib/swarm-agent/map/map_0.yaml"
mv "$ROOT/var/lib/swarm-agent/map/map_0.pgm" "$ROOT/var/lib/swarm-agent/map/map.pgm"
mv "$ROOT/var/lib/swarm-agent/map/map_0.yaml" "$ROOT/var/lib/swarm-agent/map/map.yaml"
in_root chgrp -R swarm-agent /var/lib/swarm-agent/map

echo "== 2. under systemd (systemd-nspawn --boot)"
systemd-nspawn -q -D "$ROOT" --register=no --keep-unit --private-network -b >"$ROOT.boot.log" 2>&1 &
nspawn=$!
stop_container() {
  kill -TERM "$nspawn" 2>/dev/null || true
  wait "$nspawn" 2>/dev/null || true
}
trap stop_container EXIT
init=""
for _ in $(seq 1 100); do
  init="$(pgrep -P "$nspawn" -x systemd || true)"
  [ -n "$init" ] && break
  sleep 0.1
done
[ -n "$init" ] || { cat "$ROOT.boot.log" >&2; echo "test-package: the container did not boot" >&2; exit 1; }
in_ct() { nsenter -t "$init" -m -u -i -n -p -- "$@"; }
for _ in $(seq 1 60); do
  state="$(in_ct systemctl is-system-running 2>/dev/null || true)"
  case "$state" in running | degraded) break ;; esac
  sleep 1
done
check "system up ($state)" test -n "$state"
check "swarm-agent.service active" in_ct systemctl is-active --quiet swarm-agent
main_pid="$(in_ct systemctl show -p MainPID --value swarm-agent)"
check "runs as user swarm-agent" test "$(in_ct stat -c %U "/proc/$main_pid")" = swarm-agent
for _ in $(seq 1 30); do
  [ -e "$ROOT/var/lib/swarm-agent/status.json" ] && [ -e "$ROOT/var/lib/swarm-agent/merged.pgm" ] && break
  sleep 1
done
check "wrote status.json and merged.pgm under /var/lib/swarm-agent" \
  test -e "$ROOT/var/lib/swarm-agent/status.json" -a -e "$ROOT/var/lib/swarm-agent/merged.pgm"
in_ct journalctl -u swarm-agent --no-pager -o cat >"$ROOT.journal.txt" 2>&1 || true
check "journal: the agent's log lines" grep -q "starting" "$ROOT.journal.txt"
in_ct systemctl stop swarm-agent
result="$(in_ct systemctl show -p Result --value swarm-agent)"
status="$(in_ct systemctl show -p ExecMainStatus --value swarm-agent)"
check "systemctl stop: SIGTERM, exit $status, result $result" test "$status/$result" = "0/success"
in_ct journalctl -u swarm-agent --no-pager -o cat >"$ROOT.journal.txt" 2>&1 || true
check "journal: shut down cleanly (bye)" grep -q "bye" "$ROOT.journal.txt"
sed -i '1i robot_id = "Not An Id"' "$ROOT/etc/swarm-agent/agent.toml"
in_ct systemctl start swarm-agent || true
sleep 2
check "a broken config: the unit fails" test "$(in_ct systemctl is-active swarm-agent || true)" != active
in_ct journalctl -u swarm-agent --no-pager -o cat >"$ROOT.journal.txt" 2>&1 || true
check "journal: the reason (error: ...)" grep -q "^error:" "$ROOT.journal.txt"
in_ct systemctl stop swarm-agent || true
stop_container
trap - EXIT

echo "== 3. apt purge"
if in_root env DEBIAN_FRONTEND=noninteractive apt-get purge -y swarm-agent >"$ROOT/tmp/purge.log" 2>&1; then
  ok "apt purge swarm-agent"
else
  tail -n 20 "$ROOT/tmp/purge.log" >&2
  fail "apt purge swarm-agent"
fi
check "outputs gone" test ! -e "$ROOT/var/lib/swarm-agent/status.json"
check "config gone" test ! -e "$ROOT/etc/swarm-agent/agent.toml"
check "the map saver's map/ kept" test -e "$ROOT/var/lib/swarm-agent/map/map.yaml"

if [ "$failed" -ne 0 ]; then
  echo "test-package: FAILED (journal in $ROOT.journal.txt, boot log in $ROOT.boot.log)" >&2
  exit 1
fi
echo "test-package: all passed ($deb)"
