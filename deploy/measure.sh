#!/usr/bin/env bash
# Measures the figures deploy/README.md states, on loopback only:
#   deploy/measure.sh [--agent X86_BIN] [--arm AARCH64_BIN] [--peers N] [--settle S]
# 1. stripped size of each binary;
# 2. resident memory of one agent with N (8) peers of 1000x1000 cells: N+1 real agents over
#    Zenoh on loopback, each with its own 1000x1000 map cut from fixtures/maps/belgioioso_corrected
#    (a 600x760-cell window, 110 rows further along per robot, turned by its own angle), as in
#    `cargo bench -p agent --bench runtime`. Once robot 0 has merged every peer (or after S
#    seconds), its VmRSS is sampled every 0.5 s for S more seconds: the largest VmRSS, its
#    VmHWM (peak) and its CPU use over those S seconds are printed. The environment passes
#    through to every agent (e.g. MALLOC_ARENA_MAX=2, as the systemd unit sets);
# 3. start to first publish: with a listening agent already up, the time from starting a second
#    agent to the listener's /status.json showing that agent's map (grid_revision set), polled
#    every 20 ms; natively, and with the second agent under qemu-aarch64 when --arm is given.
# Needs python3 (map cutting, standard library only), curl, jq; SYSROOT as deploy/cross-build.sh.
set -euo pipefail
cd "$(dirname "$0")/.."

agent="${CARGO_TARGET_DIR:-target}/release/swarm-agent"
arm=""
peers=8
settle=30
while [ $# -gt 0 ]; do
  case "$1" in
    --agent) agent="${2:?}"; shift 2 ;;
    --arm) arm="${2:?}"; shift 2 ;;
    --peers) peers="${2:?}"; shift 2 ;;
    --settle) settle="${2:?}"; shift 2 ;;
    -h | --help) sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "measure.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
SYSROOT="${SYSROOT:-/opt/sysroot-bookworm-arm64}"
[ -x "$agent" ] || { echo "measure.sh: no agent binary $agent (--agent PATH)" >&2; exit 1; }
for t in python3 curl jq; do
  command -v "$t" >/dev/null || { echo "measure.sh: needs $t" >&2; exit 1; }
done

work="$(mktemp -d)"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

echo "== 1. stripped size"
for b in "$agent" ${arm:+"$arm"}; do
  strip_tool="strip"
  file -b "$b" | grep -q aarch64 && strip_tool=aarch64-linux-gnu-strip
  "$strip_tool" -o "$work/stripped" "$b"
  echo "size: $b: $(stat -c %s "$b") bytes, stripped $(stat -c %s "$work/stripped") bytes" \
    "($(awk -v s="$(stat -c %s "$work/stripped")" 'BEGIN { printf "%.1f", s / 1e6 }') MB)"
done

echo "== 2. resident memory, one agent with $peers peers of 1000x1000 cells"
# The world as a plain PGM (trinary: 0 occupied, 254 free, 205 unknown), by the agent itself.
"$agent" map convert fixtures/maps/belgioioso_corrected.yaml --output "$work/world.yaml" >/dev/null 2>&1
python3 - "$work/world.pgm" "$work" "$((peers + 1))" <<'EOF'
import math, sys

def read_pgm(path):
    data = open(path, "rb").read()
    fields, pos = [], 0
    while len(fields) < 4:  # magic, width, height, maxval; '#' comments skipped
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    assert fields[0] == b"P5" and fields[3] == b"255", "not an 8-bit P5 PGM"
    w, h = int(fields[1]), int(fields[2])
    return w, h, data[pos + 1:pos + 1 + w * h]

src, out, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
w, h, px = read_pgm(src)
side, win_w, win_h = 1000, 600, 760
for k in range(n):
    # Image rows count from the top; the window's rows from the map's bottom, as in the bench.
    col0, row0 = 30, h - (60 + 110 * k) - win_h
    theta = 0.0 if k == 0 else 0.4 * k - 1.7
    c, s = math.cos(theta), math.sin(theta)
    img = bytearray([205]) * (side * side)
    half = side / 2
    for r in range(side):
        for q in range(side):
            # Cell centre in the new map (centred), turned back into the window.
            x, y = q + 0.5 - half, half - (r + 0.5)
            u, v = c * x + s * y, -s * x + c * y
            wc, wr = int(math.floor(u + win_w / 2)), int(math.floor(win_h / 2 - v))
            if 0 <= wc < win_w and 0 <= wr < win_h:
                img[r * side + q] = px[(row0 + wr) * w + col0 + wc]
    with open(f"{out}/robot{k}.pgm", "wb") as f:
        f.write(b"P5\n%d %d\n255\n" % (side, side) + bytes(img))
    with open(f"{out}/robot{k}.yaml", "w") as f:
        f.write(f"image: robot{k}.pgm\nresolution: 0.05\norigin: [-25.0, -25.0, 0.0]\n"
                "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n")
