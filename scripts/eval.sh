#!/usr/bin/env bash
# Development evaluation of `swarm-agent merge` against the reference mergers.
#
# usage (from anywhere; paths are relative to the repo root):
#   scripts/eval.sh [--suite DIR] [--regen] [--generate-only] [METHOD...]
#     METHOD    any of: mexplore mexplore-ros2 seed project
#               (default: mexplore mexplore-ros2 seed project)
#     --suite   suite folder (default target/eval-suite, gitignored)
#     --regen   delete and regenerate the suite even if it is up to date
#     --generate-only   make sure the venv and the suite exist, run nothing
#     --scale K        K times as many cases per line of the spec (default 1)
#     --seed-offset N  add N to every seed of the spec: other cases of the same kinds
#                      (e.g. --suite target/eval-x3 --scale 3 --seed-offset 100)
#
# environment:
#   SHARED_EVAL  folder with make_cases.py, baselines.py, score.py, gridio.py
#                (default ../shared/eval, relative to the repo root)
#   SHARED_MAPS  folder with the source maps (default $SHARED_EVAL/../data/maps)
#   PY           python with numpy + opencv-python-headless<5 (default .venv/bin/python,
#                created if missing)
#   MERGE_CMD    the project's binary (default ./target/release/swarm-agent); this script
#                builds nothing: run `cargo build --release -p agent` first.
#
# What it does:
#   1. creates .venv (numpy, opencv-python-headless<5) if it is missing or cannot import cv2;
#   2. generates the suite with make_cases.py if it is missing or was made from a different
#      spec (the spec below is written to DIR/.spec; same seeds => same cases, idempotent);
#   3. runs every chosen method on every case, interleaved case by case (one run, so load from
#      other processes hits all methods alike and the times are comparable). Baselines are
#      called exactly as ../shared/eval/run.sh calls them; `project` runs
#      "$MERGE_CMD merge --report CASE/project.json --output CASE/project_merged.pgm MAPS..."
#      with a 120 s timeout, log in CASE/project.log. A missing binary, a crash, a timeout or a
#      report that is not valid (JSON with one entry per input map, each with `merged` and a
#      `transform` that is null or {x, y, theta}) leaves no CASE/project.json, which score.py
#      counts as missed (invalid reports are kept as CASE/project.json.invalid);
#   4. scores each method per category with score.py (details in DIR/results/METHOD.txt) and
#      prints one table: per category and overall, placed/must, false merges, wrong
#      placements, median error (cells RMS, over accurate placements), median merge ms, and the
#      ratio of project's median ms to mexplore's.
#
# The suite mirrors the held-out suite's categories (pair, small, swarm, neg, real), cut from
# the four shared maps. There is no `real` category: the shared data has no pair of
# independently made maps of one building. hbrs_c069 is a single room, used only for pairs
# with a large share (0.5). "share" = fraction of the source map's free cells each robot
# knows (each robot draws its own target in [0.6, 1.4] x share).
set -uo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root" || exit 1

shared=${SHARED_EVAL:-../shared/eval}
maps_dir=${SHARED_MAPS:-$shared/../data/maps}
suite=target/eval-suite
regen=0
gen_only=0
scale=1
seed_offset=0
methods=()
while [ $# -gt 0 ]; do
  case $1 in
    --suite) suite=$2; shift 2 ;;
    --regen) regen=1; shift ;;
    --generate-only) gen_only=1; shift ;;
    --scale) scale=$2; shift 2 ;;
    --seed-offset) seed_offset=$2; shift 2 ;;
    -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    mexplore|mexplore-ros2|seed|project) methods+=("$1"); shift ;;
    *) echo "eval.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
