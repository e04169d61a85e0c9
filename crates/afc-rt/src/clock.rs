//! Monotonic time in nanoseconds and the absolute-deadline loop clock.

/// CLOCK_MONOTONIC now, in ns.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// `ns` nanoseconds as a timespec.
fn timespec_of(ns: u64) -> libc::timespec {
    libc::timespec { tv_sec: (ns / 1_000_000_000) as libc::time_t, tv_nsec: (ns % 1_000_000_000) as _ }
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (returns at once if it has). Restarts after
/// signals, so only the deadline ends it.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = timespec_of(t_ns);
    loop {
        // SAFETY: valid pointers; a null remainder is allowed with TIMER_ABSTIME.
        let rc =
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut()) };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// What [`wait_readable_until`] saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readable {
    /// The descriptor can be read.
    Yes,
    /// The deadline passed first.
    Timeout,
    /// A signal arrived (a stop request, most likely): the caller decides.
    Interrupted,
}

/// Blocks until `fd` is readable or CLOCK_MONOTONIC reaches `deadline_ns`, whichever is first,
/// with the precision of the kernel's high-resolution timers (ppoll; for a SCHED_FIFO thread the
/// timer slack is zero). Unlike iceoryx2 0.10's own waits, which round to a jiffy or a
/// millisecond, a deadline 50 us ahead is a 50 us wait. No allocation; one system call.
pub fn wait_readable_until(fd: i32, deadline_ns: u64) -> Readable {
    let left = deadline_ns.saturating_sub(now_ns());
    let ts = timespec_of(left);
    let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid pollfd (nfds = 1) and a valid timespec on the stack; a null signal mask
    // leaves the mask unchanged. An invalid `fd` is reported in `revents` (POLLNVAL), not UB.
    let n = unsafe { libc::ppoll(&mut p, 1, &ts, core::ptr::null()) };
    // An error or hang-up on the descriptor also counts as readable: the caller's read reports it.
    match n {
        n if n > 0 => Readable::Yes,
        0 => Readable::Timeout,
        _ => Readable::Interrupted,
    }
}

/// A one-shot CLOCK_MONOTONIC timer (a timerfd), set to an absolute time ahead of the wait it
/// ends, so that the wait itself needs no timeout.
///
/// A `ppoll` timeout arms a kernel timer at each call and cancels it when the event comes first;
/// when that timer is the CPU's next one, both reprogram the CPU's timer hardware, and on a virtual
/// machine (TSC-deadline writes trap to the hypervisor) that is a VM exit each, on the round trip's
/// path (without them the shared-CPU round trip on the development VM is half as long, see
/// BENCHMARKS.md). Setting this timer costs the same, but at a time of the caller's choosing: after
/// a cycle rather than inside it.
#[derive(Debug)]
pub struct DeadlineTimer {
    fd: std::os::fd::OwnedFd,
}

impl DeadlineTimer {
    /// A timer, not set.
    pub fn new() -> std::io::Result<Self> {
        use std::os::fd::FromRawFd as _;
        // SAFETY: no pointers; the flags are valid for timerfd_create.
        let fd = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: `fd` was just returned by timerfd_create and is owned by nothing else.
        Ok(Self { fd: unsafe { std::os::fd::OwnedFd::from_raw_fd(fd) } })
    }

    /// Sets the timer to expire once at `at_ns` (CLOCK_MONOTONIC; a time already past expires at
    /// once). Replaces any earlier setting and clears an expiry not yet waited for.
    pub fn set(&self, at_ns: u64) -> std::io::Result<()> {
        use std::os::fd::AsRawFd as _;
        let spec = libc::itimerspec { it_interval: timespec_of(0), it_value: timespec_of(at_ns.max(1)) };
        // SAFETY: the timer's own open descriptor; `spec` is a valid itimerspec and a null old
        // value is allowed.
        if unsafe { libc::timerfd_settime(self.fd.as_raw_fd(), libc::TFD_TIMER_ABSTIME, &spec, core::ptr::null_mut()) }
            != 0
        {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }

    fn raw(&self) -> i32 {
        use std::os::fd::AsRawFd as _;
        self.fd.as_raw_fd()
    }
}

/// What [`wait_readable_or_expiry`] saw: either or both may be set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ready {
    /// The descriptor can be read.
    pub readable: bool,
    /// The timer has expired since it was last set.
    pub expired: bool,
}

/// Blocks until `fd` is readable or `timer` has expired since it was last set, with no timeout of
/// its own (so the wait arms and cancels no kernel timer); `None` if a signal came first.
pub fn wait_readable_or_expiry(fd: i32, timer: &DeadlineTimer) -> Option<Ready> {
    let mut p = [
        libc::pollfd { fd, events: libc::POLLIN, revents: 0 },
        libc::pollfd { fd: timer.raw(), events: libc::POLLIN, revents: 0 },
    ];
    // SAFETY: two valid pollfds (nfds = 2); a null timeout blocks and a null mask keeps the mask.
    let n = unsafe { libc::ppoll(p.as_mut_ptr(), 2, core::ptr::null(), core::ptr::null()) };
    // As in `wait_readable_until`, an error or hang-up counts as readable.
    (n > 0).then_some(Ready { readable: p[0].revents != 0, expired: p[1].revents != 0 })
}

