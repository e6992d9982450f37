//! nexo's global allocator: counting, and a pre-reserved real-time pool.
//!
//! tract allocates every intermediate tensor on every run (~1,600 allocations per frame on
//! a net like ours, FIELD-NOTES). With the system allocator that means `mmap`/`munmap`/`brk`
//! and thousands of minor page faults per frame — non-deterministic latency. The answer
//! here: once [`reserve_pool`] has run (the runtime does it at start-up), every Rust heap
//! allocation of the process is served in O(1) by a TLSF allocator (`rlsf`) from one
//! anonymous mapping that was populated and touched page by page up front (optionally
//! `mlock`ed). The pool never returns memory to the kernel, so the steady-state frame loop
//! makes no memory system calls and takes no page faults. When the pool is exhausted an
//! allocation falls back to the system allocator and is counted ([`PoolStats::fallbacks`]).
//!
//! The pool is guarded by a spin lock: allocation is O(1) and short, and on the frame path
//! only the inference thread (and tract's intra-op workers, when enabled) allocate, so
//! contention is rare. Pointers are routed on `dealloc` by address range, so memory from
//! before the pool existed goes back to the system allocator.
//!
//! Counting: every allocation (pool or system) bumps the calling thread's counters;
//! allocations made while the thread is inside [`tract_scope`] are attributed to tract.
//! "nexo's own code makes zero allocations per frame" is asserted on these counters.
//!
//! The allocator is installed as `#[global_allocator]` by the `pool-allocator` feature
//! (default). Without the feature, counting and the pool are inactive.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

/// The pool's TLSF instance (FLLEN 28, SLLEN 32: blocks up to 8 GiB, 32 sub-classes).
struct Tlsf(rlsf::Tlsf<'static, u32, u32, 28, 32>);

const MAX_REGIONS: usize = 8;

struct PoolCell {
    lock: AtomicBool,
    tlsf: UnsafeCell<Tlsf>,
}

// SAFETY: `tlsf` is only touched while `lock` is held (see `with_pool`).
unsafe impl Sync for PoolCell {}

static POOL: PoolCell = PoolCell {
    lock: AtomicBool::new(false),
    tlsf: UnsafeCell::new(Tlsf(rlsf::Tlsf::new())),
};
static REGION_START: [AtomicUsize; MAX_REGIONS] = [const { AtomicUsize::new(0) }; MAX_REGIONS];
static REGION_END: [AtomicUsize; MAX_REGIONS] = [const { AtomicUsize::new(0) }; MAX_REGIONS];
static REGIONS: AtomicUsize = AtomicUsize::new(0);
static ACTIVE: AtomicBool = AtomicBool::new(false);

static POOL_BYTES: AtomicUsize = AtomicUsize::new(0);
static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static POOL_ALLOCS: AtomicU64 = AtomicU64::new(0);
static FALLBACKS: AtomicU64 = AtomicU64::new(0);

/// Per-thread allocation counters (monotonic).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ThreadCounters {
    /// Allocations (and reallocations) made outside [`tract_scope`]: nexo's own code.
    pub own: u64,
    /// Allocations made inside [`tract_scope`]: tract's intermediates.
    pub tract: u64,
    /// Allocations made inside [`ipc_scope`]: iceoryx2's per-sample bookkeeping (one
    /// small `Arc` per loaned sample in 0.10).
    pub ipc: u64,
    /// Allocations served by the system allocator while the pool was active (pool full
    /// or unsuitable): each may be a memory system call.
    pub system: u64,
    /// Bytes requested, all scopes.
    pub bytes: u64,
}

impl ThreadCounters {
    pub const ZERO: ThreadCounters = ThreadCounters {
        own: 0,
        tract: 0,
        ipc: 0,
        system: 0,
        bytes: 0,
    };

    /// Counter differences `self − earlier`.
    pub fn since(&self, earlier: &ThreadCounters) -> ThreadCounters {
        ThreadCounters {
            own: self.own - earlier.own,
            tract: self.tract - earlier.tract,
            ipc: self.ipc - earlier.ipc,
            system: self.system - earlier.system,
            bytes: self.bytes - earlier.bytes,
        }
    }
}

thread_local! {
    static COUNTERS: Cell<ThreadCounters> = const { Cell::new(ThreadCounters::ZERO) };
    /// 0: nexo's own code, 1: tract, 2: iceoryx2.
    static SCOPE: Cell<u8> = const { Cell::new(0) };
}

/// The calling thread's counters.
pub fn thread_counters() -> ThreadCounters {
    COUNTERS.try_with(Cell::get).unwrap_or_default()
}

fn scoped<R>(scope: u8, f: impl FnOnce() -> R) -> R {
    let prev = SCOPE.try_with(|c| c.replace(scope)).unwrap_or(0);
    let r = f();
    let _ = SCOPE.try_with(|c| c.set(prev));
    r
}

