//! A fixed single-producer, single-consumer ring of `Copy` items: the real-time thread pushes
//! (never allocates, locks or blocks; a full ring counts the item as dropped), another thread
//! pops. Used for what the loop hands to a slower writer (the HAL's fault record).

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

pub struct Ring<T: Copy, const N: usize> {
    slots: [UnsafeCell<MaybeUninit<T>>; N],
    /// Items pushed so far (the producer's), and popped so far (the consumer's).
    head: AtomicUsize,
    tail: AtomicUsize,
    dropped: AtomicU64,
}

// SAFETY: a slot is written only by the producer while it is outside [tail, head) and read only
// by the consumer while it is inside; the Release/Acquire pair on head and tail orders the data.
// One producer and one consumer at a time is the caller's contract (documented on push and pop).
unsafe impl<T: Copy + Send, const N: usize> Sync for Ring<T, N> {}

impl<T: Copy, const N: usize> std::fmt::Debug for Ring<T, N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ring").field("capacity", &N).field("dropped", &self.dropped()).finish_non_exhaustive()
    }
}

impl<T: Copy, const N: usize> Default for Ring<T, N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Copy, const N: usize> Ring<T, N> {
    pub fn new() -> Self {
        Ring {
            slots: std::array::from_fn(|_| UnsafeCell::new(MaybeUninit::uninit())),
            head: AtomicUsize::new(0),
            tail: AtomicUsize::new(0),
            dropped: AtomicU64::new(0),
        }
    }

    /// Adds `t` (from the one producer thread); `false`, and counted, when the ring is full.
    pub fn push(&self, t: T) -> bool {
        let head = self.head.load(Ordering::Relaxed);
        if head.wrapping_sub(self.tail.load(Ordering::Acquire)) >= N {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        // SAFETY: the slot is outside [tail, head): the consumer does not read it (see Sync).
        unsafe { (*self.slots[head % N].get()).write(t) };
        self.head.store(head.wrapping_add(1), Ordering::Release);
        true
    }

    /// Takes the oldest item (from the one consumer thread).
    pub fn pop(&self) -> Option<T> {
        let tail = self.tail.load(Ordering::Relaxed);
        if tail == self.head.load(Ordering::Acquire) {
            return None;
        }
        // SAFETY: the slot is inside [tail, head): written by the producer before its Release
        // store of head, which the Acquire load above saw.
        let t = unsafe { (*self.slots[tail % N].get()).assume_init() };
        self.tail.store(tail.wrapping_add(1), Ordering::Release);
        Some(t)
    }

    /// Items that did not fit.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn keeps_order_and_counts_what_did_not_fit() {
        let r: Ring<u32, 4> = Ring::new();
        for i in 0..6 {
            r.push(i);
        }
        assert_eq!(r.dropped(), 2);
        assert_eq!((0..5).map(|_| r.pop()).collect::<Vec<_>>(), [Some(0), Some(1), Some(2), Some(3), None]);
        // Wraps around.
        for i in 10..13 {
            assert!(r.push(i));
        }
        assert_eq!(r.pop(), Some(10));
    }

    #[test]
    fn one_producer_and_one_consumer_on_two_threads_lose_nothing_that_fit() {
        let r: Arc<Ring<u64, 64>> = Arc::new(Ring::new());
        let p = {
            let r = r.clone();
            std::thread::spawn(move || {
                let mut pushed = Vec::new();
                for i in 0..100_000u64 {
                    if r.push(i) {
                        pushed.push(i);
                    }
                }
                pushed
            })
        };
        let mut got = Vec::new();
        while !p.is_finished() {
            if let Some(v) = r.pop() {
                got.push(v);
            }
        }
        while let Some(v) = r.pop() {
            got.push(v);
        }
        let pushed = p.join().unwrap();
        assert_eq!(got, pushed, "every item that fit, in order");
        assert_eq!(pushed.len() as u64 + r.dropped(), 100_000);
    }
}
