//! Panics that stop the hardware before they explain themselves.
//!
//! Rust's default panic hook prints the backtrace (under `RUST_BACKTRACE`) before unwinding
//! begins, and resolving it reads the executable's debug information: hundreds of milliseconds on
//! a PC, and in the emulated test guest longer than a drive's heartbeat consumer (a test's 30 s).
//! All that time the drive keeps the last torque, the master silent, and the `Drop` that would
//! quick-stop it has not run yet. With [`install`] and a [`StopFirst`] guard alive on the thread,
//! a panic prints its message at once, captures the backtrace without resolving it, unwinds (the
//! drops stop the drive), and prints the backtrace when unwinding passes the guard. Elsewhere the
//! hook prints as the default one does.
//!
//! A `Drop` never runs on abort or `kill -9`: there the drive's own supervision (heartbeat
//! consumer, RPDO deadline) is the safety net, and it has its own tests.

use std::backtrace::{Backtrace, BacktraceStatus};
use std::cell::Cell;
use std::sync::Mutex;

thread_local! {
    /// Whether a [`StopFirst`] guard is alive on this thread.
    static DEFER: Cell<u32> = const { Cell::new(0) };
}

/// The backtrace of a deferred panic, until its guard prints it.
static DEFERRED: Mutex<Option<Backtrace>> = Mutex::new(None);

/// Replaces the panic hook (once per process; later calls do nothing).
pub fn install() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| std::panic::set_hook(Box::new(hook)));
}

fn hook(info: &std::panic::PanicHookInfo<'_>) {
    let thread = std::thread::current();
    let name = thread.name().unwrap_or("<unnamed>");
    let msg = info
        .payload()
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| info.payload().downcast_ref::<String>().map(String::as_str))
        .unwrap_or("Box<dyn Any>");
    let at = info.location().map_or_else(String::new, |l| format!(" at {l}"));
    // Unresolved: walking the stack is quick, naming its frames is not.
    let bt = Backtrace::capture();
    if DEFER.with(Cell::get) > 0 {
        let note = if bt.status() == BacktraceStatus::Captured { " (its backtrace follows the safe stop)" } else { "" };
        eprintln!("thread '{name}' panicked{at}:\n{msg}{note}");
        if let Ok(mut slot) = DEFERRED.lock() {
            *slot = Some(bt);
        }
    } else if bt.status() == BacktraceStatus::Captured {
        eprintln!("thread '{name}' panicked{at}:\n{msg}\nstack backtrace:\n{bt}");
    } else {
        eprintln!("thread '{name}' panicked{at}:\n{msg}\nnote: run with `RUST_BACKTRACE=1` to display a backtrace");
    }
}

/// While alive, a panic on this thread defers its backtrace until unwinding drops the guard:
/// create it before the value whose `Drop` stops the hardware, so that value drops first.
#[derive(Debug)]
pub struct StopFirst(());

impl StopFirst {
    pub fn new() -> StopFirst {
        install();
        DEFER.with(|d| d.set(d.get() + 1));
        StopFirst(())
    }
}

impl Default for StopFirst {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for StopFirst {
    fn drop(&mut self) {
        DEFER.with(|d| d.set(d.get().saturating_sub(1)));
        if std::thread::panicking()
            && let Some(bt) = DEFERRED.lock().ok().and_then(|mut s| s.take())
            && bt.status() == BacktraceStatus::Captured
        {
            eprintln!("stack backtrace (of the panic above, printed after the safe stop):\n{bt}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A value whose drop records whether the panic's backtrace was already printed (taken).
    struct Hardware<'a>(&'a Mutex<Vec<&'static str>>);
    impl Drop for Hardware<'_> {
        fn drop(&mut self) {
            let deferred = DEFERRED.lock().unwrap().is_some();
            self.0.lock().unwrap().push(if deferred { "stopped, backtrace pending" } else { "stopped" });
        }
    }

    #[test]
    fn the_drop_runs_before_the_backtrace_is_printed() {
        install();
        let seen = Mutex::new(Vec::new());
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _g = StopFirst::new();
            let _hw = Hardware(&seen);
            panic!("a bug in the loop");
        }));
        assert!(r.is_err());
        // The slot holds a backtrace only where RUST_BACKTRACE asks for one: either way the
        // hardware was stopped while the guard still held it, and the guard emptied it after.
        let seen = seen.into_inner().unwrap();
        assert_eq!(seen.len(), 1, "{seen:?}");
        if Backtrace::capture().status() == BacktraceStatus::Captured {
            assert_eq!(seen[0], "stopped, backtrace pending");
        }
        assert!(DEFERRED.lock().unwrap().is_none(), "the guard printed it");
        assert_eq!(DEFER.with(Cell::get), 0);
    }
}
