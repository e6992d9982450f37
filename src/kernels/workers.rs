//! The runtime's worker threads: created once at start-up, then lent to nexo's operators for
//! one data-parallel job at a time.
//!
//! * **Deterministic partition.** A job is `tasks` independent pieces of work; thread `t` of
//!   `T` (0 is the caller, the inference thread) runs tasks `t·n/T .. (t+1)·n/T`. The ops
//!   choose their tasks from shapes alone and every output element is computed by one task
//!   with the same arithmetic as on one thread, so the output is bitwise identical whatever
//!   the thread count.
//! * **No blocking locks, no allocation per job.** The caller publishes the job through
//!   atomics, wakes a parked worker with `Thread::unpark` (a futex wake, only when that
//!   worker is asleep), runs its own share, then spins until the workers are done. Workers
//!   spin for [`Workers::spin`] after a job, so the next job of a frame finds them awake, and
//!   then park: an idle runtime burns no CPU.
//! * **Nested jobs run inline.** A task that starts a job (an op inside another op's task)
//!   runs it on its own thread, so the pool cannot deadlock on itself.
//! * **Panics stay contained.** A panicking task is caught on its worker, the job still
//!   completes, and [`Workers::run`] reports it as an error.

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

/// How long a worker spins for the next job before it parks.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(200);

/// A job's closure: called once per task index.
pub type Task<'a> = &'a (dyn Fn(usize) + Sync);

/// A task panicked (on a worker or on the caller's share).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TaskPanicked;

impl std::fmt::Display for TaskPanicked {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a task of a parallel job panicked")
    }
}

impl std::error::Error for TaskPanicked {}

/// What the caller hands the workers: the closure (its lifetime erased; `run` does not
/// return before every worker is done with it) and the task count.
#[derive(Clone, Copy)]
struct Job {
    f: *const (dyn Fn(usize) + Sync),
    tasks: usize,
}

struct Shared {
    threads: usize,
    /// Bumped once per job (and once to stop); a worker runs a job when it sees a new value.
    epoch: AtomicU64,
    /// The current job; written by the caller before the epoch is bumped.
    job: std::sync::atomic::AtomicPtr<Job>,
    /// Workers still running the current job.
    pending: AtomicUsize,
    /// Per worker: parked (or about to park) and waiting for an unpark.
    sleeping: Vec<AtomicBool>,
    stop: AtomicBool,
    panicked: AtomicBool,
    spin: Duration,
    /// Per worker, published after each job: its allocation counters (own, tract, system)
    /// and minor page faults, so that the frame loop's allocations and faults are counted
    /// on every thread.
    tallies: Vec<Tally>,
}

/// One worker's published counters.
#[derive(Default)]
struct Tally {
    own: AtomicU64,
    tract: AtomicU64,
    system: AtomicU64,
    faults: AtomicU64,
}

// SAFETY: `job` points to a `Job` on the caller's stack whose closure is `Sync`; it is only
// dereferenced by workers between the epoch bump and their `pending` decrement, while the
// caller waits in `run` (so the pointee is alive and not mutated). Everything else is
// atomics.
unsafe impl Sync for Shared {}
// SAFETY: as above; the raw pointer is the only non-Send field.
unsafe impl Send for Shared {}

thread_local! {
    /// Set while this thread runs a task (nested jobs then run inline).
    static IN_TASK: Cell<bool> = const { Cell::new(false) };
    /// This thread's index in the pool whose task it runs (0: the caller, or no task).
    static THREAD_INDEX: Cell<usize> = const { Cell::new(0) };
    /// The pool that ops running on this thread may use (see [`Workers::enter`]).
    static CURRENT: Cell<*const Workers> = const { Cell::new(std::ptr::null()) };
}

/// A fixed pool of `threads − 1` worker threads plus the caller.
pub struct Workers {
    shared: Arc<Shared>,
    workers: Vec<Thread>,
    handles: Vec<JoinHandle<()>>,
    /// The workers' CPU-time clocks (see [`Workers::cpu_ns`]).
    clocks: Vec<libc::clockid_t>,
}

