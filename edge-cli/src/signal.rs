//! Stopping a stream cleanly: the first SIGINT (Ctrl-C) or SIGTERM asks the pipeline to stop
//! after the frame in hand, so that `cloud.ply` and `summary.json` are written for everything
//! done; a second one kills the process as usual.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

/// Whether a stop was asked for.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

#[cfg(unix)]
extern "C" fn on_signal(sig: libc::c_int) {
    // Only async-signal-safe work: an atomic store, and restoring the default action so that a
    // second signal ends the process.
    STOP.store(true, Ordering::Relaxed);
    // SAFETY: signal() is async-signal-safe; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(sig, libc::SIG_DFL);
    }
}

/// Installs the handlers (once, at the start of a stream).
pub fn install() {
    #[cfg(unix)]
    // SAFETY: the handler only performs async-signal-safe operations.
    unsafe {
        let h = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::signal(libc::SIGINT, h);
        libc::signal(libc::SIGTERM, h);
    }
}