/// Runs `f` with this thread's allocations attributed to tract.
pub fn tract_scope<R>(f: impl FnOnce() -> R) -> R {
    scoped(1, f)
}

/// Runs `f` with this thread's allocations attributed to iceoryx2.
pub fn ipc_scope<R>(f: impl FnOnce() -> R) -> R {
    scoped(2, f)
}

#[inline]
fn count(bytes: usize, system_while_active: bool) {
    let _ = COUNTERS.try_with(|c| {
        let mut v = c.get();
        match SCOPE.try_with(Cell::get).unwrap_or(0) {
            1 => v.tract += 1,
            2 => v.ipc += 1,
            _ => v.own += 1,
        }
        v.system += system_while_active as u64;
        v.bytes += bytes as u64;
        c.set(v);
    });
}

/// Process-wide pool figures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PoolStats {
    /// Reserved bytes (0 before [`reserve_pool`]).
    pub reserved: usize,
    pub in_use: usize,
    /// High-water mark of `in_use`.
    pub peak: usize,
    pub allocations: u64,
    /// Allocations that fell back to the system allocator while the pool was active.
    pub fallbacks: u64,
}

pub fn pool_stats() -> PoolStats {
    PoolStats {
        reserved: POOL_BYTES.load(Ordering::Relaxed),
        in_use: IN_USE.load(Ordering::Relaxed),
        peak: PEAK.load(Ordering::Relaxed),
        allocations: POOL_ALLOCS.load(Ordering::Relaxed),
        fallbacks: FALLBACKS.load(Ordering::Relaxed),
    }
}

/// Whether nexo's allocator is the process's global allocator (the `pool-allocator`
/// feature).
pub const fn installed() -> bool {
    cfg!(feature = "pool-allocator")
}

#[inline]
fn with_pool<R>(f: impl FnOnce(&mut rlsf::Tlsf<'static, u32, u32, 28, 32>) -> R) -> R {
    while POOL
        .lock
        .compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed)
        .is_err()
    {
        std::hint::spin_loop();
    }
    // SAFETY: the lock above gives this thread exclusive access until it is released below;
    // `f` never re-enters the allocator (TLSF does not allocate).
    let r = f(unsafe { &mut (*POOL.tlsf.get()).0 });
    POOL.lock.store(false, Ordering::Release);
    r
}

#[inline]
fn in_pool(ptr: *mut u8) -> bool {
    let p = ptr as usize;
    let n = REGIONS.load(Ordering::Acquire);
    (0..n).any(|i| {
        p >= REGION_START[i].load(Ordering::Relaxed) && p < REGION_END[i].load(Ordering::Relaxed)
    })
}

fn note_alloc(size: usize) {
    POOL_ALLOCS.fetch_add(1, Ordering::Relaxed);
    let now = IN_USE.fetch_add(size, Ordering::Relaxed) + size;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

/// Why the pool could not be reserved.
#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    #[error("nexo's allocator is not installed (build with the `pool-allocator` feature)")]
    NotInstalled,
    #[error("pool of {0} bytes is too small (minimum 1 MiB)")]
    TooSmall(usize),
    #[error("all {MAX_REGIONS} pool regions are in use")]
    TooManyRegions,
    #[error("mmap of {bytes} bytes failed: {source}")]
    Map {
        bytes: usize,
        source: std::io::Error,
    },
}

/// Result of a reservation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reservation {
    /// Total reserved bytes after this call.
    pub reserved: usize,
    /// Whether `mlock` succeeded (false when not asked or not permitted).
    pub locked: bool,
}

