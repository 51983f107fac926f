//! Stopping cleanly. A long command (synth --all, reconstruct, the evaluations, bench, training)
//! may be stopped by Ctrl-C (SIGINT), by SIGTERM or by its reader closing stdout; none of these
//! may leave a half-written output behind.
//!
//! # Mechanism
//!
//! Every output is built under a temporary name (see [`crate::io`]) that is registered while it
//! exists. [`install`] blocks SIGINT and SIGTERM in the calling thread before any other thread
//! starts, so every thread the process starts later inherits the block, and one thread of its
//! own waits for them with `sigwait`: it runs in ordinary code, not in a signal handler, so it
//! may take locks and touch files. On a signal it removes every registered temporary output and
//! ends the process with the shell's convention, 128 + the signal (130 for SIGINT, 143 for
//! SIGTERM). A finished output has already been renamed into place and is kept.
//!
//! A closed stdout is a failed write, not a signal (Rust ignores SIGPIPE): the CLI's print
//! calls [`exit_cleanly`] with 141, what a shell shows for a process ended by SIGPIPE.

/// Blocks SIGINT and SIGTERM and starts the thread that stops the process on them (see the
/// module docs). Call it first in `main`, before anything starts a thread. A no-op off Unix.
///
/// Child processes inherit the blocked signals; the engine starts none.
pub fn install() -> std::io::Result<()> {
    #[cfg(unix)]
    {
        // SAFETY: plain libc calls on a signal set owned by this frame.
        let set = unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            libc::sigaddset(&mut set, libc::SIGINT);
            libc::sigaddset(&mut set, libc::SIGTERM);
            let code = libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
            if code != 0 {
                return Err(std::io::Error::from_raw_os_error(code));
            }
            set
        };
        std::thread::Builder::new().name("vm-engine-signals".into()).spawn(move || {
            let mut signal: libc::c_int = 0;
            // SAFETY: `set` is a valid, initialised signal set; `signal` a valid out-pointer.
            // sigwait fails only on an invalid set; then the signals simply stay blocked.
            if unsafe { libc::sigwait(&set, &mut signal) } == 0 {
                let name = if signal == libc::SIGINT { "SIGINT" } else { "SIGTERM" };
                let removed = crate::io::remove_in_progress();
                eprintln!("vm-engine: stopped by {name}; removed {removed} unfinished output(s)");
                std::process::exit(128 + signal);
            }
        })?;
    }
    Ok(())
}

/// Removes every unfinished output and ends the process with `code` (141 after a closed stdout).
pub fn exit_cleanly(code: i32) -> ! {
    crate::io::remove_in_progress();
    std::process::exit(code)
}
