//! The control step allocates nothing: a counting global allocator with a per-thread count
//! (so other test threads cannot disturb it) over 10 000 steps of the whole loop and of the
//! controller on its bad-input and saturation paths.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded unchanged to the system allocator; only a counter is added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's layout, passed on (GlobalAlloc's contract).
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout (every allocation goes there).
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: as for dealloc; the arguments are passed on unchanged.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

fn load(name: &str) -> afc_config::Config {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(format!("{name}.toml"));
    afc_config::Config::load(p).unwrap()
}

#[test]
fn ten_thousand_steps_allocate_nothing() {
    for name in ["ex1-pendulum-thm1", "ex1-pendulum-thm2", "ex3-third-order-thm2"] {
        let mut sim = afc_sim::Simulation::new(&load(name));
        let mut sink = 0.0;
        let before = allocations();
        for _ in 0..10_000 {
            sink += sim.step().out.u;
        }
        assert_eq!(allocations() - before, 0, "{name}");
        assert!(sink.is_finite());
    }
}

#[test]
fn bad_input_and_saturation_paths_allocate_nothing() {
    let cfg = load("ex1-pendulum-thm2");
    let mut params = cfg.controller.clone();
    params.output_limit = Some(afcmac::OutputLimit { max_abs: 1.0, mode: afcmac::SaturationMode::Project });
    let mut ctrl = afcmac::Afcmac::new(&params).unwrap();
    let yd = [0.0, 0.0, 0.0];
    let before = allocations();
    let mut flags = 0;
    for k in 0..10_000 {
        let x = match k % 4 {
            0 => [f64::NAN, 0.0],
            1 => [-3.0, 0.0],
            2 => [1e300, -1e300],
            _ => [0.01, 0.0],
        };
        flags |= ctrl.step(&x, &yd).flags;
        flags |= ctrl.step(&x[..1], &yd).flags;
    }
    assert_eq!(allocations() - before, 0);
    assert_ne!(flags & afcmac::flags::NONFINITE_INPUT, 0);
    assert_ne!(flags & afcmac::flags::SATURATED, 0);
    assert_ne!(flags & afcmac::flags::BAD_LENGTH, 0);
}

#[test]
fn live_changes_between_steps_allocate_nothing() {
    // What the controller's loop does when a change arrives: new gains (Theorem 2's check
    // included) and a new reference signal, between two steps.
    let cfg = load("ex1-pendulum-thm2");
    let mut ctrl = cfg.build_controller();
    let mut reference = cfg.build_reference();
    reference.reserve_changes(64);
    let live = cfg.tuning.reference.expect("a square wave can be changed live");
    let signals: Vec<afcmac::Signal> =
        [(2, 1.5, 4.0), (1, 0.8, 10.0), (0, 0.3, 0.0)].iter().map(|&(k, a, p)| live.signal(k, a, p).unwrap()).collect();
    let mut x = [0.0, 0.0];
    let before = allocations();
    for k in 0..10_000u64 {
        if k % 200 == 100 {
            let g =
                afcmac::Gains { gamma1: 30.0 + (k / 200) as f64, gamma2: 0.05, sigma1: 0.5, sigma2: 0.01, beta: 1.0 };
            assert!(ctrl.set_gains(&g));
            // Theorem 2 broken: refused on the real-time path too, without allocating.
            assert!(!ctrl.set_gains(&afcmac::Gains { sigma1: 0.9, ..g }));
            assert!(reference.change_signal(k, signals[(k / 200) as usize % 3].clone()));
        }
        reference.seek(k);
        let out = ctrl.step(&x, &reference.derivatives());
        x[0] += 1e-4 * out.u.clamp(-1.0, 1.0);
    }
    assert_eq!(allocations() - before, 0);
    assert_eq!(reference.changes().len(), 50);
}
