//! Process plumbing: stop on SIGTERM/SIGINT, and die with the supervisor.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

use crate::error::StageError;

/// Set by the signal handler; read by the stage loop.
static STOP_SIGNALLED: AtomicBool = AtomicBool::new(false);
/// The last stop signal received (0 when none).
static LAST_SIGNAL: AtomicI32 = AtomicI32::new(0);

/// The handler: stores to two lock-free atomics, which is async-signal-safe.
extern "C" fn on_stop_signal(signal: libc::c_int) {
    LAST_SIGNAL.store(signal, Ordering::Relaxed);
    STOP_SIGNALLED.store(true, Ordering::Release);
}

/// Whether SIGTERM or SIGINT arrived since [`install_stop_handlers`].
pub fn stop_signalled() -> bool {
    STOP_SIGNALLED.load(Ordering::Acquire)
}

/// The last stop signal received, if any (for the log).
pub fn last_stop_signal() -> Option<i32> {
    match LAST_SIGNAL.load(Ordering::Relaxed) {
        0 => None,
        s => Some(s),
    }
}

/// Install SIGTERM and SIGINT handlers that request a cooperative stop (the stage loop sees
/// [`stop_signalled`] between steps). `SA_RESTART` is set; a blocking wait that still returns
/// `EINTR` surfaces as [`occ_transport::TransportError::Interrupted`], which the runtime treats
/// as an idle step.
pub fn install_stop_handlers() -> Result<(), StageError> {
    for (signal, op) in [
        (libc::SIGTERM, "sigaction(SIGTERM)"),
        (libc::SIGINT, "sigaction(SIGINT)"),
    ] {
        // SAFETY: an all-zero sigaction is a valid value (no flags, default mask) that is
        // completed below before use.
        let mut action: libc::sigaction = unsafe { std::mem::zeroed() };
        action.sa_sigaction = on_stop_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        action.sa_flags = libc::SA_RESTART;
        // SAFETY: `action.sa_mask` is a valid sigset_t owned by this frame.
        unsafe { libc::sigemptyset(&mut action.sa_mask) };
        // SAFETY: `action` is fully initialised, its handler only touches lock-free atomics
        // (async-signal-safe), and a null old-action pointer is allowed.
        let rc = unsafe { libc::sigaction(signal, &action, std::ptr::null_mut()) };
        if rc != 0 {
            return Err(StageError::Io {
                op,
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(())
}

/// Ask the kernel to send this process SIGTERM when its parent dies (`PR_SET_PDEATHSIG`), so a
/// stage never outlives its supervisor. Linux only; elsewhere a no-op.
///
/// The signal follows the parent *thread* that spawned the process: the supervisor must spawn
/// stages from a thread that lives as long as it does.
pub fn set_parent_death_signal() -> Result<(), StageError> {
    #[cfg(target_os = "linux")]
    {
        let signal = libc::c_ulong::try_from(libc::SIGTERM).unwrap_or(15);
        // SAFETY: PR_SET_PDEATHSIG takes the signal number as its only argument; it touches no
        // memory of this process.
        let rc = unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, signal, 0, 0, 0) };
        if rc != 0 {
            return Err(StageError::Io {
                op: "prctl(PR_SET_PDEATHSIG)",
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(())
}
