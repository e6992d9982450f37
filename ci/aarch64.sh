#!/usr/bin/env bash
# The aarch64 check: cross-builds nexo for aarch64-unknown-linux-gnu with Debian's own Rust
# (rustc-web + the arm64 standard library) and runs the tests that can run under qemu-user.
# Run it before merging a change to a kernel (src/kernels, src/model): the vehicle's CPU is
# aarch64 and CI on x86-64 does not build the portable paths for it.
#
#   ci/aarch64.sh                 # every suite below
#   ci/aarch64.sh --test attention  # one suite (any cargo test arguments)
#
# Needs root once (apt-get) on a Debian 12 x86-64 machine. A cold cross-build takes ~20 min
# on 2 cores; qemu emulates, so nothing here measures speed.
# Not run under qemu: the sidecar and transport tests (iceoryx2 between qemu processes),
# valgrind and callgrind (x86 tools), the C ABI tests (they build with the host's gcc) and
# the CLI tests that start those.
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

if [ $# -gt 0 ]; then
  cargo test --target $T "$@"
  exit
fi
for t in --lib "--test attention" "--test linear" "--test linear_int8" "--test conv" \
         "--test anchor_prior" "--test erpe" "--test anchors" "--test calib" "--test lens" \
         "--test runtime" "--test degraded" "--test no_alloc" "--test model_parity" \
         "--test ffi_pointers" "--test pool"; do
  echo "== cargo test $t (qemu-aarch64)"
  # shellcheck disable=SC2086
  cargo test --target $T $t
done
