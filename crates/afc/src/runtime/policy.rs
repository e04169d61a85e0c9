//! The HAL's cycle policy, as a pure type: what one cycle saw goes in (how late the loop woke,
//! the measurement or the backend's error, the command or its absence, an operator's re-arm),
//! what to do comes out (write, hold, make the safe reaction, resume, skip, stop), and every miss,
//! miss run, fault, late answer and overrun is recorded. No I/O, no clock, no allocation after
//! [`Policy::new`]: `runtime::hal` keeps only the I/O around it, and the tests below cover every
//! path and the count identities deterministically, without processes.
//!
//! One counter decides: up to `max_misses` consecutive misses hold the last command; the next one
//! makes the safe reaction. A miss is a cycle without its command by the deadline: the command
//! never came, or came late (a late answer), or the HAL itself woke after the deadline and skipped
//! the cycle (an overrun). A backend that may not skip a bus cycle (`may_skip = false`) makes the
//! safe reaction at the first overrun: its drive would fault on the missing cycle anyway.
//!
//! Resumption: in the safe state, a valid command on a valid measurement resumes at once
//! (`resume = "auto"`) or when the operator has re-armed (`"rearm"`); the backend is re-activated
//! first, and if that fails the HAL stays in the safe state and says so ([`Cause::ResumeFailed`]).
//! Every resumption needs the enable gate's [`Permit`] (`runtime::gate`): armed, with every hard
//! fault of the session acknowledged; a start without it ([`Policy::start_disabled`]), a hard
//! fault ([`Policy::hard_fault`]), a limit, and `"rearm"` all wait for a newer enable than the
//! one in force when they happened.

use afc_config::{Limits, Resume, SafeReaction};
use afc_hal::ErrorKind;
use afc_ipc::hal_flags;
use afc_report::{Cause, Fault, MissRun, Reaction};

use super::gate::Permit;

/// Faults held for the loop to hand to the fault record ([`Policy::take_new_faults`]).
const NEW_FAULTS: usize = 4;

/// What the policy needs of the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Lockstep: no wall-clock period, no overruns; a missing command is a stall that ends the run.
    pub lockstep: bool,
    pub period_ns: u64,
    /// How long after a cycle's due time its command may arrive.
    pub deadline_ns: u64,
    pub max_misses: u32,
    pub safe_reaction: SafeReaction,
    pub resume: Resume,
    pub command_limit: f64,
    pub measurement_limit: f64,
    /// Whether the backend tolerates a cycle without its traffic (see the module docs).
    pub may_skip: bool,
    /// Capacity of each record list (miss runs, faults, late answers); beyond it they are counted.
    pub records: usize,
    /// Travel and speed limits, checked on every valid measurement.
    pub limits: Option<Limits>,
}

/// A list of records with a capacity fixed at construction: pushing past it counts, never
/// allocates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Bounded<T> {
    items: Vec<T>,
    dropped: u64,
}

impl<T> Bounded<T> {
    fn with_capacity(n: usize) -> Self {
        Bounded { items: Vec::with_capacity(n), dropped: 0 }
    }
    fn push(&mut self, t: T) {
        if self.items.len() < self.items.capacity() {
            self.items.push(t);
        } else {
            self.dropped += 1;
        }
    }
    pub fn items(&self) -> &[T] {
        &self.items
    }
    #[cfg(test)]
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
    pub fn into_parts(self) -> (Vec<T>, u64) {
        (self.items, self.dropped)
    }
}

/// Everything the policy counted and recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct Records {
    /// Cycles without their command by the deadline (overruns included).
    pub misses: u64,
    /// Of the misses, cycles skipped because the HAL woke after their deadline.
    pub overrun_cycles: u64,
    /// Late wake-ups that skipped cycles.
    pub overrun_events: u64,
    /// Commands the backend accepted.
    pub applied: u64,
    /// Cycles in which the last command was held after a miss.
    pub held: u64,
    pub miss_runs: Bounded<MissRun>,
    pub faults: Bounded<Fault>,
    /// The cycles whose command arrived after their deadline (each also a miss).
    pub late_answers: Bounded<u64>,
}

/// After waking for a cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Wake {
    /// On time: run the cycle.
    Run,
    /// Woke after the deadline of `cycles` cycles: they are skipped (already counted as misses);
    /// make `react` first if set.
    Skip { cycles: u64, react: Option<SafeReaction> },
}

/// The outcome of waiting for the cycle's command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Answer {
    /// The command of this cycle arrived in time.
    Command(f64),
    /// None by the deadline.
    Missing,
    /// A stop was requested while waiting.
    Stopped,
    /// The controller's last answer: its run is over (`command_flags::END_OF_RUN`).
    End,
}

