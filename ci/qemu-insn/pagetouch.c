/*
 * pagetouch: a TCG plugin for qemu-user (QEMU plugin API version 1, as in
 * QEMU 7.2) that tells whether a stretch of a guest program touched guest
 * memory it had not touched before -- the guest's own page faults, apart
 * from qemu's.
 *
 *   qemu-aarch64 -plugin ./libpagetouch.so,out=/tmp/pages.txt ./program
 *
 * Why: under qemu-user, getrusage() reports the faults of the host thread
 * that runs a guest thread, and that thread also translates code, grows
 * qemu's tables and writes its code buffer. A guest that takes no fault of
 * its own can still see a few there.
 *
 * What it counts: every guest load, store and translated instruction marks
 * its 4 KiB guest pages as read, written or executed. An access is a
 * first touch -- where the kernel would fault for the guest -- when it
 * reads or executes a page with no mark, or writes a page never written
 * (a page only read is mapped to the shared zero page or a file page; its
 * first store faults). munmap, madvise(DONTNEED/FREE/REMOVE/PAGEOUT), a
 * shrinking brk and the ranges mmap returns clear the marks, so memory given
 * back and taken again counts again; mremap moves the marks with the pages
 * (they stay resident), and the part it adds is new. Memory the kernel or
 * qemu writes for the guest (a read() buffer) is not seen, which can only
 * add first touches, never hide one.
 *
 * The stretch is marked by the guest with a system call no kernel has,
 * number 0x4e58 with first argument 0x6e65786f ("nexo"): second argument 1
 * opens it, 2 closes it. The call returns ENOSYS (natively too); on the
 * close the plugin appends one line to out=PATH before the guest resumes:
 *
 *   interval <k> first_touches <n> reads <r> writes <w> exec <x>
 *       translations <t> overlapped <0|1> pages <hex>...
 *
 * translations: blocks qemu translated inside the stretch (qemu's own work,
 * which is where its host faults come from); overlapped: another stretch
 * was opened before this one closed (the counts then mix both); pages: the
 * first few first-touched page addresses.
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

#define PAGE_SHIFT 12
#define CHUNK_SHIFT 18 /* pages per chunk: 1 GiB of guest address space */
#define TOP_BITS (48 - PAGE_SHIFT - CHUNK_SHIFT)
#define MARK_READ 1u
#define MARK_WRITE 2u
#define MARK_EXEC 4u
#define MARKER_SYSCALL 0x4e58
#define MARKER_MAGIC 0x6e65786fu
#define MAX_VCPUS 1024
#define SHOWN_PAGES 8

/* aarch64 (asm-generic) system call numbers */
#define NR_BRK 214
#define NR_MUNMAP 215
#define NR_MREMAP 216
#define NR_MMAP 222
#define NR_MADVISE 233

static uint8_t *chunks[1u << TOP_BITS];
static const char *out_path;
static pid_t owner_pid;

static int measuring;
static int overlapped;
static uint64_t n_intervals;
static uint64_t n_reads, n_writes, n_exec, n_translations;
static uint64_t shown[SHOWN_PAGES];
static uint64_t n_shown;
static uint64_t cur_brk;

struct pending {
    int64_t num;
    uint64_t a1, a2, a3;
};
static struct pending pending[MAX_VCPUS];

/* The mark byte of a page, its chunk allocated on first use (NULL above 2^48). */
static uint8_t *mark_of(uint64_t page, int create)
{
    uint64_t top = page >> CHUNK_SHIFT;
    uint8_t *c;

    if (top >= (1u << TOP_BITS)) {
        return NULL;
    }
    c = __atomic_load_n(&chunks[top], __ATOMIC_ACQUIRE);
    if (c == NULL) {
        uint8_t *fresh;
        if (!create) {
            return NULL;
        }
        fresh = calloc(1u << CHUNK_SHIFT, 1);
        if (fresh == NULL) {
            fprintf(stderr, "pagetouch: out of memory\n");
            abort();
        }
        if (!__atomic_compare_exchange_n(&chunks[top], &c, fresh, 0, __ATOMIC_ACQ_REL,
                                         __ATOMIC_ACQUIRE)) {
            free(fresh); /* another vCPU won; c now holds its chunk */
        } else {
            c = fresh;
        }
    }
    return &c[page & ((1u << CHUNK_SHIFT) - 1)];
}

