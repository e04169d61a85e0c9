//! The paper's results, reproduced in closed loop. Each run names the figure of ours that is set
//! against the paper's number and requires it within a factor of 2 (README's reproduction table
//! lists the deviations); the paper's orderings and the chattering contrast are asserted too.

use std::path::Path;

use afc_config::Config;
use afc_sim::{Record, Simulation, Summary, summary_builder};
use afcmac::fcmac;

fn load(name: &str) -> Config {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(format!("{name}.toml"));
    Config::load(p).unwrap_or_else(|e| panic!("{e}"))
}

fn run(cfg: &Config, mut each: impl FnMut(&Record)) -> Summary {
    let mut sim = Simulation::new(cfg);
    let mut b = summary_builder(cfg);
    sim.run(
        |r| {
            b.push(r.k, r.out.e, r.out.u, r.out.d_hat, r.out.w_norm);
            each(r);
        },
        u64::MAX,
        |_, _| {},
    );
    b.finish(0.0)
}

fn summary(name: &str) -> Summary {
    run(&load(name), |_| {})
}

fn within_factor_2(what: &str, ours: f64, paper: f64) {
    let ratio = ours / paper;
    assert!((0.5..=2.0).contains(&ratio), "{what}: ours {ours:.6} vs paper {paper} (ratio {ratio:.3})");
}

/// The `[[paper]]` entries of a config, each checked against the named figure of ours.
fn check_paper_entries(name: &str, s: &Summary) -> usize {
    let cfg = load(name);
    for p in &cfg.paper {
        within_factor_2(&format!("{name} {} {}", p.figure, p.metric), s.metric(&p.metric).unwrap(), p.value);
    }
    cfg.paper.len()
}

#[test]
fn example_1_residual_sets_and_their_ordering() {
    // Figure set against the paper's residual set (configs' [[paper]] entries): max |e| after
    // the first reference switch, within a factor of 2 of 0.0096 and 0.0037.
    let coarse = summary("ex1-pendulum-thm2");
    let fine = summary("ex1-pendulum-thm2-fine");
    assert_eq!(check_paper_entries("ex1-pendulum-thm2", &coarse), 1);
    assert_eq!(check_paper_entries("ex1-pendulum-thm2-fine", &fine), 1);
    assert!(fine.max_abs_e_after_transient < coarse.max_abs_e_after_transient, "(72) must be below (71)");
}

#[test]
fn example_1_theorem_1_chatters_and_theorem_2_does_not() {
    let thm1 = summary("ex1-pendulum-thm1");
    let thm2 = summary("ex1-pendulum-thm2");
    assert!(
        thm1.chattering_tv_per_s >= 100.0 * thm2.chattering_tv_per_s,
        "Theorem 1 {} vs Theorem 2 {}",
        thm1.chattering_tv_per_s,
        thm2.chattering_tv_per_s
    );
    // "Does not chatter": over the tail, u varies by less than its own range per second;
    // "chatters": by more than ten times its range per second.
    assert!(thm2.chattering_tv_per_s < thm2.max_abs_u, "{thm2:?}");
    assert!(thm1.chattering_tv_per_s > 10.0 * thm1.max_abs_u, "{thm1:?}");
    // Theorem 1 tracks (its error settles in a band set by the sample rate, not at zero).
    assert!(thm1.max_abs_e_after_transient < 0.0096, "{thm1:?}");
}

#[test]
fn figure_6_small_initial_bound_still_chatters_under_theorem_1() {
    let thm1 = summary("ex1-pendulum-fig6-thm1");
    let thm2 = summary("ex1-pendulum-fig6-thm2");
    assert!(thm1.chattering_tv_per_s >= 100.0 * thm2.chattering_tv_per_s, "{thm1:?} vs {thm2:?}");
    assert!(thm1.chattering_tv_per_s > 10.0 * thm1.max_abs_u);
    assert!(thm2.chattering_tv_per_s < thm2.max_abs_u);
}

#[test]
fn example_2_stays_within_the_papers_plot_ranges() {
    // The paper gives no residual number for Example 2; its Fig. 7 shows the error within
    // +-0.1 rad and the control within +-20. Ours: max |e| over the run (the initial error of
    // 0.1 included) and max |u| (set by D_hat(0) = 30 at the first sample).
    let s = summary("ex2-robot-thm2");
    assert_eq!(check_paper_entries("ex2-robot-thm2", &s), 2);
    assert!(s.max_abs_e_after_transient < 0.1);
}

#[test]
fn example_3_residual_sets_and_the_tenfold_reduction() {
    // Figure set against the paper's residual set (configs' [[paper]] entries): |e| at the end
    // of the run (the steady error on the last reference plateau), against 0.0036 and 0.00036.
    let coarse = summary("ex3-third-order-thm2");
    let fine = summary("ex3-third-order-thm2-fine");
    assert_eq!(check_paper_entries("ex3-third-order-thm2", &coarse), 1);
    assert_eq!(check_paper_entries("ex3-third-order-thm2-fine", &fine), 1);
    // "About a tenth": within a factor of 2 of one tenth.
    let ratio = fine.final_abs_e / coarse.final_abs_e;
    assert!((0.05..=0.2).contains(&ratio), "(83)/(82) = {ratio}");
    assert!(coarse.chattering_tv_per_s < coarse.max_abs_u && fine.chattering_tv_per_s < fine.max_abs_u);
}