/// What the loop does with the cycle's command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Apply `u`, then report the backend's answer to [`Policy::on_written`].
    Write(f64),
    /// Re-activate the backend, report it to [`Policy::on_resumed`], which says what follows.
    Resume(f64),
    /// Hold the last command `u` (a miss within `max_misses`).
    Hold(f64),
    /// Make the safe reaction.
    React(SafeReaction),
    /// Nothing: the HAL is in its safe state.
    Idle,
    /// End the loop, after making `react` if set.
    Stop { react: Option<SafeReaction> },
}

/// The cycle policy.
#[derive(Debug, Clone)]
pub struct Policy {
    s: Settings,
    r: Records,
    consecutive: u32,
    in_safe: bool,
    after_overrun: bool,
    measurement_valid: bool,
    /// A limit made the safe reaction: only an operator's re-arm resumes, and only inside.
    limit_latched: bool,
    /// Not yet enabled, or a hard fault: only a newer enable resumes.
    enable_latched: bool,
    /// The enable generation in force when the safe state was entered (a re-arm is a newer one).
    latch_generation: u32,
    /// The last permit seen.
    permit: Permit,
    /// Hard faults of this run (the drive changed state by itself): each must be acknowledged.
    hard_faults: u32,
    inside_limits: bool,
    last_u: f64,
    last_seq: u64,
    /// Faults since the last [`Policy::take_new_faults`] (beyond its room: counted).
    new_faults: [Option<Fault>; NEW_FAULTS],
    new_count: usize,
    new_dropped: u64,
}

/// The limit the state `x = [y, y', ...]` is about to cross, if any: the predicted stop beyond a
/// position limit, or the speed beyond its limit.
pub fn crossed(l: &Limits, x: &[f64]) -> Option<Cause> {
    let (y, v) = (x.first().copied().unwrap_or(0.0), x.get(1).copied().unwrap_or(0.0));
    let stop = l.predicted_stop(y, v);
    if v.abs() > l.max_speed {
        Some(Cause::SpeedLimit)
    } else if stop > l.position_max || y > l.position_max {
        Some(Cause::UpperLimit)
    } else if stop < l.position_min || y < l.position_min {
        Some(Cause::LowerLimit)
    } else {
        None
    }
}

fn reaction(r: SafeReaction) -> Reaction {
    match r {
        SafeReaction::ZeroTorque => Reaction::ZeroTorque,
        SafeReaction::Hold => Reaction::Hold,
        SafeReaction::QuickStop => Reaction::QuickStop,
    }
}

impl Policy {
    /// A policy with its records preallocated (the only allocation it makes).
    pub fn new(s: Settings) -> Self {
        Policy {
            r: Records {
                misses: 0,
                overrun_cycles: 0,
                overrun_events: 0,
                applied: 0,
                held: 0,
                miss_runs: Bounded::with_capacity(s.records),
                faults: Bounded::with_capacity(s.records),
                late_answers: Bounded::with_capacity(s.records),
            },
            s,
            consecutive: 0,
            in_safe: false,
            after_overrun: false,
            measurement_valid: true,
            limit_latched: false,
            enable_latched: false,
            latch_generation: 0,
            permit: Permit { armed: true, generation: 0, acked_hard: 0 },
            hard_faults: 0,
            inside_limits: true,
            last_u: 0.0,
            last_seq: 0,
            new_faults: [None; NEW_FAULTS],
            new_count: 0,
            new_dropped: 0,
        }
    }

    /// The run starts with the plant not energised: the first command waits for an enable newer
    /// than `permit` (the gate's at the start). No fault is recorded: nothing went wrong.
    pub fn start_disabled(&mut self, permit: Permit) {
        self.in_safe = true;
        self.enable_latched = true;
        self.permit = permit;
        self.latch_generation = permit.generation;
    }

    /// The fault just recorded was the drive changing state by itself (it rebooted, or left
    /// operation enabled): resuming needs its acknowledgement and a newer enable, whatever
    /// `resume` says.
    pub fn hard_fault(&mut self) {
        self.hard_faults = self.hard_faults.saturating_add(1);
        self.enable_latched = true;
        self.latch_generation = self.permit.generation;
    }

    /// Hands the faults recorded since the last call to `f` (oldest first), and how many did not
    /// fit in between.
    pub fn take_new_faults(&mut self, mut f: impl FnMut(Fault)) -> u64 {
        for slot in &mut self.new_faults[..self.new_count] {
            if let Some(x) = slot.take() {
                f(x);
            }
        }
        self.new_count = 0;
        std::mem::take(&mut self.new_dropped)
    }

    /// The enable generation the last resume attempt used.
    pub fn taken_generation(&self) -> u32 {
        self.latch_generation
    }

    /// Whether the HAL is in its safe state (or not yet enabled).
    pub fn in_safe(&self) -> bool {
        self.in_safe
    }

    /// Whether it waits for an operator's enable (not yet enabled, a hard fault, a limit, or
    /// `resume = "rearm"` after a fault).
    pub fn awaiting_enable(&self) -> bool {
        self.in_safe && (self.enable_latched || self.limit_latched || self.s.resume == Resume::Rearm)
    }

