//! A global allocator that counts the allocations made while the current thread is inside a
//! real-time section. The `afc` binary installs it; the roles mark their loops with
//! [`enter`]/[`leave`] and report [`count`], and a test asserts it stays zero.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

thread_local! {
    static IN_RT: Cell<bool> = const { Cell::new(false) };
}

static RT_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

/// The system allocator, counting allocations made inside real-time sections.
#[derive(Debug)]
pub struct CountingAlloc;

fn note() {
    // try_with: never panics, even during thread teardown.
    if IN_RT.try_with(|f| f.get()).unwrap_or(false) {
        RT_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Marks the current thread as inside its real-time section.
pub fn enter() {
    IN_RT.with(|f| f.set(true));
}

/// Marks the current thread as outside its real-time section.
pub fn leave() {
    IN_RT.with(|f| f.set(false));
}

/// Allocations made inside real-time sections so far (all threads).
pub fn count() -> u64 {
    RT_ALLOCATIONS.load(Ordering::Relaxed)
}
