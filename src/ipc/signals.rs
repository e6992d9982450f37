//! SIGTERM / SIGINT → a flag the sidecar loop checks, so that it shuts down cleanly (ports
//! dropped, node removed) instead of leaving shared memory behind.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Installs the handlers (idempotent).
pub fn install() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic (async-signal-safe); SIGINT and SIGTERM
    // are valid signal numbers.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Requests a stop from code (tests, `demo`).
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
}
