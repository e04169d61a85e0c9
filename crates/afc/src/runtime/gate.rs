//! The HAL's enable gate: whether it may energise the plant, from its fault record and the
//! operator's requests. A pure type: the record's entries, the requests and the loop's events go
//! in with the time; the state and the loop's permit come out. No I/O, no clock: `record.rs`
//! reads and writes the file, the HAL's supervisor thread serves the requests, and the tests below
//! cover every path without processes.
//!
//! Three states:
//! - **armed**: the HAL may energise (an operator's `afc enable`, or `hal.enable = "on_start"`
//!   with a clean record);
//! - **disabled**: it waits for `afc enable`; the drive is booted and supervised, not energised;
//! - **unacknowledged**: a recorded fault waits for `afc ack` (then `afc enable`). Faults that need
//!   it: one still unresolved when the HAL ended (the run ended in its safe state), an unclean end
//!   (a session with no clean stop: kill -9, the watchdog, power loss), a damaged line of the
//!   record, and, during a run, the drive itself rebooting or leaving operation enabled (a hard
//!   fault), whatever `hal.resume` says.
//!
//! An enable is an act at a moment: one the loop has not taken within [`Gate::ENABLE_WINDOW_NS`]
//! lapses, so it does not energise the motor long after, when commands first arrive.

pub use afc_config::EnableMode;
use serde::{Deserialize, Serialize};

/// What an entry of the fault record says.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Event {
    /// A HAL process started.
    Start { pid: u32, enable: EnableMode },
    /// A safe reaction and its cause. `hard`: the drive itself changed state (it rebooted, or left
    /// operation enabled): acknowledged only by an operator, whatever `hal.resume` says.
    Fault {
        cycle: u64,
        cause: String,
        reaction: String,
        hard: bool,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        statusword: Option<u16>,
        /// The last EMCY's eight raw bytes, hex.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        emcy: Option<String>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        detail: Option<String>,
    },
    /// The plant energised (the first activation of a session, or after an enable).
    Energised { cycle: u64 },
    /// Commands applied again after a safe reaction (an automatic resume or a re-arm).
    Resumed { cycle: u64 },
    /// The operator's enable request was accepted.
    Enabled { uid: u32, via: String },
    /// The operator acknowledged every unacknowledged fault up to and including entry `up_to`.
    Acknowledged { uid: u32, up_to: u64 },
    /// The HAL ended cleanly. `in_safe`: it ended in its safe state after a fault.
    Stop { cycle: u64, reason: String, in_safe: bool },
    /// An EMCY the drive sent: its eight bytes, hex, as received (the record keeps every one).
    Emcy { cycle: u64, bytes: String },
    /// The file was rotated: every fault still unacknowledged then was carried over before this.
    Rotated { previous_entries: u64 },
    /// A fault still unacknowledged, carried over (by a rotation) or noted without an entry of
    /// its own (a write that failed, a note of the loop that was lost): it waits for `afc ack`.
    Carried { what: String },
    /// A line of the record that is not an entry, found at a start: a fault to acknowledge (an
    /// acknowledgement written before the damage cannot have seen it). Recorded once: the same
    /// damage (line and hash) found again is this entry's.
    Damaged { line: usize, hash: u32 },
}

/// One line of the record.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Entry {
    /// Its number in the record, counted across rotations.
    pub seq: u64,
    /// Wall-clock time, ns since the Unix epoch.
    pub unix_ns: u64,
    #[serde(flatten)]
    pub event: Event,
}

/// A line of the record as read: an entry, or a line that is not one (its number, from 1, and
/// the CRC-32 of its bytes, which tells it from another damage at the same place).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Line {
    Entry(Entry),
    Damaged { line: usize, hash: u32 },
}

/// A fault that waits for `afc ack`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pending {
    /// The entry's number, which `afc ack` names (a damaged line: the entry before it).
    pub seq: u64,
    /// What it was, in words.
    pub what: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    Armed,
    Disabled,
    Unacknowledged,
}

/// Why a request was refused; its text is the operator's answer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal(pub String);

/// What the loop reads each cycle (one atomic word): whether it may energise, the count of enable
/// requests accepted (a newer one is the operator's re-arm), and how many of the session's hard
/// faults the operator has acknowledged (a hard fault the supervisor has not seen yet is not).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Permit {
    pub armed: bool,
    pub generation: u32,
    pub acked_hard: u32,
}