    pub fn records(&self) -> &Records {
        &self.r
    }
    pub fn into_records(self) -> Records {
        self.r
    }
    pub fn consecutive_misses(&self) -> u32 {
        self.consecutive
    }
    /// The last command the backend accepted.
    pub fn last_command(&self) -> f64 {
        self.last_u
    }
    /// The cycle of the last command the backend accepted.
    pub fn last_command_seq(&self) -> u64 {
        self.last_seq
    }

    fn miss(&mut self, k: u64) {
        self.r.misses += 1;
        if let Some(last) = self.r.miss_runs.items.last_mut()
            && last.first + last.count == k
        {
            last.count += 1;
            return;
        }
        self.r.miss_runs.push(MissRun { first: k, count: 1 });
    }

    fn fault(&mut self, k: u64, cause: Cause, reaction: Reaction) {
        let f = Fault { cycle: k, cause, reaction };
        self.r.faults.push(f);
        if self.new_count < NEW_FAULTS {
            self.new_faults[self.new_count] = Some(f);
            self.new_count += 1;
        } else {
            self.new_dropped += 1;
        }
    }

    /// Enters the safe state for `cause` at cycle `k`; the reaction to make, if not in it already.
    fn enter_safe(&mut self, k: u64, cause: Cause) -> Option<SafeReaction> {
        if self.in_safe {
            return None;
        }
        self.in_safe = true;
        self.latch_generation = self.permit.generation;
        self.fault(k, cause, reaction(self.s.safe_reaction));
        Some(self.s.safe_reaction)
    }

    /// The loop woke for cycle `k`, `lateness_ns` after its due time, with `remaining` cycles left
    /// in the run. Lockstep never overruns.
    pub fn on_wake(&mut self, k: u64, lateness_ns: u64, remaining: u64) -> Wake {
        if self.s.lockstep {
            return Wake::Run;
        }
        let over = lateness_ns.saturating_sub(self.s.deadline_ns);
        let overdue = (over / self.s.period_ns.max(1) + u64::from(lateness_ns > self.s.deadline_ns)).min(remaining);
        if overdue == 0 {
            self.after_overrun = false;
            return Wake::Run;
        }
        for j in k..k + overdue {
            self.miss(j);
        }
        self.r.overrun_cycles += overdue;
        self.r.overrun_events += 1;
        self.after_overrun = true;
        self.consecutive = self.consecutive.saturating_add(overdue.min(u32::MAX as u64) as u32);
        let react = if !self.s.may_skip || self.consecutive > self.s.max_misses {
            self.enter_safe(k + overdue - 1, Cause::Overrun)
        } else {
            None
        };
        Wake::Skip { cycles: overdue, react }
    }

    /// The cycle's measurement (`Ok`) or the backend's error; the reaction to make, if any.
    /// An invalid measurement (NaN, infinite, beyond the limit) is not published as valid.
    pub fn on_read(&mut self, k: u64, read: Result<&[f64], ErrorKind>) -> Option<SafeReaction> {
        let cause = match read {
            Ok(x) if x.iter().all(|v| v.is_finite() && v.abs() <= self.s.measurement_limit) => {
                self.measurement_valid = true;
                let crossed = self.s.limits.and_then(|l| crossed(&l, x));
                self.inside_limits = crossed.is_none();
                let cause = crossed?;
                let react = self.enter_safe(k, cause);
                if react.is_some() {
                    self.limit_latched = true;
                }
                return react;
            }
            Ok(_) => Cause::InvalidMeasurement,
            Err(_) => Cause::BackendError,
        };
        self.measurement_valid = false;
        self.enter_safe(k, cause)
    }

    /// Whether the last measurement was valid.
    pub fn measurement_valid(&self) -> bool {
        self.measurement_valid
    }

    /// The outcome of waiting for cycle `k`'s command, under the enable gate's `permit` of this
    /// cycle.
    pub fn on_command(&mut self, k: u64, answer: Answer, permit: Permit) -> Action {
        self.permit = permit;
        match answer {
            // Not applied: the loop ends as at the end of its cycles, and the HAL's stop follows.
            Answer::Stopped | Answer::End => Action::Stop { react: None },
            Answer::Command(u) => {
                self.consecutive = 0;
                if !(u.is_finite() && u.abs() <= self.s.command_limit) {
                    return self.enter_safe(k, Cause::InvalidCommand).map_or(Action::Idle, Action::React);
                }
                if !self.in_safe {
                    return Action::Write(u);
                }
                // A re-arm is an enable newer than the one in force when the safe state began.
                let rearmed = permit.generation != self.latch_generation;
                let needs_rearm = self.enable_latched || self.limit_latched || self.s.resume == Resume::Rearm;
                let go = self.measurement_valid
                    && self.inside_limits
                    && permit.armed
                    && permit.acked_hard >= self.hard_faults
                    && (rearmed || !needs_rearm);
                if go {
                    // This enable is used up by the attempt: a failed one needs a newer.
                    self.latch_generation = permit.generation;
                    Action::Resume(u)
                } else {
                    Action::Idle
                }
            }
            Answer::Missing if self.s.lockstep => {
                self.miss(k);
                Action::Stop { react: self.enter_safe(k, Cause::Stalled) }
            }
            Answer::Missing => {
                self.miss(k);
                self.consecutive = self.consecutive.saturating_add(1);
                if self.in_safe {
                    Action::Idle
                } else if self.consecutive <= self.s.max_misses {
                    self.r.held += 1;
                    Action::Hold(self.last_u)
                } else {
                    self.enter_safe(k, Cause::CommandsMissed).map_or(Action::Idle, Action::React)
                }
            }
        }
    }

