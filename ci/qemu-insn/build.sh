#!/usr/bin/env bash
# Builds the insncount TCG plugin for Debian 12's qemu-user 7.2 (plugin API version 1):
#
#   ci/qemu-insn/build.sh [OUTPUT]      # default: target/qemu-insn/libinsncount.so
#
# then count an aarch64 program's executed instructions with
#
#   qemu-aarch64 -plugin target/qemu-insn/libinsncount.so,out=/tmp/n.txt ./prog args
#   cat /tmp/n.txt                      # insns <N>
#
# Arguments after the .so: out=PATH (default: the line goes to stderr), mode=atomic (default,
# exact with guest threads) or mode=inline (faster, single-threaded guests only).
# Needs only the host gcc: the vendored qemu-plugin.h (QEMU 7.2's, unchanged) includes no glib.
# A relative OUTPUT is taken from the repository root.
# Licence: this directory is a development tool under GPL-2.0-or-later (QEMU's plugin API,
# whose header it vendors); nothing in it is linked into nexo.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
out="${1:-target/qemu-insn/libinsncount.so}"
mkdir -p "$(dirname "$out")"
gcc -shared -fPIC -O2 -Wall -Wextra -Werror -fvisibility=hidden \
  -I "$here" -o "$out" "$here/insncount.c"
echo "built $out"