/// CPU time (user + system) the calling thread has used, in ns (getrusage RUSAGE_THREAD).
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid out-pointer; CLOCK_THREAD_CPUTIME_ID always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time (user + system) the whole process has used, every thread, in ns.
pub fn process_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid out-pointer; CLOCK_PROCESS_CPUTIME_ID always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// A periodic clock: cycle `k` is due at `start + k * period`.
#[derive(Debug, Clone, Copy)]
pub struct LoopClock {
    start_ns: u64,
    period_ns: u64,
}

impl LoopClock {
    /// A clock whose cycle 0 is due `lead_ns` from now.
    pub fn starting_in(period_ns: u64, lead_ns: u64) -> Self {
        LoopClock { start_ns: now_ns() + lead_ns, period_ns }
    }
    /// A clock whose cycle `k` is due now: for resuming a count.
    pub fn at_cycle(period_ns: u64, k: u64) -> Self {
        LoopClock { start_ns: now_ns().saturating_sub(k * period_ns), period_ns }
    }
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
    pub fn due_ns(&self, k: u64) -> u64 {
        self.start_ns + k * self.period_ns
    }
    /// Sleeps until cycle `k` is due; returns the wake-up latency (now - due) in ns.
    pub fn wait(&self, k: u64) -> u64 {
        let due = self.due_ns(k);
        sleep_until_ns(due);
        now_ns().saturating_sub(due)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_readable_descriptor_returns_at_once_and_a_silent_one_at_its_deadline() {
        let mut fds = [0; 2];
        // SAFETY: a valid array of two ints for pipe(2) to fill.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        let (r, w) = (fds[0], fds[1]);
        let due = now_ns() + 2_000_000;
        assert_eq!(wait_readable_until(r, due), Readable::Timeout);
        assert!(now_ns() >= due, "returned before the deadline");
        // SAFETY: writes one byte from a valid buffer to the pipe's open write end.
        assert_eq!(unsafe { libc::write(w, [1u8].as_ptr().cast(), 1) }, 1);
        assert_eq!(wait_readable_until(r, now_ns() + 10_000_000_000), Readable::Yes);
        // A deadline in the past does not block.
        let mut buf = [0u8; 1];
        // SAFETY: reads one byte into a valid buffer from the pipe's open read end.
        assert_eq!(unsafe { libc::read(r, buf.as_mut_ptr().cast(), 1) }, 1);
        assert_eq!(wait_readable_until(r, 0), Readable::Timeout);
        let t = thread_cpu_ns();
        let mut x = 0u64;
        for i in 0..1_000_000u64 {
            x = x.wrapping_mul(31).wrapping_add(i);
        }
        std::hint::black_box(x);
        assert!(thread_cpu_ns() > t, "CPU time does not advance");
        // SAFETY: closing the two descriptors pipe(2) opened, once each.
        unsafe {
            libc::close(r);
            libc::close(w);
        }
    }

    #[test]
    fn a_deadline_timer_ends_a_silent_wait_at_its_time_and_a_new_setting_replaces_an_expiry() {
        let mut fds = [0; 2];
        // SAFETY: a valid array of two ints for pipe(2) to fill.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        let (r, w) = (fds[0], fds[1]);
        let t = DeadlineTimer::new().unwrap();
        // Nothing to read: the timer ends the wait, never before its time.
        let at = now_ns() + 2_000_000;
        t.set(at).unwrap();
        assert_eq!(wait_readable_or_expiry(r, &t).unwrap(), Ready { readable: false, expired: true });
        assert!(now_ns() >= at, "woke before the timer's time");
        // The expiry stays until the timer is set again; setting it far ahead clears it.
        assert!(wait_readable_or_expiry(r, &t).unwrap().expired);
        t.set(now_ns() + 60_000_000_000).unwrap();
        // A readable descriptor ends the wait, the timer not expired.
        // SAFETY: writes one byte from a valid buffer to the pipe's open write end.
        assert_eq!(unsafe { libc::write(w, [1u8].as_ptr().cast(), 1) }, 1);
        assert_eq!(wait_readable_or_expiry(r, &t).unwrap(), Ready { readable: true, expired: false });
        // A time already past expires at once.
        t.set(1).unwrap();
        assert!(wait_readable_or_expiry(-1, &t).unwrap().expired);
        // SAFETY: closing the two descriptors pipe(2) opened, once each.
        unsafe {
            libc::close(r);
            libc::close(w);
        }
    }

    #[test]
    fn the_clock_never_wakes_early() {
        // Behaviour, not timing: a wake-up is never before its deadline, and deadlines advance
        // by exactly one period per cycle (no drift by construction).
        let c = LoopClock::starting_in(200_000, 100_000);
        for k in 0..20 {
            let due = c.due_ns(k);
            c.wait(k);
            assert!(now_ns() >= due);
            assert_eq!(c.due_ns(k + 1) - due, 200_000);
        }
    }
}