    /// The backend's answer to re-activation before applying `u` at cycle `k`.
    pub fn on_resumed(&mut self, k: u64, u: f64, result: Result<(), ErrorKind>) -> Action {
        match result {
            Ok(()) => {
                self.in_safe = false;
                self.limit_latched = false;
                self.enable_latched = false;
                self.fault(k, Cause::Resumed, Reaction::ApplyCommands);
                Action::Write(u)
            }
            Err(_) => {
                // Stays in the safe state (and makes it again: the activation may have half
                // succeeded). Another attempt (with its fault resets) waits for an operator's
                // enable: a drive whose fault comes back is not reset again and again.
                self.enable_latched = true;
                self.fault(k, Cause::ResumeFailed, reaction(self.s.safe_reaction));
                Action::React(self.s.safe_reaction)
            }
        }
    }

    /// The backend's answer to writing `u` at cycle `k`; the reaction to make, if it refused.
    pub fn on_written(&mut self, k: u64, u: f64, result: Result<(), ErrorKind>) -> Option<SafeReaction> {
        match result {
            Ok(()) => {
                self.last_u = u;
                self.last_seq = k;
                self.r.applied += 1;
                None
            }
            // The backend's own limit (a drive's torque limit) is an invalid command here too.
            Err(ErrorKind::InvalidCommand) => self.enter_safe(k, Cause::InvalidCommand),
            Err(_) => self.enter_safe(k, Cause::BackendError),
        }
    }

    /// A command for cycle `seq` arrived after its deadline (and was discarded).
    pub fn late_answer(&mut self, seq: u64) {
        self.r.late_answers.push(seq);
    }

    /// The HalStatus / StateSample flags the policy owns: safe reaction, awaiting re-arm, overrun.
    pub fn flags(&self) -> u32 {
        let mut f = 0;
        if self.in_safe {
            f |= hal_flags::SAFE_REACTION;
            if self.awaiting_enable() {
                f |= hal_flags::AWAITING_REARM;
            }
        }
        if self.after_overrun {
            f |= hal_flags::OVERRUN;
        }
        f
    }

