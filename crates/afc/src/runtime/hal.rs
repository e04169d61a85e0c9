//! `afc hal CONFIG`: owns the period. Each cycle it reads the plant, publishes the state, waits
//! for this cycle's command until the deadline, then writes it (or holds the last one, or makes
//! the safe reaction). One policy, one counter: up to `hal.max_misses` consecutive misses hold
//! the last command; the next one makes the safe reaction. A dead or stalled controller is
//! simply a run of misses.
//!
//! Architecture invariant: the cycle loop does not allocate, lock or log. Its records (miss
//! runs, faults) are preallocated; node supervision (iceoryx2's node list, dead-node clean-up)
//! runs on a separate thread and reaches the loop through atomics.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, SystemTime};

use afc_config::{Config, Resume, SafeReaction};
use afc_hal::{Hal, HalError, Measurement};
use afc_ipc::iceoryx2::port::update_connections::UpdateConnections as _;
use afc_ipc::iceoryx2::service::port_factory::PortFactory as _;
use afc_ipc::{CommandSample, HalStatus, PROTOCOL_VERSION, ServiceSettings, StateSample, hal_flags};
use afc_rt::clock::{LoopClock, now_ns};
use afc_rt::latency::{Latency, Stats};
use afc_rt::{alloc_count, signals};
use afc_sim::{Summary, summary_builder_for};
use anyhow::{Context, Result, bail};
use hal_can::master::{CanHal, Counters, MasterFault};
use hal_can::monitor::{Monitor, MonitorReport, MonitorSettings};
use hal_sim::SimHal;
use serde::Serialize;

use super::{RoleArgs, ready, realtime_setup, write_report};

#[derive(Debug, Clone, clap::Args)]
pub struct HalArgs {
    #[command(flatten)]
    pub role: RoleArgs,
    /// Cycles to run [default: the config's run length]; 0 runs until stopped (deployments).
    #[arg(long)]
    pub cycles: Option<u64>,
    /// Timing audits: alternate blocks of this many periods of the pipeline with as many of a
    /// bare clock_nanosleep loop (the machine's floor), so both see the same machine. The
    /// pipeline's cycles stay consecutive; 0 turns it off.
    #[arg(long, default_value_t = 0)]
    pub floor_block: u64,
    /// CAN backend: never enable the drive's power stage (controlword 0x0000, torque 0), for
    /// timing audits of the bus with the motor safe. The loop runs as usual.
    #[arg(long)]
    pub no_energise: bool,
}

/// The backends behind one type, so the loop is the same for both.
#[derive(Debug)]
// One per process, built once: the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
enum Backend {
    Sim(SimHal),
    Can(CanHal),
}

impl Hal for Backend {
    type Error = afc_hal::Error;
    fn activate(&mut self) -> Result<(), Self::Error> {
        match self {
            Backend::Sim(h) => h.activate(),
            Backend::Can(h) => h.activate(),
        }
    }
    fn read(&mut self, cycle: u64, out: &mut Measurement) -> Result<(), Self::Error> {
        match self {
            Backend::Sim(h) => h.read(cycle, out),
            Backend::Can(h) => h.read(cycle, out),
        }
    }
    fn write(&mut self, cycle: u64, u: f64) -> Result<(), Self::Error> {
        match self {
            Backend::Sim(h) => h.write(cycle, u),
            Backend::Can(h) => h.write(cycle, u),
        }
    }
    fn safe_stop(&mut self) -> Result<(), Self::Error> {
        match self {
            Backend::Sim(h) => h.safe_stop(),
            Backend::Can(h) => h.safe_stop(),
        }
    }
    fn deactivate(&mut self) -> Result<(), Self::Error> {
        match self {
            Backend::Sim(h) => h.deactivate(),
            Backend::Can(h) => h.deactivate(),
        }
    }
    fn lifecycle(&self) -> afc_hal::Lifecycle {
        match self {
            Backend::Sim(h) => h.lifecycle(),
            Backend::Can(h) => h.lifecycle(),
        }
    }
}