impl Permit {
    pub fn pack(self) -> u64 {
        (u64::from(self.acked_hard) << 32) | (u64::from(self.generation & 0x7FFF_FFFF) << 1) | u64::from(self.armed)
    }
    pub fn unpack(w: u64) -> Permit {
        Permit { armed: w & 1 == 1, generation: ((w >> 1) & 0x7FFF_FFFF) as u32, acked_hard: (w >> 32) as u32 }
    }
}

/// The gate.
#[derive(Debug, Clone)]
pub struct Gate {
    pending: Vec<Pending>,
    /// Soft faults of this session not yet resolved by a resume: pending if the HAL ends with them.
    unresolved: Vec<Pending>,
    armed: bool,
    /// The loop applies commands (energised, not in its safe state).
    energised: bool,
    generation: u32,
    /// Hard faults of this session the loop reported, and how many were acknowledged.
    hard_seen: u32,
    hard_acked: u32,
    /// When the last enable was accepted, until the loop takes it (ns, the caller's clock).
    enable_at: Option<u64>,
    next_seq: u64,
}

fn fault_text(cycle: u64, cause: &str, detail: Option<&String>) -> String {
    match detail {
        Some(d) => format!("{cause} at cycle {cycle} ({d})"),
        None => format!("{cause} at cycle {cycle}"),
    }
}

fn unclean_text(pid: u32) -> String {
    format!("the HAL (pid {pid}) ended without a clean stop (killed, hung, or the power was lost)")
}

/// What the fold of a record found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Opening {
    /// The last session's pid, if it has no clean stop: the new session's start entry is then an
    /// unacknowledged fault.
    pub unclean: Option<u32>,
    /// Damaged lines no [`Event::Damaged`] entry has recorded yet: the new session records each.
    pub damaged: Vec<(usize, u32)>,
}

fn damage_text(line: usize) -> String {
    format!("the fault record is damaged at line {line} (an entry that cannot be trusted)")
}

impl Gate {
    /// How long an accepted enable waits for the loop to energise before it lapses.
    pub const ENABLE_WINDOW_NS: u64 = 10_000_000_000;

    /// The gate before a start, from the record as read (in order). The caller then writes its
    /// [`Event::Start`] and gives it to [`Gate::on_entry`], which arms the gate where `mode`
    /// allows.
    pub fn from_record(lines: &[Line]) -> (Gate, Opening) {
        let mut pending: Vec<Pending> = Vec::new();
        let mut unresolved: Vec<Pending> = Vec::new();
        let mut open: Option<u32> = None;
        let mut last_seq = 0;
        let recorded: Vec<(usize, u32)> = lines
            .iter()
            .filter_map(|l| match l {
                Line::Entry(Entry { event: Event::Damaged { line, hash }, .. }) => Some((*line, *hash)),
                _ => None,
            })
            .collect();
        let mut damaged = Vec::new();
        for line in lines {
            let e = match line {
                Line::Entry(e) => e,
                Line::Damaged { line, hash } => {
                    if !recorded.contains(&(*line, *hash)) {
                        damaged.push((*line, *hash));
                    }
                    continue;
                }
            };
            last_seq = last_seq.max(e.seq);
            match &e.event {
                Event::Start { pid, .. } => {
                    if let Some(prev) = open {
                        pending.append(&mut unresolved);
                        pending.push(Pending { seq: e.seq, what: unclean_text(prev) });
                    }
                    unresolved.clear();
                    open = Some(*pid);
                }
                Event::Fault { cycle, cause, hard, detail, .. } => {
                    let p = Pending { seq: e.seq, what: fault_text(*cycle, cause, detail.as_ref()) };
                    if *hard { pending.push(p) } else { unresolved.push(p) }
                }
                Event::Resumed { .. } => unresolved.clear(),
                Event::Acknowledged { up_to, .. } => {
                    pending.retain(|p| p.seq > *up_to);
                    unresolved.retain(|p| p.seq > *up_to);
                }
                Event::Stop { in_safe, .. } => {
                    if *in_safe {
                        pending.append(&mut unresolved);
                    }
                    unresolved.clear();
                    open = None;
                }
                Event::Carried { what } => pending.push(Pending { seq: e.seq, what: what.clone() }),
                Event::Damaged { line, .. } => pending.push(Pending { seq: e.seq, what: damage_text(*line) }),
                Event::Energised { .. } | Event::Enabled { .. } | Event::Rotated { .. } | Event::Emcy { .. } => {}
            }
        }
        // The last session, still open, ended uncleanly: its unresolved faults are pending with it
        // (the unclean end itself is the new start's entry).
        if open.is_some() {
            pending.append(&mut unresolved);
        }
        let g = Gate {
            pending,
            unresolved: Vec::new(),
            armed: false,
            energised: false,
            generation: 0,
            hard_seen: 0,
            hard_acked: 0,
            enable_at: None,
            next_seq: last_seq + 1,
        };
        (g, Opening { unclean: open, damaged })
    }