static void first_touch(uint64_t page, uint64_t *counter)
{
    uint64_t i;

    if (!__atomic_load_n(&measuring, __ATOMIC_RELAXED)) {
        return;
    }
    __atomic_fetch_add(counter, 1, __ATOMIC_RELAXED);
    i = __atomic_fetch_add(&n_shown, 1, __ATOMIC_RELAXED);
    if (i < SHOWN_PAGES) {
        shown[i] = page << PAGE_SHIFT;
    }
}

static void touch(uint64_t page, unsigned kind)
{
    uint8_t *m = mark_of(page, 1);
    uint8_t old;

    if (m == NULL) {
        return;
    }
    old = __atomic_load_n(m, __ATOMIC_RELAXED);
    if ((old & kind) == kind) {
        return;
    }
    old = __atomic_fetch_or(m, (uint8_t)kind, __ATOMIC_RELAXED);
    if (kind == MARK_WRITE ? !(old & MARK_WRITE) : old == 0) {
        first_touch(page, kind == MARK_WRITE ? &n_writes : kind == MARK_READ ? &n_reads
                                                                              : &n_exec);
    }
}

static void clear_range(uint64_t addr, uint64_t len)
{
    uint64_t p, end;

    if (len == 0) {
        return;
    }
    end = (addr + len - 1) >> PAGE_SHIFT;
    for (p = addr >> PAGE_SHIFT; p <= end; p++) {
        uint8_t *m = mark_of(p, 0);
        if (m != NULL) {
            __atomic_store_n(m, 0, __ATOMIC_RELAXED);
        }
    }
}

/*
 * mremap keeps the pages it moves resident: their marks go with them (from old to new,
 * the old range cleared); pages past the old length are new. Moved ranges do not overlap
 * (the kernel refuses it).
 */
static void move_marks(uint64_t old_addr, uint64_t old_len, uint64_t new_addr,
                       uint64_t new_len)
{
    uint64_t k, old_pages = (old_len + (1u << PAGE_SHIFT) - 1) >> PAGE_SHIFT;
    uint64_t new_pages = (new_len + (1u << PAGE_SHIFT) - 1) >> PAGE_SHIFT;
    uint64_t kept = old_pages < new_pages ? old_pages : new_pages;

    if (new_addr != old_addr) {
        for (k = 0; k < kept; k++) {
            uint8_t *from = mark_of((old_addr >> PAGE_SHIFT) + k, 0);
            uint8_t *to = mark_of((new_addr >> PAGE_SHIFT) + k, 1);
            if (to != NULL) {
                __atomic_store_n(to, from ? __atomic_load_n(from, __ATOMIC_RELAXED) : 0,
                                 __ATOMIC_RELAXED);
            }
        }
        clear_range(old_addr, old_len);
    } else if (old_pages > new_pages) {
        clear_range(old_addr + (new_pages << PAGE_SHIFT), (old_pages - new_pages) << PAGE_SHIFT);
    }
    if (new_pages > kept) {
        clear_range(new_addr + (kept << PAGE_SHIFT), (new_pages - kept) << PAGE_SHIFT);
    }
}

static void mem_access(unsigned int vcpu_index, qemu_plugin_meminfo_t info, uint64_t vaddr,
                       void *udata)
{
    unsigned kind = qemu_plugin_mem_is_store(info) ? MARK_WRITE : MARK_READ;
    uint64_t size = 1ull << qemu_plugin_mem_size_shift(info);
    uint64_t p, last = (vaddr + size - 1) >> PAGE_SHIFT;

    (void)vcpu_index;
    (void)udata;
    for (p = vaddr >> PAGE_SHIFT; p <= last; p++) {
        touch(p, kind);
    }
}

static void tb_trans(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    size_t i, n = qemu_plugin_tb_n_insns(tb);

    (void)id;
    if (__atomic_load_n(&measuring, __ATOMIC_RELAXED)) {
        __atomic_fetch_add(&n_translations, 1, __ATOMIC_RELAXED);
    }
    for (i = 0; i < n; i++) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        uint64_t a = qemu_plugin_insn_vaddr(insn);
        uint64_t s = qemu_plugin_insn_size(insn);
        uint64_t p;

        for (p = a >> PAGE_SHIFT; p <= (a + s - 1) >> PAGE_SHIFT; p++) {
            touch(p, MARK_EXEC);
        }
        qemu_plugin_register_vcpu_mem_cb(insn, mem_access, QEMU_PLUGIN_CB_NO_REGS,
                                         QEMU_PLUGIN_MEM_RW, NULL);
    }
}