/// Why the pool could not start.
#[derive(Debug, thiserror::Error)]
pub enum WorkersError {
    #[error("threads = {0} must be at least 1")]
    NoThreads(usize),
    #[error("spawning worker thread {index}: {source}")]
    Spawn {
        index: usize,
        source: std::io::Error,
    },
    #[error("worker thread {index} could not be set up: {reason}")]
    Setup { index: usize, reason: String },
}

impl Workers {
    /// Starts `threads − 1` workers (thread 0 is whoever calls [`Workers::run`]). Each runs
    /// `setup(index)` first (FTZ/DAZ, pinning); an error there stops the pool and is
    /// returned.
    pub fn start(
        threads: usize,
        spin: Duration,
        setup: impl Fn(usize) -> Result<(), String> + Send + Sync + 'static,
    ) -> Result<Workers, WorkersError> {
        if threads == 0 {
            return Err(WorkersError::NoThreads(threads));
        }
        let shared = Arc::new(Shared {
            threads,
            epoch: AtomicU64::new(0),
            job: std::sync::atomic::AtomicPtr::new(std::ptr::null_mut()),
            pending: AtomicUsize::new(0),
            sleeping: (1..threads).map(|_| AtomicBool::new(false)).collect(),
            stop: AtomicBool::new(false),
            panicked: AtomicBool::new(false),
            spin,
            tallies: (1..threads).map(|_| Tally::default()).collect(),
        });
        let setup = Arc::new(setup);
        let mut pool = Workers {
            shared: shared.clone(),
            workers: Vec::with_capacity(threads - 1),
            handles: Vec::with_capacity(threads - 1),
            clocks: Vec::with_capacity(threads - 1),
        };
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<(usize, Result<(), String>)>();
        for index in 1..threads {
            let (shared, setup, ready) = (shared.clone(), setup.clone(), ready_tx.clone());
            let handle = std::thread::Builder::new()
                .name(format!("nexo-worker-{index}"))
                .spawn(move || {
                    let r = setup(index);
                    let ok = r.is_ok();
                    let _ = ready.send((index, r));
                    if ok {
                        worker_loop(&shared, index);
                    }
                })
                .map_err(|source| WorkersError::Spawn { index, source })?;
            pool.workers.push(handle.thread().clone());
            {
                use std::os::unix::thread::JoinHandleExt;
                if let Some(c) = super::cpu::thread_cpu_clock(handle.as_pthread_t()) {
                    pool.clocks.push(c);
                }
            }
            pool.handles.push(handle);
        }
        drop(ready_tx);
        for _ in 1..threads {
            match ready_rx.recv() {
                Ok((_, Ok(()))) => {}
                Ok((index, Err(reason))) => return Err(WorkersError::Setup { index, reason }),
                Err(_) => {
                    return Err(WorkersError::Setup {
                        index: 0,
                        reason: "a worker exited during set-up".into(),
                    })
                }
            }
        }
        Ok(pool)
    }

    /// Threads that share a job, the caller included.
    pub fn threads(&self) -> usize {
        self.shared.threads
    }

    /// How long an idle worker spins before it parks.
    pub fn spin(&self) -> Duration {
        self.shared.spin
    }

    /// CPU time consumed so far by the calling thread and every worker, nanoseconds: what a
    /// frame costs in CPU is the difference of two readings on the inference thread (the
    /// workers' spinning between jobs included). Two system calls per thread, no allocation.
    pub fn cpu_ns(&self) -> u64 {
        super::cpu::thread_cpu_ns()
            + self
                .clocks
                .iter()
                .map(|&c| super::cpu::clock_ns(c))
                .sum::<u64>()
    }

    /// The workers' allocation counters (own, tract, system; `ipc` and `bytes` are not
    /// tracked) and minor page faults, summed, as of the end of their last job.
    pub fn tallies(&self) -> (crate::alloc::ThreadCounters, u64) {
        let mut c = crate::alloc::ThreadCounters::ZERO;
        let mut faults = 0;
        for t in &self.shared.tallies {
            c.own += t.own.load(Ordering::Acquire);
            c.tract += t.tract.load(Ordering::Acquire);
            c.system += t.system.load(Ordering::Acquire);
            faults += t.faults.load(Ordering::Acquire);
        }
        (c, faults)
    }