    pub fn state(&self) -> State {
        if !self.pending.is_empty() {
            State::Unacknowledged
        } else if self.armed {
            State::Armed
        } else {
            State::Disabled
        }
    }

    pub fn pending(&self) -> &[Pending] {
        &self.pending
    }

    /// The number the next entry gets; entries are written in this order.
    pub fn take_seq(&mut self) -> u64 {
        let s = self.next_seq;
        self.next_seq += 1;
        s
    }

    /// An entry this session wrote, numbered by [`Gate::take_seq`]. `unclean` (for the start):
    /// the last session's pid if it had no clean stop.
    pub fn on_entry(&mut self, seq: u64, event: &Event, unclean: Option<u32>) {
        match event {
            Event::Start { enable, .. } => {
                if let Some(prev) = unclean {
                    self.pending.push(Pending { seq, what: unclean_text(prev) });
                }
                self.armed = *enable == EnableMode::OnStart && self.pending.is_empty();
            }
            Event::Fault { cycle, cause, hard, detail, .. } => {
                let p = Pending { seq, what: fault_text(*cycle, cause, detail.as_ref()) };
                self.energised = false;
                if *hard {
                    self.hard_seen += 1;
                    self.pending.push(p);
                    self.armed = false;
                    self.enable_at = None;
                } else {
                    self.unresolved.push(p);
                }
            }
            Event::Energised { .. } | Event::Resumed { .. } => {
                self.unresolved.clear();
                self.energised = true;
                self.enable_at = None;
            }
            Event::Acknowledged { up_to, .. } => {
                self.pending.retain(|p| p.seq > *up_to);
                self.unresolved.retain(|p| p.seq > *up_to);
                if self.pending.is_empty() {
                    self.hard_acked = self.hard_seen;
                }
            }
            Event::Stop { in_safe, .. } => {
                if *in_safe {
                    self.pending.append(&mut self.unresolved);
                }
                self.unresolved.clear();
                self.energised = false;
            }
            Event::Carried { what } => {
                self.pending.push(Pending { seq, what: what.clone() });
                self.armed = false;
                self.enable_at = None;
            }
            Event::Damaged { line, .. } => {
                self.pending.push(Pending { seq, what: damage_text(*line) });
                self.armed = false;
            }
            Event::Enabled { .. } | Event::Rotated { .. } | Event::Emcy { .. } => {}
        }
    }

    /// `afc enable` at `now_ns`: refused while a fault is unacknowledged (naming the newest). On an
    /// energised plant it changes nothing. Accepted, the caller records [`Event::Enabled`].
    pub fn enable(&mut self, now_ns: u64) -> Result<Option<u32>, Refusal> {
        if let Some(newest) = self.pending.last() {
            let list: Vec<String> = self.pending.iter().map(|p| format!("#{} {}", p.seq, p.what)).collect();
            let (n, them) = match list.len() {
                1 => ("fault is".to_string(), "its cause"),
                n => (format!("{n} faults are"), "their causes"),
            };
            return Err(Refusal(format!(
                "{n} not acknowledged: {}. Clear {them}, then `afc ack DEPLOYMENT {}`",
                list.join("; "),
                newest.seq
            )));
        }
        if self.energised {
            return Ok(None);
        }
        self.generation = (self.generation + 1) & 0x7FFF_FFFF;
        self.armed = true;
        self.enable_at = Some(now_ns);
        Ok(Some(self.generation))
    }

    /// A re-arm where the gate only records (the simulator): a newer generation, whatever is
    /// pending.
    pub fn rearm_recording_only(&mut self) -> u32 {
        self.generation = (self.generation + 1) & 0x7FFF_FFFF;
        self.generation
    }

