//! The HAL's keeper of its fault record and its enable gate, on the HAL's supervisor thread: it
//! writes what the loop hands it (through a fixed ring: the loop never writes a file), serves the
//! deployment's gate service (`afc enable`, `afc ack`), takes SIGUSR1 as an enable (the re-arm's
//! old alias), lets an enable the loop did not take lapse, and publishes the loop's permit as one
//! atomic word. The decisions are [`Gate`]'s; the file is [`Record`]'s.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use afc_config::EnableMode;
use afc_ipc::{GateRequest, GateResponse, gate_kind, gate_state, gate_status};
use afc_report::{Cause, Fault, GateSummary};
use afc_rt::ring::Ring;

use super::gate::{Entry, Event, Gate, Permit, State};
use super::record::Record;

/// Notes the loop can hand over between two looks of the keeper (every 10 ms).
pub const RING: usize = 64;

/// What the loop hands the keeper: `Copy`, no allocation.
#[derive(Debug, Clone, Copy)]
pub enum Note<E: Copy> {
    /// A fault the policy recorded (a safe reaction, a resume, a failed resume).
    Fault {
        fault: Fault,
        /// The drive itself changed state: it needs an operator's ack.
        hard: bool,
        /// The backend's error behind it, if any.
        error: Option<E>,
        /// A cause the policy has no name for (a drive found in fault while not energised).
        label: Option<&'static str>,
        statusword: Option<u16>,
        emcy: Option<[u8; 8]>,
    },
    /// The plant energised at the start.
    Energised { cycle: u64 },
    /// An EMCY of the drive: its eight bytes.
    Emcy { cycle: u64, bytes: [u8; 8] },
}

/// What the loop and the keeper share.
#[derive(Debug)]
pub struct Shared<E: Copy> {
    pub ring: Ring<Note<E>, RING>,
    /// [`Permit::pack`].
    pub permit: AtomicU64,
    /// Notes of a fault of the drive itself that did not fit the ring: each is still a pending
    /// fault (the keeper records it as such), never a fault nobody was told of.
    pub hard_lost: std::sync::atomic::AtomicU32,
    /// The enable generation the loop has begun to act on (an activation under way).
    pub taken: std::sync::atomic::AtomicU32,
}

impl<E: Copy> Shared<E> {
    pub fn permit(&self) -> Permit {
        Permit::unpack(self.permit.load(Ordering::Acquire))
    }
}

/// CLOCK_REALTIME now, ns since the Unix epoch (the record's times, a request's deadline).
pub fn unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02X}")).collect::<Vec<_>>().join(" ")
}

/// A unit enum's name as the reports spell it (its serde name).
fn snake<T: serde::Serialize + std::fmt::Debug>(x: T) -> String {
    serde_json::to_value(&x).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_else(|| format!("{x:?}"))
}

/// How the session ended, for its stop entry.
#[derive(Debug, Clone)]
pub struct End {
    pub cycle: u64,
    pub reason: String,
    pub in_safe: bool,
}

pub struct Keeper<E: Copy + std::fmt::Display> {
    gate: Gate,
    record: Record,
    shared: Arc<Shared<E>>,
    deployment: String,
    /// Whether the gate decides (a CAN drive); on the simulator it only records.
    enforce: bool,
    t0: Instant,
    /// The gate's state at the start, and what was pending then.
    summary: GateSummary,
    end: Option<End>,
}

/// The gate service's server: created on the keeper's thread (an iceoryx2 node stays on the
/// thread that made it), so it is not part of the keeper, which moves there.
pub struct GateServer {
    server: afc_ipc::iceoryx2::port::server::Server<
        afc_ipc::iceoryx2::service::ipc::Service,
        GateRequest,
        (),
        GateResponse,
        (),
    >,
    _service: afc_ipc::GateService,
    _node: afc_ipc::iceoryx2::node::Node<afc_ipc::iceoryx2::service::ipc::Service>,
}

impl GateServer {
    /// The deployment's gate service, served by this thread.
    pub fn open(deployment: &str) -> anyhow::Result<GateServer> {
        let node = afc_ipc::node(deployment, "hal-gate")?;
        let service = afc_ipc::open_gate(&node, deployment)?;
        let server = service.server_builder().create().map_err(|e| anyhow::anyhow!("gate server: {e:?}"))?;
        Ok(GateServer { server, _service: service, _node: node })
    }
}