    /// Runs `f(0..tasks)` across the threads: thread `t` takes tasks `t·n/T .. (t+1)·n/T`.
    /// Returns when every task has run. Inline (on this thread, in order) with one thread,
    /// one task, or when called from inside a task.
    pub fn run(&self, tasks: usize, f: Task<'_>) -> Result<(), TaskPanicked> {
        let t = self.shared.threads;
        if t == 1 || tasks <= 1 || IN_TASK.with(Cell::get) {
            for i in 0..tasks {
                f(i);
            }
            return Ok(());
        }
        let sh = &*self.shared;
        // SAFETY: only the lifetime is erased (same fat-pointer layout); the pointer is
        // dereferenced by workers only until `pending` reaches 0, and this function does not
        // return before then, so the closure outlives every use.
        let f_static: *const (dyn Fn(usize) + Sync + 'static) = unsafe { std::mem::transmute(f) };
        let mut job = Job { f: f_static, tasks };
        sh.panicked.store(false, Ordering::Relaxed);
        sh.job.store(&mut job, Ordering::Relaxed);
        sh.pending.store(t - 1, Ordering::Relaxed);
        // SeqCst pairs with the worker's SeqCst `sleeping` store then epoch load: either it
        // sees the new epoch, or this thread sees it asleep and unparks it.
        sh.epoch.fetch_add(1, Ordering::SeqCst);
        for (w, thread) in self.workers.iter().enumerate() {
            if sh.sleeping[w].load(Ordering::SeqCst) {
                thread.unpark();
            }
        }
        let own = run_share(f, tasks, 0, t);
        let mut spins = 0u32;
        while sh.pending.load(Ordering::Acquire) != 0 {
            spins = spins.wrapping_add(1);
            if spins & 4095 == 0 {
                // A worker was descheduled: give the core back rather than spin on it.
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        sh.job.store(std::ptr::null_mut(), Ordering::Relaxed);
        if own.is_err() || sh.panicked.load(Ordering::Acquire) {
            return Err(TaskPanicked);
        }
        Ok(())
    }

    /// Runs `f(t)` once on each thread `t` of the pool (0 = the caller), e.g. to read
    /// per-thread counters. Not from inside a task (it would run inline, all on one thread).
    pub fn on_each_thread(&self, f: Task<'_>) -> Result<(), TaskPanicked> {
        // With tasks = threads, the partition gives thread t exactly task t.
        self.run(self.shared.threads, f)
    }

    /// Runs `f` with this pool as the calling thread's current pool, which nexo's ops find
    /// through [`run_current`].
    pub fn enter<R>(&self, f: impl FnOnce() -> R) -> R {
        struct Restore(*const Workers);
        impl Drop for Restore {
            fn drop(&mut self) {
                CURRENT.with(|c| c.set(self.0));
            }
        }
        let _restore = Restore(CURRENT.with(|c| c.replace(self)));
        f()
    }
}

/// Runs `f(0..tasks)` on the calling thread's current pool ([`Workers::enter`]), or inline
/// when there is none.
pub fn run_current(tasks: usize, f: Task<'_>) -> Result<(), TaskPanicked> {
    let pool = CURRENT.with(Cell::get);
    if pool.is_null() {
        for i in 0..tasks {
            f(i);
        }
        return Ok(());
    }
    // SAFETY: CURRENT is only set by `Workers::enter`, which restores the previous value
    // before the borrow of the pool it was given ends; so a non-null value points to a live
    // pool for the duration of this call on this thread.
    unsafe { &*pool }.run(tasks, f)
}

/// Splits `out` into consecutive chunks of `chunk` elements (the last may be shorter) and
/// runs `f(index, chunk)` for each on the current pool ([`run_current`]). Each chunk is
/// handed to exactly one task, so the tasks write disjoint memory.
pub fn par_chunks_mut<T: Send>(
    out: &mut [T],
    chunk: usize,
    f: &(dyn Fn(usize, &mut [T]) + Sync),
) -> Result<(), TaskPanicked> {
    let chunk = chunk.max(1);
    let (len, base) = (out.len(), SendPtr(out.as_mut_ptr()));
    let tasks = len.div_ceil(chunk);
    run_current(tasks, &|i| {
        let from = i * chunk;
        let n = chunk.min(len - from);
        // SAFETY: task i owns elements from·· from + n of `out`, which `out`'s exclusive
        // borrow (held for the whole call) covers; tasks are distinct indices, so no two
        // slices overlap, and each index runs exactly once.
        let part = unsafe { std::slice::from_raw_parts_mut(base.get().add(from), n) };
        f(i, part)
    })
}

/// [`par_chunks_mut`] with per-thread scratch: `f(index, chunk, slot)`, `slot` being the
/// entry of `slots` that belongs to the thread running the task (see [`run_with_slots`]).
pub fn par_chunks_with_slots<T: Send, S: Send>(
    out: &mut [T],
    chunk: usize,
    slots: &mut [S],
    f: &(dyn Fn(usize, &mut [T], &mut S) + Sync),
) -> Result<(), SlotsError> {
    let chunk = chunk.max(1);
    let (len, base) = (out.len(), SendPtr(out.as_mut_ptr()));
    run_with_slots(slots, len.div_ceil(chunk), &|i, slot| {
        let from = i * chunk;
        let n = chunk.min(len - from);
        // SAFETY: as in `par_chunks_mut`: task i alone owns elements from..from + n.
        let part = unsafe { std::slice::from_raw_parts_mut(base.get().add(from), n) };
        f(i, part, slot)
    })
}

/// Runs `f(i, &mut a[i], &mut b_chunk)` for every i on the current pool, `b_chunk` being
/// chunk `slot[i]` of `b` cut in chunks of `chunk` elements: e.g. a per-camera resampler
/// and the tensor slot that camera fills. `slot` must be a permutation of distinct chunk
/// indices (checked, so every task gets its own memory), as long as `a`.
pub fn par_pairs_mut<A: Send, B: Send>(
    a: &mut [A],
    b: &mut [B],
    chunk: usize,
    slot: &[usize],
    f: &(dyn Fn(usize, &mut A, &mut [B]) + Sync),
) -> Result<(), PairsError> {
    let chunks = b.len() / chunk.max(1);
    if slot.len() != a.len() {
        return Err(PairsError("one slot per item"));
    }
    for (i, &s) in slot.iter().enumerate() {
        if s >= chunks || slot[..i].contains(&s) {
            return Err(PairsError("slots must be distinct chunks of b"));
        }
    }
    let (pa, pb) = (SendPtr(a.as_mut_ptr()), SendPtr(b.as_mut_ptr()));
    run_current(a.len(), &|i| {
        // SAFETY: task i is the only one to touch a[i] and chunk slot[i] of b (the slots
        // were checked distinct and in range above); both slices are exclusively borrowed
        // for the call.
        let (x, y) = unsafe {
            (
                &mut *pa.get().add(i),
                std::slice::from_raw_parts_mut(pb.get().add(slot[i] * chunk), chunk),
            )
        };
        f(i, x, y)
    })
    .map_err(|_| PairsError("a task panicked"))
}

/// Why [`par_pairs_mut`] refused or did not complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct PairsError(pub &'static str);

/// Runs `f(task, slot)` for tasks `0..tasks` on the current pool, `slot` being the entry of
/// `slots` that belongs to the thread running the task — per-thread scratch without locks.
/// `slots` must have an entry per thread of the pool ([`current_threads`]); a shorter
/// slice is refused before anything runs.
pub fn run_with_slots<T: Send>(
    slots: &mut [T],
    tasks: usize,
    f: &(dyn Fn(usize, &mut T) + Sync),
) -> Result<(), SlotsError> {
    if slots.len() < current_threads() {
        return Err(SlotsError::TooFew {
            slots: slots.len(),
            threads: current_threads(),
        });
    }
    let (len, base) = (slots.len(), SendPtr(slots.as_mut_ptr()));
    run_current(tasks, &|i| {
        // Inline runs (one thread, one task, a nested job) keep the enclosing task's
        // index, whose slot this thread already owns.
        let t = THREAD_INDEX.with(Cell::get).min(len - 1);
        // SAFETY: within one job, thread t runs its tasks one after another and is the only
        // thread with index t (each worker has its own index, the caller 0), so slot t is
        // borrowed by one task at a time; `slots` is exclusively borrowed for the call.
        let slot = unsafe { &mut *base.get().add(t) };
        f(i, slot)
    })
    .map_err(|_| SlotsError::Panicked)
}

/// Why [`run_with_slots`] did not complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SlotsError {
    #[error("{slots} per-thread slots for {threads} threads")]
    TooFew { slots: usize, threads: usize },
    #[error("a task of a parallel job panicked")]
    Panicked,
}

/// A raw pointer the tasks of one job may share (each derives a disjoint slice from it).
struct SendPtr<T>(*mut T);
impl<T> Clone for SendPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SendPtr<T> {}
// SAFETY: only used by `par_chunks_mut`, whose tasks write disjoint ranges.
unsafe impl<T: Send> Send for SendPtr<T> {}
// SAFETY: as above.
unsafe impl<T: Send> Sync for SendPtr<T> {}
impl<T> SendPtr<T> {
    fn get(self) -> *mut T {
        self.0
    }
}

/// Threads of the calling thread's current pool (1 when there is none): what ops size their
/// partitions by.
pub fn current_threads() -> usize {
    let pool = CURRENT.with(Cell::get);
    if pool.is_null() {
        1
    } else {
        // SAFETY: as in `run_current`.
        unsafe { &*pool }.threads()
    }
}

/// Thread `t`'s share of a job; a panic is caught and reported.
fn run_share(f: Task<'_>, tasks: usize, t: usize, threads: usize) -> Result<(), TaskPanicked> {
    let (from, to) = (t * tasks / threads, (t + 1) * tasks / threads);
    IN_TASK.with(|c| c.set(true));
    THREAD_INDEX.with(|c| c.set(t));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        for i in from..to {
            f(i);
        }
    }));
    THREAD_INDEX.with(|c| c.set(0));
    IN_TASK.with(|c| c.set(false));
    r.map_err(|_| TaskPanicked)
}

