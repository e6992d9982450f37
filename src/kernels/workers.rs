//! The runtime's worker threads: created once at start-up, then lent to nexo's operators for
//! one data-parallel job at a time.
//!
//! * **Deterministic work, claimed by whoever is running.** A job is `tasks` independent
//!   pieces of work, chosen by the ops from shapes alone; every output element is computed
//!   by one task with the same arithmetic as on one thread, so the output is bitwise
//!   identical whatever the thread count and whichever thread runs a task. Threads claim
//!   tasks from one counter: a worker that the OS or the hypervisor has descheduled holds
//!   nothing up — the caller (the inference thread) takes its tasks, and returns once every
//!   task has run, without waiting for the late worker to check in.
//! * **No blocking locks, no allocation per job.** The caller publishes the job through
//!   atomics, wakes a parked worker with `Thread::unpark` (a futex wake, only when that
//!   worker is asleep), claims and runs tasks, then spins until every claimed task is done.
//!   Workers spin for [`Workers::spin`] after a job, so the next job of a frame finds them
//!   awake, and then park: an idle runtime burns no CPU.
//! * **Nested jobs run inline.** A task that starts a job (an op inside another op's task)
//!   runs it on its own thread, so the pool cannot deadlock on itself.
//! * **Panics stay contained.** A panicking task is caught on its worker, the job still
//!   completes, and [`Workers::run`] reports it as an error.

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

/// How long a worker spins for the next job before it parks.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(200);

/// A job's closure: called once per task index.
pub type Task<'a> = &'a (dyn Fn(usize) + Sync);

/// A task panicked (on a worker or on the caller).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TaskPanicked;

impl std::fmt::Display for TaskPanicked {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a task of a parallel job panicked")
    }
}

impl std::error::Error for TaskPanicked {}

/// Where the caller publishes a job: the closure (a pointer to the caller's `Task`
/// reference, its lifetime erased: `run` does not return before every task has run), the
/// task count, and whether thread `t` must run task `t` itself ([`Workers::on_each_thread`]).
/// Two of them, alternating by job number, so that a worker still reading the last job's
/// fields never reads the fields being written for the next one (see [`Shared::claim`]).
struct JobSlot {
    f: AtomicPtr<()>,
    tasks: AtomicUsize,
    each_thread: AtomicBool,
}

impl JobSlot {
    fn new() -> JobSlot {
        JobSlot {
            f: AtomicPtr::new(std::ptr::null_mut()),
            tasks: AtomicUsize::new(0),
            each_thread: AtomicBool::new(false),
        }
    }
}

