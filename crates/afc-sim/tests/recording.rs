//! The lean loop and the recording give the runs of `Simulation::step` bit for bit: the summary
//! of the lean loop equals the one over the stepped records, a recording's regenerated records
//! equal the stepped ones, and a run that goes non-finite is flagged.

use std::path::Path;

use afc_config::Config;
use afc_sim::{Record, Recording, Simulation, Summary, run_summary, summary_builder};

fn load(name: &str) -> Config {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(format!("{name}.toml"));
    Config::load(p).unwrap_or_else(|e| panic!("{e}"))
}

/// Every figure but `wall_s` (each run's own time), as bits.
fn bits(s: &Summary) -> Vec<u64> {
    [
        s.max_abs_e,
        s.max_abs_e_after_transient,
        s.max_abs_e_tail,
        s.final_abs_e,
        s.max_abs_u,
        s.chattering_tv_per_s,
        s.final_d_hat,
        s.w_hat_norm,
        s.transient_end_s,
        s.tail_start_s,
    ]
    .iter()
    .map(|v| v.to_bits())
    .chain([s.steps])
    .collect()
}

fn record_bits(r: &Record) -> Vec<u64> {
    let o = &r.out;
    [r.t, r.y, r.yd, r.u_applied, o.u, o.u_fcmac, o.u_r, o.d_hat, o.w_norm, o.e, o.e_s, o.s1, o.s2]
        .iter()
        .chain(&r.w)
        .map(|v| v.to_bits())
        .chain([r.k, o.flags as u64])
        .collect()
}

/// The summary the way it was made before the lean loop: over the records of `step`.
fn summary_of_steps(cfg: &Config) -> Summary {
    let mut sim = Simulation::new(cfg);
    let mut b = summary_builder(cfg);
    while !sim.done() {
        let r = sim.step();
        b.push(r.k, r.out.e, r.out.u, r.out.d_hat, r.out.w_norm);
    }
    b.finish(0.0)
}

#[test]
fn the_lean_loop_gives_the_summary_of_the_stepped_records() {
    for name in ["ex1-pendulum-thm1", "ex1-pendulum-thm2", "ex2-robot-thm2", "servo-thm2-50hz", "vcan-pendulum"] {
        let cfg = load(name);
        let lean = run_summary(&cfg);
        assert_eq!(bits(&lean.summary), bits(&summary_of_steps(&cfg)), "{name}");
        assert_eq!(lean.safe_outputs, 0, "{name}");
        assert!(lean.summary.wall_s > 0.0);
        // The extremes a tuner reads, against the stepped records'.
        let mut sim = Simulation::new(&cfg);
        let (mut e_s, mut lo, mut hi) = (0.0f64, f64::INFINITY, f64::NEG_INFINITY);
        while !sim.done() {
            let r = sim.step();
            e_s = e_s.max(r.out.e_s.abs());
            lo = lo.min(r.out.d_hat);
            hi = hi.max(r.out.d_hat);
        }
        assert_eq!((lean.max_abs_e_s, lean.d_hat_min, lean.d_hat_max), (e_s, lo, hi), "{name}");
        assert!(e_s > 0.0 && lo < hi, "{name}: the run moved neither e_s nor D_hat");
    }
}

#[test]
fn a_recording_regenerates_the_stepped_records_bit_for_bit() {
    // Theorem 1 (many stick-slip reversals), third order, a command delay.
    for name in ["ex1-pendulum-thm1", "ex3-third-order-thm2", "vcan-pendulum"] {
        let mut cfg = load(name);
        // Several chunks and a partial last one.
        cfg.run.steps = cfg.run.steps.min(3 * afc_sim::CHUNK + 1234);
        let mut sim = Simulation::new(&cfg);
        let stepped: Vec<Vec<u64>> = std::iter::from_fn(|| (!sim.done()).then(|| record_bits(&sim.step()))).collect();
        let mut reports = Vec::new();
        let rec = Recording::run(&cfg, |done, total| reports.push((done, total)));
        assert_eq!(rec.chunks() as u64, cfg.run.steps.div_ceil(afc_sim::CHUNK), "{name}");
        assert!(rec.chunks() >= 3);
        assert_eq!(reports.last(), Some(&(cfg.run.steps, cfg.run.steps)), "{name}: {reports:?}");
        let mut replayed = Vec::new();
        rec.replay(|r| replayed.push(record_bits(r)));
        assert_eq!(replayed.len(), stepped.len(), "{name}");
        for (k, (a, b)) in replayed.iter().zip(&stepped).enumerate() {
            assert_eq!(a, b, "{name}: sample {k} differs");
        }
        // Chunk by chunk, out of order, as the trajectory writer's threads take them.
        for i in (0..rec.chunks()).rev() {
            let mut v = Vec::new();
            rec.replay_chunk(i, |r| v.push(record_bits(r)));
            let range = rec.chunk_range(i);
            assert_eq!(v, stepped[range.start as usize..range.end as usize], "{name}: chunk {i}");
        }
        assert_eq!(bits(&rec.outcome.summary), bits(&summary_of_steps(&cfg)), "{name}");
    }
}

#[test]
fn a_run_that_goes_non_finite_is_flagged() {
    // D_hat(0) = 1e300 drives the third-order plant to infinity at once: from then on the
    // controller sees non-finite measurements, commands 0 and reports e = 0, so the error
    // figures alone would look fine.
    let mut cfg = load("ex3-third-order-thm2");
    cfg.run.steps = 1000;
    let ok = run_summary(&cfg);
    cfg.controller.d_hat0 = 1e300;
    let bad = run_summary(&cfg);
    assert!(!ok.diverged() && ok.first_safe_output_s.is_none() && ok.safe_outputs == 0);
    assert!(bad.diverged(), "{bad:?}");
    assert_eq!(bad.first_safe_output_s, Some(0.001));
    assert_eq!(bad.safe_outputs, 999);
    assert_ne!(bad.flags & afcmac::flags::NONFINITE_INPUT, 0);
    assert!(bad.summary.max_abs_e_tail == 0.0, "the error figures do not show it: {bad:?}");
}
