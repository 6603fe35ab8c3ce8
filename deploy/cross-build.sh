#!/usr/bin/env bash
# Cross-builds swarm-agent for the Raspberry Pi (aarch64: Raspberry Pi OS 64-bit, Debian
# bookworm arm64) on a Debian bookworm x86_64 host, and optionally tests and packages it:
#   deploy/cross-build.sh            the binary: target/aarch64-unknown-linux-gnu/release/swarm-agent
#   deploy/cross-build.sh --smoke    ... then run it under qemu-aarch64 (--version, a merge of two
#                                    fixture maps compared with the x86_64 build's transforms)
#   deploy/cross-build.sh --deb      ... then the Debian package target/debian/swarm-agent_*_arm64.deb
# (`make pi` runs both.) Needs root (or sudo) for apt-get; installs what it needs itself.
#
# OpenCV for arm64 comes from a private sysroot: apt resolves and downloads the arm64 -dev
# packages with its own configuration and state under $SYSROOT, and dpkg-deb unpacks them
# there. The host's dpkg database and architectures are left alone (Debian's libopencv-dev
# cannot be installed for amd64 and arm64 side by side), and no arm64 code runs while the
# sysroot is made, so neither binfmt_misc nor a chroot is needed.
#
# Environment: SYSROOT (default /opt/sysroot-bookworm-arm64), MIRROR, SUITE, X86_AGENT (the
# x86_64 binary --smoke compares with; default target/release/swarm-agent, else
# target/debug/swarm-agent, else a release build is made). Idempotent: the sysroot is made
# once per package list (marker file); later runs only build.
set -euo pipefail

cd "$(dirname "$0")/.."
TARGET=aarch64-unknown-linux-gnu
SYSROOT="${SYSROOT:-/opt/sysroot-bookworm-arm64}"
SUITE="${SUITE:-bookworm}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
target_dir="${CARGO_TARGET_DIR:-target}"
bin="$target_dir/$TARGET/release/swarm-agent"

smoke=0
deb=0
usage() { sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --smoke) smoke=1 ;;
    --deb) deb=1 ;;
    -h | --help) usage ;;
    *) echo "cross-build.sh: unknown argument $1" >&2; usage 2 ;;
  esac
  shift
done

for tool in rustup cargo; do
  command -v "$tool" >/dev/null || { echo "cross-build.sh: needs Rust through rustup (https://rustup.rs): no $tool" >&2; exit 1; }
done

say() { printf '\n==> %s\n' "$*" >&2; }
run() { printf '+ %s\n' "$*" >&2; "$@"; }
sudo=()
[ "$(id -u)" -ne 0 ] && sudo=(sudo)

say "host packages"
# gcc-aarch64-linux-gnu: the linker (and binutils: strip, readelf). clang/libclang-dev: the
# C/C++ compiler and the opencv crate's binding generator (libclang), both run on the host.
# qemu-user-static and jq: run the arm64 binary and read its reports for --smoke.
# debian-archive-keyring: checks the arm64 packages' signatures.
host_packages=(gcc-aarch64-linux-gnu binutils-aarch64-linux-gnu clang libclang-dev
  qemu-user-static jq debian-archive-keyring ca-certificates file)
missing=()
for p in "${host_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  run "${sudo[@]}" apt-get update -qq
  run "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# What the link needs for arm64: libc and libstdc++ (headers, crt files, libstdc++.so) and the
# four OpenCV modules the binary links (features2d needs flann). apt adds their dependencies.
sysroot_packages=(libc6-dev libstdc++-12-dev libopencv-core-dev libopencv-imgproc-dev
  libopencv-features2d-dev libopencv-flann-dev)
stamp="$SUITE ${sysroot_packages[*]} (libs.txt)"
ready="$SYSROOT/.swarm-agent-sysroot"

