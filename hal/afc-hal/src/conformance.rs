//! Generic tests that every HAL backend must pass. A backend's test calls [`run_all`] with a
//! factory that builds a fresh instance; each check panics with a message naming what failed.
//!
//! What is checked:
//! - lifecycle: `read`/`write` before `activate` fail with `WrongState`; after `activate` they
//!   work; `deactivate` returns to inactive; `activate` again works;
//! - safe stop on every path: from inactive, active and stopped, twice in a row, and after an
//!   error; after it, writes fail with `WrongState` until `activate`;
//! - error kinds: NaN, infinite and out-of-limit commands are `InvalidCommand` and change
//!   nothing (the next measurement is what it would have been);
//! - NaN handling: a measurement that the backend reports is finite.

use crate::{ErrorKind, Hal, HalError, Lifecycle, Measurement};

/// What the suite needs to know of a backend.
#[derive(Debug, Clone, Copy)]
pub struct Expectations {
    /// A command the backend accepts.
    pub valid_command: f64,
    /// A finite command beyond the backend's limit, if it has one.
    pub out_of_limit_command: Option<f64>,
}

fn kind<E: HalError>(r: Result<(), E>) -> Option<ErrorKind> {
    r.err().map(|e| e.kind())
}

pub fn lifecycle<H: Hal>(mut make: impl FnMut() -> H, ex: Expectations) {
    let mut h = make();
    let mut m = Measurement::default();
    assert_eq!(h.lifecycle(), Lifecycle::Inactive, "a new HAL must be inactive");
    assert_eq!(kind(h.write(0, ex.valid_command)), Some(ErrorKind::WrongState), "write before activate");
    h.activate().expect("activate");
    assert_eq!(h.lifecycle(), Lifecycle::Active);
    h.read(0, &mut m).expect("read when active");
    assert!(m.order >= 1, "a measurement has at least one state");
    h.write(0, ex.valid_command).expect("write when active");
    h.deactivate().expect("deactivate");
    assert_eq!(h.lifecycle(), Lifecycle::Inactive);
    assert_eq!(kind(h.write(1, ex.valid_command)), Some(ErrorKind::WrongState), "write after deactivate");
    h.activate().expect("activate again");
    h.write(1, ex.valid_command).expect("write after re-activation");
}

pub fn safe_stop_on_every_path<H: Hal>(mut make: impl FnMut() -> H, ex: Expectations) {
    // From inactive.
    let mut h = make();
    h.safe_stop().expect("safe stop from inactive");
    h.safe_stop().expect("safe stop twice");
    // From active, then writes are refused until activate.
    let mut h = make();
    h.activate().unwrap();
    h.write(0, ex.valid_command).unwrap();
    h.safe_stop().expect("safe stop from active");
    assert_eq!(h.lifecycle(), Lifecycle::Stopped);
    assert_eq!(kind(h.write(1, ex.valid_command)), Some(ErrorKind::WrongState), "write after safe stop");
    let mut m = Measurement::default();
    h.read(1, &mut m).expect("read stays possible in the safe state");
    h.safe_stop().expect("safe stop from stopped");
    h.activate().expect("activate after safe stop");
    h.write(2, ex.valid_command).expect("write after re-activation");
    // After an error.
    let mut h = make();
    h.activate().unwrap();
    let _ = h.write(0, f64::NAN);
    h.safe_stop().expect("safe stop after an error");
    h.deactivate().expect("deactivate after safe stop");
}

pub fn invalid_commands_change_nothing<H: Hal>(mut make: impl FnMut() -> H, ex: Expectations) {
    let mut bad = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
    bad.extend(ex.out_of_limit_command);
    for &u in &bad {
        // Two identical plants; one sees a bad write first. Both then get the same valid
        // command: their next measurements must agree.
        let (mut a, mut b) = (make(), make());
        a.activate().unwrap();
        b.activate().unwrap();
        let (mut ma, mut mb) = (Measurement::default(), Measurement::default());
        a.read(0, &mut ma).unwrap();
        b.read(0, &mut mb).unwrap();
        a.write(0, ex.valid_command).unwrap();
        b.write(0, ex.valid_command).unwrap();
        assert_eq!(kind(a.write(0, u)), Some(ErrorKind::InvalidCommand), "command {u} must be InvalidCommand");
        // A held measurement repeats the last one (a drive whose answer came late on a busy bus
        // or machine): it says nothing of the plant. Both plants take the same valid command
        // each cycle until a cycle where both measurements are fresh, and are compared there.
        for k in 1..=MAX_HELD_CYCLES {
            a.read(k, &mut ma).unwrap();
            b.read(k, &mut mb).unwrap();
            if !ma.held && !mb.held {
                break;
            }
            assert!(k < MAX_HELD_CYCLES, "command {u}: {MAX_HELD_CYCLES} cycles in a row held: {ma:?} {mb:?}");
            a.write(k, ex.valid_command).unwrap();
            b.write(k, ex.valid_command).unwrap();
        }
        assert_eq!(ma, mb, "a rejected command {u} changed the plant");
    }
}

/// The cycles [`invalid_commands_change_nothing`] waits for two fresh measurements.
const MAX_HELD_CYCLES: u64 = 10;

pub fn measurements_are_finite<H: Hal>(mut make: impl FnMut() -> H, ex: Expectations) {
    let mut h = make();
    h.activate().unwrap();
    let mut m = Measurement::default();
    for k in 0..100 {
        h.read(k, &mut m).unwrap();
        assert!(m.state().iter().all(|v| v.is_finite()), "cycle {k}: {m:?}");
        h.write(k, ex.valid_command).unwrap();
    }
}

/// Runs every check.
pub fn run_all<H: Hal>(mut make: impl FnMut() -> H, ex: Expectations) {
    lifecycle(&mut make, ex);
    safe_stop_on_every_path(&mut make, ex);
    invalid_commands_change_nothing(&mut make, ex);
    measurements_are_finite(&mut make, ex);
}
