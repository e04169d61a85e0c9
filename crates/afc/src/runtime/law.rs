//! The controller's law as a function of what it consumed: the state samples it answered (with
//! their cycles), the adaptive state it started from and the parameter changes it applied. The
//! controller process (`runtime::controller`) and `afc replay` both step this one type, so a
//! replay computes what the controller computed, bit for bit, within one build.
//!
//! No clock, no I/O; after construction (and [`Law::new`]'s reservation of room for the
//! run's changes) nothing allocates.

use afc_config::{Config, LiveReference};
use afc_ipc::{CommandSample, PROTOCOL_VERSION, ParamChange, param_keys};

/// The AFCMAC, the reference model with its live changes, and the engagement state.
#[derive(Debug, Clone)]
pub struct Law {
    pub ctrl: afcmac::Afcmac,
    pub reference: afcmac::ReferenceModel,
    n: usize,
    bumpless: bool,
    engage_seq: Option<u64>,
    ramp_samples: f64,
    /// The reference as a live change sees it (`None`: a step or piecewise reference).
    live: Option<LiveReference>,
    /// The last cycle answered.
    pub last_seq: Option<u64>,
}

/// Why a change could not be applied (never expected: the tuning service checked it first).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ApplyError {
    Gains,
    Reference,
}

impl Law {
    /// The law of `cfg` from its initial adaptive state, with room for `cfg.tuning.max_changes`.
    pub fn new(cfg: &Config) -> Law {
        let ctrl = cfg.build_controller();
        let mut reference = cfg.build_reference();
        reference.reserve_changes(cfg.tuning.max_changes);
        Law {
            n: ctrl.order(),
            ctrl,
            reference,
            bumpless: cfg.runtime.bumpless,
            engage_seq: None,
            ramp_samples: (cfg.runtime.ramp / cfg.run.sample_period).max(1.0),
            live: cfg.tuning.reference,
            last_seq: None,
        }
    }

    /// Applies a change (its whole parameter set) from cycle `c.seq` on: the gains from the next
    /// step, the reference's signal where the change set a reference key. No allocation.
    pub fn apply(&mut self, c: &ParamChange) -> Result<(), ApplyError> {
        let gains =
            afcmac::Gains { gamma1: c.gamma1, gamma2: c.gamma2, sigma1: c.sigma1, sigma2: c.sigma2, beta: c.beta };
        let reference_keys = param_keys::REF_KIND | param_keys::REF_AMPLITUDE | param_keys::REF_PERIOD;
        let signal = if c.keys & reference_keys != 0 {
            let live = self.live.ok_or(ApplyError::Reference)?;
            Some(live.signal(c.ref_kind, c.ref_amplitude, c.ref_period).ok_or(ApplyError::Reference)?)
        } else {
            None
        };
        if gains != self.ctrl.gains() && !self.ctrl.set_gains(&gains) {
            return Err(ApplyError::Gains);
        }
        if let Some(s) = signal
            && !self.reference.change_signal(c.seq, s)
        {
            return Err(ApplyError::Reference);
        }
        Ok(())
    }

    /// Does the part of cycle `k`'s step that does not depend on its measurement (the reference
    /// model's sample), ahead of it: for a loop that has answered cycle `k - 1` and waits. The
    /// step then computes the same command, bit for bit, as without it (replay never calls it);
    /// a change applied at `k` or a restart of the reference discards what was prepared.
    pub fn prepare(&mut self, k: u64) {
        self.reference.prepare(k);
    }

    /// The answer to the state `x` of cycle `k` that the HAL published while not applying
    /// commands (`command_flags::DISENGAGED`): no step, no adaptation, `u` = 0; the next
    /// [`Law::step`] starts afresh as after a gap (the s2 estimator reset; with bumpless
    /// engagement, the reference restarted at the measured state and the command ramped in).
    pub fn hold(&mut self, k: u64, x: &[f64; afc_ipc::MAX_STATE]) -> CommandSample {
        self.last_seq = None;
        if self.bumpless {
            self.engage_seq = None;
        }
        // The reference goes on (its sample at k, for the log): only the controller waits.
        self.reference.seek(k);
        let yd = self.reference.derivatives()[0];
        CommandSample {
            version: PROTOCOL_VERSION,
            flags: afc_ipc::command_flags::DISENGAGED,
            seq: k,
            yd,
            order: self.n as u32,
            x: *x,
            ..CommandSample::default()
        }
    }

    /// The command answering the state `x` of cycle `k` (timing, index and session left 0):
    /// a gap in the cycles (a stall, a restart) resets the s2 estimator; with bumpless
    /// engagement the first sample restarts the reference at the measured state and the
    /// command ramps in.
    pub fn step(&mut self, k: u64, x: &[f64; afc_ipc::MAX_STATE]) -> CommandSample {
        if self.last_seq.is_none_or(|l| k != l + 1) {
            self.ctrl.reset_s2();
            if self.bumpless && self.engage_seq.is_none() {
                // Start the reference from the measured state; ramp the command in.
                self.reference.restart_at(k, &x[..self.n]);
                self.engage_seq = Some(k);
            }
        }
        // One step forward on consecutive samples; a catch-up after a gap or a restart.
        self.reference.seek(k);
        let yd = self.reference.derivatives();
        let out = self.ctrl.step(&x[..self.n], &yd);
        let alpha = match self.engage_seq {
            Some(k0) => ((k - k0) as f64 / self.ramp_samples).min(1.0),
            None => 1.0,
        };
        self.last_seq = Some(k);
        CommandSample {
            version: PROTOCOL_VERSION,
            flags: out.flags,
            seq: k,
            u: alpha * out.u,
            u_fcmac: out.u_fcmac,
            u_r: out.u_r,
            d_hat: out.d_hat,
            e: out.e,
            e_s: out.e_s,
            s1: out.s1,
            s2: out.s2,
            yd: yd[0],
            w_norm: out.w_norm,
            order: self.n as u32,
            x: *x,
            ..CommandSample::default()
        }
    }
}

/// The fields of a command the law computes, by name (replay compares them bit for bit).
pub const COMPARED: [&str; 11] = ["u", "u_fcmac", "u_r", "d_hat", "e", "e_s", "s1", "s2", "yd", "w_hat_norm", "flags"];

/// `c`'s compared fields, as bits, in the order of [`COMPARED`].
pub fn compared_bits(c: &CommandSample) -> [u64; 11] {
    [
        c.u.to_bits(),
        c.u_fcmac.to_bits(),
        c.u_r.to_bits(),
        c.d_hat.to_bits(),
        c.e.to_bits(),
        c.e_s.to_bits(),
        c.s1.to_bits(),
        c.s2.to_bits(),
        c.yd.to_bits(),
        c.w_norm.to_bits(),
        u64::from(c.flags),
    ]
}