[ ${#methods[@]} -gt 0 ] || methods=(mexplore mexplore-ros2 seed project)

for f in make_cases.py baselines.py score.py gridio.py; do
  [ -f "$shared/$f" ] || { echo "eval.sh: $shared/$f not found (set SHARED_EVAL)" >&2; exit 1; }
done

# --- 1. python venv ---------------------------------------------------------------------------
if [ -z "${PY:-}" ]; then
  PY=.venv/bin/python
  if ! "$PY" -c 'import cv2, numpy' 2>/dev/null; then
    echo "eval.sh: creating .venv (numpy, opencv-python-headless<5)" >&2
    python3 -m venv .venv && .venv/bin/pip install -q numpy "opencv-python-headless<5" || {
      echo "eval.sh: could not create .venv" >&2; exit 1; }
  fi
fi
"$PY" -c 'import cv2, numpy' || { echo "eval.sh: $PY cannot import cv2/numpy" >&2; exit 1; }

# --- 2. the suite ----------------------------------------------------------------------------
# category map cases robots share seed extra-flags
spec='pair  freiburg_079_corrected 8 2 0.25 1
pair  fhw_corrected          8 2 0.25 1
pair  belgioioso_corrected   8 2 0.25 1
pair  hbrs_c069              4 2 0.5  1
small freiburg_079_corrected 8 2 0.12 2
small fhw_corrected          8 2 0.12 2
small belgioioso_corrected   8 2 0.12 2
swarm freiburg_079_corrected 4 4 0.2  3
swarm fhw_corrected          4 4 0.2  3
swarm belgioioso_corrected   4 4 0.2  3
neg   freiburg_079_corrected 4 2 0.08 4 --negative
neg   fhw_corrected          4 2 0.08 4 --negative
neg   belgioioso_corrected   4 2 0.08 4 --negative'

# Scaled and offset as asked (the defaults leave it as written).
spec=$(while read -r cat map n k share seed extra; do
  echo "$cat $map $((n * scale)) $k $share $((seed + seed_offset)) $extra" | sed 's/ *$//'
done <<<"$spec")

stamp="$suite/.spec"
if [ $regen = 1 ] || [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$spec" ]; then
  echo "eval.sh: generating $suite (a few minutes)" >&2
  rm -rf "$suite"
  mkdir -p "$suite"
  t0=$(date +%s)
  while read -r cat map n k share seed extra; do
    "$PY" "$shared/make_cases.py" "$maps_dir/$map.yaml" --out "$suite/$cat/$map" \
      --cases "$n" --robots "$k" --share "$share" --seed "$seed" $extra >&2 \
      || { echo "eval.sh: make_cases.py failed for $cat/$map" >&2; exit 1; }
  done <<<"$spec"
  printf '%s' "$spec" >"$stamp"
  echo "eval.sh: suite generated in $(( $(date +%s) - t0 )) s" >&2
fi
[ $gen_only = 1 ] && exit 0

# --- 3. run ----------------------------------------------------------------------------------
merge_cmd=${MERGE_CMD:-./target/release/swarm-agent}
run_project=1
if [[ " ${methods[*]} " == *" project "* ]] && [ ! -x "$merge_cmd" ]; then
  echo "eval.sh: $merge_cmd not found: run cargo build --release -p agent first" >&2
  echo "eval.sh: (project is scored as missing every map)" >&2
  run_project=0
fi

# exits non-zero unless $1 is a report score.py can read for a case with $2 maps
valid_report() {
  "$PY" - "$1" "$2" <<'EOF' 2>/dev/null
import json, math, sys
r = json.load(open(sys.argv[1]))
ms = r["maps"]
assert isinstance(ms, list) and len(ms) == int(sys.argv[2])
for m in ms:
    assert isinstance(m["merged"], bool)
    t = m["transform"]
    if t is not None:
        assert all(math.isfinite(float(t[k])) for k in ("x", "y", "theta"))
EOF
}

cases=$(find -L "$suite" -name truth.json -printf '%h\n' | sort)
ncase=$(printf '%s\n' "$cases" | grep -c .)
i=0
for d in $cases; do
  i=$((i + 1))
  [ -t 2 ] && printf '\reval.sh: case %d/%d ' "$i" "$ncase" >&2
  maps=$(ls "$d"/map_*.yaml | sort -V)
  nmaps=$(printf '%s\n' "$maps" | grep -c .)
  for m in "${methods[@]}"; do
    rep=$d/$m.json
    rm -f "$rep" "$rep.invalid" "$d/$m.err"
    case $m in
      seed) "$PY" "$shared/baselines.py" seed "$rep" $maps ;;
      mexplore) "$PY" "$shared/baselines.py" mexplore "$rep" --confidence 1.0 $maps ;;
      mexplore-ros2) "$PY" "$shared/baselines.py" mexplore "$rep" --confidence 0.6 $maps ;;
      project)
        rm -f "$d/project_merged.pgm" "$d/project.log"
        if [ $run_project = 1 ]; then
          timeout 120 "$merge_cmd" merge --report "$rep" --output "$d/project_merged.pgm" $maps \
            >"$d/project.log" 2>&1
          echo "exit status $?" >>"$d/project.log"
        fi ;;
    esac
    if [ -f "$rep" ] && ! valid_report "$rep" "$nmaps"; then
      mv "$rep" "$rep.invalid"
      echo "eval.sh: $rep is not a valid report (kept as $rep.invalid); counted as missed" >>"$d/$m.err"
    fi
  done
