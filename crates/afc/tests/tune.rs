//! `afc tune` on axes identified through the real processes (`afc identify --lockstep` on the
//! simulator: logger, identify role and HAL over iceoryx2), judged by `afc sim` on the true axis,
//! which the tuner never sees: the tuned config tracks it within the tuner's own prediction at
//! every corner of the uncertainty set; settings that meet Theorem 2 but whose sampled loop
//! with its delay is unstable are refused, and `afc sim` shows them oscillate; a torque limit
//! too small for the reference is refused with the shortfall named.

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::Mutex;

use afc_tune::design::fmt_g;
use serde_json::Value;

mod common;
use common::afc;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

/// The true axis: not the config's default servo, and unknown to the tuner but through
/// `afc identify`.
const J: f64 = 0.08;
const VISCOUS: f64 = 0.03;
const COULOMB: f64 = 0.08;
const BREAKAWAY: f64 = 0.11;

/// The 50 Hz servo config at `period` with the true axis as its plant and `limit` as
/// `hal.command_limit`: (config, run directory).
fn config(name: &str, period: f64, limit: f64) -> (PathBuf, PathBuf) {
    let plant = format!(
        "model = \"servo\"\ninitial_state = [0.0, 0.0]\ninertia = {J}\nviscous = {VISCOUS}\ncoulomb = {COULOMB}\n\
         breakaway = {BREAKAWAY}\ngear_ratio = 10.0\nencoder_counts = 4096"
    );
    let (cfg, out, _) = common::test_config(
        "t",
        "servo-thm2-50hz",
        name,
        &[
            ("sample_period = 0.02    # s: 50 Hz", &format!("sample_period = {period}")),
            ("model = \"servo\"\ninitial_state = [0.0, 0.0]", &plant),
        ],
        &format!("[hal]\ncommand_limit = {limit}\n"),
    );
    (cfg, out)
}

/// `afc identify CFG --lockstep`: the report's path.
fn identify(cfg: &Path, out: &Path) -> PathBuf {
    let o = afc().arg("identify").arg(cfg).arg("--lockstep").arg("--out").arg(out).output().unwrap();
    assert!(o.status.success(), "afc identify: {}", String::from_utf8_lossy(&o.stderr));
    out.join("identify.json")
}

/// `afc tune CFG --identified REPORT --json ARGS...`: the output and the JSON report.
fn tune(cfg: &Path, report: &Path, args: &[&str]) -> (Output, Value) {
    let o = afc().arg("tune").arg(cfg).arg("--identified").arg(report).arg("--json").args(args).output().unwrap();
    let v: Value = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("no JSON report ({e}); stderr: {}", String::from_utf8_lossy(&o.stderr)));
    (o, v)
}

