//! Putting the current thread into real-time operation: memory locked and prefaulted, pinned to
//! a CPU, SCHED_FIFO. Each step that fails for lack of privilege becomes a warning.

use thread_priority::{
    RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    set_thread_priority_and_policy, thread_native_id,
};

/// What a real-time thread asks for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// SCHED_FIFO priority (1..=99), or none to stay SCHED_OTHER.
    pub fifo_priority: Option<u8>,
    /// The CPU to pin to.
    pub cpu: Option<usize>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE) and prefault the stack.
    pub lock_memory: bool,
}

/// What was achieved.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtOutcome {
    pub fifo: bool,
    pub pinned: bool,
    pub locked: bool,
    pub warnings: Vec<String>,
}

/// Applies `req` to the calling thread.
pub fn apply(req: &RtRequest) -> RtOutcome {
    let mut out = RtOutcome::default();
    if req.lock_memory {
        // SAFETY: mlockall(2) takes flags only and touches no memory of ours; failure is a return code.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            out.locked = true;
            prefault_stack();
        } else {
            out.warnings.push(format!(
                "mlockall failed ({}): page faults may add latency (needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)",
                std::io::Error::last_os_error()
            ));
        }
    }
    if let Some(cpu) = req.cpu {
        let ids = core_affinity::get_core_ids().unwrap_or_default();
        if ids.iter().any(|c| c.id == cpu) && core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
            out.pinned = true;
        } else {
            out.warnings.push(format!(
                "could not pin to CPU {cpu} (available: {:?})",
                ids.iter().map(|c| c.id).collect::<Vec<_>>()
            ));
        }
    }
    if let Some(p) = req.fifo_priority {
        let policy = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
        match set_thread_priority_and_policy(thread_native_id(), ThreadPriority::Crossplatform(ThreadPriorityValue::try_from(p).unwrap_or(ThreadPriorityValue::MAX)), policy) {
            Ok(()) => out.fifo = true,
            Err(e) => out.warnings.push(format!(
                "SCHED_FIFO {p} refused ({e:?}): running without real-time scheduling (needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {p})"
            )),
        }
    }
    out
}

/// Touches 256 KiB of stack so that its pages are resident before the loop starts.
pub fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    for i in (0..buf.len()).step_by(4096) {
        // Volatile, so the writes are not optimised away.
        // SAFETY: `&mut buf[i]` is a valid, aligned, exclusive pointer into the local array.
        unsafe { core::ptr::write_volatile(&mut buf[i], 1) };
    }
    core::hint::black_box(&buf);
}

/// The CPUs the calling thread may run on (its affinity mask).
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity(2) fills at most its size.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    // SAFETY: `set` is a valid, writable cpu_set_t of the size passed.
    if unsafe { libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) } != 0 {
        return Vec::new();
    }
    // SAFETY: CPU_ISSET reads the set within its bounds (c < CPU_SETSIZE).
    (0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect()
}

/// The calling thread's scheduling policy and priority, as the kernel reports them.
pub fn current_policy() -> (String, i32) {
    // SAFETY: sched_getscheduler(2) on the calling thread (pid 0) reads no memory of ours.
    let policy = unsafe { libc::sched_getscheduler(0) };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid, writable sched_param the call fills.
    unsafe { libc::sched_getparam(0, &mut param) };
    let name = match policy {
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "unknown",
    };
    (name.into(), param.sched_priority)
}