impl<E: Copy + std::fmt::Display> Keeper<E> {
    /// Opens the record in `dir`, folds it into the gate, writes this session's start. `enforce`:
    /// the gate decides whether the plant may be energised (CAN); otherwise it is always armed.
    pub fn open(dir: &Path, deployment: &str, mode: EnableMode, enforce: bool) -> anyhow::Result<Keeper<E>> {
        let (record, lines) = Record::open(dir).map_err(|e| {
            anyhow::anyhow!(
                "the HAL's fault record {}: {e}: without it the HAL does not start",
                dir.join(super::record::FILE).display()
            )
        })?;
        let (mut gate, opening) = Gate::from_record(&lines);
        let mut k = Keeper {
            gate: gate.clone(),
            record,
            shared: Arc::new(Shared {
                ring: Ring::new(),
                permit: AtomicU64::new(0),
                hard_lost: Default::default(),
                taken: Default::default(),
            }),
            deployment: deployment.to_string(),
            enforce,
            t0: Instant::now(),
            summary: GateSummary::default(),
            end: None,
        };
        let seq = gate.take_seq();
        let start = Event::Start { pid: std::process::id(), enable: mode };
        gate.on_entry(seq, &start, opening.unclean);
        k.gate = gate;
        k.write(seq, start)?;
        // Damage found now is a fault of its own, recorded once.
        for (line, hash) in opening.damaged {
            k.note(Event::Damaged { line, hash });
        }
        k.summary = GateSummary {
            record: k.record_path().display().to_string(),
            enable: format!("{mode:?}").to_lowercase(),
            enforced: enforce,
            state_at_start: format!("{:?}", k.gate.state()).to_lowercase(),
            pending_at_start: k.gate.pending().iter().map(|p| format!("#{} {}", p.seq, p.what)).collect(),
            ..GateSummary::default()
        };
        k.publish();
        Ok(k)
    }

    fn record_path(&self) -> PathBuf {
        self.record.dir().join(super::record::FILE)
    }

    pub fn shared(&self) -> Arc<Shared<E>> {
        self.shared.clone()
    }

    /// What the journal says at the start.
    pub fn describe(&self) -> String {
        let d = &self.deployment;
        let path = self.record_path();
        match self.gate.state() {
            State::Unacknowledged if self.enforce => {
                let list: Vec<String> = self.gate.pending().iter().map(|p| format!("#{} {}", p.seq, p.what)).collect();
                let newest = self.gate.pending().last().map_or(0, |p| p.seq);
                format!(
                    "the fault record {} holds {} unacknowledged fault(s): {}. The drive is booted and supervised \
                     but stays switch-on disabled, and no fault is reset, until an operator clears the cause and runs \
                     `afc ack {d} {newest}`, then `afc enable {d}`",
                    path.display(),
                    list.len(),
                    list.join("; ")
                )
            }
            State::Unacknowledged => format!(
                "the fault record {} holds {} unacknowledged fault(s) (the simulator runs regardless)",
                path.display(),
                self.gate.pending().len()
            ),
            State::Disabled => format!(
                "hal.enable = \"on_request\": the drive is booted and supervised, switch-on disabled, until `afc enable {d}`"
            ),
            State::Armed => {
                format!("armed at start (hal.enable = \"on_start\", the fault record {} is clean)", path.display())
            }
        }
    }

    fn write(&mut self, seq: u64, event: Event) -> anyhow::Result<()> {
        let e = Entry { seq, unix_ns: unix_ns(), event };
        self.record.append(&e)?;
        Ok(())
    }

    /// Rotates a grown record: the newest entries, every unacknowledged fault carried over as an
    /// entry of its own (so that none depends on an entry the rotation left behind), and the mark.
    fn rotate(&mut self) -> anyhow::Result<()> {
        let pending: Vec<String> = self.gate.pending().iter().map(|p| format!("#{} {}", p.seq, p.what)).collect();
        let mut gate = self.gate.clone();
        let mut carried = Vec::new();
        for what in pending {
            carried.push(Entry { seq: gate.take_seq(), unix_ns: unix_ns(), event: Event::Carried { what } });
        }
        let marker = Entry {
            seq: gate.take_seq(),
            unix_ns: unix_ns(),
            event: Event::Rotated { previous_entries: self.record.entries() as u64 },
        };
        self.record.rotate(&carried, &marker)?;
        // The carried entries are the pending faults now (the same faults, under their new numbers).
        gate.replace_pending(carried.iter().map(|e| (e.seq, &e.event)));
        self.gate = gate;
        Ok(())
    }