/// `afc sim CFG --set ...`: its summary.
fn sim(cfg: &Path, out: &Path, sets: &[String]) -> Value {
    let mut c = afc();
    c.args(["sim", "--json", "--no-plots", "--out"]).arg(out).arg(cfg);
    for s in sets {
        c.arg("--set").arg(s);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "afc sim {sets:?}: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// The true axis scaled to a corner of the uncertainty set, as `--set`s.
fn true_axis_at(corner: &Value) -> Vec<String> {
    let (js, fs) = (f(&corner["inertia_scale"]), f(&corner["friction_scale"]));
    vec![
        format!("plant.inertia={}", J * js),
        format!("plant.viscous={}", VISCOUS * fs),
        format!("plant.coulomb={}", COULOMB * fs),
        format!("plant.breakaway={}", BREAKAWAY * fs),
        format!("run.command_delay={}", corner["delay"].as_u64().unwrap()),
    ]
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn the_tuned_config_tracks_the_true_axis_within_the_prediction_at_every_corner() {
    let _g = serial();
    let limit = 2.0;
    let (cfg, out) = config("tracks", 0.001, limit);
    let report = identify(&cfg, &out);
    let tuned = out.with_file_name("tuned.toml");
    let (o, v) = tune(&cfg, &report, &["--out", tuned.to_str().unwrap()]);
    assert!(o.status.success(), "afc tune: {}", String::from_utf8_lossy(&o.stderr));
    let verdict = &v["verdict"];
    assert_eq!(verdict["failures"].as_array().map(Vec::len), Some(0), "{verdict}");
    assert_eq!(v["written"].as_str(), tuned.to_str());
    assert_eq!(v["problem"]["torque_limit_source"].as_str(), Some("hal.command_limit"));
    // The design step accepts it too.
    let check = afc().arg("check").arg(&tuned).output().unwrap();
    assert!(check.status.success(), "afc check: {}", String::from_utf8_lossy(&check.stderr));

    let worst = f(&verdict["predicted_max_abs_e"]);
    let runs = verdict["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 9, "the identified axis and the 8 corners");
    for (i, r) in runs.iter().enumerate() {
        let corner = &r["corner"];
        let s = sim(&tuned, &out.with_file_name(format!("sim-{i}")), &true_axis_at(corner));
        let (e, u) = (f(&s["max_abs_e_after_transient"]), f(&s["max_abs_u"]));
        let predicted = f(&r["max_abs_e_after_transient"]);
        eprintln!("{corner}: true axis max |e| {e:.6} (predicted {predicted:.6}, worst {worst:.6}), max |u| {u:.4}");
        assert!(e > 0.0 && e <= worst, "{corner}: max |e| {e} beyond the tuner's worst {worst}");
        // The prediction is of this corner, not only a bound: the identification's error is small.
        assert!((e / predicted - 1.0).abs() < 0.05, "{corner}: max |e| {e} against the predicted {predicted}");
        assert!(u <= limit * 0.9, "{corner}: max |u| {u} beyond the usable torque");
    }
}

#[test]
fn settings_that_meet_theorem_2_but_whose_delayed_sampled_loop_is_unstable_are_refused_and_oscillate() {
    let _g = serial();
    let period = 0.02;
    let (cfg, out) = config("unstable", period, 2.0);
    let report = identify(&cfg, &out);
    let tuned = out.with_file_name("tuned.toml");
    let (o, v) = tune(&cfg, &report, &["--out", tuned.to_str().unwrap()]);
    assert!(o.status.success(), "afc tune: {}", String::from_utf8_lossy(&o.stderr));
    // The tuned surface rate omega_s with beta divided so that omega_s T = 1.5: with one sample
    // of delay the surface loop z^2 - z + omega_s T = 0 is unstable (beyond 1), without it
    // (z - 1 + omega_s T = 0) it is not. c, Q and the sigmas, all Theorem 2 reads, are unchanged.
    let omega_s = f(&v["search"]["chosen"]["omega_s"]);
    let beta = f(&v["verdict"]["settings"]["beta"]);
    let hot = beta * omega_s * period / 1.5;
    let text = std::fs::read_to_string(&tuned).unwrap();
    let line = text.lines().find(|l| l.starts_with("beta = ")).expect("a beta line");
    let unstable = out.with_file_name("unstable.toml");
    std::fs::write(&unstable, text.replace(line, &format!("beta = {hot:?}"))).unwrap();

    let check = afc().arg("check").arg(&unstable).output().unwrap();
    let said = String::from_utf8_lossy(&check.stdout);
    assert!(check.status.success(), "afc check refuses it: {}", String::from_utf8_lossy(&check.stderr));
    assert!(said.contains("Theorem 2: max(sigma1, 3/4 sigma2)") && said.contains("holds"), "{said}");

    let (o, v) = tune(&unstable, &report, &["--check"]);
    assert!(!o.status.success(), "afc tune --check passed settings whose loop is unstable");
    let verdict = &v["verdict"];
    assert_eq!(verdict["theorem2"]["holds"].as_bool(), Some(true), "Theorem 2 with its margin holds: {verdict}");
    let nominal = &verdict["linear"]["corners"][0];
    assert_eq!(nominal["corner"]["inertia_scale"].as_f64(), Some(1.0));
    assert!(f(&nominal["max_modulus"]) > 1.0, "the identified axis's loop is not unstable: {nominal}");
    let failures: Vec<&str> = verdict["failures"].as_array().unwrap().iter().filter_map(Value::as_str).collect();
    assert!(failures.iter().any(|f| f.contains("sampled loop") && f.contains("unstable")), "{failures:?}");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("unstable: |z| ="), "the refusal says why: {stderr}");

    // afc sim on the true axis: the tuned loop is calm, the constructed one oscillates to the
    // end (the chattering index is of the run's last 30 %), and it is the delay that does it.
    let calm = sim(&tuned, &out.with_file_name("sim-calm"), &[]);
    let hot_run = sim(&unstable, &out.with_file_name("sim-hot"), &[]);
    let no_delay = sim(&unstable, &out.with_file_name("sim-hot-0"), &["run.command_delay=0".into()]);
    let tv = |s: &Value| f(&s["chattering_tv_per_s"]);
    eprintln!(
        "chattering, 1/s: tuned {}, unstable {}, unstable without the delay {}",
        tv(&calm),
        tv(&hot_run),
        tv(&no_delay)
    );
    assert!(tv(&hot_run) > 50.0 * tv(&calm), "no oscillation: {} against {}", tv(&hot_run), tv(&calm));
    assert!(tv(&hot_run) > 2.0 * tv(&no_delay), "the delay made no difference: {} and {}", tv(&hot_run), tv(&no_delay));
}

#[test]
fn a_torque_limit_too_small_for_the_reference_is_refused_naming_the_shortfall() {
    let _g = serial();
    let (cfg, out) = config("torque", 0.02, 2.0);
    let report = identify(&cfg, &out);
    // The same axis and reference with a 0.5 N m limit: the reference needs J x1.5 times its
    // 5 rad/s^2 at a switch, with friction x2, beyond the 0.45 N m the margin leaves.
    let low = out.with_file_name("low.toml");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&low, text.replace("command_limit = 2", "command_limit = 0.5")).unwrap();
    let written = out.with_file_name("never.toml");
    let (o, v) = tune(&low, &report, &["--out", written.to_str().unwrap()]);
    assert!(!o.status.success(), "afc tune accepted a torque limit too small");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("torque limit is too small") && stderr.contains("short by"), "{stderr}");
    let shortfall = f(&v["torque_shortfall"]);
    let need = f(&v["demand"]["total"]);
    let usable = 0.5 * (1.0 - f(&v["problem"]["margins"]["torque"]));
    assert!(shortfall > 0.0 && (need - usable - shortfall).abs() < 1e-9, "{need} - {usable} != {shortfall}");
    let id: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let j = f(&id["identified"]["inertia"]["value"]);
    assert!(need >= 1.5 * j * 5.0 * 0.99, "the demand {need} is below the inertia's own 1.5 J 5 rad/s^2");
    assert_eq!(v["problem"]["torque_limit_source"].as_str(), Some("hal.command_limit"));
    assert!(stderr.contains(&format!("short by {} N m", fmt_g(shortfall))), "{stderr}");
    assert!(v["written"].is_null() && !written.exists(), "a refused tuning wrote a config");

    // Input it cannot tune for is an error that says what to change, before any work.
    let refuse = |name: &str, text: String, says: &str| {
        let path = out.with_file_name(name);
        std::fs::write(&path, text).unwrap();
        let o = afc().arg("tune").arg(&path).arg("--identified").arg(&report).output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(says), "{name}: {stderr}");
    };
    refuse("no-limit.toml", text.replace("[hal]\ncommand_limit = 2\n", ""), "no torque limit");
    refuse(
        "other-rate.toml",
        text.replace("sample_period = 0.02", "sample_period = 0.01"),
        "identified at a sample period of 0.02 s, the config runs at 0.01 s",
    );
}