#[test]
fn plateau_weights_match_the_sigma_modification_equilibrium() {
    // On a plateau of Theorem 2 where w_hat has settled, w_hat' = 0 gives
    // w_hat = -(gamma1/sigma1) e_s A^T h, so u_FCMAC = -(gamma1/sigma1) |A^T h|^2 e_s, and with
    // h close to 1/4 each, |A^T h|^2 = 117/16. Checked just before the first switch (t = 16 s),
    // after 16 s (8 time constants of sigma1 = 0.5) on the r = 1 plateau.
    let cfg = load("ex1-pendulum-thm2");
    let (gamma1, sigma1) = match cfg.controller.compensation {
        afcmac::Compensation::Smooth { sigma1, .. } => (cfg.controller.gamma1, sigma1),
        _ => unreachable!(),
    };
    let k_check = (16.0 / cfg.run.sample_period) as u64 - 1;
    let mut at = None;
    run(&cfg, |r| {
        if r.k == k_check {
            at = Some(*r);
        }
    });
    let r = at.unwrap();
    let h = fcmac::firing(&cfg.controller.membership, r.out.s1, r.out.s2);
    let a = fcmac::regressor(&h);
    let norm2: f64 = a.iter().map(|v| v * v).sum();
    assert!((norm2 / (117.0 / 16.0) - 1.0).abs() < 0.01, "|A^T h|^2 = {norm2}, h = {h:?}");
    let predicted = -(gamma1 / sigma1) * norm2 * r.out.e_s;
    let rel = (r.out.u_fcmac - predicted).abs() / predicted.abs();
    assert!(r.out.u_fcmac.abs() > 1.0, "not a loaded plateau: u_fcmac = {}", r.out.u_fcmac);
    assert!(rel < 0.01, "u_FCMAC = {} vs predicted {predicted} (rel. {rel:.2e})", r.out.u_fcmac);
    // And the weights themselves lie along A^T h (whose entries are at most 1).
    let scale = -(gamma1 / sigma1) * r.out.e_s;
    for (w, aj) in r.w.iter().zip(a.iter()) {
        assert!((w - scale * aj).abs() < 0.01 * scale.abs(), "w = {:?} vs {scale} A^T h", r.w);
    }
}

#[test]
fn two_runs_are_bit_identical() {
    for name in ["ex1-pendulum-thm1", "ex3-third-order-thm2"] {
        let cfg = load(name);
        let mut a = Vec::new();
        let mut b = Vec::new();
        run(&cfg, |r| a.push(*r));
        run(&cfg, |r| b.push(*r));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(format!("{x:?}"), format!("{y:?}"), "{name} differs at sample {}", x.k);
        }
    }
}

#[test]
fn command_delay_applies_the_command_of_k_minus_delay() {
    let mut cfg = load("ex1-pendulum-thm2");
    cfg.run.command_delay = 1;
    let mut v = Vec::new();
    run(&cfg, |r| v.push(*r));
    assert_eq!(v[0].u_applied, 0.0);
    for w in v.windows(2).take(5000) {
        assert_eq!(w[1].u_applied, w[0].out.u);
    }
    // The paper's gains keep Example 1 stable at 1 kHz with one sample of delay.
    let s = run(&cfg, |_| {});
    assert!(s.max_abs_e_after_transient < 0.02, "{s:?}");
}

#[test]
fn the_servo_tracks_at_50_hz_with_one_sample_of_delay() {
    // The low-rate config for the real-time CAN run in the emulated VM: it must track in the
    // simulator at the same rate and delay ("tracks" is defined against this run).
    let cfg = load("servo-thm2-50hz");
    assert_eq!((cfg.run.sample_period, cfg.run.command_delay), (0.02, 1));
    let s = run(&cfg, |_| {});
    assert!(s.max_abs_e_after_transient < 0.05, "{s:?}");
    assert!(s.final_abs_e < 0.01, "{s:?}");
    assert!(s.chattering_tv_per_s < s.max_abs_u, "{s:?}");
    // The tuning matters: with the paper's beta = 1 the same loop does not track at this rate and delay.
    let mut tight = cfg.clone();
    if let afcmac::Compensation::Smooth { sigma1, sigma2, .. } = tight.controller.compensation {
        tight.controller.compensation = afcmac::Compensation::Smooth { sigma1, sigma2, beta: 1.0 };
    }
    let t = run(&tight, |_| {});
    assert!(!(t.max_abs_e_tail < 0.05), "beta = 1 should not track at 50 Hz with delay: {t:?}");
}
