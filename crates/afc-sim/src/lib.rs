//! The closed loop in one process: plant, reference model and AFCMAC stepped at the sample
//! period, deterministic to the bit, with the command delay a CiA 402 drive adds.
//!
//! - [`Simulation`]: one run built from a validated configuration.
//! - [`Record`]: what one sample leaves behind (the trajectory file's row).
//! - [`SummaryBuilder`] / [`Summary`]: the tracking figures, accumulated online in constant
//!   memory so that the real-time processes can use the same definitions.

mod summary;

pub use summary::{Summary, SummaryBuilder};

use afc_config::Config;
use afcmac::{Afcmac, ReferenceModel, StepOutput, WEIGHTS};
use plant::{DelayLine, Plant, PlantModel};

/// One sample of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Record {
    pub k: u64,
    pub t: f64,
    pub y: f64,
    pub yd: f64,
    /// The controller's output (commanded) and the internals behind it.
    pub out: StepOutput,
    /// The input the plant received during this sample (the command of `k - delay`).
    pub u_applied: f64,
    /// `w_hat` after this sample's update.
    pub w: [f64; WEIGHTS],
}

/// One closed-loop run.
#[derive(Debug)]
pub struct Simulation {
    pub plant: PlantModel,
    pub controller: Afcmac,
    pub reference: ReferenceModel,
    delay: DelayLine,
    period: f64,
    substeps: u32,
    steps: u64,
    k: u64,
}

impl Simulation {
    pub fn new(cfg: &Config) -> Self {
        Simulation {
            plant: cfg.build_plant(),
            controller: cfg.build_controller(),
            reference: cfg.build_reference(),
            delay: DelayLine::new(cfg.run.command_delay),
            period: cfg.run.sample_period,
            substeps: cfg.run.substeps,
            steps: cfg.run.steps,
            k: 0,
        }
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }
    pub fn done(&self) -> bool {
        self.k >= self.steps
    }

    /// Runs sample `k`: measure, compute, apply (after the delay), integrate one period.
    pub fn step(&mut self) -> Record {
        let k = self.k;
        let t = k as f64 * self.period;
        let yd = self.reference.derivatives();
        let x = self.plant.state();
        let y = x[0];
        let out = self.controller.step(x, &yd);
        let u_applied = self.delay.push(out.u);
        self.plant.advance(t, u_applied, self.period, self.substeps);
        self.reference.advance();
        self.k += 1;
        Record { k, t, y, yd: yd[0], out, u_applied, w: *self.controller.weights() }
    }

    /// Runs the remaining samples into `sink`, calling `progress(done, total)` every `every`
    /// samples.
    pub fn run(&mut self, mut sink: impl FnMut(&Record), every: u64, mut progress: impl FnMut(u64, u64)) {
        let every = every.max(1);
        while !self.done() {
            let r = self.step();
            sink(&r);
            if self.k.is_multiple_of(every) {
                progress(self.k, self.steps);
            }
        }
    }
}

/// The index of the first sample after the transient (see [`SummaryBuilder`]) in a run of
/// `steps` samples: the first reference switch, or 10 % of the run where it has none.
pub fn transient_end(cfg: &Config, steps: u64) -> u64 {
    let duration = steps as f64 * cfg.run.sample_period;
    let t = cfg.reference.signal.first_switch().filter(|&t| t < duration).unwrap_or(0.1 * duration);
    ((t / cfg.run.sample_period).ceil() as u64).min(steps)
}

/// A summary builder with this configuration's windows, for a run of `steps` samples.
pub fn summary_builder_for(cfg: &Config, steps: u64) -> SummaryBuilder {
    SummaryBuilder::new(steps, cfg.run.sample_period, transient_end(cfg, steps))
}

/// A summary builder for the configuration's own run length.
pub fn summary_builder(cfg: &Config) -> SummaryBuilder {
    summary_builder_for(cfg, cfg.run.steps)
}