    /// Records `event` (numbered now) and tells the gate. An entry that cannot be written is a
    /// pending fault of its own: the gate cannot arm on a record that does not keep what happened.
    fn note(&mut self, event: Event) {
        if self.record.needs_rotation()
            && let Err(e) = self.rotate()
        {
            eprintln!("afc hal: error: rotating the fault record {}: {e}", self.record_path().display());
        }
        let seq = self.gate.take_seq();
        self.gate.on_entry(seq, &event, None);
        if let Err(e) = self.write(seq, event.clone()) {
            eprintln!("afc hal: error: the fault record {}: {e}: entry #{seq} is lost", self.record_path().display());
            self.summary.write_errors += 1;
            let what = format!("the fault record could not be written ({e}); entry #{seq} is lost");
            let seq = self.gate.take_seq();
            self.gate.on_entry(seq, &Event::Carried { what }, None);
        }
    }

    /// One look: the loop's notes, the requests (`server`, opened on this thread), SIGUSR1, the
    /// enable's lapse; then the permit.
    pub fn serve(&mut self, server: Option<&GateServer>) {
        while let Some(n) = self.shared.ring.pop() {
            self.take(n);
        }
        let dropped = self.shared.ring.dropped();
        if dropped > self.summary.notes_dropped {
            self.summary.notes_dropped = dropped;
        }
        // A fault of the drive itself whose note the ring could not take is still a fault.
        let lost = self.shared.hard_lost.swap(0, Ordering::AcqRel);
        for _ in 0..lost {
            let what = "a fault of the drive itself, whose details were lost (the HAL's notes overflowed)".to_string();
            let event = Event::Carried { what };
            let seq = self.gate.take_seq();
            if let Err(e) = self.write(seq, event.clone()) {
                eprintln!("afc hal: error: the fault record: {e}");
            }
            self.gate.on_lost_hard(seq, &event);
        }
        if afc_rt::signals::take_rearm() {
            let r = self.enable(std::process::id(), "SIGUSR1");
            eprintln!("afc hal: SIGUSR1: {}", r.reason());
        }
        if let Some(server) = server {
            self.serve_requests(server);
        }
        let now = self.t0.elapsed().as_nanos() as u64;
        if self.gate.tick(now, self.shared.taken.load(Ordering::Acquire)) {
            eprintln!(
                "afc hal: the enable lapsed: the plant was not energised within {} s (no valid command, or the axis \
                 outside its limits); `afc enable {}` again",
                Gate::ENABLE_WINDOW_NS / 1_000_000_000,
                self.deployment
            );
        }
        self.publish();
    }

    fn publish(&self) {
        let mut p = self.gate.permit();
        if !self.enforce {
            p = Permit { armed: true, generation: p.generation, acked_hard: u32::MAX };
        }
        self.shared.permit.store(p.pack(), Ordering::Release);
    }

    fn take(&mut self, n: Note<E>) {
        match n {
            Note::Energised { cycle } => self.note(Event::Energised { cycle }),
            Note::Emcy { cycle, bytes } => self.note(Event::Emcy { cycle, bytes: hex(&bytes) }),
            Note::Fault { fault, hard, error, label, statusword, emcy } => {
                let event = match fault.cause {
                    Cause::Resumed => Event::Resumed { cycle: fault.cycle },
                    c => Event::Fault {
                        cycle: fault.cycle,
                        cause: label.map_or_else(|| snake(c), str::to_string),
                        reaction: snake(fault.reaction),
                        hard,
                        statusword,
                        emcy: emcy.map(|b| hex(&b)),
                        detail: error.map(|e| e.to_string()),
                    },
                };
                if let Event::Fault { cause, detail, hard: true, .. } = &event
                    && self.enforce
                {
                    eprintln!(
                        "afc hal: fault of the drive itself ({cause}{}): it is not energised again until `afc ack {}` \
                         and `afc enable {}`",
                        detail.as_ref().map_or(String::new(), |d| format!(": {d}")),
                        self.deployment,
                        self.deployment
                    );
                }
                self.note(event);
            }
        }
    }

    fn state_code(&self) -> u32 {
        match self.gate.state() {
            State::Armed => gate_state::ARMED,
            State::Disabled => gate_state::DISABLED,
            State::Unacknowledged => gate_state::UNACKNOWLEDGED,
        }
    }

    fn answer(&self, status: u32, text: &str) -> GateResponse {
        GateResponse {
            status,
            state: self.state_code(),
            pending: self.gate.pending().len() as u32,
            newest: self.gate.pending().last().map_or(0, |p| p.seq),
            ..GateResponse::default()
        }
        .with_reason(text)
    }