done
[ -t 2 ] && echo >&2

# --- 4. score and print ----------------------------------------------------------------------
out=$suite/results
mkdir -p "$out"
cats=()
for c in pair small swarm neg real; do [ -d "$suite/$c" ] && cats+=("$c"); done
cats+=(all)
declare -A line
for m in "${methods[@]}"; do
  : >"$out/$m.txt"
  for c in "${cats[@]}"; do
    dir=$suite/$c; [ "$c" = all ] && dir=$suite
    echo "== $c" >>"$out/$m.txt"
    "$PY" "$shared/score.py" "$m.json" $(find -L "$dir" -name truth.json -printf '%h\n' | sort) \
      >"$out/tmp" 2>&1
    cat "$out/tmp" >>"$out/$m.txt"
    line[$m,$c]=$(grep '^score:' "$out/tmp" | tail -1)
  done
done
rm -f "$out/tmp"

field() { sed -n "s/.*$1=\([^ ]*\).*/\1/p" <<<"$2"; }
{
  printf '%-6s' ""
  for m in "${methods[@]}"; do printf ' | %-31s' "$m"; done
  has_ratio=0
  [[ " ${methods[*]} " == *" project "* && " ${methods[*]} " == *" mexplore "* ]] && has_ratio=1
  [ $has_ratio = 1 ] && printf ' | %s' "project/mexplore"
  echo
  printf '%-6s' "cat"
  for m in "${methods[@]}"; do printf ' | %7s %5s %5s %5s %6s' placed false wrong err ms; done
  [ $has_ratio = 1 ] && printf ' | %s' "median ms"
  echo
  for c in "${cats[@]}"; do
    printf '%-6s' "$c"
    for m in "${methods[@]}"; do
      l=${line[$m,$c]}
      if [ -z "$l" ]; then printf ' | %-31s' "(score.py failed)"; continue; fi
      printf ' | %7s %5s %5s %5s %6s' "$(field placed "$l")" "$(field false "$l")" \
        "$(field wrong "$l")" "$(field median_err_cells "$l")" "$(field median_ms "$l")"
    done
    if [ $has_ratio = 1 ]; then
      p=$(field median_ms "${line[project,$c]}"); q=$(field median_ms "${line[mexplore,$c]}")
      printf ' | %s' "$(awk -v p="$p" -v q="$q" 'BEGIN { if (p == "nan" || p == "" || q + 0 == 0) print "n/a"; else printf "%.2f", p / q }')"
    fi
    echo
  done
} | tee "$out/table.txt"
echo "details (per-map misses, false merges, wrong placements): $out/<method>.txt"