    /// `afc ack NUMBER`: the number must be the newest pending fault's (an operator acknowledges
    /// what they were shown); every pending fault up to it is acknowledged. The caller records
    /// [`Event::Acknowledged`] and gives it to [`Gate::on_entry`].
    pub fn check_ack(&self, named: u64) -> Result<(), Refusal> {
        let Some(newest) = self.pending.last() else {
            return Err(Refusal("no fault is unacknowledged: nothing to acknowledge".into()));
        };
        if named != newest.seq {
            return Err(Refusal(format!(
                "#{named} is not the newest unacknowledged fault: that is #{}, {}",
                newest.seq, newest.what
            )));
        }
        Ok(())
    }

    /// The time passes: an enable the loop has not taken within the window lapses (the gate is
    /// disarmed). `taken`: the newest generation the loop has begun to act on (an activation
    /// under way takes the enable: it does not lapse under it). Whether it lapsed.
    pub fn tick(&mut self, now_ns: u64, taken: u32) -> bool {
        if self.enable_at.is_some() && taken == self.generation {
            self.enable_at = None;
            return false;
        }
        match self.enable_at {
            Some(at) if now_ns.saturating_sub(at) > Self::ENABLE_WINDOW_NS => {
                self.enable_at = None;
                self.armed = false;
                true
            }
            _ => false,
        }
    }

    /// What the loop reads.
    pub fn permit(&self) -> Permit {
        Permit { armed: self.state() == State::Armed, generation: self.generation, acked_hard: self.hard_acked }
    }