    fn enable(&mut self, uid: u32, via: &str) -> GateResponse {
        if !self.enforce {
            // The simulator: a re-arm, nothing to refuse.
            self.gate.rearm_recording_only();
            self.note(Event::Enabled { uid, via: via.to_string() });
            self.summary.enables += 1;
            self.publish();
            return self.answer(gate_status::ACCEPTED, "accepted (the simulator: re-armed)");
        }
        let now = self.t0.elapsed().as_nanos() as u64;
        match self.gate.enable(now) {
            Ok(Some(_)) => {
                self.note(Event::Enabled { uid, via: via.to_string() });
                self.summary.enables += 1;
                self.publish();
                let text = "accepted: the HAL energises the plant at the next valid command (within 10 s, or the \
                            enable lapses)";
                self.answer(gate_status::ACCEPTED, text)
            }
            Ok(None) => self.answer(gate_status::ACCEPTED, "already energised: nothing changed"),
            Err(r) => {
                let text = r.0.replace("DEPLOYMENT", &self.deployment);
                self.answer(gate_status::REFUSED, &text)
            }
        }
    }

    fn ack(&mut self, uid: u32, seq: u64) -> GateResponse {
        match self.gate.check_ack(seq) {
            Ok(()) => {
                let n = self.gate.pending().len();
                self.note(Event::Acknowledged { uid, up_to: seq });
                self.summary.acks += 1;
                self.publish();
                let text = format!(
                    "acknowledged {n} fault(s) up to #{seq}; the drive stays disabled until `afc enable {}`",
                    self.deployment
                );
                self.answer(gate_status::ACCEPTED, &text)
            }
            Err(r) => self.answer(gate_status::REFUSED, &r.0),
        }
    }

    fn serve_requests(&mut self, server: &GateServer) {
        let me = afc_ipc::effective_uid();
        loop {
            let active = match server.server.receive() {
                Ok(Some(a)) => a,
                _ => return,
            };
            let req = *active.payload();
            let resp = if req.version != afc_ipc::PROTOCOL_VERSION {
                self.answer(gate_status::REFUSED, "a request of another protocol version (a mixed installation)")
            } else if req.deadline_unix_ns != 0 && unix_ns() > req.deadline_unix_ns {
                // Its sender has given up on it: an enable is an act at a moment, not later.
                self.answer(gate_status::REFUSED, "the request came after its sender stopped waiting: nothing done")
            } else if req.uid != me {
                self.answer(
                    gate_status::REFUSED,
                    &format!("uid {} may not change deployment `{}` (it runs as uid {me})", req.uid, self.deployment),
                )
            } else {
                match req.kind {
                    gate_kind::ENABLE => self.enable(req.uid, "afc enable"),
                    gate_kind::ACK => self.ack(req.uid, req.seq),
                    gate_kind::STATUS => {
                        let text = self.status_text();
                        self.answer(gate_status::ACCEPTED, &text)
                    }
                    k => self.answer(gate_status::REFUSED, &format!("unknown request kind {k}")),
                }
            };
            let _ = active.send_copy(resp);
        }
    }

    fn status_text(&self) -> String {
        let pending: Vec<String> = self.gate.pending().iter().map(|p| format!("#{} {}", p.seq, p.what)).collect();
        match self.gate.state() {
            State::Unacknowledged => format!("fault unacknowledged: {}", pending.join("; ")),
            State::Disabled => "disabled: waits for afc enable".to_string(),
            State::Armed if self.gate.energised() => "armed, energised".to_string(),
            State::Armed => "armed, not energised yet".to_string(),
        }
    }

    /// How the session ends; written when the keeper stops.
    pub fn set_end(&mut self, end: End) {
        self.end = Some(end);
    }

    /// Writes the stop entry (once): the end given, or, without one, an end before the loop (an
    /// error or a panic), in the safe state if the plant was ever energised.
    pub fn finish(&mut self) -> GateSummary {
        if self.summary.state_at_end.is_empty() {
            while let Some(n) = self.shared.ring.pop() {
                self.take(n);
            }
            let end = match self.end.take() {
                Some(e) => e,
                None => {
                    let reason = "the HAL ended outside its loop (its error, or a panic)".to_string();
                    if self.gate.energised() {
                        // Energised and ended abnormally: a fault for the operator to look at.
                        self.note(Event::Fault {
                            cycle: 0,
                            cause: "abnormal_end".into(),
                            reaction: "safe_stop".into(),
                            hard: true,
                            statusword: None,
                            emcy: None,
                            detail: Some(reason.clone()),
                        });
                    }
                    End { cycle: 0, reason, in_safe: self.gate.energised() }
                }
            };
            self.note(Event::Stop { cycle: end.cycle, reason: end.reason, in_safe: end.in_safe });
            self.summary.state_at_end = format!("{:?}", self.gate.state()).to_lowercase();
            self.summary.pending_at_end =
                self.gate.pending().iter().map(|p| format!("#{} {}", p.seq, p.what)).collect();
        }
        self.summary.clone()
    }
}