/// Ensures at least `bytes` of pool memory are reserved and prefaulted (grows the pool by
/// another region when more is asked for than is there). Call at start-up, off the frame
/// path: this maps, touches and optionally `mlock`s memory.
pub fn reserve_pool(bytes: usize, lock_memory: bool) -> Result<Reservation, PoolError> {
    if !installed() {
        return Err(PoolError::NotInstalled);
    }
    if bytes < (1 << 20) {
        return Err(PoolError::TooSmall(bytes));
    }
    // One reservation at a time (start-up of two runtimes in parallel).
    static RESERVING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = RESERVING.lock().unwrap_or_else(|e| e.into_inner());
    let have = POOL_BYTES.load(Ordering::Acquire);
    if have >= bytes {
        return Ok(Reservation {
            reserved: have,
            locked: false,
        });
    }
    let n = REGIONS.load(Ordering::Acquire);
    if n >= MAX_REGIONS {
        return Err(PoolError::TooManyRegions);
    }
    let len = (bytes - have).next_multiple_of(2 << 20);
    // SAFETY: an anonymous private mapping with no address hint cannot alias any existing
    // Rust object; the result is checked against MAP_FAILED.
    let base = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            len,
            libc::PROT_READ | libc::PROT_WRITE,
            // (Miri's mmap knows no MAP_POPULATE; the loop below prefaults anyway.)
            if cfg!(miri) {
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS
            } else {
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_POPULATE
            },
            -1,
            0,
        )
    };
    if base == libc::MAP_FAILED {
        return Err(PoolError::Map {
            bytes: len,
            source: std::io::Error::last_os_error(),
        });
    }
    let base = base as *mut u8;
    // Prefault: MAP_POPULATE asks for it; writing one byte per page makes it so even
    // where populate is advisory (and breaks copy-on-write sharing of the zero page).
    for off in (0..len).step_by(4096) {
        // SAFETY: `off < len`, inside the mapping just created and owned by nobody else.
        unsafe { base.add(off).write_volatile(0) };
    }
    // SAFETY: `base..base+len` is the mapping above; mlock only pins it.
    let locked = lock_memory && unsafe { libc::mlock(base as *const libc::c_void, len) } == 0;
    REGION_START[n].store(base as usize, Ordering::Relaxed);
    // SAFETY: `base + len` is one past the end of the mapping.
    REGION_END[n].store(unsafe { base.add(len) } as usize, Ordering::Relaxed);
    REGIONS.store(n + 1, Ordering::Release);
    let block = NonNull::slice_from_raw_parts(
        // SAFETY: mmap succeeded, so `base` is non-null.
        unsafe { NonNull::new_unchecked(base) },
        len,
    );
    // SAFETY: the block is a fresh mapping that is never unmapped, so it outlives the
    // 'static pool, and nothing else refers to it.
    with_pool(|t| unsafe { t.insert_free_block_ptr(block) });
    POOL_BYTES.fetch_add(len, Ordering::Release);
    ACTIVE.store(true, Ordering::Release);
    Ok(Reservation {
        reserved: have + len,
        locked,
    })
}

/// The allocator. See the module documentation.
pub struct NexoAllocator;

// SAFETY: every block handed out comes either from `System` (and is returned to it) or from
// the TLSF pool (and is returned to it, routed by address range); layouts are passed
// through unchanged, so size and alignment guarantees are those of the two allocators.
unsafe impl GlobalAlloc for NexoAllocator {
    #[inline]
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ACTIVE.load(Ordering::Relaxed) {
            if let Some(p) = with_pool(|t| t.allocate(layout)) {
                note_alloc(layout.size());
                count(layout.size(), false);
                return p.as_ptr();
            }
            FALLBACKS.fetch_add(1, Ordering::Relaxed);
            count(layout.size(), true);
        } else {
            count(layout.size(), false);
        }
        // SAFETY: forwarded with the caller's layout, as GlobalAlloc requires.
        unsafe { System.alloc(layout) }
    }

    #[inline]
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if in_pool(ptr) {
            IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
            // SAFETY: `ptr` lies in a pool region, so it was allocated by the pool with
            // this layout's alignment (GlobalAlloc contract).
            with_pool(|t| unsafe { t.deallocate(NonNull::new_unchecked(ptr), layout.align()) });
        } else {
            // SAFETY: not a pool pointer, so it came from `System` with this layout.
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    #[inline]
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: GlobalAlloc guarantees new_size > 0 and that it does not overflow when
        // rounded to the alignment.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        if in_pool(ptr) {
            if let Some(p) = with_pool(|t| {
                // SAFETY: pool pointer with this alignment (see dealloc).
                unsafe { t.reallocate(NonNull::new_unchecked(ptr), new_layout) }
            }) {
                IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
                note_alloc(new_size);
                count(new_size, false);
                return p.as_ptr();
            }
            // Pool full: move the block to the system allocator.
            FALLBACKS.fetch_add(1, Ordering::Relaxed);
            count(new_size, true);
            // SAFETY: forwarded layout; the copy covers the smaller of both sizes, and the
            // old pool block is released only after the copy.
            unsafe {
                let q = System.alloc(new_layout);
                if !q.is_null() {
                    std::ptr::copy_nonoverlapping(ptr, q, layout.size().min(new_size));
                    self.dealloc(ptr, layout);
                }
                q
            }
        } else {
            count(new_size, ACTIVE.load(Ordering::Relaxed));
            // SAFETY: a system pointer, forwarded with its layout.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }
}

/// Minor page faults taken by the calling thread so far (`getrusage(RUSAGE_THREAD)`).
pub fn thread_minor_faults() -> u64 {
    let mut ru = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: `ru` is a valid out-pointer for one rusage struct.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_THREAD, ru.as_mut_ptr()) };
    if rc != 0 {
        return 0;
    }
    // SAFETY: getrusage succeeded and filled the struct.
    unsafe { ru.assume_init() }.ru_minflt as u64
}