    /// After a rotation: the pending faults are the carried entries (`seq`, [`Event::Carried`]).
    pub fn replace_pending<'a>(&mut self, carried: impl Iterator<Item = (u64, &'a Event)>) {
        self.pending = carried
            .filter_map(|(seq, e)| match e {
                Event::Carried { what } => Some(Pending { seq, what: what.clone() }),
                _ => None,
            })
            .collect();
    }

    /// Hard faults of this session the keeper has seen (each a pending fault until acknowledged).
    #[cfg(test)]
    pub fn hard_seen(&self) -> u32 {
        self.hard_seen
    }

    /// A fault of the drive itself that has no entry of its own (its note was lost): counted as
    /// the loop counts it, and pending as `event` (an [`Event::Carried`]) says.
    pub fn on_lost_hard(&mut self, seq: u64, event: &Event) {
        self.hard_seen += 1;
        self.on_entry(seq, event, None);
    }

    /// Whether the plant is energised, as the loop last reported.
    pub fn energised(&self) -> bool {
        self.energised
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn e(seq: u64, event: Event) -> Line {
        Line::Entry(Entry { seq, unix_ns: seq * S, event })
    }
    fn start(seq: u64, pid: u32) -> Line {
        e(seq, Event::Start { pid, enable: EnableMode::OnRequest })
    }
    fn fault(seq: u64, hard: bool) -> Line {
        e(
            seq,
            Event::Fault {
                cycle: 10 * seq,
                cause: "commands_missed".into(),
                reaction: "quick_stop".into(),
                hard,
                statusword: None,
                emcy: None,
                detail: None,
            },
        )
    }
    fn stop(seq: u64, in_safe: bool) -> Line {
        e(seq, Event::Stop { cycle: 0, reason: "signal 15".into(), in_safe })
    }

    /// A new session on `lines`: the gate after its start entry (and the damage it records).
    fn open(lines: &[Line], mode: EnableMode) -> Gate {
        let (mut g, o) = Gate::from_record(lines);
        let seq = g.take_seq();
        g.on_entry(seq, &Event::Start { pid: 99, enable: mode }, o.unclean);
        for (line, hash) in o.damaged {
            let seq = g.take_seq();
            g.on_entry(seq, &Event::Damaged { line, hash }, None);
        }
        g
    }

    #[test]
    fn an_empty_record_waits_for_enable_on_request_and_is_armed_on_start() {
        assert_eq!(open(&[], EnableMode::OnRequest).state(), State::Disabled);
        assert!(!open(&[], EnableMode::OnRequest).permit().armed);
        assert_eq!(open(&[], EnableMode::OnStart).state(), State::Armed);
    }

    #[test]
    fn a_clean_stop_after_a_resumed_fault_leaves_nothing_pending() {
        let r = [start(1, 10), fault(2, false), e(3, Event::Resumed { cycle: 30 }), stop(4, false)];
        let g = open(&r, EnableMode::OnStart);
        assert_eq!(g.state(), State::Armed);
        assert!(g.pending().is_empty());
    }

    #[test]
    fn an_unclean_end_is_pending_whatever_the_mode_and_names_the_start() {
        // Killed: no stop entry. The new start's own entry (seq 3) is the fault.
        let r = [start(1, 10), e(2, Event::Energised { cycle: 0 })];
        let g = open(&r, EnableMode::OnStart);
        assert_eq!(g.state(), State::Unacknowledged);
        assert_eq!(g.pending().len(), 1);
        assert_eq!(g.pending()[0].seq, 3);
        assert!(g.pending()[0].what.contains("pid 10"), "{:?}", g.pending());
        assert!(!g.permit().armed);
    }

    #[test]
    fn an_earlier_unclean_session_stays_pending_until_acknowledged() {
        // Session 10 was killed; session 11 started (seq 3: its start is the fault) and stopped
        // cleanly without an ack; the fault is still pending at the third start.
        let r = [start(1, 10), start(3, 11), stop(4, false)];
        let g = open(&r, EnableMode::OnStart);
        assert_eq!(g.pending().iter().map(|p| p.seq).collect::<Vec<_>>(), [3]);
        // Acknowledged, it is gone.
        let acked = [start(1, 10), start(3, 11), e(4, Event::Acknowledged { uid: 0, up_to: 3 }), stop(5, false)];
        assert_eq!(open(&acked, EnableMode::OnStart).state(), State::Armed);
    }

    #[test]
    fn a_run_that_ended_in_its_safe_state_leaves_its_fault_pending() {
        let r = [start(1, 10), fault(2, false), stop(3, true)];
        let g = open(&r, EnableMode::OnStart);
        assert_eq!(g.pending().iter().map(|p| p.seq).collect::<Vec<_>>(), [2]);
        // The same fault, resolved by a resume before the stop, is not.
        let r = [start(1, 10), fault(2, false), e(3, Event::Resumed { cycle: 40 }), stop(4, false)];
        assert!(open(&r, EnableMode::OnStart).pending().is_empty());
    }

    #[test]
    fn a_hard_fault_stays_pending_after_a_resume_and_a_clean_stop() {
        let r = [start(1, 10), fault(2, true), e(3, Event::Resumed { cycle: 40 }), stop(4, false)];
        assert_eq!(open(&r, EnableMode::OnStart).pending().len(), 1);
    }

    #[test]
    fn a_damaged_line_is_a_fault_no_earlier_ack_covers_and_one_ack_clears() {
        let dmg = Line::Damaged { line: 2, hash: 7 };
        let r = [start(1, 10), dmg.clone(), stop(2, false)];
        let g = open(&r, EnableMode::OnStart);
        assert_eq!(g.pending().len(), 1);
        assert!(g.pending()[0].what.contains("line 2"));
        // An ack written after the line does not cover it: the damage may have come later.
        let r = [start(1, 10), dmg.clone(), stop(2, false), e(3, Event::Acknowledged { uid: 0, up_to: 2 })];
        assert_eq!(open(&r, EnableMode::OnStart).pending().len(), 1);
        // Recorded (by the start that found it) and acknowledged: the same damage is not again.
        let r = [
            start(1, 10),
            dmg.clone(),
            stop(2, false),
            start(3, 11),
            e(4, Event::Damaged { line: 2, hash: 7 }),
            e(5, Event::Acknowledged { uid: 0, up_to: 4 }),
            stop(6, false),
        ];
        assert!(open(&r, EnableMode::OnStart).pending().is_empty());
        // Another damage at the same line (another hash) is new.
        let mut r = r.to_vec();
        r[1] = Line::Damaged { line: 2, hash: 8 };
        assert_eq!(open(&r, EnableMode::OnStart).pending().len(), 1);
    }

    #[test]
    fn enable_is_refused_while_a_fault_is_unacknowledged_and_names_it() {
        let mut g = open(&[start(1, 10)], EnableMode::OnRequest);
        let Refusal(why) = g.enable(0).unwrap_err();
        assert!(why.contains("#2") && why.contains("afc ack DEPLOYMENT 2"), "{why}");
        assert!(why.contains("without a clean stop"), "the refusal says what it was: {why}");
        // An ack must name the newest.
        assert!(g.check_ack(1).is_err());
        assert!(g.check_ack(2).is_ok());
        let seq = g.take_seq();
        g.on_entry(seq, &Event::Acknowledged { uid: 0, up_to: 2 }, None);
        assert_eq!(g.state(), State::Disabled, "acknowledged is not enabled");
        assert_eq!(g.enable(5 * S).unwrap(), Some(1));
        assert_eq!(g.permit(), Permit { armed: true, generation: 1, acked_hard: 0 });
        assert!(g.check_ack(3).unwrap_err().0.contains("nothing to acknowledge"));
    }

    #[test]
    fn an_enable_the_loop_does_not_take_lapses() {
        let mut g = open(&[], EnableMode::OnRequest);
        g.enable(S).unwrap();
        assert!(!g.tick(S + Gate::ENABLE_WINDOW_NS, 0), "not yet");
        assert!(g.tick(S + Gate::ENABLE_WINDOW_NS + 1, 0));
        assert_eq!(g.state(), State::Disabled);
        // Taken in time, it stays armed.
        g.enable(100 * S).unwrap();
        g.on_entry(9, &Event::Energised { cycle: 5 }, None);
        assert!(!g.tick(1000 * S, 0));
        assert_eq!(g.state(), State::Armed);
        assert!(g.energised());
        // An enable on an energised plant changes nothing.
        assert_eq!(g.enable(1001 * S).unwrap(), None);
        assert!(!g.tick(2000 * S, 0));
        // An activation under way takes the enable: no lapse however long the walk takes.
        let mut g = open(&[], EnableMode::OnRequest);
        let g1 = g.enable(S).unwrap().unwrap();
        assert!(!g.tick(100 * S, g1));
        assert_eq!(g.state(), State::Armed);
    }

    #[test]
    fn a_hard_fault_in_a_run_disarms_and_only_its_ack_counts_it() {
        let mut g = open(&[], EnableMode::OnStart);
        g.on_entry(2, &Event::Energised { cycle: 0 }, None);
        let Line::Entry(f) = fault(3, true) else { unreachable!() };
        g.on_entry(3, &f.event, None);
        assert_eq!(g.state(), State::Unacknowledged);
        assert_eq!(g.permit(), Permit { armed: false, generation: 0, acked_hard: 0 });
        g.check_ack(3).unwrap();
        g.on_entry(4, &Event::Acknowledged { uid: 0, up_to: 3 }, None);
        assert_eq!(g.permit().acked_hard, 1);
        assert!(!g.permit().armed, "an ack alone does not energise");
        g.enable(0).unwrap();
        assert_eq!(g.permit(), Permit { armed: true, generation: 1, acked_hard: 1 });
    }

    #[test]
    fn a_soft_fault_keeps_the_gate_armed_for_hal_resume() {
        let mut g = open(&[], EnableMode::OnStart);
        g.on_entry(2, &Event::Energised { cycle: 0 }, None);
        let Line::Entry(f) = fault(3, false) else { unreachable!() };
        g.on_entry(3, &f.event, None);
        assert_eq!(g.state(), State::Armed);
        // A re-arm (rearm mode) is an enable: a newer generation.
        assert_eq!(g.enable(0).unwrap(), Some(1));
    }

    #[test]
    fn the_permit_packs_into_one_word() {
        for p in [
            Permit::default(),
            Permit { armed: true, generation: 0x7FFF_FFFF, acked_hard: u32::MAX },
            Permit { armed: false, generation: 12, acked_hard: 3 },
        ] {
            assert_eq!(Permit::unpack(p.pack()), p);
        }
    }

    #[test]
    fn a_refusal_lists_every_unacknowledged_fault_and_carried_ones_count() {
        let r = [start(1, 10), e(2, Event::Carried { what: "a fault carried over".into() })];
        let mut g = open(&r, EnableMode::OnStart);
        let Refusal(why) = g.enable(0).unwrap_err();
        assert!(why.starts_with("2 faults are not acknowledged"), "{why}");
        assert!(why.contains("#2 a fault carried over") && why.contains("#3 the HAL (pid 10)"), "{why}");
        assert!(why.contains("afc ack DEPLOYMENT 3"), "the newest is named: {why}");
        // A lost note of the loop: pending, counted as a hard fault.
        let mut g = open(&[], EnableMode::OnStart);
        g.on_lost_hard(2, &Event::Carried { what: "a fault of the drive itself (its note was lost)".into() });
        assert_eq!((g.state(), g.hard_seen()), (State::Unacknowledged, 1));
    }
}
