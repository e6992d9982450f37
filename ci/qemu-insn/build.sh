#!/usr/bin/env bash
# Builds the TCG plugins of this directory for Debian 12's qemu-user 7.2 (plugin API
# version 1):
#
#   ci/qemu-insn/build.sh [DIR]      # default: target/qemu-insn; writes DIR/libinsncount.so
#                                    # and DIR/libpagetouch.so
#
# insncount counts an aarch64 program's executed instructions:
#
#   qemu-aarch64 -plugin DIR/libinsncount.so,out=/tmp/n.txt ./prog args
#   cat /tmp/n.txt                   # insns <N>
#
# (arguments after the .so: out=PATH, default stderr; mode=atomic, the default, exact with
# guest threads, or mode=inline, faster, single-threaded guests only).
#
# pagetouch reports the guest pages a marked stretch of the program touched for the first
# time (the guest's own page faults, apart from qemu's): see pagetouch.c.
#
# Needs only the host gcc: the vendored qemu-plugin.h (QEMU 7.2's, unchanged) includes no glib.
# A relative DIR is taken from the repository root.
# Licence: this directory is a development tool under GPL-2.0-or-later (QEMU's plugin API,
# whose header it vendors); nothing in it is linked into nexo.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../.."
out="${1:-target/qemu-insn}"
mkdir -p "$out"
for p in insncount pagetouch; do
  gcc -shared -fPIC -O2 -Wall -Wextra -Werror -fvisibility=hidden \
    -I "$here" -o "$out/lib$p.so" "$here/$p.c"
  echo "built $out/lib$p.so"
done
