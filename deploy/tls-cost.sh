#!/usr/bin/env bash
# What TLS costs: the same exchange between two agents over plain TCP and over TLS (with the
# access control on), on loopback only, and the CPU time and bytes on the wire of each.
#   deploy/tls-cost.sh [--agent BIN] [--seconds S] [--runs N]
# Agents r0 and r1 run `swarm-agent run` on the maps of fixtures/cases/trio_freiburg (as
# agent/tests/zenoh_swarm.rs), multicast off; r1 connects to r0 through a small counting TCP
# relay (python3), so every byte between them is counted, in each direction, TLS records
# included. After S (30) seconds from r1's start both get SIGTERM; CPU is utime + stime from
# /proc/PID/stat just before. Each mode runs N (1) times, alternating, and prints one line a run.
# Certificates come from deploy/tls-certs.sh in a temporary folder. Needs python3 and openssl.
set -euo pipefail
cd "$(dirname "$0")/.."

agent="${SWARM_AGENT:-${CARGO_TARGET_DIR:-target}/debug/swarm-agent}"
seconds=30
runs=1
while [ $# -gt 0 ]; do
  case "$1" in
    --agent) agent="${2:?}"; shift 2 ;;
    --seconds) seconds="${2:?}"; shift 2 ;;
    --runs) runs="${2:?}"; shift 2 ;;
    -h | --help) sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "tls-cost.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
[ -x "$agent" ] || { echo "tls-cost.sh: no agent binary $agent (--agent PATH)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "tls-cost.sh: needs python3" >&2; exit 1; }

work="$(mktemp -d)"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  [ -n "${KEEP:-}" ] || rm -rf "$work"; [ -z "${KEEP:-}" ] || echo "kept $work" >&2
}
trap cleanup EXIT

deploy/tls-certs.sh "$work/tls" ca >/dev/null
for r in r0 r1; do deploy/tls-certs.sh "$work/tls" cert "$r" >/dev/null; done

# A free loopback port (closed again at once; the agent binds it a moment later).
free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# The relay: listens on $1, forwards to $2, and on SIGTERM writes "up down" (bytes from the
# connecting side, bytes back) to $3.
cat >"$work/relay.py" <<'EOF'
import asyncio, signal, sys

listen, target, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
counts = [0, 0]

async def pipe(reader, writer, i):
    try:
        while data := await reader.read(65536):
            counts[i] += len(data)
            writer.write(data)
            await writer.drain()
    except (ConnectionError, asyncio.CancelledError):
        pass
    finally:
        writer.close()

async def handle(reader, writer):
    try:
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", target)
    except OSError:
        # r0 gone (shutting down) while r1 redials: nothing to forward.
        writer.close()
        return
    await asyncio.gather(pipe(reader, up_writer, 0), pipe(up_reader, writer, 1))

async def main():
    server = await asyncio.start_server(handle, "127.0.0.1", listen)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    await stop.wait()
    server.close()
    with open(out, "w") as f:
        f.write(f"{counts[0]} {counts[1]}\n")

asyncio.run(main())
EOF

# CPU seconds (utime + stime) of PID so far.
cpu_s() {
  awk -v hz="$(getconf CLK_TCK)" '{ printf "%.2f", ($14 + $15) / hz }' "/proc/$1/stat"
}

map_of() { echo "fixtures/cases/trio_freiburg/map_$((2 - $1)).yaml"; }

run_once() {
  local mode="$1" n="$2" p0 pr tls_args=() r0 r1 relay
  p0="$(free_port)"
  pr="$(free_port)"
  if [ "$mode" = tls ]; then
    tls_args=(--tls-robots "r0,r1")
  fi
  local out="$work/$mode-$n"
  mkdir -p "$out"
  python3 "$work/relay.py" "$pr" "$p0" "$out/bytes" &
  relay=$!
  pids+=("$relay")
  start_agent() {
    local i="$1"
    shift
    local args=(run --robot-id "r$i" --swarm "cost$$" --map "$(map_of "$i")" --no-multicast
      --output "$out/r$i" --output-interval-ms 1000 "$@")
    if [ "$mode" = tls ]; then
      args+=(--tls-ca "$work/tls/r$i/ca.pem" --tls-cert "$work/tls/r$i/robot.pem"
        --tls-key "$work/tls/r$i/robot-key.pem" "${tls_args[@]}")
    fi
    RUST_LOG=${RUST_LOG:-warn} NO_COLOR=1 "$agent" "${args[@]}" 2>"$out/r$i.log" &
    pids+=("$!")
  }
  start_agent 0 --listen "$mode/127.0.0.1:$p0"
  r0=$!
  sleep 1
  start_agent 1 --listen "$mode/127.0.0.1:0" --connect "$mode/127.0.0.1:$pr"
  r1=$!
  sleep "$seconds"
  local cpu0 cpu1 merged
  cpu0="$(cpu_s "$r0")"
  cpu1="$(cpu_s "$r1")"
  merged="$(cat "$out/r0/status.json" "$out/r1/status.json" 2>/dev/null | grep -c '"merged": *true' || true)"
  kill -TERM "$r0" "$r1"
  wait "$r0" "$r1" || true
  kill -TERM "$relay"
  wait "$relay" || true
  read -r up down <"$out/bytes"
  printf '%-4s run %d: cpu r0 %5.2f s, r1 %5.2f s; bytes r1->r0 %9d, r0->r1 %9d; peers merged %d of 2\n' \
    "$mode" "$n" "$cpu0" "$cpu1" "$up" "$down" "$merged"
}

echo "tls-cost: $agent, ${seconds}s per run, two agents on trio_freiburg"
for n in $(seq 1 "$runs"); do
  run_once tcp "$n"
  run_once tls "$n"
done