EOF
port=$((21000 + $$ % 20000))
swarm="measure$$"
common=(run --swarm "$swarm" --no-multicast --output-interval-ms 1000)
RUST_LOG=warn "$agent" "${common[@]}" --robot-id robot0 --map "$work/robot0.yaml" \
  --listen "tcp/127.0.0.1:$port" --output "$work/out0" --http "127.0.0.1:$((port + 100))" \
  2>"$work/robot0.log" &
pids+=($!)
measured=$!
sleep 1
for k in $(seq 1 "$peers"); do
  RUST_LOG=warn "$agent" "${common[@]}" --robot-id "robot$k" --map "$work/robot$k.yaml" \
    --listen "tcp/127.0.0.1:$((port + k))" --connect "tcp/127.0.0.1:$port" \
    2>"$work/robot$k.log" &
  pids+=($!)
done
status() { curl -sf "http://127.0.0.1:$((port + 100))/status.json" || echo '{}'; }
merged=0
start_s=$(date +%s)
while [ $(($(date +%s) - start_s)) -lt $((settle * 4)) ]; do
  merged="$(status | jq '[.peers[]? | select(.merged)] | length')"
  [ "$merged" -ge "$peers" ] && break
  sleep 1
done
seen="$(status | jq '[.peers[]? | select(.grid_revision != null)] | length')"
echo "rss: robot0 holds $seen peer maps, merged $merged of $peers after $(($(date +%s) - start_s)) s"
cpu_ticks() { awk '{ sub(/^.*\) /, ""); print $12 + $13 }' "/proc/$measured/stat"; }
cpu0="$(cpu_ticks)"
rss_max=0
for _ in $(seq 1 $((settle * 2))); do
  rss="$(awk '/^VmRSS/ { print $2 }' "/proc/$measured/status")"
  [ "$rss" -gt "$rss_max" ] && rss_max="$rss"
  sleep 0.5
done
hwm="$(awk '/^VmHWM/ { print $2 }' "/proc/$measured/status")"
cpu1="$(cpu_ticks)"
echo "rss: robot0 with $peers peers: largest VmRSS over ${settle} s $((rss_max / 1024)) MB, peak (VmHWM) $((hwm / 1024)) MB"
echo "cpu: robot0 used $(awk -v t=$((cpu1 - cpu0)) -v s="$settle" -v hz="$(getconf CLK_TCK)" 'BEGIN { printf "%.0f%%", 100 * t / hz / s }') of one core over those ${settle} s"
for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
wait 2>/dev/null || true
pids=()

echo "== 3. start to first publish"
# The listener (robot0 with its map) is up first; then the agent under test starts.
first_publish() { # label, command...
  local label="$1"
  shift
  local p=$((port + 200))
  RUST_LOG=warn "$agent" run --swarm "$swarm-fp" --no-multicast --robot-id listener \
    --listen "tcp/127.0.0.1:$p" --http "127.0.0.1:$((p + 1))" 2>"$work/listener.log" &
  local listener=$!
  pids+=("$listener")
  for _ in $(seq 1 100); do
    curl -sf "http://127.0.0.1:$((p + 1))/status.json" >/dev/null && break
    sleep 0.1
  done
  local t0 t1 rev
  t0=$(date +%s%3N)
  RUST_LOG=warn "$@" run --swarm "$swarm-fp" --no-multicast --robot-id newcomer \
    --map "$work/robot1.yaml" --connect "tcp/127.0.0.1:$p" 2>"$work/newcomer.log" &
  local newcomer=$!
  pids+=("$newcomer")
  rev=null
  while [ $(($(date +%s%3N) - t0)) -lt 60000 ]; do
    rev="$(curl -sf "http://127.0.0.1:$((p + 1))/status.json" |
      jq -r '[.peers[]? | select(.id == "newcomer") | .grid_revision][0] // "null"')"
    [ "$rev" != null ] && break
    sleep 0.02
  done
  t1=$(date +%s%3N)
  if [ "$rev" = null ]; then
    echo "first publish: $label: not seen within 60 s"
  else
    echo "first publish: $label: $((t1 - t0)) ms from start to its 1000x1000 map at a peer"
  fi
  kill -TERM "$newcomer" "$listener" 2>/dev/null || true
  wait "$newcomer" "$listener" 2>/dev/null || true
  pids=()
}
for i in 1 2 3; do first_publish "native x86_64 (run $i)" "$agent"; done
if [ -n "$arm" ]; then
  for i in 1 2 3; do first_publish "aarch64 under qemu-aarch64 (run $i)" qemu-aarch64-static -L "$SYSROOT" "$arm"; done
fi
