/*
 * insncount: a TCG plugin for qemu-user (QEMU plugin API version 1, as in
 * QEMU 7.2) that counts the guest instructions a whole program executes.
 *
 *   qemu-aarch64 -plugin ./libinsncount.so,out=/tmp/n.txt ./program args
 *
 * At exit it writes one line, "insns <N>", to the file named by out=PATH,
 * or to stderr when out= is not given. (qemu_plugin_outs() is not used for
 * that: in QEMU 7.2 it prints only under `-d plugin`.)
 *
 * mode=atomic (default): at translation time every translation block gets an
 *   execution callback that adds the block's instruction count to one 64-bit
 *   counter with an atomic add. Exact with several guest threads (each one
 *   runs on its own vCPU thread in qemu-user).
 * mode=inline: the block's count is added by an inline TCG op instead
 *   (QEMU_PLUGIN_INLINE_ADD_U64). Faster, but the add is not atomic, so
 *   guest threads that run at the same time can lose counts. Use it only for
 *   single-threaded guests.
 *
 * The count is per translation block: a block counts all its instructions
 * when it starts, so a block left early (a fault in the middle of it) counts
 * the instructions after the fault too. Only the process that loaded the
 * plugin writes the result; a fork()ed guest child writes nothing.
 *
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#include <errno.h>
#include <inttypes.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "qemu-plugin.h"

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

static uint64_t insn_total;
static int use_inline;
static const char *out_path;
static pid_t owner_pid;

static void tb_exec_atomic(unsigned int vcpu_index, void *udata)
{
    (void)vcpu_index;
    __atomic_fetch_add(&insn_total, (uint64_t)(uintptr_t)udata, __ATOMIC_RELAXED);
}

static void tb_trans(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    size_t n = qemu_plugin_tb_n_insns(tb);

    (void)id;
    if (use_inline) {
        qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64,
                                                 &insn_total, n);
    } else {
        qemu_plugin_register_vcpu_tb_exec_cb(tb, tb_exec_atomic,
                                             QEMU_PLUGIN_CB_NO_REGS,
                                             (void *)(uintptr_t)n);
    }
}

static void at_exit(qemu_plugin_id_t id, void *udata)
{
    uint64_t n = __atomic_load_n(&insn_total, __ATOMIC_RELAXED);
    FILE *f;

    (void)id;
    (void)udata;
    if (getpid() != owner_pid) {
        return;
    }
    if (out_path == NULL) {
        fprintf(stderr, "insns %" PRIu64 "\n", n);
        return;
    }
    f = fopen(out_path, "w");
    if (f == NULL) {
        fprintf(stderr, "insncount: cannot open %s: %s\n", out_path, strerror(errno));
        fprintf(stderr, "insns %" PRIu64 "\n", n);
        return;
    }
    fprintf(f, "insns %" PRIu64 "\n", n);
    if (fclose(f) != 0) {
        fprintf(stderr, "insncount: cannot write %s: %s\n", out_path, strerror(errno));
    }
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id,
                                           const qemu_info_t *info,
                                           int argc, char **argv)
{
    int i;

    if (info->version.min > QEMU_PLUGIN_VERSION) {
        fprintf(stderr, "insncount: QEMU needs plugin API >= %d, built for %d\n",
                info->version.min, QEMU_PLUGIN_VERSION);
        return -1;
    }
    for (i = 0; i < argc; i++) {
        const char *a = argv[i];
        if (strncmp(a, "out=", 4) == 0 && a[4] != '\0') {
            out_path = a + 4;
        } else if (strcmp(a, "mode=atomic") == 0) {
            use_inline = 0;
        } else if (strcmp(a, "mode=inline") == 0) {
            use_inline = 1;
        } else {
            fprintf(stderr, "insncount: unknown argument '%s' "
                    "(expected out=PATH, mode=atomic or mode=inline)\n", a);
            return -1;
        }
    }
    owner_pid = getpid();
    qemu_plugin_register_vcpu_tb_trans_cb(id, tb_trans);
    qemu_plugin_register_atexit_cb(id, at_exit, NULL);
    return 0;
}