struct Shared {
    threads: usize,
    /// Bumped once per job (and once to stop): wakes the workers (see `sleeping`).
    epoch: AtomicU64,
    /// The job number (high 32 bits, the epoch's low 32) and the next unclaimed task (low
    /// 32). A task is claimed by a compare-exchange of this word, so a claim succeeds only
    /// while its job is the current one: a worker that read a finished job's fields fails
    /// its claim instead of running anything. (A claim could only be fooled by a worker
    /// stalled between its load and its exchange for exactly 2³² jobs.)
    claim: AtomicU64,
    /// The current and the previous job, by the job number's parity.
    slots: [JobSlot; 2],
    /// Tasks of the current job that have run.
    done: AtomicUsize,
    /// Per worker: parked (or about to park) and waiting for an unpark.
    sleeping: Vec<AtomicBool>,
    stop: AtomicBool,
    panicked: AtomicBool,
    spin: Duration,
    /// Per worker, published when [`Workers::tallies`] asks: its allocation counters (own,
    /// tract, system) and minor page faults, so that the frame loop's allocations and
    /// faults are counted on every thread.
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
    /// The epoch after the last [`Workers::tallies`] synchronization: while no job has run
    /// since, the published counters are current.
    synced: AtomicU64,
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
            claim: AtomicU64::new(0),
            slots: [JobSlot::new(), JobSlot::new()],
            done: AtomicUsize::new(0),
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
            synced: AtomicU64::new(u64::MAX),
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
    /// tracked) and minor page faults, summed, as of now: when a job has run since the last
    /// reading, every worker publishes its counters first (a job of one task per thread:
    /// a worker may still be finishing the last job after the caller has moved on). An
    /// error means a worker could not take part; the counters are then those it published
    /// last.
    pub fn tallies(&self) -> (crate::alloc::ThreadCounters, u64) {
        if self.shared.threads > 1
            && self.synced.load(Ordering::Relaxed) != self.shared.epoch.load(Ordering::Relaxed)
        {
            let _ = self.on_each_thread(&|_| {});
            self.synced
                .store(self.shared.epoch.load(Ordering::Relaxed), Ordering::Relaxed);
        }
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

    /// Runs `f(0..tasks)` across the threads, each task once, on whichever thread claims it
    /// first. Returns when every task has run. Inline (on this thread, in order) with one
    /// thread, one task, or when called from inside a task.
    pub fn run(&self, tasks: usize, f: Task<'_>) -> Result<(), TaskPanicked> {
        if self.shared.threads == 1 || tasks <= 1 || IN_TASK.with(Cell::get) {
            return run_inline(f, tasks);
        }
        self.publish_and_wait(tasks, f, false)
    }

    /// Runs `f(t)` once on each thread `t` of the pool (0 = the caller), e.g. to read
    /// per-thread counters. Not from inside a task (it would run inline, all on one thread).
    pub fn on_each_thread(&self, f: Task<'_>) -> Result<(), TaskPanicked> {
        let t = self.shared.threads;
        if t == 1 || IN_TASK.with(Cell::get) {
            return run_inline(f, t);
        }
        self.publish_and_wait(t, f, true)
    }

    /// Publishes a job, takes part in it and returns when all its tasks have run.
    fn publish_and_wait(
        &self,
        tasks: usize,
        f: Task<'_>,
        each_thread: bool,
    ) -> Result<(), TaskPanicked> {
        if tasks > u32::MAX as usize {
            // More tasks than the claim word counts: not a size any op asks for.
            return run_inline(f, tasks);
        }
        let sh = &*self.shared;
        let epoch = sh.epoch.load(Ordering::Relaxed) + 1;
        let job = epoch as u32;
        // The workers find the closure through this reference, which lives on this stack
        // frame until every task has run (below).
        let task_ref: Task<'_> = f;
        let slot = &sh.slots[(job & 1) as usize];
        // Release: a worker that reads any of these fields of a later job also sees the claim
        // word moved past the job it loaded (see `take_part`).
        slot.f
            .store(&task_ref as *const Task<'_> as *mut (), Ordering::Release);
        slot.tasks.store(tasks, Ordering::Release);
        slot.each_thread.store(each_thread, Ordering::Release);
        sh.panicked.store(false, Ordering::Relaxed);
        sh.done.store(0, Ordering::Relaxed);
        // Release: a worker that reads this job number in the claim word sees the fields.
        sh.claim.store(u64::from(job) << 32, Ordering::Release);
        // SeqCst pairs with the worker's SeqCst `sleeping` store then epoch load: either it
        // sees the new epoch, or this thread sees it asleep and unparks it.
        sh.epoch.store(epoch, Ordering::SeqCst);
        for (w, thread) in self.workers.iter().enumerate() {
            if sh.sleeping[w].load(Ordering::SeqCst) {
                thread.unpark();
            }
        }
        if each_thread {
            run_task(sh, f, 0, 0);
        } else {
            claim_loop(sh, job, tasks, |i| run_task(sh, f, i, 0));
        }
        let mut spins = 0u32;
        while sh.done.load(Ordering::Acquire) != tasks {
            spins = spins.wrapping_add(1);
            if spins & 4095 == 0 {
                // A worker holding a task was descheduled: give the core back rather than
                // spin on it.
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        if sh.panicked.load(Ordering::Acquire) {
            return Err(TaskPanicked);
        }
        Ok(())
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

/// Outputs [`par_chunks_group_mut`] cuts at most.
pub(crate) const MAX_GROUP: usize = 4;

/// [`par_chunks_mut`] over several outputs at once: chunk i of `outs[p]` is `chunks[p]`
/// consecutive elements (the last may be shorter), and `f(i, parts)` gets chunk i of every
/// output — e.g. one row block of each of the layers that read the same rows. Every output
/// must give the same number of chunks (checked, as are the counts). Each task owns its
/// chunks alone, as in [`par_chunks_mut`].
pub fn par_chunks_group_mut<T: Send>(
    outs: &mut [&mut [T]],
    chunks: &[usize],
    f: &(dyn Fn(usize, &mut [&mut [T]]) + Sync),
) -> Result<(), GroupError> {
    let p = outs.len();
    if p == 0 || p > MAX_GROUP || chunks.len() != p || chunks.contains(&0) {
        return Err(GroupError(
            "1 to MAX_GROUP outputs, a non-zero chunk length each",
        ));
    }
    let tasks = outs[0].len().div_ceil(chunks[0]);
    if outs
        .iter()
        .zip(chunks)
        .any(|(o, c)| o.len().div_ceil(*c) != tasks)
    {
        return Err(GroupError(
            "the outputs cut into different numbers of chunks",
        ));
    }
    let mut bases = [(SendPtr(std::ptr::null_mut::<T>()), 0usize); MAX_GROUP];
    for (b, o) in bases.iter_mut().zip(outs.iter_mut()) {
        *b = (SendPtr(o.as_mut_ptr()), o.len());
    }
    run_current(tasks, &|i| {
        let mut parts: [&mut [T]; MAX_GROUP] = Default::default();
        for ((part, &(base, len)), &chunk) in parts.iter_mut().zip(&bases).zip(chunks) {
            let from = i * chunk;
            // SAFETY: as in `par_chunks_mut`, for each output: task i alone owns its
            // elements from..from + n (i < tasks, so from < len), and the outputs are
            // distinct exclusive borrows held for the whole call.
            *part = unsafe {
                std::slice::from_raw_parts_mut(base.get().add(from), chunk.min(len - from))
            };
        }
        f(i, &mut parts[..p])
    })
    .map_err(|_| GroupError("a task panicked"))
}

/// Why [`par_chunks_group_mut`] refused or did not complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct GroupError(pub &'static str);

/// [`par_chunks_mut`] for a fallible `f`: whether every task returned `Ok` (the first
/// error's value is not kept: the ops report which buffers did not fit). The pattern the
/// ops had each written with an atomic flag.
pub fn par_chunks_try_mut<T: Send, E>(
    out: &mut [T],
    chunk: usize,
    f: &(impl Fn(usize, &mut [T]) -> Result<(), E> + Sync),
) -> Result<bool, TaskPanicked> {
    none_failed(|failed| {
        par_chunks_mut(out, chunk, &|i, part| {
            if f(i, part).is_err() {
                failed()
            }
        })
    })
}

/// Runs `run` with a callback a task calls when it fails: whether none did (or `run`'s
/// own error). The fallible runs below share it.
fn none_failed<E>(run: impl FnOnce(&(dyn Fn() + Sync)) -> Result<(), E>) -> Result<bool, E> {
    let failed = std::sync::atomic::AtomicBool::new(false);
    run(&|| failed.store(true, std::sync::atomic::Ordering::Relaxed))?;
    Ok(!failed.load(std::sync::atomic::Ordering::Relaxed))
}

/// [`par_chunks_with_slots`] for a fallible `f`: whether every task returned `Ok`.
pub fn par_chunks_with_slots_try<T: Send, S: Send, E>(
    out: &mut [T],
    chunk: usize,
    slots: &mut [S],
    f: &(impl Fn(usize, &mut [T], &mut S) -> Result<(), E> + Sync),
) -> Result<bool, SlotsError> {
    none_failed(|failed| {
        par_chunks_with_slots(out, chunk, slots, &|i, part, slot| {
            if f(i, part, slot).is_err() {
                failed()
            }
        })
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

/// [`run_with_slots`] for a fallible `f`: whether every task returned `Ok`.
pub fn run_with_slots_try<T: Send, E>(
    slots: &mut [T],
    tasks: usize,
    f: &(impl Fn(usize, &mut T) -> Result<(), E> + Sync),
) -> Result<bool, SlotsError> {
    none_failed(|failed| {
        run_with_slots(slots, tasks, &|i, slot| {
            if f(i, slot).is_err() {
                failed()
            }
        })
    })
}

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

/// A job on the calling thread alone, in task order; a panic is caught and reported.
fn run_inline(f: Task<'_>, tasks: usize) -> Result<(), TaskPanicked> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        for i in 0..tasks {
            f(i);
        }
    }))
    .map_err(|_| TaskPanicked)
}

/// Runs task `i` of the current job as thread `t` (nested jobs inline, `t`'s per-thread
/// slots), records a panic, and counts the task done — the last access to the job.
fn run_task(sh: &Shared, f: Task<'_>, i: usize, t: usize) {
    IN_TASK.with(|c| c.set(true));
    THREAD_INDEX.with(|c| c.set(t));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(i)));
    THREAD_INDEX.with(|c| c.set(0));
    IN_TASK.with(|c| c.set(false));
    if r.is_err() {
        sh.panicked.store(true, Ordering::Release);
    }
    sh.done.fetch_add(1, Ordering::AcqRel);
}

/// The job number and the next unclaimed task of a claim word ([`Shared::claim`]).
fn split_claim(c: u64) -> (u32, usize) {
    ((c >> 32) as u32, (c & u64::from(u32::MAX)) as usize)
}

/// Claims tasks of job `job` (of `tasks`) one at a time and calls `run(task)` for each,
/// until none is left or the job is no longer the current one.
fn claim_loop(sh: &Shared, job: u32, tasks: usize, mut run: impl FnMut(usize)) {
    let mut c = sh.claim.load(Ordering::Acquire);
    loop {
        let (current, next) = split_claim(c);
        if current != job || next >= tasks {
            return;
        }
        match sh
            .claim
            .compare_exchange_weak(c, c + 1, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => {
                run(next);
                c = sh.claim.load(Ordering::Acquire);
            }
            Err(now) => c = now,
        }
    }
}

/// A worker's part in the job the claim word shows, if any: its own task of an
/// each-thread job (once per job: `ran_each` is the last one it ran), or claimed tasks.
fn take_part(sh: &Shared, index: usize, ran_each: &mut Option<u32>) {
    let (job, _) = split_claim(sh.claim.load(Ordering::Acquire));
    let slot = &sh.slots[(job & 1) as usize];
    let f = slot.f.load(Ordering::Acquire) as *const Task<'static>;
    let tasks = slot.tasks.load(Ordering::Acquire);
    let each_thread = slot.each_thread.load(Ordering::Acquire);
    // The slot is rewritten for the job after next only once the claim word has moved on
    // (and the stores are Release): the same job number after the reads means the fields
    // read are this job's.
    if f.is_null() || split_claim(sh.claim.load(Ordering::Acquire)).0 != job {
        return;
    }
    if each_thread {
        if *ran_each == Some(job) || index >= tasks {
            return;
        }
        *ran_each = Some(job);
        // SAFETY: the caller does not return before this worker's task is counted done, so
        // the job is live and the caller's `Task` reference that `f` points to is alive
        // (only its lifetime was erased).
        let f: Task<'_> = unsafe { *f };
        // Publish before the task counts as done: the caller reads the tallies next.
        sh.tallies[index - 1].publish();
        run_task(sh, f, index, index);
        return;
    }
    claim_loop(sh, job, tasks, |i| {
        // SAFETY: the claim of task i succeeded, so job `job` is current and unfinished (task
        // i is not counted done yet): the caller is inside `run` and the `Task` reference `f`
        // points to is alive.
        let f: Task<'_> = unsafe { *f };
        run_task(sh, f, i, index);
    });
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
    let mut ran_each = None;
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
        take_part(sh, index, &mut ran_each);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn pool(threads: usize) -> Workers {
        Workers::start(threads, DEFAULT_SPIN, |_| Ok(())).unwrap()
    }

    /// Chunk i of every output goes to task i alone (each element written once, by the
    /// task that owns it), on one thread and on three; counts that do not cut the outputs
    /// alike are refused before anything runs.
    #[test]
    fn grouped_chunks_hand_each_task_its_chunk_of_every_output() {
        for threads in [1, 3] {
            let p = pool(threads);
            let (mut a, mut b, mut c) = (vec![0u32; 10], vec![0u32; 15], vec![0u32; 4]);
            let mut outs: [&mut [u32]; 3] = [&mut a, &mut b, &mut c];
            p.enter(|| {
                par_chunks_group_mut(&mut outs, &[3, 4, 1], &|i, parts| {
                    assert_eq!(parts.len(), 3);
                    for (j, part) in parts.iter_mut().enumerate() {
                        for v in part.iter_mut() {
                            assert_eq!(*v, 0, "written twice");
                            *v = (i * 10 + j) as u32 + 1;
                        }
                    }
                })
            })
            .unwrap();
            assert_eq!(a, [1, 1, 1, 11, 11, 11, 21, 21, 21, 31]);
            assert_eq!(b, [2, 2, 2, 2, 12, 12, 12, 12, 22, 22, 22, 22, 32, 32, 32]);
            assert_eq!(c, [3, 13, 23, 33]);
        }
        let (mut a, mut b) = (vec![0u32; 10], vec![0u32; 10]);
        let never = |_: usize, _: &mut [&mut [u32]]| panic!("ran");
        let mut outs: [&mut [u32]; 2] = [&mut a, &mut b];
        assert!(par_chunks_group_mut(&mut outs, &[3, 5], &never).is_err());
        assert!(par_chunks_group_mut(&mut outs, &[3, 0], &never).is_err());
        assert!(par_chunks_group_mut(&mut outs, &[3], &never).is_err());
        assert!(par_chunks_group_mut(&mut outs[..0], &[], &never).is_err());
        let mut five: Vec<Vec<u32>> = vec![vec![0; 2]; MAX_GROUP + 1];
        let mut views: Vec<&mut [u32]> = five.iter_mut().map(|v| &mut v[..]).collect();
        assert!(par_chunks_group_mut(&mut views, &[1; MAX_GROUP + 1], &never).is_err());
    }

    /// Every chunk runs whether or not another failed, and the result says whether all
    /// succeeded.
    #[test]
    fn fallible_chunks_report_a_failure_and_still_run_every_task() {
        let mut out = vec![0u32; 10];
        let all = par_chunks_try_mut(&mut out, 3, &|i, part: &mut [u32]| {
            part.fill(i as u32 + 1);
            if i == 1 {
                Err(())
            } else {
                Ok(())
            }
        });
        assert_eq!(all, Ok(false));
        assert_eq!(out, [1, 1, 1, 2, 2, 2, 3, 3, 3, 4]);
        let ok = par_chunks_try_mut(&mut out, 4, &|_, _: &mut [u32]| Ok::<(), ()>(()));
        assert_eq!(ok, Ok(true));
        // The same with per-thread slots, by chunks and by task.
        let mut slots = vec![0u32; current_threads()];
        let all = par_chunks_with_slots_try(&mut out, 5, &mut slots, &|i, part, _| {
            part.fill(7 + i as u32);
            if i == 0 {
                Err(())
            } else {
                Ok(())
            }
        });
        assert_eq!(all, Ok(false));
        assert_eq!(out, [7, 7, 7, 7, 7, 8, 8, 8, 8, 8]);
        let ran = std::sync::atomic::AtomicUsize::new(0);
        let all = run_with_slots_try(&mut slots, 6, &|i, _| {
            ran.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if i == 5 {
                Err(())
            } else {
                Ok(())
            }
        });
        assert_eq!((all, ran.into_inner()), (Ok(false), 6));
        let ok = run_with_slots_try(&mut slots, 3, &|_, _| Ok::<(), ()>(()));
        assert_eq!(ok, Ok(true));
    }

    #[test]
    fn every_task_runs_exactly_once_across_many_jobs() {
        for threads in [2, 3] {
            let p = pool(threads);
            let counts: Vec<AtomicUsize> = (0..257).map(|_| AtomicUsize::new(0)).collect();
            for job in 0..2000usize {
                let tasks = 2 + job % 255;
                p.run(tasks, &|i| {
                    counts[i].fetch_add(1, Ordering::Relaxed);
                })
                .unwrap();
                // Park the workers now and then, so that jobs also start from asleep.
                if job % 500 == 499 {
                    std::thread::sleep(Duration::from_millis(2));
                }
            }
            let expected: Vec<usize> = (0..257)
                .map(|i| (0..2000usize).filter(|j| i < 2 + j % 255).count())
                .collect();
            let got: Vec<usize> = counts.iter().map(|c| c.load(Ordering::Relaxed)).collect();
            assert_eq!(got, expected, "{threads} threads");
        }
    }

    #[test]
    fn each_thread_jobs_run_once_on_every_thread_between_claimed_jobs() {
        let p = pool(3);
        let seen: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        for _ in 0..500 {
            p.run(7, &|_| {}).unwrap();
            p.on_each_thread(&|t| {
                assert_eq!(THREAD_INDEX.with(Cell::get), t, "task t on thread t");
                seen[t].fetch_add(1, Ordering::Relaxed);
            })
            .unwrap();
        }
        for s in &seen {
            assert_eq!(s.load(Ordering::Relaxed), 500);
        }
    }

    #[test]
    fn the_caller_finishes_a_job_whose_worker_is_held_up() {
        // The worker's first task blocks until the caller has run every other task: with
        // tasks handed out in fixed shares the caller could not get at the worker's share,
        // and the job would never finish.
        let p = pool(2);
        let finished = AtomicUsize::new(0);
        let worker_blocked = AtomicBool::new(false);
        let tasks = 64;
        p.run(tasks, &|_| {
            let t0 = Instant::now();
            if THREAD_INDEX.with(Cell::get) == 1 {
                if !worker_blocked.swap(true, Ordering::AcqRel) {
                    while finished.load(Ordering::Acquire) < tasks - 1 {
                        assert!(
                            t0.elapsed() < Duration::from_secs(20),
                            "caller did not take over"
                        );
                        std::hint::spin_loop();
                    }
                }
            } else {
                // The caller's tasks wait until the worker holds one, so that the worker
                // surely takes part.
                while !worker_blocked.load(Ordering::Acquire) {
                    assert!(
                        t0.elapsed() < Duration::from_secs(20),
                        "the worker never came"
                    );
                    std::hint::spin_loop();
                }
            }
            finished.fetch_add(1, Ordering::AcqRel);
        })
        .unwrap();
        assert!(worker_blocked.load(Ordering::Relaxed));
        assert_eq!(finished.load(Ordering::Relaxed), tasks);
    }

    #[test]
    fn a_panicking_task_is_reported_and_the_pool_keeps_working() {
        let p = pool(2);
        assert_eq!(
            p.run(16, &|i| {
                if i == 11 {
                    panic!("task 11");
                }
            }),
            Err(TaskPanicked)
        );
        let n = AtomicUsize::new(0);
        p.run(16, &|_| {
            n.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(n.load(Ordering::Relaxed), 16);
    }
}