    /// The input the plant receives this cycle, for the status record.
    pub fn applied_input(&self) -> f64 {
        if self.in_safe && self.s.safe_reaction != SafeReaction::Hold { 0.0 } else { self.last_u }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn settings() -> Settings {
        Settings {
            lockstep: false,
            period_ns: MS,
            deadline_ns: MS / 2,
            max_misses: 3,
            safe_reaction: SafeReaction::QuickStop,
            resume: Resume::Auto,
            command_limit: 10.0,
            measurement_limit: 100.0,
            may_skip: true,
            records: 1024,
            limits: None,
        }
    }

    /// The gate's permit: armed, every hard fault acknowledged, and, with `rearm`, an enable newer
    /// than the one in force when the safe state began.
    fn permit(p: &Policy, rearm: bool) -> Permit {
        let g = p.latch_generation;
        Permit { armed: true, generation: if rearm { g.wrapping_add(1) } else { g }, acked_hard: u32::MAX }
    }

    /// One cycle as the loop runs it, with a backend that always accepts.
    fn cycle(p: &mut Policy, k: u64, answer: Answer, rearm: bool) -> Action {
        assert_eq!(p.on_read(k, Ok(&[0.1, 0.0])), None);
        let pm = permit(p, rearm);
        let a = p.on_command(k, answer, pm);
        match a {
            Action::Write(u) => assert_eq!(p.on_written(k, u, Ok(())), None),
            Action::Resume(u) => {
                assert_eq!(p.on_resumed(k, u, Ok(())), Action::Write(u));
                assert_eq!(p.on_written(k, u, Ok(())), None);
            }
            _ => {}
        }
        a
    }

    fn causes(p: &Policy) -> Vec<(u64, Cause)> {
        p.records().faults.items().iter().map(|f| (f.cycle, f.cause)).collect()
    }

    #[test]
    fn misses_within_max_hold_the_last_command_then_the_safe_reaction() {
        let mut p = Policy::new(settings());
        assert_eq!(cycle(&mut p, 0, Answer::Command(2.0), false), Action::Write(2.0));
        for k in 1..=3 {
            assert_eq!(cycle(&mut p, k, Answer::Missing, false), Action::Hold(2.0), "cycle {k}");
            assert_eq!(p.applied_input(), 2.0);
        }
        assert_eq!(cycle(&mut p, 4, Answer::Missing, false), Action::React(SafeReaction::QuickStop));
        assert!(p.in_safe() && p.applied_input() == 0.0);
        assert_eq!(cycle(&mut p, 5, Answer::Missing, false), Action::Idle, "one reaction, not one per miss");
        let r = p.records();
        assert_eq!((r.misses, r.held, r.applied), (5, 3, 1));
        assert_eq!(r.miss_runs.items(), &[MissRun { first: 1, count: 5 }]);
        assert_eq!(causes(&p), vec![(4, Cause::CommandsMissed)]);
        assert_eq!(p.flags() & hal_flags::SAFE_REACTION, hal_flags::SAFE_REACTION);
    }

    #[test]
    fn an_answer_resets_the_run_so_isolated_misses_never_react() {
        let mut p = Policy::new(settings());
        for k in 0..100 {
            let a = if k % 4 == 3 { Answer::Missing } else { Answer::Command(1.0) };
            let act = cycle(&mut p, k, a, false);
            assert!(matches!(act, Action::Write(_) | Action::Hold(_)), "cycle {k}: {act:?}");
        }
        assert_eq!(p.records().misses, 25);
        assert_eq!(p.records().miss_runs.items().len(), 25);
        assert!(causes(&p).is_empty());
    }

    #[test]
    fn auto_resume_reactivates_and_applies_the_command() {
        let mut p = Policy::new(settings());
        cycle(&mut p, 0, Answer::Command(1.0), false);
        for k in 1..=4 {
            cycle(&mut p, k, Answer::Missing, false);
        }
        assert!(p.in_safe());
        assert_eq!(cycle(&mut p, 5, Answer::Command(3.0), false), Action::Resume(3.0));
        assert!(!p.in_safe());
        assert_eq!(p.last_command(), 3.0);
        assert_eq!(causes(&p), vec![(4, Cause::CommandsMissed), (5, Cause::Resumed)]);
    }

    #[test]
    fn rearm_resume_waits_for_the_operator() {
        let mut p = Policy::new(Settings { resume: Resume::Rearm, ..settings() });
        cycle(&mut p, 0, Answer::Command(1.0), false);
        assert_eq!(cycle(&mut p, 1, Answer::Command(f64::NAN), false), Action::React(SafeReaction::QuickStop));
        assert!(p.flags() & hal_flags::AWAITING_REARM != 0);
        for k in 2..10 {
            assert_eq!(cycle(&mut p, k, Answer::Command(1.0), false), Action::Idle, "cycle {k}");
        }
        assert_eq!(p.records().applied, 1, "nothing applied while awaiting the re-arm");
        assert_eq!(cycle(&mut p, 10, Answer::Command(1.5), true), Action::Resume(1.5));
        assert_eq!(causes(&p), vec![(1, Cause::InvalidCommand), (10, Cause::Resumed)]);
        assert_eq!(p.flags() & (hal_flags::AWAITING_REARM | hal_flags::SAFE_REACTION), 0);
    }

    #[test]
    fn a_failed_reactivation_stays_safe_and_says_so() {
        let mut p = Policy::new(settings());
        cycle(&mut p, 0, Answer::Command(1.0), false);
        p.on_read(1, Err(ErrorKind::DeviceFault));
        assert!(p.in_safe());
        p.on_read(2, Ok(&[0.0, 0.0]));
        let a = {
            let pm = permit(&p, false);
            p.on_command(2, Answer::Command(1.0), pm)
        };
        assert_eq!(a, Action::Resume(1.0));
        assert_eq!(p.on_resumed(2, 1.0, Err(ErrorKind::DeviceFault)), Action::React(SafeReaction::QuickStop));
        assert!(p.in_safe(), "a failed activation must not resume");
        assert_eq!(causes(&p), vec![(1, Cause::BackendError), (2, Cause::ResumeFailed)]);
        assert_eq!(p.records().applied, 1);
    }

    #[test]
    fn invalid_measurements_react_and_block_resumption() {
        let mut p = Policy::new(settings());
        for (k, x) in [(0, [f64::NAN, 0.0]), (1, [0.0, 1000.0]), (2, [f64::INFINITY, 0.0])] {
            p.on_read(k, Ok(&x));
            assert!(!p.measurement_valid());
            assert_eq!(
                {
                    let pm = permit(&p, true);
                    p.on_command(k, Answer::Command(1.0), pm)
                },
                Action::Idle,
                "no resumption on cycle {k}"
            );
        }
        assert_eq!(causes(&p), vec![(0, Cause::InvalidMeasurement)]);
        assert_eq!(cycle(&mut p, 3, Answer::Command(1.0), false), Action::Resume(1.0));
    }

    #[test]
    fn a_refused_write_is_an_invalid_command_or_a_backend_error() {
        let mut p = Policy::new(settings());
        assert_eq!(p.on_written(0, 9.0, Err(ErrorKind::InvalidCommand)), Some(SafeReaction::QuickStop));
        let mut q = Policy::new(settings());
        assert_eq!(q.on_written(0, 1.0, Err(ErrorKind::Io)), Some(SafeReaction::QuickStop));
        assert_eq!(causes(&p), vec![(0, Cause::InvalidCommand)]);
        assert_eq!(causes(&q), vec![(0, Cause::BackendError)]);
        assert_eq!(p.records().applied + q.records().applied, 0);
    }

    #[test]
    fn overruns_skip_the_overdue_cycles_as_misses() {
        let mut p = Policy::new(settings());
        assert_eq!(p.on_wake(0, MS / 2, 100), Wake::Run, "at the deadline is still on time");
        cycle(&mut p, 0, Answer::Command(1.0), false);
        // 0.6 ms late: cycle 1's deadline (0.5 ms) has passed: skip it.
        assert_eq!(p.on_wake(1, 600_000, 99), Wake::Skip { cycles: 1, react: None });
        assert!(p.flags() & hal_flags::OVERRUN != 0);
        // 2.7 ms late for cycle 2: cycles 2, 3, 4 are over (4's deadline was 2.5 ms after 2's due).
        assert_eq!(p.on_wake(2, 2_700_000, 98), Wake::Skip { cycles: 3, react: Some(SafeReaction::QuickStop) });
        assert_eq!(p.on_wake(5, 10_000, 95), Wake::Run);
        assert_eq!(p.flags() & hal_flags::OVERRUN, 0);
        let r = p.records();
        assert_eq!((r.misses, r.overrun_cycles, r.overrun_events), (4, 4, 2));
        assert_eq!(r.miss_runs.items(), &[MissRun { first: 1, count: 4 }]);
        assert_eq!(causes(&p), vec![(4, Cause::Overrun)]);
        // Never more than the run has left.
        let mut q = Policy::new(settings());
        assert_eq!(q.on_wake(98, 50 * MS, 2), Wake::Skip { cycles: 2, react: None });
    }

    #[test]
    fn a_backend_that_may_not_skip_reacts_at_the_first_overrun() {
        let mut p = Policy::new(Settings { may_skip: false, ..settings() });
        assert_eq!(p.on_wake(3, 700_000, 10), Wake::Skip { cycles: 1, react: Some(SafeReaction::QuickStop) });
        assert_eq!(causes(&p), vec![(3, Cause::Overrun)]);
    }

    #[test]
    fn lockstep_stalls_end_the_run_with_the_safe_reaction() {
        let mut p = Policy::new(Settings { lockstep: true, ..settings() });
        assert_eq!(p.on_wake(0, 10 * MS, 10), Wake::Run, "lockstep has no period");
        cycle(&mut p, 0, Answer::Command(1.0), false);
        assert_eq!(cycle(&mut p, 1, Answer::Missing, false), Action::Stop { react: Some(SafeReaction::QuickStop) });
        assert_eq!(causes(&p), vec![(1, Cause::Stalled)]);
        assert_eq!(p.records().misses, 1);
        assert_eq!(cycle(&mut p, 2, Answer::Stopped, false), Action::Stop { react: None });
        assert_eq!(p.records().misses, 1, "a stop request is not a miss");
    }

    #[test]
    fn the_controllers_end_of_run_stops_the_loop_without_a_miss_or_a_fault() {
        let mut p = Policy::new(settings());
        assert_eq!(cycle(&mut p, 0, Answer::Command(1.5), false), Action::Write(1.5));
        assert_eq!(
            {
                let pm = permit(&p, false);
                p.on_command(1, Answer::End, pm)
            },
            Action::Stop { react: None }
        );
        assert_eq!((p.records().misses, p.records().faults.items().len()), (0, 0));
        // In lockstep too, where a missing answer would be a stall.
        let mut p = Policy::new(Settings { lockstep: true, ..settings() });
        assert_eq!(
            {
                let pm = permit(&p, false);
                p.on_command(0, Answer::End, pm)
            },
            Action::Stop { react: None }
        );
        assert_eq!(p.records().misses, 0);
    }

    #[test]
    fn hold_as_the_safe_reaction_keeps_the_last_input() {
        let mut p = Policy::new(Settings { safe_reaction: SafeReaction::Hold, ..settings() });
        cycle(&mut p, 0, Answer::Command(4.0), false);
        for k in 1..=4 {
            cycle(&mut p, k, Answer::Missing, false);
        }
        assert!(p.in_safe());
        assert_eq!(p.applied_input(), 4.0);
        assert_eq!(p.records().faults.items()[0].reaction, Reaction::Hold);
    }

    #[test]
    fn records_past_their_capacity_are_counted_not_grown() {
        let mut p = Policy::new(Settings { records: 4, max_misses: 1000, ..settings() });
        for k in 0..20 {
            // Alternate, so every miss starts a run of its own.
            cycle(&mut p, k, if k % 2 == 0 { Answer::Missing } else { Answer::Command(0.0) }, false);
            p.late_answer(k);
        }
        let r = p.records();
        assert_eq!((r.miss_runs.items().len(), r.miss_runs.dropped()), (4, 6));
        assert_eq!((r.late_answers.items().len(), r.late_answers.dropped()), (4, 16));
        assert_eq!(r.miss_runs.items.capacity(), 4);
    }

    #[test]
    fn a_predicted_stop_beyond_a_limit_reacts_and_only_a_rearm_inside_resumes() {
        let limits =
            Limits { position_min: -1.0, position_max: 1.0, max_speed: 5.0, deceleration: 10.0, reaction: 0.0 };
        let mut p = Policy::new(Settings { limits: Some(limits), ..settings() });
        // 0.5 rad at 2 rad/s stops at 0.7: inside.
        assert_eq!(p.on_read(0, Ok(&[0.5, 2.0])), None);
        // 0.9 rad at 2 rad/s would stop at 1.1: the reaction starts before the limit is reached.
        assert_eq!(p.on_read(1, Ok(&[0.9, 2.0])), Some(SafeReaction::QuickStop));
        assert_eq!(causes(&p), vec![(1, Cause::UpperLimit)]);
        // Resume = auto does not resume a limit, not even once stopped inside.
        assert_eq!(p.on_read(2, Ok(&[0.95, 0.0])), None);
        assert_eq!(
            {
                let pm = permit(&p, false);
                p.on_command(2, Answer::Command(1.0), pm)
            },
            Action::Idle
        );
        // A re-arm while the axis is still beyond: refused.
        p.on_read(3, Ok(&[1.2, 0.0]));
        assert_eq!(
            {
                let pm = permit(&p, true);
                p.on_command(3, Answer::Command(1.0), pm)
            },
            Action::Idle
        );
        // A re-arm inside: resumed.
        p.on_read(4, Ok(&[0.95, 0.0]));
        assert_eq!(
            {
                let pm = permit(&p, true);
                p.on_command(4, Answer::Command(1.0), pm)
            },
            Action::Resume(1.0)
        );
        // The lower side and the speed.
        let mut q = Policy::new(Settings { limits: Some(limits), ..settings() });
        assert_eq!(q.on_read(0, Ok(&[-0.5, -3.3])), Some(SafeReaction::QuickStop));
        assert_eq!(crossed(&limits, &[0.0, 6.0]), Some(Cause::SpeedLimit));
        assert_eq!(crossed(&limits, &[0.0, 0.0]), None);
        assert_eq!(causes(&q), vec![(0, Cause::LowerLimit)]);
    }

    /// A deterministic controller model for the count identities: each cycle's command comes in
    /// time, late (in a later cycle, so the HAL discards it as a late answer), or never; the HAL
    /// sometimes wakes late. Whatever happens, the misses are exactly the cycles never answered
    /// in time, which split into never answered, answered late and skipped.
    #[test]
    fn the_count_identities_hold_over_random_runs() {
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for run in 0..200 {
            let s = Settings {
                max_misses: (next() % 6) as u32,
                resume: if run % 3 == 0 { Resume::Rearm } else { Resume::Auto },
                ..settings()
            };
            let mut p = Policy::new(s);
            let cycles = 2000u64;
            let (mut never, mut late, mut skipped, mut in_time) = (0u64, 0u64, 0u64, 0u64);
            let mut pending_late: Option<u64> = None;
            let mut k = 0;
            while k < cycles {
                let roll = next() % 100;
                let lateness = if roll < 3 { (next() % 5) * MS + MS / 2 + 1 } else { next() % (MS / 2) };
                if let Wake::Skip { cycles: n, .. } = p.on_wake(k, lateness, cycles - k) {
                    skipped += n;
                    k += n;
                    continue;
                }
                p.on_read(k, Ok(&[0.0, 0.0]));
                // A late answer of an earlier cycle shows up while this cycle waits.
                if let Some(seq) = pending_late.take() {
                    p.late_answer(seq);
                }
                let roll = next() % 100;
                let answer = if roll < 85 {
                    in_time += 1;
                    Answer::Command(((next() % 200) as f64 - 100.0) / 20.0)
                } else if roll < 93 {
                    late += 1;
                    pending_late = Some(k);
                    Answer::Missing
                } else {
                    never += 1;
                    Answer::Missing
                };
                let rearm = next() % 50 == 0;
                let pm = permit(&p, rearm);
                match p.on_command(k, answer, pm) {
                    Action::Write(u) => assert_eq!(p.on_written(k, u, Ok(())), None),
                    Action::Resume(u) => {
                        assert_eq!(p.on_resumed(k, u, Ok(())), Action::Write(u));
                        assert_eq!(p.on_written(k, u, Ok(())), None);
                    }
                    Action::Stop { .. } => unreachable!("real time never stops by itself"),
                    _ => {}
                }
                k += 1;
            }
            if let Some(seq) = pending_late {
                p.late_answer(seq);
            }
            let r = p.records();
            assert_eq!(r.misses, never + late + skipped, "run {run}");
            assert_eq!(r.late_answers.items().len() as u64, late, "run {run}");
            assert_eq!(r.overrun_cycles, skipped, "run {run}");
            assert_eq!(in_time + never + late + skipped, cycles, "run {run}");
            assert_eq!(r.miss_runs.items().iter().map(|m| m.count).sum::<u64>(), r.misses, "run {run}");
            // Applied: every in-time command outside the safe state; never more than arrived.
            assert!(r.applied <= in_time, "run {run}");
            let resumed = r.faults.items().iter().filter(|f| f.cause == Cause::Resumed).count();
            let entered = r.faults.items().iter().filter(|f| f.cause != Cause::Resumed).count();
            assert!(entered == resumed || entered == resumed + 1, "run {run}: {:?}", r.faults.items());
            assert!(r.miss_runs.items().windows(2).all(|w| w[0].first + w[0].count < w[1].first), "run {run}");
        }
    }

    #[test]
    fn a_run_started_disabled_waits_for_a_newer_enable() {
        let mut p = Policy::new(settings());
        let at_start = Permit { armed: false, generation: 4, acked_hard: 0 };
        p.start_disabled(at_start);
        assert!(p.in_safe() && p.awaiting_enable());
        assert_eq!(p.flags() & hal_flags::AWAITING_REARM, hal_flags::AWAITING_REARM);
        p.on_read(0, Ok(&[0.0, 0.0]));
        // Commands come, resume is "auto": nothing is energised without the operator.
        assert_eq!(p.on_command(0, Answer::Command(1.0), at_start), Action::Idle);
        // Armed but by the enable in force at the start (none newer): still nothing.
        assert_eq!(p.on_command(1, Answer::Command(1.0), Permit { armed: true, ..at_start }), Action::Idle);
        // An enable: a newer generation, armed.
        let enabled = Permit { armed: true, generation: 5, acked_hard: 0 };
        assert_eq!(p.on_command(2, Answer::Command(1.0), enabled), Action::Resume(1.0));
        assert_eq!(p.on_resumed(2, 1.0, Ok(())), Action::Write(1.0));
        assert!(causes(&p).iter().all(|(_, c)| *c == Cause::Resumed), "no fault at the start: {:?}", causes(&p));
    }

    #[test]
    fn a_hard_fault_waits_for_its_ack_and_an_enable_whatever_resume_says() {
        let mut p = Policy::new(settings());
        let permit = Permit { armed: true, generation: 1, acked_hard: 0 };
        p.on_read(0, Ok(&[0.0, 0.0]));
        assert_eq!(p.on_command(0, Answer::Command(1.0), permit), Action::Write(1.0));
        // The drive rebooted: a backend error, and the loop marks it hard.
        assert_eq!(p.on_read(1, Err(ErrorKind::DeviceFault)), Some(SafeReaction::QuickStop));
        p.hard_fault();
        p.on_read(2, Ok(&[0.0, 0.0]));
        // resume = "auto" would resume here; a hard fault does not.
        assert_eq!(p.on_command(2, Answer::Command(1.0), permit), Action::Idle);
        // A newer enable before the ack covers it: not enough.
        assert_eq!(p.on_command(3, Answer::Command(1.0), Permit { generation: 2, ..permit }), Action::Idle);
        // Acknowledged but no newer enable than the one in force at the fault: not enough either.
        assert_eq!(p.on_command(4, Answer::Command(1.0), Permit { acked_hard: 1, ..permit }), Action::Idle);
        let ok = Permit { armed: true, generation: 2, acked_hard: 1 };
        assert_eq!(p.on_command(5, Answer::Command(1.0), ok), Action::Resume(1.0));
    }

    #[test]
    fn a_disarmed_gate_stops_an_automatic_resume() {
        let mut p = Policy::new(settings());
        let permit = Permit { armed: true, generation: 0, acked_hard: 0 };
        p.on_read(0, Ok(&[0.0, 0.0]));
        assert_eq!(p.on_command(0, Answer::Missing, permit), Action::Hold(0.0));
        for k in 1..=3 {
            p.on_command(k, Answer::Missing, permit);
        }
        assert!(p.in_safe());
        // resume = "auto": valid commands again, but the gate is not armed (an enable lapsed).
        let off = Permit { armed: false, ..permit };
        assert_eq!(p.on_command(5, Answer::Command(1.0), off), Action::Idle);
        assert_eq!(p.on_command(6, Answer::Command(1.0), permit), Action::Resume(1.0));
    }
}
