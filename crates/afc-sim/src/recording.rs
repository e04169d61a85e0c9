//! A whole run, kept for what is wanted of it afterwards.
//!
//! - [`run_summary`]: the figures only ([`Outcome`]): the loop of the benchmark plus the
//!   summary, nothing kept per sample. What the batch runs and a tuner need.
//! - [`Recording::run`]: the same loop, plus a checkpoint (a clone of the [`Simulation`]) every
//!   [`CHUNK`] samples. The trajectory is regenerated from the checkpoints afterwards, chunk by
//!   chunk and on as many threads as wanted, bit for bit the records [`Simulation::step`] gives
//!   (a run is a function of its configuration). Keeping every sample instead (about 216 bytes
//!   each, 13 MB for the 60 s Example 1 run) costs more than the loop itself on a VM where a
//!   page fault takes microseconds; the checkpoints take a few kilobytes.
//!
//! Both measure `wall_s` the same way: from building the simulation (plant, design step,
//! reference model) to the end of the last sample, with the summary and, for a recording, the
//! checkpoints (their allocation included). Regenerating, formatting and writing the outputs
//! come after and are not counted.

use std::ops::Range;
use std::time::Instant;

use afc_config::Config;
use afcmac::flags;
use serde::Serialize;

use crate::{Record, Simulation, Summary, summary_builder};

/// Samples per checkpoint of a [`Recording`] (and between progress reports).
pub const CHUNK: u64 = 4096;

/// A run's figures: the [`Summary`] and what its flags tell (cheap, counted in the loop).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Outcome {
    pub summary: Summary,
    /// Samples whose command was the safe output `u = 0` ([`flags::SAFE_OUTPUT`]): a non-finite
    /// measurement or reference (the plant went non-finite), or an adaptive state that
    /// overflowed and was reset. The summary's error figures skip such samples' error (it is
    /// reported as 0), so a tuner must look here.
    pub safe_outputs: u64,
    /// The time of the first such sample, s.
    pub first_safe_output_s: Option<f64>,
    /// Samples whose command the output limit clipped.
    pub saturated: u64,
    /// The flags of every sample, OR-ed ([`afcmac::flags`]).
    pub flags: u32,
    /// The largest |e_s| (the sliding variable of the adaptive laws) over the run.
    pub max_abs_e_s: f64,
    /// The smallest and largest `D_hat` the commands used.
    pub d_hat_min: f64,
    pub d_hat_max: f64,
}

impl Outcome {
    /// Whether the run went non-finite or overflowed (any safe output).
    pub fn diverged(&self) -> bool {
        self.safe_outputs > 0
    }
}

/// Counts the flags of the samples, in the loop.
#[derive(Debug, Default)]
struct FlagCount {
    safe_outputs: u64,
    first_safe_output: Option<u64>,
    saturated: u64,
    flags: u32,
    max_e_s: f64,
    d_hat: Option<(f64, f64)>,
}

impl FlagCount {
    #[inline(always)]
    fn push(&mut self, k: u64, f: u32, e_s: f64, d_hat: f64) {
        self.flags |= f;
        self.max_e_s = self.max_e_s.max(e_s.abs());
        let (lo, hi) = self.d_hat.unwrap_or((d_hat, d_hat));
        self.d_hat = Some((lo.min(d_hat), hi.max(d_hat)));
        if f & flags::SAFE_OUTPUT != 0 {
            self.safe_outputs += 1;
            self.first_safe_output.get_or_insert(k);
        }
        if f & flags::SATURATED != 0 {
            self.saturated += 1;
        }
    }
}

/// The one loop of both: `at_chunk` sees the simulation at the start of each chunk,
/// `progress(done, total)` is called at its end.
#[inline(always)]
fn drive(cfg: &Config, mut at_chunk: impl FnMut(&Simulation), mut progress: impl FnMut(u64, u64)) -> Outcome {
    let start = Instant::now();
    let mut sim = Simulation::new(cfg);
    let mut summary = summary_builder(cfg);
    let mut count = FlagCount::default();
    while !sim.done() {
        at_chunk(&sim);
        sim.run_to(sim.k() + CHUNK, |k, out| {
            summary.push(k, out.e, out.u, out.d_hat, out.w_norm);
            count.push(k, out.flags, out.e_s, out.d_hat);
        });
        progress(sim.k(), sim.steps());
    }
    let wall_s = start.elapsed().as_secs_f64();
    Outcome {
        summary: summary.finish(wall_s),
        safe_outputs: count.safe_outputs,
        first_safe_output_s: count.first_safe_output.map(|k| k as f64 * cfg.run.sample_period),
        saturated: count.saturated,
        flags: count.flags,
        max_abs_e_s: count.max_e_s,
        d_hat_min: count.d_hat.map_or(f64::NAN, |d| d.0),
        d_hat_max: count.d_hat.map_or(f64::NAN, |d| d.1),
    }
}

/// Runs `cfg` keeping its figures only. The summary equals, bit for bit, one accumulated over
/// the records of [`Simulation::step`]; `wall_s` is this run's (see the module's docs).
pub fn run_summary(cfg: &Config) -> Outcome {
    drive(cfg, |_| {}, |_, _| {})
}

/// A run kept for its outputs: its figures, and a checkpoint every [`CHUNK`] samples from which
/// the records are regenerated.
#[derive(Debug)]
pub struct Recording {
    pub outcome: Outcome,
    checkpoints: Vec<Simulation>,
    steps: u64,
}

impl Recording {
    /// Runs `cfg`, calling `progress(done, total)` every [`CHUNK`] samples (the caller decides by
    /// the clock whether to show it).
    pub fn run(cfg: &Config, progress: impl FnMut(u64, u64)) -> Recording {
        // Allocated inside the timed loop, at its first chunk: `wall_s` includes it.
        let mut checkpoints = Vec::new();
        let chunks = cfg.run.steps.div_ceil(CHUNK) as usize;
        let outcome = drive(
            cfg,
            |sim| {
                checkpoints.reserve_exact(chunks.saturating_sub(checkpoints.len()));
                checkpoints.push(sim.clone());
            },
            progress,
        );
        Recording { outcome, checkpoints, steps: cfg.run.steps }
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The number of chunks, each regenerated on its own.
    pub fn chunks(&self) -> usize {
        self.checkpoints.len()
    }

    /// The samples of chunk `i`.
    pub fn chunk_range(&self, i: usize) -> Range<u64> {
        let start = i as u64 * CHUNK;
        start.min(self.steps)..(start + CHUNK).min(self.steps)
    }

    /// Regenerates the records of chunk `i` into `sink`, in order.
    pub fn replay_chunk(&self, i: usize, mut sink: impl FnMut(&Record)) {
        let Some(checkpoint) = self.checkpoints.get(i) else { return };
        let mut sim = checkpoint.clone();
        for _ in self.chunk_range(i) {
            sink(&sim.step());
        }
    }

    /// Regenerates every record into `sink`, in order.
    pub fn replay(&self, mut sink: impl FnMut(&Record)) {
        for i in 0..self.chunks() {
            self.replay_chunk(i, &mut sink);
        }
    }
}
