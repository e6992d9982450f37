#!/usr/bin/env bash
# The aarch64 check: cross-builds nexo for aarch64-unknown-linux-gnu with Debian's own Rust
# (rustc-web + the arm64 standard library) and runs the tests that can run under qemu-user.
# Run it before merging a change to a kernel (src/kernels, src/model): the vehicle's CPU is
# aarch64 and CI on x86-64 does not build the portable paths for it.
#
#   ci/aarch64.sh                   # every suite below
#   ci/aarch64.sh --test attention  # one suite (any cargo test arguments)
#   ci/aarch64.sh --instructions    # instructions per frame, NEON and portable paths
#
# Needs root once (apt-get) on a Debian 12 x86-64 machine. A cold cross-build takes ~35 min
# on 2 cores; qemu emulates, so nothing here measures speed (instructions are counted by
# the TCG plugin in ci/qemu-insn, not timed).
# Not run under qemu: the sidecar and transport tests (iceoryx2 between qemu processes), the
# CLI tests that start those, valgrind and callgrind (x86 tools), and in the C ABI suite
# the AddressSanitizer run (ASan's shadow memory does not map under qemu-user), valgrind,
# the CMake consumer and the C++ sidecar client (iceoryx2 again): listed by name below.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! [ -d /usr/lib/rustlib/aarch64-unknown-linux-gnu/lib ] || ! command -v qemu-aarch64 >/dev/null \
   || ! command -v aarch64-linux-gnu-gcc >/dev/null; then
  dpkg --add-architecture arm64
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends rustc-web cargo-web libstd-rust-web-dev:arm64 \
    gcc-aarch64-linux-gnu g++-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user >/dev/null
fi
# Debian's toolchain, not rustup's; its own target directory (the two toolchains' artifacts
# are not interchangeable).
export PATH=/usr/bin:/bin:/usr/sbin:/sbin
unset RUSTUP_TOOLCHAIN
export RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc CARGO=/usr/bin/cargo
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
# The plain runner: with `-L /usr/aarch64-linux-gnu`, programs that start threads hang.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER=qemu-aarch64
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc CXX_aarch64_unknown_linux_gnu=aarch64-linux-gnu-g++
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/aarch64-cross}"
T=aarch64-unknown-linux-gnu
echo "== $(rustc --version), $(qemu-aarch64 --version | head -1)"

echo "== build (a warning fails the check; RUSTFLAGS stay unset so that the cache is reused)"
log=$(mktemp)
cargo build --target $T --lib --tests 2>&1 | tee "$log"
if grep -q '^warning' "$log"; then
  echo "the aarch64 build has warnings"
  exit 1
fi

if [ "${1:-}" = --instructions ]; then
  # Executed guest instructions of `nexo frames` (1 camera of the nuScenes rig, 34k LiDAR
  # points) for 1 and 3 frames: the difference / 2 is one frame, start-up cancelled. The
  # dev profile (opt-level 3 with debug assertions), so a ratio between the paths rather
  # than the release build's count.
  ci/qemu-insn/build.sh "$CARGO_TARGET_DIR/qemu-insn" >/dev/null
  cargo build --target $T --bin nexo
  bin="$CARGO_TARGET_DIR/$T/debug/nexo"
  count() { # $1: NEXO_NEON value, $2: frames
    local f; f=$(mktemp)
    NEXO_NEON=$1 qemu-aarch64 -plugin "$CARGO_TARGET_DIR/qemu-insn/libinsncount.so,out=$f" \
      "$bin" frames --cameras 1 --frames "$2" >/dev/null
    awk '{print $2}' "$f"; rm -f "$f"
  }
  for path in 1 0; do
    one=$(count $path 1); three=$(count $path 3)
    echo "NEXO_NEON=$path: $(( (three - one) / 2 )) instructions per frame ($one for 1 frame, $three for 3)"
  done
  exit
fi
if [ $# -gt 0 ]; then
  cargo test --target $T "$@"
  exit
fi
for t in --lib "--test attention" "--test linear" "--test linear_int8" "--test conv" \
         "--test anchor_prior" "--test erpe" "--test anchors" "--test calib" "--test lens" \
         "--test runtime" "--test degraded" "--test model_parity" "--test ffi_pointers" \
         "--test pool"; do
  echo "== cargo test $t (qemu-aarch64)"
  # shellcheck disable=SC2086
  NEXO_TEST_FRAMES=40 cargo test --target $T $t
done
echo "== cargo test --test no_alloc (qemu-aarch64 with the pagetouch plugin)"
# 40 frames per test here instead of 400–1,000 (a frame of the shipped network takes seconds
# under emulation). getrusage counts qemu's host threads, translation included, so the
# page-fault half is the guest's own first touches of memory, counted by the plugin; one
# test at a time, since the plugin's stretches are process-wide.
ci/qemu-insn/build.sh "$CARGO_TARGET_DIR/qemu-insn" >/dev/null
pages=$(mktemp) plugin=$(realpath "$CARGO_TARGET_DIR/qemu-insn/libpagetouch.so")
NEXO_TEST_FRAMES=40 NEXO_PAGETOUCH_REPORT="$pages" \
  CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -plugin $plugin,out=$pages" \
  cargo test --target $T --test no_alloc -- --test-threads=1 --nocapture
rm -f "$pages"
echo "== cargo test --test c_abi (aarch64-linux-gnu-gcc/g++, programs under qemu-aarch64)"
skip=(under_address_and_undefined_behaviour_sanitizers valgrind_infer_c valgrind_infer_cpp
      valgrind_bad_input cmake_package_is_found_by_a_consumer_project
      cpp_sidecar_client_gets_depth_from_a_real_sidecar)
echo "   not run under qemu: ${skip[*]}"
cargo test --target $T --test c_abi -- "${skip[@]/#/--skip=}"