static void report(void)
{
    FILE *f = out_path ? fopen(out_path, "a") : NULL;
    FILE *o = f ? f : stderr;
    uint64_t i, r = n_reads, w = n_writes, x = n_exec;

    if (out_path && f == NULL) {
        fprintf(stderr, "pagetouch: cannot open %s: %s\n", out_path, strerror(errno));
    }
    fprintf(o, "interval %" PRIu64 " first_touches %" PRIu64 " reads %" PRIu64
            " writes %" PRIu64 " exec %" PRIu64 " translations %" PRIu64 " overlapped %d pages",
            n_intervals, r + w + x, r, w, x, n_translations, overlapped);
    for (i = 0; i < n_shown && i < SHOWN_PAGES; i++) {
        fprintf(o, " 0x%" PRIx64, shown[i]);
    }
    fprintf(o, "\n");
    if (f != NULL && fclose(f) != 0) {
        fprintf(stderr, "pagetouch: cannot write %s: %s\n", out_path, strerror(errno));
    }
}

static void marker(uint64_t what)
{
    if (what == 1) {
        if (__atomic_load_n(&measuring, __ATOMIC_RELAXED)) {
            overlapped = 1;
            return;
        }
        n_reads = n_writes = n_exec = n_translations = n_shown = 0;
        overlapped = 0;
        __atomic_store_n(&measuring, 1, __ATOMIC_SEQ_CST);
    } else if (what == 2 && __atomic_load_n(&measuring, __ATOMIC_RELAXED)) {
        __atomic_store_n(&measuring, 0, __ATOMIC_SEQ_CST);
        n_intervals++;
        if (getpid() == owner_pid) {
            report();
        }
    }
}

static void syscall_enter(qemu_plugin_id_t id, unsigned int vcpu, int64_t num, uint64_t a1,
                          uint64_t a2, uint64_t a3, uint64_t a4, uint64_t a5, uint64_t a6,
                          uint64_t a7, uint64_t a8)
{
    (void)id;
    (void)a4;
    (void)a5;
    (void)a6;
    (void)a7;
    (void)a8;
    if (num == MARKER_SYSCALL && a1 == MARKER_MAGIC) {
        marker(a2);
    }
    if (vcpu < MAX_VCPUS) {
        pending[vcpu] = (struct pending){ num, a1, a2, a3 };
    }
}

static void syscall_return(qemu_plugin_id_t id, unsigned int vcpu, int64_t num, int64_t ret)
{
    struct pending p;
    int ok = ret >= 0 || ret < -4095;

    (void)id;
    if (vcpu >= MAX_VCPUS || pending[vcpu].num != num) {
        return;
    }
    p = pending[vcpu];
    switch (num) {
    case NR_MMAP:
        if (ok) {
            clear_range((uint64_t)ret, p.a2);
        }
        break;
    case NR_MUNMAP:
        if (ret == 0) {
            clear_range(p.a1, p.a2);
        }
        break;
    case NR_MREMAP:
        if (ok) {
            move_marks(p.a1, p.a2, (uint64_t)ret, p.a3);
        }
        break;
    case NR_MADVISE:
        /* MADV_DONTNEED, MADV_FREE, MADV_REMOVE, MADV_PAGEOUT drop pages */
        if (ret == 0 && (p.a3 == 4 || p.a3 == 8 || p.a3 == 9 || p.a3 == 21)) {
            clear_range(p.a1, p.a2);
        }
        break;
    case NR_BRK:
        if (cur_brk != 0 && (uint64_t)ret < cur_brk) {
            clear_range((uint64_t)ret, cur_brk - (uint64_t)ret);
        }
        cur_brk = (uint64_t)ret;
        break;
    default:
        break;
    }
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv)
{
    int i;

    if (info->version.min > QEMU_PLUGIN_VERSION) {
        fprintf(stderr, "pagetouch: QEMU needs plugin API >= %d, built for %d\n",
                info->version.min, QEMU_PLUGIN_VERSION);
        return -1;
    }
    for (i = 0; i < argc; i++) {
        const char *a = argv[i];
        if (strncmp(a, "out=", 4) == 0 && a[4] != '\0') {
            out_path = a + 4;
        } else {
            fprintf(stderr, "pagetouch: unknown argument '%s' (expected out=PATH)\n", a);
            return -1;
        }
    }
    owner_pid = getpid();
    qemu_plugin_register_vcpu_tb_trans_cb(id, tb_trans);
    qemu_plugin_register_vcpu_syscall_cb(id, syscall_enter);
    qemu_plugin_register_vcpu_syscall_ret_cb(id, syscall_return);
    return 0;
}