make_sysroot() {
  say "arm64 sysroot in $SYSROOT"
  run "${sudo[@]}" rm -rf "$SYSROOT"
  run "${sudo[@]}" mkdir -p "$SYSROOT"/etc/apt/apt.conf.d "$SYSROOT"/etc/apt/preferences.d \
    "$SYSROOT"/var/lib/apt/lists/partial "$SYSROOT"/var/cache/apt/archives/partial \
    "$SYSROOT"/var/lib/dpkg
  "${sudo[@]}" touch "$SYSROOT/var/lib/dpkg/status"
  # apt with its own root: APT_CONFIG keeps the host's /etc/apt out entirely.
  "${sudo[@]}" tee "$SYSROOT/etc/apt/apt.conf" >/dev/null <<EOF
Dir "$SYSROOT/";
Dir::State::status "$SYSROOT/var/lib/dpkg/status";
APT::Architecture "arm64";
APT::Architectures { "arm64"; };
APT::Install-Recommends "false";
Acquire::Languages "none";
EOF
  "${sudo[@]}" tee "$SYSROOT/etc/apt/sources.list" >/dev/null <<EOF
deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR $SUITE main
deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR $SUITE-updates main
EOF
  local apt=("${sudo[@]}" env APT_CONFIG="$SYSROOT/etc/apt/apt.conf" apt-get)
  run "${apt[@]}" update -qq
  run "${apt[@]}" install -y -qq --download-only "${sysroot_packages[@]}"
  say "unpacking $(find "$SYSROOT/var/cache/apt/archives" -name '*.deb' | wc -l) arm64 packages"
  # libs.txt: "package file" for every shared library, to check the .deb's Depends (--deb).
  for d in "$SYSROOT"/var/cache/apt/archives/*.deb; do
    "${sudo[@]}" dpkg-deb -x "$d" "$SYSROOT"
    pkg="$(dpkg-deb -f "$d" Package)"
    dpkg-deb -c "$d" | awk -v p="$pkg" '$6 ~ /\.so(\.[0-9]+)*$/ { sub(/^\./, "", $6); print p, $6 }'
  done | "${sudo[@]}" tee "$SYSROOT/libs.txt" >/dev/null
  # Absolute symlinks (libz.so -> /lib/..., /etc/alternatives/...) would point into the host's
  # /; make them relative so that they resolve inside the sysroot.
  say "making the sysroot's absolute symlinks relative"
  "${sudo[@]}" find "$SYSROOT" -xdev -type l -lname '/*' -print0 |
    while IFS= read -r -d '' link; do
      dest="$(readlink "$link")"
      "${sudo[@]}" ln -sfn "$(realpath -ms --relative-to="$(dirname "$link")" "$SYSROOT$dest")" "$link"
    done
  # What the maintainer scripts (not run here) would do that the link needs: libopencv_core
  # needs libblas.so.3 and liblapack.so.3, which update-alternatives links from the reference
  # implementations' folders.
  libdir="$SYSROOT/usr/lib/aarch64-linux-gnu"
  for alt in blas/libblas.so.3 lapack/liblapack.so.3; do
    if [ -e "$libdir/$alt" ]; then "${sudo[@]}" ln -sfn "$alt" "$libdir/$(basename "$alt")"; fi
  done
  "${sudo[@]}" rm -f "$SYSROOT"/var/cache/apt/archives/*.deb
  echo "$stamp" | "${sudo[@]}" tee "$ready" >/dev/null
}

if [ -e "$ready" ] && [ "$(cat "$ready")" = "$stamp" ]; then
  say "sysroot $SYSROOT is ready (remove it to make a new one)"
else
  make_sysroot
fi

say "rust target $TARGET"
# Needs the Rust distribution server (static.rust-lang.org) the first time.
rustup target list --installed | grep -qx "$TARGET" || run rustup target add "$TARGET"

gcc_dir="$(find "$SYSROOT/usr/lib/gcc/aarch64-linux-gnu" -mindepth 1 -maxdepth 1 -type d | sort -V | tail -n1)"
clang_target="--target=aarch64-linux-gnu --sysroot=$SYSROOT"
say "environment"
# Linker: the cross gcc, finding crt files and libc in the sysroot; libstdc++.so (unversioned,
# for -lstdc++) lives in the sysroot's gcc directory, which the cross gcc does not search.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C link-arg=--sysroot=$SYSROOT -L native=$gcc_dir"
# C/C++ (the opencv crate's wrappers, ring): host clang, which knows Debian's multiarch layout
# inside a sysroot (the cross gcc looks for C++ headers outside it).
export CC_aarch64_unknown_linux_gnu=clang CXX_aarch64_unknown_linux_gnu=clang++
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CFLAGS_aarch64_unknown_linux_gnu="$clang_target" CXXFLAGS_aarch64_unknown_linux_gnu="$clang_target"
# The opencv crate: only the "environment" probe, so it cannot pick up the host's amd64 OpenCV.
export OPENCV_DISABLE_PROBES=pkg_config,cmake,vcpkg_cmake,vcpkg
export OPENCV_INCLUDE_PATHS="$SYSROOT/usr/include/opencv4,$SYSROOT/usr/include/aarch64-linux-gnu/opencv4"
export OPENCV_LINK_PATHS="$SYSROOT/usr/lib/aarch64-linux-gnu"
export OPENCV_LINK_LIBS=opencv_features2d,opencv_flann,opencv_imgproc,opencv_core
# Its binding generator parses the arm64 headers with libclang (char is unsigned on aarch64),
# adding the system include folders that `$CLANG_PATH -E -v` lists: without CLANG_PATH that is
# the host's clang, whose x86_64 /usr/include wins over the sysroot's (gnu/stubs-32.h not
# found). The wrapper lists the sysroot's arm64 folders instead.
export OPENCV_CLANG_ARGS="$clang_target"
clang_wrapper="$target_dir/$TARGET/clang-sysroot"
mkdir -p "$(dirname "$clang_wrapper")"
printf '#!/bin/sh\nexec clang %s "$@"\n' "$clang_target" >"$clang_wrapper"
chmod +x "$clang_wrapper"
CLANG_PATH="$(realpath "$clang_wrapper")"
export CLANG_PATH
# The same for bindgen-based crates (none in Cargo.lock today).
export BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu="$clang_target"
# pkg-config-based crates (none today), for the target only.
export PKG_CONFIG_ALLOW_CROSS_aarch64_unknown_linux_gnu=1
export PKG_CONFIG_SYSROOT_DIR_aarch64_unknown_linux_gnu="$SYSROOT"
export PKG_CONFIG_LIBDIR_aarch64_unknown_linux_gnu="$SYSROOT/usr/lib/aarch64-linux-gnu/pkgconfig:$SYSROOT/usr/share/pkgconfig"
env | grep -E '^(CARGO_TARGET_AARCH64|CC_|CXX_|AR_|CFLAGS_|CXXFLAGS_|OPENCV_|CLANG_PATH|BINDGEN_|PKG_CONFIG_)' | sort >&2

say "cargo build"
start_s=$(date +%s)
run cargo build --release --locked --target "$TARGET" -p agent --bin swarm-agent
echo "cross-build: cargo build took $(($(date +%s) - start_s)) s" >&2
run file "$bin"
stripped="$(mktemp)"
trap 'rm -f "$stripped"' EXIT
aarch64-linux-gnu-strip -o "$stripped" "$bin"
echo "cross-build: $bin: $(stat -c %s "$bin") bytes, stripped $(stat -c %s "$stripped") bytes" >&2

# Runs the arm64 binary: qemu-user with the sysroot as its root for the dynamic loader and the
# libraries (no binfmt_misc needed).
qemu() { qemu-aarch64-static -L "$SYSROOT" "$@"; }

# Each map's merged flag and transform in a merge report, one line per map.
placements() { jq -r '.maps[] | "\(.merged) \(.transform.x // "-") \(.transform.y // "-") \(.transform.theta // "-")"' "$1"; }

if [ "$smoke" = 1 ]; then
  say "smoke test under qemu-aarch64"
  x86="${X86_AGENT:-}"
  if [ -z "$x86" ]; then
    for b in "$target_dir/release/swarm-agent" "$target_dir/debug/swarm-agent"; do
      [ -x "$b" ] && x86="$b" && break
    done
  fi
  if [ -z "$x86" ]; then
    # Natively: without the OPENCV_* settings above, which point at the arm64 sysroot.
    run env -u OPENCV_DISABLE_PROBES -u OPENCV_INCLUDE_PATHS -u OPENCV_LINK_PATHS \
      -u OPENCV_LINK_LIBS -u OPENCV_CLANG_ARGS cargo build --release --locked -p agent --bin swarm-agent
    x86="$target_dir/release/swarm-agent"
  fi
  smoke_dir="$target_dir/$TARGET/smoke"
  rm -rf "$smoke_dir"
  mkdir -p "$smoke_dir"
  run qemu "$bin" --version
  [ "$(qemu "$bin" --version)" = "$("$x86" --version)" ] ||
    { echo "cross-build: --version differs from $x86's" >&2; exit 1; }
  # Transforms agree to 1e-6 m and rad; merged flags exactly.
  tol=1e-6
  smoke_failed=0
  for case in pair_freiburg pair_hbrs; do
    maps=("fixtures/cases/$case/map_0.yaml" "fixtures/cases/$case/map_1.yaml")
    for arch in x86_64 aarch64; do
      if [ "$arch" = aarch64 ]; then cmd=(qemu "$bin"); else cmd=("$x86"); fi
      start_ms=$(date +%s%3N)
      RUST_LOG=warn "${cmd[@]}" merge --output "$smoke_dir/$case-$arch.pgm" \
        --report "$smoke_dir/$case-$arch.json" "${maps[@]}" >/dev/null
      echo "smoke: $case: $arch merge took $(($(date +%s%3N) - start_ms)) ms" >&2
      placements "$smoke_dir/$case-$arch.json" >"$smoke_dir/$case-$arch.txt"
    done
    echo "smoke: $case (merged x y theta per map; x86_64 | aarch64):" >&2
    paste -d'|' "$smoke_dir/$case-x86_64.txt" "$smoke_dir/$case-aarch64.txt" | sed 's/^/  /' >&2
    if paste -d' ' "$smoke_dir/$case-x86_64.txt" "$smoke_dir/$case-aarch64.txt" | awk -v tol="$tol" '
        function abs(v) { return v < 0 ? -v : v }
        { if ($1 != $5 || $1 != "true") bad = 1
          for (i = 2; i <= 4; i++) { d = abs($i - $(i + 4)); if (d > worst) worst = d }
          if (worst > tol) bad = 1 }
        END { printf "  largest difference %g (tolerance %g)\n", worst, tol > "/dev/stderr"; exit bad }'; then
      echo "smoke: $case: same placements" >&2
    else
      echo "smoke: $case: FAILED: the aarch64 build places the maps differently (or not at all)" >&2
      smoke_failed=1
    fi
  done
  [ "$smoke_failed" = 0 ] || exit 1
  echo "cross-build: smoke test passed ($bin under qemu-aarch64 vs $x86)" >&2
fi

if [ "$deb" = 1 ]; then
  say "Debian package"
  if ! cargo deb --version >/dev/null 2>&1; then
    run nice -n 10 cargo install cargo-deb --locked
  fi
  # --strip: the release profile keeps line tables, and cargo-deb strips only when asked then;
  # with the cross binutils.
  export STRIP_aarch64_unknown_linux_gnu=aarch64-linux-gnu-strip OBJCOPY_aarch64_unknown_linux_gnu=aarch64-linux-gnu-objcopy
  run cargo deb -p agent --target "$TARGET" --no-build --strip
  package="$(find "$target_dir/debian" -maxdepth 1 -name 'swarm-agent_*_arm64.deb' -newer "$bin" | sort -V | tail -n1)"
  [ -n "$package" ] || { echo "cross-build: cargo deb made no arm64 package" >&2; exit 1; }
  dpkg-deb --info "$package" | sed -n '/Package:/,$p' >&2
  dpkg-deb --contents "$package" >&2
  depends="$(dpkg-deb --field "$package" Depends)"
  # The package names in Depends, one a line (versions and alternatives' bars dropped).
  depends_names="$(sed 's/ *([^)]*)//g; s/ *| */,/g' <<<"$depends" | tr ',' '\n' | sed 's/^ *//; s/ *$//')"
  # Every library the binary needs must come from a package in Depends (libs.txt maps the
  # sysroot's libraries to their packages).
  work="$(mktemp -d)"
  trap 'rm -f "$stripped"; rm -rf "$work"' EXIT
  dpkg-deb -x "$package" "$work"
  deb_failed=0
  for soname in $(aarch64-linux-gnu-readelf -d "$work/usr/bin/swarm-agent" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p'); do
    owner="$(awk -v f="$soname" '{ n = split($2, parts, "/"); if (parts[n] == f) { print $1; exit } }' "$SYSROOT/libs.txt")"
    if [ -z "$owner" ]; then
      echo "deb: $soname: no package in the sysroot ships it" >&2
      deb_failed=1
    elif ! grep -Fxq "$owner" <<<"$depends_names"; then
      echo "deb: $soname is in $owner, which Depends does not name" >&2
      deb_failed=1
    else
      echo "deb: $soname from $owner: in Depends" >&2
    fi
  done
  # The newest glibc symbol version the binary uses must not exceed the libc6 in Depends.
  glibc_needed="$(aarch64-linux-gnu-readelf -V "$work/usr/bin/swarm-agent" | grep -o 'GLIBC_[0-9.]*' | sed 's/GLIBC_//' | sort -V | tail -n1)"
  glibc_declared="$(sed -n 's/.*libc6 (>= \([0-9.]*\)).*/\1/p' <<<"$depends")"
  if [ -n "$glibc_declared" ] && dpkg --compare-versions "$glibc_needed" le "$glibc_declared"; then
    echo "deb: needs GLIBC_$glibc_needed, Depends libc6 (>= $glibc_declared)" >&2
  else
    echo "deb: needs GLIBC_$glibc_needed but Depends has libc6 (>= ${glibc_declared:-?})" >&2
    deb_failed=1
  fi
  # apt resolves Depends against bookworm arm64 (simulated install into the empty sysroot
  # state: what `apt install ./swarm-agent_*.deb` would pull on a Pi).
  if env APT_CONFIG="$SYSROOT/etc/apt/apt.conf" apt-get install -s -q "$(realpath "$package")" >"$work/apt.txt" 2>&1; then
    echo "deb: apt resolves its Depends for arm64; from nothing it would install $(grep -c '^Inst' "$work/apt.txt") packages, among them:" >&2
    grep '^Inst' "$work/apt.txt" | awk '{print $2}' | grep -E '^(libopencv|libstdc|libgcc|libc6|adduser|swarm-agent)' | tr '\n' ' ' >&2
    echo >&2
  else
    cat "$work/apt.txt" >&2
    echo "deb: apt cannot resolve the package's Depends for arm64" >&2
    deb_failed=1
  fi
  [ "$deb_failed" = 0 ] || exit 1
  echo "cross-build: $package ($(stat -c %s "$package") bytes)" >&2
fi