/// The CAN backend's part of the report.
#[derive(Debug, Serialize)]
pub struct CanReport {
    pub iface: String,
    pub node_id: u8,
    pub energised: bool,
    pub counters: Counters,
    /// The first reason the master stopped trusting the drive.
    pub first_fault: Option<MasterFault>,
    pub drive_state: String,
    pub statusword: u16,
    /// Bus timing from kernel timestamps (`can.monitor`, `can.trace`, audits).
    pub monitor: Option<MonitorReport>,
}

/// Why the HAL made its safe reaction (or stopped).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Cause {
    /// More than `max_misses` consecutive commands missed their deadline.
    CommandsMissed,
    /// A command was NaN, infinite or beyond `hal.command_limit`.
    InvalidCommand,
    /// The measurement was NaN, infinite or beyond `hal.measurement_limit`.
    InvalidMeasurement,
    /// The backend reported an error.
    BackendError,
    /// Lockstep: no command for `hal.stall_timeout`.
    Stalled,
    /// The HAL itself woke after a cycle's deadline: the overdue cycles were skipped (each is a
    /// miss, with the last command held), and the run of misses grew past `max_misses`.
    Overrun,
    /// Commands are back and the loop applies them again.
    Resumed,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Fault {
    pub cycle: u64,
    pub cause: Cause,
    pub reaction: &'static str,
}

/// A run of consecutive missed cycles.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MissRun {
    pub first: u64,
    pub count: u64,
}

#[derive(Debug, Serialize)]
pub struct HalReport {
    pub deployment: String,
    pub lockstep: bool,
    pub cycles: u64,
    pub last_seq: Option<u64>,
    pub period_s: f64,
    pub deadline_misses: u64,
    /// Of the misses, cycles skipped because the HAL woke too late for them.
    pub overrun_cycles: u64,
    pub miss_runs: Vec<MissRun>,
    pub miss_runs_dropped: u64,
    /// Cycles whose command arrived after its deadline (discarded; each of these cycles is a
    /// miss). With the controller's own gaps, they account for every miss.
    pub late_answers: Vec<u64>,
    /// Late answers too late for their due time to be known (see `DUE_RING`): not in `end_to_end`.
    pub late_answers_unmeasured: u64,
    pub faults: Vec<Fault>,
    pub faults_dropped: u64,
    pub commands_applied: u64,
    /// Cycles during which the logger's node was dead or absent (a status flag, nothing more).
    pub cycles_logger_dead: u64,
    pub summary: Summary,
    pub wakeup: Stats,
    /// State published to command received, minus the controller's compute time.
    pub ipc: Stats,
    pub compute: Stats,
    /// State published to command received (the round trip, compute included).
    pub round_trip: Stats,
    /// Time spent publishing the state and the status in one cycle.
    pub publish: Stats,
    /// State published to the controller's receipt.
    pub state_to_controller: Stats,
    /// Command published to the HAL's receipt.
    pub command_back: Stats,
    /// The cycle's due time to the command's receipt, late answers included.
    pub end_to_end: Stats,
    /// Wake-up latency of the bare loop in the floor blocks (audits only).
    pub floor_wakeup: Stats,
    /// Pipeline cycles the HAL executed (cycles minus the skipped overdue ones).
    pub pipeline_ticks: u64,
    /// Late wake-ups that made the HAL skip cycles (each is also a wake-up sample).
    pub overrun_events: u64,
    pub floor_ticks: u64,
    pub floor_block: u64,
    pub latency_log: String,
    pub sched_policy: String,
    pub sched_priority: i32,
    pub rt_allocations: u64,
    pub rt_pool_allocations: u64,
    pub stopped_by_signal: Option<i32>,
    pub can: Option<CanReport>,
}

const MAX_RECORDS: usize = 65536;
/// Due times kept for late answers: an answer later than this many cycles (a controller held up
/// for seconds) is counted in `late_answers_unmeasured` instead of the end-to-end histogram.
const DUE_RING: usize = 4096;

fn reaction_name(r: SafeReaction) -> &'static str {
    match r {
        SafeReaction::ZeroTorque => "zero_torque",
        SafeReaction::Hold => "hold",
        SafeReaction::QuickStop => "quick_stop",
    }
}

