#!/usr/bin/env bash
# Installs swarm-agent on a robot: the binary, a system user, the systemd unit and
# /etc/swarm-agent/agent.toml from one of deploy/config/ (an existing agent.toml is kept).
# Run as root on the robot, from a copy of this deploy/ folder:
#   sudo ./install.sh --binary ./swarm-agent --config lan      (lan|static-peers|router|tls)
#   ./install.sh --dry-run ...                                  only prints the commands
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
binary=""
example=lan
dry=0
usage() { sed -n '2,6p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --binary) binary="${2:?--binary needs a path}"; shift 2 ;;
    --config) example="${2:?--config needs a name}"; shift 2 ;;
    --dry-run) dry=1; shift ;;
    -h|--help) usage ;;
    *) echo "install.sh: unknown argument $1" >&2; usage 2 ;;
  esac
done

# Default binary: the cross build's, else a native release build, both in the repository.
if [ -z "$binary" ]; then
  for b in "$here/../target/aarch64-unknown-linux-gnu/release/swarm-agent" "$here/../target/release/swarm-agent"; do
    [ -x "$b" ] && binary="$b" && break
  done
fi
if [ -z "$binary" ] || [ ! -x "$binary" ]; then
  echo "install.sh: no executable binary; give --binary PATH" >&2
  exit 1
fi
config="$here/config/$example.toml"
[ -f "$config" ] || { echo "install.sh: no $config (choose lan, static-peers, router or tls)" >&2; exit 1; }
[ "$dry" = 1 ] || [ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root (or with --dry-run)" >&2; exit 1; }

run() { echo "+ $*"; [ "$dry" = 1 ] || "$@"; }

run install -m 0755 "$binary" /usr/local/bin/swarm-agent
# A system user with no login and no home of its own: the unit runs the agent as it.
if ! getent passwd swarm-agent >/dev/null; then
  run useradd --system --user-group --home-dir /var/lib/swarm-agent --no-create-home \
    --shell /usr/sbin/nologin swarm-agent
fi
run install -d -m 0755 /etc/swarm-agent
if [ -e /etc/swarm-agent/agent.toml ]; then
  echo "# keeping the existing /etc/swarm-agent/agent.toml"
else
  run install -m 0644 "$config" /etc/swarm-agent/agent.toml
fi
if [ "$example" = tls ]; then
  # Keys go here, readable by the agent's group only.
  run install -d -m 0750 -g swarm-agent /etc/swarm-agent/tls
fi
# State directory (systemd would create it too) and map/, where the SLAM map saver writes:
# setgid, group-writable, so a map saver user in group swarm-agent can write there.
run install -d -m 0755 -o swarm-agent -g swarm-agent /var/lib/swarm-agent
run install -d -m 2775 -o swarm-agent -g swarm-agent /var/lib/swarm-agent/map
# The unit is the Debian package's, which runs /usr/bin/swarm-agent.
echo "+ sed s|/usr/bin/swarm-agent|/usr/local/bin/swarm-agent| $here/systemd/swarm-agent.service >/etc/systemd/system/swarm-agent.service"
if [ "$dry" = 0 ]; then
  sed 's|/usr/bin/swarm-agent|/usr/local/bin/swarm-agent|' "$here/systemd/swarm-agent.service" \
    >/etc/systemd/system/swarm-agent.service
  chmod 0644 /etc/systemd/system/swarm-agent.service
fi
if [ -d /run/systemd/system ]; then
  run systemctl daemon-reload
else
  echo "# systemd is not running here: skipping systemctl daemon-reload"
fi
# The binary must find its libraries, and the config must load, before the service is enabled.
if [ "$dry" = 0 ] && ldd /usr/local/bin/swarm-agent 2>/dev/null | grep -q 'not found'; then
  echo "install.sh: missing shared libraries:" >&2
  ldd /usr/local/bin/swarm-agent | grep 'not found' >&2
  echo "on Raspberry Pi OS / Debian bookworm install them, then run install.sh again:" >&2
  echo "  apt-get install libopencv-core406 libopencv-imgproc406 libopencv-features2d406 libopencv-flann406" >&2
  exit 1
fi
check=(/usr/local/bin/swarm-agent config --config /etc/swarm-agent/agent.toml)
echo "+ ${check[*]} >/dev/null"
if [ "$example" = tls ] && [ ! -e /etc/swarm-agent/tls/robot.pem ]; then
  # tls.toml needs this robot's certificate and its robot_id, which come after the install.
  echo "# no /etc/swarm-agent/tls/robot.pem yet: install the certificates and set robot_id"
  echo "# (deploy/README.md, TLS), then check with: ${check[*]}"
elif [ "$dry" = 0 ]; then
  "${check[@]}" >/dev/null
fi

[ "$dry" = 1 ] && echo "(dry run: nothing was changed)"
cat <<EOF

Next:
  edit /etc/swarm-agent/agent.toml (robot_id, map.file; see deploy/README.md)
  usermod -aG swarm-agent <user running the SLAM map saver>   # so it can write /var/lib/swarm-agent/map
  systemctl enable --now swarm-agent
  journalctl -u swarm-agent -f
EOF