impl Tally {
    /// Publishes the calling worker's allocation counters and page faults.
    fn publish(&self) {
        let c = crate::alloc::thread_counters();
        self.own.store(c.own, Ordering::Relaxed);
        self.tract.store(c.tract, Ordering::Relaxed);
        self.system.store(c.system, Ordering::Relaxed);
        self.faults
            .store(crate::alloc::thread_minor_faults(), Ordering::Relaxed);
    }
}

fn worker_loop(sh: &Shared, index: usize) {
    let slot = index - 1;
    let mut seen = 0u64;
    loop {
        // Wait for a new epoch: spin for `spin`, then park until unparked.
        let since = Instant::now();
        let mut spins = 0u32;
        loop {
            let e = sh.epoch.load(Ordering::Acquire);
            if e != seen {
                seen = e;
                break;
            }
            spins = spins.wrapping_add(1);
            if spins & 63 != 0 || since.elapsed() < sh.spin {
                std::hint::spin_loop();
                continue;
            }
            sh.sleeping[slot].store(true, Ordering::SeqCst);
            if sh.epoch.load(Ordering::SeqCst) == seen {
                std::thread::park();
            }
            sh.sleeping[slot].store(false, Ordering::SeqCst);
        }
        if sh.stop.load(Ordering::Acquire) {
            return;
        }
        let job = sh.job.load(Ordering::Relaxed);
        if !job.is_null() {
            // SAFETY: the caller stored the job before bumping the epoch (SeqCst, seen with
            // Acquire) and keeps it alive until `pending` reaches 0, which this worker has
            // not yet signalled; the closure is Sync.
            let Job { f, tasks } = unsafe { *job };
            // SAFETY: as above: the closure outlives this use.
            let f: Task<'_> = unsafe { &*f };
            if run_share(f, tasks, index, sh.threads).is_err() {
                sh.panicked.store(true, Ordering::Release);
            }
        }
        sh.tallies[slot].publish();
        sh.pending.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.epoch.fetch_add(1, Ordering::SeqCst);
        for t in &self.workers {
            t.unpark();
        }
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

impl std::fmt::Debug for Workers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workers")
            .field("threads", &self.shared.threads)
            .field("spin", &self.shared.spin)
            .finish()
    }
}
