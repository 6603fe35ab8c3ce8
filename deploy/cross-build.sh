#!/usr/bin/env bash
# Cross-builds swarm-agent for the Raspberry Pi (aarch64: Raspberry Pi OS 64-bit, Debian
# bookworm arm64) on a Debian bookworm x86_64 host. Run from anywhere; needs root (or sudo)
# for apt-get, debootstrap and chroot.
#
# Debian's libopencv-dev cannot be installed for amd64 and arm64 side by side, so OpenCV comes
# from an arm64 sysroot made with debootstrap (second stage under qemu-user-static), and the
# build points the linker, the C/C++ compiler and the opencv crate into it.
#
# Environment: SYSROOT (default /opt/sysroot-bookworm-arm64), MIRROR, SUITE.
# Idempotent: the sysroot is made once (marker file), later runs only build.
set -euo pipefail

cd "$(dirname "$0")/.."
TARGET=aarch64-unknown-linux-gnu
SYSROOT="${SYSROOT:-/opt/sysroot-bookworm-arm64}"
SUITE="${SUITE:-bookworm}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
READY="$SYSROOT/.swarm-agent-sysroot-ready"

say() { printf '\n==> %s\n' "$*" >&2; }
run() { printf '+ %s\n' "$*" >&2; "$@"; }
sudo=""
[ "$(id -u)" -ne 0 ] && sudo=sudo

say "host packages"
# debootstrap + qemu-user-static (+ binfmt-support): an arm64 Debian we can chroot into.
# gcc-aarch64-linux-gnu: the linker. clang/libclang-dev: the C/C++ compiler and the opencv
# crate's binding generator (libclang), both run on the host.
host_packages=(debootstrap qemu-user-static binfmt-support gcc-aarch64-linux-gnu clang libclang-dev file)
missing=()
for p in "${host_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  run $sudo apt-get update -qq
  run $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${missing[@]}"
fi

if [ -e "$READY" ]; then
  say "sysroot $SYSROOT is ready (remove it to make a new one)"
else
  say "arm64 sysroot in $SYSROOT"
  if [ ! -d "$SYSROOT/debootstrap" ] && [ ! -x "$SYSROOT/usr/bin/apt-get" ]; then
    # First stage: download and unpack arm64 packages, no arm64 code runs yet.
    run $sudo debootstrap --arch arm64 --foreign --variant=minbase "$SUITE" "$SYSROOT" "$MIRROR"
  fi
  if [ -d "$SYSROOT/debootstrap" ]; then
    # The second stage runs arm64 binaries: the kernel must hand them to qemu.
    if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
      echo "error: no qemu-aarch64 binfmt handler. Mount binfmt_misc and enable it:" >&2
      echo "  mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc; update-binfmts --enable qemu-aarch64" >&2
      exit 1
    fi
    run $sudo chroot "$SYSROOT" /debootstrap/debootstrap --second-stage
  fi
  run $sudo cp /etc/resolv.conf "$SYSROOT/etc/resolv.conf"
  run $sudo chroot "$SYSROOT" apt-get update -qq
  # libopencv-dev: headers and libraries to link. clang/libclang-dev as for a native build on
  # the Pi; they also pull libstdc++-12-dev and libgcc-12-dev, whose C++ headers, crt files
  # and libstdc++.so the cross build uses (named too, in case that changes).
  run $sudo chroot "$SYSROOT" env DEBIAN_FRONTEND=noninteractive \
    apt-get install -y --no-install-recommends libopencv-dev clang libclang-dev libstdc++-12-dev
  run $sudo chroot "$SYSROOT" apt-get clean
  # Absolute symlinks (libz.so -> /lib/..., /etc/alternatives/...) would point into the host's
  # /; make them relative so that they resolve inside the sysroot.
  say "making the sysroot's absolute symlinks relative"
  $sudo find "$SYSROOT" -xdev -type l -lname '/*' -print0 |
    while IFS= read -r -d '' link; do
      dest="$(readlink "$link")"
      $sudo ln -sfn "$(realpath -ms --relative-to="$(dirname "$link")" "$SYSROOT$dest")" "$link"
    done
  run $sudo touch "$READY"
fi

say "rust target $TARGET"
# Needs access to the Rust distribution server (static.rust-lang.org).
run rustup target add "$TARGET"

gcc_dir="$(ls -d "$SYSROOT"/usr/lib/gcc/aarch64-linux-gnu/*/ | sort -V | tail -n1)"
clang_target="--target=aarch64-linux-gnu --sysroot=$SYSROOT"
say "environment"
# Linker: the cross gcc, finding crt files and libc in the sysroot; libstdc++.so (unversioned,
# for -lstdc++) lives in the sysroot's gcc directory, which the cross gcc does not search.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C link-arg=--sysroot=$SYSROOT -L native=$gcc_dir"
# C/C++ (the opencv crate's wrappers, ring): host clang, which knows Debian's multiarch layout
# inside a sysroot (the cross gcc looks for C++ headers outside it).
export CC_aarch64_unknown_linux_gnu=clang CXX_aarch64_unknown_linux_gnu=clang++
export CFLAGS_aarch64_unknown_linux_gnu="$clang_target" CXXFLAGS_aarch64_unknown_linux_gnu="$clang_target"
# The opencv crate: only the "environment" probe, so it cannot pick up the host's amd64 OpenCV.
export OPENCV_DISABLE_PROBES=pkg_config,cmake,vcpkg_cmake,vcpkg
export OPENCV_INCLUDE_PATHS="$SYSROOT/usr/include/opencv4,$SYSROOT/usr/include/aarch64-linux-gnu/opencv4"
export OPENCV_LINK_PATHS="$SYSROOT/usr/lib/aarch64-linux-gnu"
export OPENCV_LINK_LIBS=opencv_features2d,opencv_imgproc,opencv_core
# Its binding generator parses the arm64 headers with libclang (char is unsigned on aarch64).
export OPENCV_CLANG_ARGS="$clang_target"
# The same for bindgen-based crates (none in Cargo.lock today).
export BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu="$clang_target"
# pkg-config-based crates (none today), for the target only.
export PKG_CONFIG_ALLOW_CROSS_aarch64_unknown_linux_gnu=1
export PKG_CONFIG_SYSROOT_DIR_aarch64_unknown_linux_gnu="$SYSROOT"
export PKG_CONFIG_LIBDIR_aarch64_unknown_linux_gnu="$SYSROOT/usr/lib/aarch64-linux-gnu/pkgconfig:$SYSROOT/usr/share/pkgconfig"
env | grep -E '^(CARGO_TARGET_AARCH64|CC_|CXX_|CFLAGS_|CXXFLAGS_|OPENCV_|BINDGEN_|PKG_CONFIG_)' | sort >&2

say "cargo build"
run cargo build --release --locked --target "$TARGET" -p agent --bin swarm-agent
run file "target/$TARGET/release/swarm-agent"