pub fn run(args: HalArgs) -> Result<()> {
    signals::install();
    let cfg = Config::load(&args.role.config)?;
    let rt = &cfg.runtime;
    let lockstep = args.role.lockstep;
    let cycles = match args.cycles.unwrap_or(cfg.run.steps) {
        0 => u64::MAX,
        n => n,
    };
    let period = cfg.run.sample_period;
    let period_ns = (period * 1e9).round() as u64;
    let deadline_ns = (rt.deadline * period * 1e9) as u64;
    let stall_ns = (rt.stall_timeout * 1e9) as u64;

    let is_can = rt.hal_backend == "can";
    let mut hal = if is_can {
        let s = super::master_settings(&cfg, lockstep, !args.no_energise);
        Backend::Can(CanHal::open(s).map_err(|e| anyhow::anyhow!("{e} (is the interface up? see README: CAN set-up)"))?)
    } else {
        Backend::Sim(SimHal::new(cfg.build_plant(), period, cfg.run.substeps, cfg.run.command_delay, rt.command_limit))
    };
    let node = afc_ipc::node(&rt.deployment, "hal")?;
    let services = afc_ipc::open_services(&node, &rt.deployment, ServiceSettings { max_buffer: rt.logger_buffer })?;
    let state_pub = services.state.publisher_builder().create().context("state publisher")?;
    let status_pub = services.status.publisher_builder().create().context("status publisher")?;
    let cmd_sub = services.command.subscriber_builder().buffer_size(16).create().context("command subscriber")?;
    let notifier = services.state_event.notifier_builder().create().context("state notifier")?;

    // Node supervision (and systemd's watchdog) off the real-time thread.
    let flags = Arc::new(AtomicU32::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let alive = Arc::new(AtomicU64::new(0));
    let watcher = {
        let (flags, done, alive, deployment) = (flags.clone(), done.clone(), alive.clone(), rt.deployment.clone());
        std::thread::Builder::new()
            .name("hal-supervise".into())
            .spawn(move || supervise(&deployment, &flags, &done, &alive))?
    };

    // Wait for the controller's ports before the first cycle, so cycle 0 is not a miss.
    let t0 = std::time::Instant::now();
    while services.command.dynamic_config().number_of_publishers() == 0
        || services.state.dynamic_config().number_of_subscribers() == 0
    {
        if signals::stop_requested() {
            bail!("stopped before the controller connected");
        }
        if t0.elapsed() > Duration::from_secs_f64(cfg.runtime.ready_timeout) {
            bail!("no controller connected to deployment `{}` within {} s", rt.deployment, cfg.runtime.ready_timeout);
        }
        std::thread::sleep(Duration::from_millis(2));
    }

    eprint!("{}", afc_rt::preflight::report(rt.hal_priority));
    let rt_out = realtime_setup(
        "hal",
        &afc_rt::setup::RtRequest { fifo_priority: rt.hal_priority, cpu: rt.hal_cpu, lock_memory: rt.lock_memory },
    );
    // The bus monitor's thread inherits the loop's scheduling, so it keeps up with the bus.
    let monitor = if is_can && (rt.can.monitor || rt.can.trace || args.role.lockstep || args.floor_block > 0) {
        std::fs::create_dir_all(&args.role.out)?;
        Some(Monitor::start(MonitorSettings {
            iface: rt.can.iface.clone(),
            node: rt.can.node_id,
            master_node: rt.can.master_node_id,
            sync_id: rt.can.sync_cob_id,
            period: Duration::from_nanos(period_ns),
            trace: rt.can.trace.then(|| args.role.out.join("can.log")),
        })?)
    } else {
        None
    };
    let (policy, prio) = afc_rt::setup::current_policy();
    if rt.require_realtime && !lockstep && !rt_out.fifo {
        bail!(
            "refusing to activate the plant without real-time scheduling (hal.require_realtime): SCHED_FIFO {} was refused \
             ({}). Grant CAP_SYS_NICE (or RLIMIT_RTPRIO), or set hal.require_realtime = false to run best-effort",
            rt.hal_priority.map_or("-".to_string(), |p| p.to_string()),
            rt_out.warnings.join("; ")
        );
    }

    match &mut hal {
        Backend::Can(h) => h.activate_detailed().map_err(|e| {
            anyhow::anyhow!("activating the CAN drive (node {} on {}): {e}", rt.can.node_id, rt.can.iface)
        })?,
        h => h.activate().map_err(|e| anyhow::anyhow!("activating the HAL: {:?}", e.kind()))?,
    }
    let mut wakeup = Latency::new("wakeup");
    let mut ipc = Latency::new("ipc");
    let mut compute = Latency::new("compute");
    let mut to_ctrl = Latency::new("state_to_controller");
    let mut rtt = Latency::new("round_trip");
    let mut publish = Latency::new("publish");
    let mut back = Latency::new("command_back");
    let mut e2e = Latency::new("end_to_end");
    let mut floor = Latency::new("floor_wakeup");
    let (mut pipeline_ticks, mut floor_ticks, mut tick, mut overrun_events) = (0u64, 0u64, 0u64, 0u64);
    // Due times of the last cycles, for the end-to-end latency of late answers.
    let mut due_of = vec![0u64; DUE_RING];
    let mut late_unmeasured = 0u64;
    let floor_block = if lockstep { 0 } else { args.floor_block };
    let mut miss_runs: Vec<MissRun> = Vec::with_capacity(MAX_RECORDS);
    let mut faults: Vec<Fault> = Vec::with_capacity(MAX_RECORDS);
    let mut late_answers: Vec<u64> = Vec::with_capacity(MAX_RECORDS);
    let (mut miss_runs_dropped, mut faults_dropped) = (0u64, 0u64);
    let mut summary = summary_builder_for(&cfg, cycles);
    let mut m = Measurement::default();
    let (mut misses, mut consecutive, mut applied, mut overruns, mut index) = (0u64, 0u32, 0u64, 0u64, 0u64);
    let mut last_u = 0.0;
    let mut last_cmd_seq = 0u64;
    let mut in_safe = false;
    let mut last_seq = None;
    let base_flags = if is_can { 0 } else { hal_flags::SIMULATED } | if lockstep { hal_flags::LOCKSTEP } else { 0 };
    let started = SystemTime::now();
    let start_mono = now_ns();
    let clock = LoopClock::starting_in(period_ns, 2_000_000);

    let mut fault = |faults: &mut Vec<Fault>, cycle, cause, reaction| {
        if faults.len() < faults.capacity() {
            faults.push(Fault { cycle, cause, reaction });
        } else {
            faults_dropped += 1;
        }
    };

    // Connect to the subscribers now (it allocates), not inside the first send.
    let _ = state_pub.update_connections();
    let _ = status_pub.update_connections();
    ready("hal");
    super::sd_notify("READY=1");
    alloc_count::enter();
    let mut logger_dead = 0u64;
    let mut after_overrun = false;
    let mut k = 0u64;
    while k < cycles {
        if signals::stop_requested() {
            break;
        }
        if floor_block > 0 && (tick / floor_block) % 2 == 1 {
            // A floor tick: the bare loop, nothing else.
            let wake = clock.wait(tick);
            floor.record(wake);
            floor_ticks += 1;
            tick += 1 + wake / period_ns;
            continue;
        }
        let wake = if lockstep { 0 } else { clock.wait(tick) };
        let mut flags_now = base_flags | flags.load(Ordering::Relaxed);
        if after_overrun && !lockstep {
            flags_now |= hal_flags::OVERRUN;
        }
        if !lockstep {
            wakeup.record(wake);
            // Woken after this cycle's deadline: the cycles that are already over are skipped.
            // The plant ran through them with the last command held, so each is a miss; the
            // loop then waits for the first cycle whose deadline is still ahead.
            let overdue =
                (wake.saturating_sub(deadline_ns) / period_ns + u64::from(wake > deadline_ns)).min(cycles - k);
            if overdue > 0 {
                for j in k..k + overdue {
                    record_miss(&mut miss_runs, &mut miss_runs_dropped, j);
                }
                misses += overdue;
                overruns += overdue;
                overrun_events += 1;
                consecutive = consecutive.saturating_add(overdue as u32);
                if consecutive > rt.max_misses && !in_safe {
                    fault(&mut faults, k + overdue - 1, Cause::Overrun, reaction_name(rt.safe_reaction));
                    safe_reaction(&mut hal, rt.safe_reaction, last_u);
                    in_safe = true;
                }
                k += overdue;
                tick += overdue;
                after_overrun = true;
                continue;
            }
        }
        pipeline_ticks += 1;
        after_overrun = false;
        if flags_now & hal_flags::LOGGER_DEAD != 0 {
            logger_dead += 1;
        }
        let read_ok = hal.read(k, &mut m).is_ok();
        let valid = read_ok && m.state().iter().all(|v| v.is_finite() && v.abs() <= rt.measurement_limit);
        let mut state = StateSample {
            version: PROTOCOL_VERSION,
            seq: k,
            index,
            t_mono_ns: now_ns(),
            order: m.order as u32,
            ..StateSample::default()
        };
        state.x[..m.order].copy_from_slice(m.state());
        if !valid {
            flags_now |= hal_flags::MEASUREMENT_INVALID;
            if !in_safe {
                fault(
                    &mut faults,
                    k,
                    if read_ok { Cause::InvalidMeasurement } else { Cause::BackendError },
                    reaction_name(rt.safe_reaction),
                );
                safe_reaction(&mut hal, rt.safe_reaction, last_u);
                in_safe = true;
            }
        }
        state.hal_flags = flags_now | if in_safe { hal_flags::SAFE_REACTION } else { 0 };
        let t_send = now_ns();
        let _ = state_pub.send_copy(state);
        if rt.wait == afc_config::Wait::Event {
            let _ = notifier.notify();
        }
        let t_pub = now_ns();
        let due = if lockstep { t_pub } else { clock.due_ns(tick) };
        due_of[(k % DUE_RING as u64) as usize] = due;
        let deadline = if lockstep { t_pub + stall_ns } else { due + deadline_ns };

        // Wait for this cycle's command; older ones (late answers) are discarded.
        let mut got: Option<CommandSample> = None;
        loop {
            while let Ok(Some(s)) = cmd_sub.receive() {
                if s.version != PROTOCOL_VERSION {
                    continue;
                }
                if s.seq == k {
                    got = Some(*s);
                } else if s.seq < k {
                    if late_answers.len() < late_answers.capacity() {
                        late_answers.push(s.seq);
                    }
                    // To its publication: the HAL reads a late answer only at its next cycle,
                    // which may be a floor block later.
                    if k - s.seq < DUE_RING as u64 && !lockstep {
                        e2e.record(s.t_mono_ns.saturating_sub(due_of[(s.seq % DUE_RING as u64) as usize]));
                    } else if !lockstep {
                        late_unmeasured += 1;
                    }
                }
            }
            if got.is_some() || now_ns() >= deadline || signals::stop_requested() {
                break;
            }
            core::hint::spin_loop();
        }

        let mut status =
            HalStatus { version: PROTOCOL_VERSION, seq: k, index, wakeup_ns: wake, ..HalStatus::default() };
        match got {
            Some(c) => {
                let t_rx = now_ns();
                ipc.record(t_rx.saturating_sub(t_pub).saturating_sub(c.compute_ns));
                compute.record(c.compute_ns);
                rtt.record(t_rx.saturating_sub(t_pub));
                to_ctrl.record(c.t_rx_mono_ns.saturating_sub(state.t_mono_ns));
                back.record(t_rx.saturating_sub(c.t_mono_ns));
                e2e.record(t_rx.saturating_sub(due));
                status.ipc_ns = t_rx.saturating_sub(t_pub);
                consecutive = 0;
                if !(c.u.is_finite() && c.u.abs() <= rt.command_limit) {
                    if !in_safe {
                        fault(&mut faults, k, Cause::InvalidCommand, reaction_name(rt.safe_reaction));
                        safe_reaction(&mut hal, rt.safe_reaction, last_u);
                        in_safe = true;
                    }
                } else {
                    summary.push(k, c.e, c.u, c.d_hat, c.w_norm);
                    if in_safe && valid {
                        let rearmed = match rt.resume {
                            Resume::Auto => true,
                            Resume::Rearm => signals::take_rearm(),
                        };
                        if rearmed {
                            let _ = hal.activate();
                            fault(&mut faults, k, Cause::Resumed, "apply commands");
                            in_safe = false;
                        }
                    }
                    if !in_safe {
                        match hal.write(k, c.u) {
                            Ok(()) => {
                                last_u = c.u;
                                last_cmd_seq = c.seq;
                                applied += 1;
                            }
                            // The backend's own limit (a drive's torque limit): as out of range here.
                            Err(e) => {
                                let cause = if e.kind() == afc_hal::ErrorKind::InvalidCommand {
                                    Cause::InvalidCommand
                                } else {
                                    Cause::BackendError
                                };
                                fault(&mut faults, k, cause, reaction_name(rt.safe_reaction));
                                safe_reaction(&mut hal, rt.safe_reaction, last_u);
                                in_safe = true;
                            }
                        }
                    }
                }
            }
            None if signals::stop_requested() => {
                // Stopped while waiting: not a miss, the loop ends.
                last_seq = Some(k);
                break;
            }
            None => {
                if lockstep {
                    fault(&mut faults, k, Cause::Stalled, reaction_name(rt.safe_reaction));
                    safe_reaction(&mut hal, rt.safe_reaction, last_u);
                    misses += 1;
                    record_miss(&mut miss_runs, &mut miss_runs_dropped, k);
                    last_seq = Some(k);
                    break;
                }
                misses += 1;
                consecutive += 1;
                record_miss(&mut miss_runs, &mut miss_runs_dropped, k);
                if consecutive <= rt.max_misses && !in_safe {
                    let _ = hal.write(k, last_u);
                    status.hal_flags |= hal_flags::COMMAND_HELD;
                } else if !in_safe {
                    fault(&mut faults, k, Cause::CommandsMissed, reaction_name(rt.safe_reaction));
                    safe_reaction(&mut hal, rt.safe_reaction, last_u);
                    in_safe = true;
                }
            }
        }
        status.hal_flags |= state.hal_flags | if in_safe { hal_flags::SAFE_REACTION } else { 0 };
        if in_safe && rt.resume == Resume::Rearm {
            status.hal_flags |= hal_flags::AWAITING_REARM;
        }
        status.applied_u = if in_safe && rt.safe_reaction != SafeReaction::Hold { 0.0 } else { last_u };
        status.command_seq = last_cmd_seq;
        status.misses_total = misses;
        status.consecutive_misses = consecutive;
        status.faults = faults.len() as u32;
        let t_status = now_ns();
        let _ = status_pub.send_copy(status);
        let publishing = (t_pub - t_send) + (now_ns() - t_status);
        publish.record(publishing);
        last_seq = Some(k);
        index += 1;
        k += 1;
        tick += 1;
        alive.store(k, Ordering::Relaxed);
    }
    alloc_count::leave();
    let elapsed = Duration::from_nanos(now_ns() - start_mono);
    // An answer to the last cycle that came after its deadline is still in flight: collect it,
    // so every miss is accounted for.
    let until = now_ns() + 20_000_000;
    while now_ns() < until {
        while let Ok(Some(s)) = cmd_sub.receive() {
            if s.version == PROTOCOL_VERSION && last_seq.is_some_and(|l| s.seq <= l) {
                late_answers.push(s.seq);
                if k - s.seq < DUE_RING as u64 && !lockstep {
                    e2e.record(s.t_mono_ns.saturating_sub(due_of[(s.seq % DUE_RING as u64) as usize]));
                } else if !lockstep {
                    late_unmeasured += 1;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let _ = hal.safe_stop();
    let _ = hal.deactivate();
    let monitor = match monitor {
        Some(m) => Some(m.finish().context("the CAN bus monitor")?),
        None => None,
    };
    let can = match &hal {
        Backend::Can(h) => {
            if let Some(f) = h.last_fault() {
                eprintln!("afc hal: CAN drive: first fault {f:?} (drive state {:?})", h.drive_state());
            }
            Some(CanReport {
                iface: rt.can.iface.clone(),
                node_id: rt.can.node_id,
                energised: !args.no_energise,
                counters: *h.counters(),
                first_fault: h.last_fault(),
                drive_state: format!("{:?}", h.drive_state()),
                statusword: h.statusword(),
                monitor: monitor.as_ref().map(|m| m.report.clone()),
            })
        }
        Backend::Sim(_) => None,
    };
    drop(hal);
    done.store(true, Ordering::SeqCst);
    let _ = watcher.join();

    let dir = &args.role.out;
    std::fs::create_dir_all(dir)?;
    let log_path = dir.join("hal-latency.hlog");
    afc_rt::latency::write_log(
        &log_path,
        started,
        elapsed,
        &[&wakeup, &ipc, &compute, &rtt, &to_ctrl, &back, &e2e, &floor]
            .into_iter()
            .chain(monitor.iter().flat_map(|m| m.histograms.iter()))
            .collect::<Vec<_>>(),
    )
    .with_context(|| format!("writing {}", log_path.display()))?;
    let report = HalReport {
        deployment: rt.deployment.clone(),
        lockstep,
        // Cycles covered, those skipped after a late wake-up at the very end included.
        cycles: k.max(last_seq.map_or(0, |s| s + 1)),
        last_seq,
        period_s: period,
        deadline_misses: misses,
        overrun_cycles: overruns,
        miss_runs,
        miss_runs_dropped,
        late_answers,
        late_answers_unmeasured: late_unmeasured,
        faults,
        faults_dropped,
        commands_applied: applied,
        cycles_logger_dead: logger_dead,
        summary: summary.finish(elapsed.as_secs_f64()),
        wakeup: wakeup.stats(),
        ipc: ipc.stats(),
        compute: compute.stats(),
        round_trip: rtt.stats(),
        publish: publish.stats(),
        state_to_controller: to_ctrl.stats(),
        command_back: back.stats(),
        end_to_end: e2e.stats(),
        floor_wakeup: floor.stats(),
        pipeline_ticks,
        overrun_events,
        floor_ticks,
        floor_block,
        latency_log: log_path.display().to_string(),
        sched_policy: policy,
        sched_priority: prio,
        rt_allocations: alloc_count::count(),
        rt_pool_allocations: alloc_count::pooled(),
        stopped_by_signal: signals::stop_signal(),
        can,
    };
    write_report(dir, "hal-report.json", &report)?;
    Ok(())
}

fn record_miss(runs: &mut Vec<MissRun>, dropped: &mut u64, k: u64) {
    if let Some(last) = runs.last_mut()
        && last.first + last.count == k
    {
        last.count += 1;
        return;
    }
    if runs.len() < runs.capacity() {
        runs.push(MissRun { first: k, count: 1 });
    } else {
        *dropped += 1;
    }
}

fn safe_reaction(hal: &mut impl Hal, reaction: SafeReaction, last_u: f64) {
    match reaction {
        // Hold: keep the last good command, for a load that gravity pulls.
        SafeReaction::Hold => {
            let _ = hal.write(0, last_u);
        }
        SafeReaction::ZeroTorque | SafeReaction::QuickStop => {
            let _ = hal.safe_stop();
        }
    }
}

/// Every 50 ms: which of the deployment's nodes are alive, clean-up of dead ones, and systemd's
/// watchdog, fed only while the loop makes progress (or has not started yet).
fn supervise(deployment: &str, flags: &AtomicU32, done: &AtomicBool, alive: &AtomicU64) {
    let mut last = u64::MAX;
    while !done.load(Ordering::SeqCst) {
        let now = alive.load(Ordering::Relaxed);
        if now != last || now == 0 {
            super::sd_notify("WATCHDOG=1");
        }
        last = now;
        if let Ok((alive, dead)) = afc_ipc::list_nodes(deployment) {
            let mut f = 0;
            if !alive.iter().any(|n| n == "afc-logger") {
                f |= hal_flags::LOGGER_DEAD;
            }
            if !alive.iter().any(|n| n == "afc-controller") {
                f |= hal_flags::CONTROLLER_DEAD;
            }
            flags.store(f, Ordering::Relaxed);
            if !dead.is_empty() {
                let _ = afc_ipc::clean_dead_nodes(deployment);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
