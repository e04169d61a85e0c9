//! `afc identify` through the real processes on the simulator: the logger, the identify role (the
//! controller process running the experiment) and the HAL over real iceoryx2 services. A servo
//! drawn from the ranges is identified within 5 % (in lockstep, so the run is the same
//! every time); a travel limit, an axis that does not move, a malformed key and Ctrl-C each stop
//! with a message that says what happened. Over CAN the same command runs in `tests/can.rs`.

use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use afc_report::Cause;
use afc_report::identify::{IdentifyEnd, IdentifySummary, read_record};
use serde_json::Value;

mod common;
use common::{afc, pid_of};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

/// A fixed-seed linear congruential generator: the same draws in every run.
struct Lcg(u64);

impl Lcg {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn log_range(&mut self, lo: f64, hi: f64) -> f64 {
        (lo.ln() + (hi.ln() - lo.ln()) * self.uniform()).exp()
    }
}

/// A servo axis drawn as the issue asks: inertia 0.02-0.2 kg m^2, viscous and Coulomb friction
/// over a decade each (log-uniform), breakaway 1.0-1.6 times Coulomb; 4096 increments per motor
/// revolution behind a 10:1 gear (the encoder quantises the position).
#[derive(Debug, Clone, Copy)]
struct Servo {
    inertia: f64,
    viscous: f64,
    coulomb: f64,
    breakaway: f64,
}

fn draw(seed: u64) -> Servo {
    let mut rng = Lcg(seed ^ 0x9E37_79B9_7F4A_7C15);
    let inertia = rng.log_range(0.02, 0.2);
    let viscous = rng.log_range(0.01, 0.1);
    let coulomb = rng.log_range(0.03, 0.3);
    let breakaway = coulomb * (1.0 + 0.6 * rng.uniform());
    Servo { inertia, viscous, coulomb, breakaway }
}

/// The 50 Hz servo config at `period`, with the servo `s` as its plant, `identify` as its
/// `[identify]` section and `extra` appended: (config, run directory).
fn config(name: &str, period: f64, s: Servo, identify: &str, extra: &str) -> (PathBuf, PathBuf) {
    let plant = format!(
        "model = \"servo\"\ninitial_state = [0.0, 0.0]\ninertia = {}\nviscous = {}\ncoulomb = {}\nbreakaway = {}\n\
         gear_ratio = 10.0\nencoder_counts = 4096",
        s.inertia, s.viscous, s.coulomb, s.breakaway
    );
    let (cfg, out, _) = common::test_config(
        "i",
        "servo-thm2-50hz",
        name,
        &[
            ("sample_period = 0.02    # s: 50 Hz", &format!("sample_period = {period}")),
            ("model = \"servo\"\ninitial_state = [0.0, 0.0]", &plant),
            (SHIPPED_IDENTIFY, &format!("[identify]\n{identify}\n")),
        ],
        extra,
    );
    (cfg, out)
}

/// The config's own `[identify]`, which the tests replace.
const SHIPPED_IDENTIFY: &str =
    "[identify]                # afc identify: the experiment's limits (configs/README.md, [identify])
torque_limit = 2.0        # N m at the output
travel = 2.0              # rad either side of where the axis starts
max_speed = 5.0           # rad/s
";

/// For the tests in real time: this VM's host stalls a lone SCHED_FIFO sleeper by up to 70-90 ms
/// a minute (measured at 50 Hz), and the HAL's default tolerance, 3 cycles, would stop the
/// experiment at such a stall with its safe reaction. These tests are of the fit and of the stop
/// on a wall-clock run, not of the machine: the HAL holds through up to 1 s at 50 Hz.
const HOLD_THROUGH_STALLS: &str = "[hal]\nmax_misses = 50";

/// The experiment's limits as the library's tests use them.
const LIMITS: &str = "torque_limit = 2.0\ntravel = 3.0\nmax_speed = 5.0\ninertia_range = [0.02, 0.2]";

fn identify(cfg: &Path, out: &Path, args: &[&str]) -> Child {
    afc()
        .arg("identify")
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .arg("--json")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The command's report (from stdout, and the same in identify.json) and its output.
fn finish(child: Child) -> (IdentifySummary, Output) {
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    let s: IdentifySummary =
        serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("no JSON report ({e}); stderr: {stderr}"));
    let file: IdentifySummary = afc_report::read(Path::new(&s.files.report)).unwrap();
    assert_eq!(file.identified, s.identified);
    (s, o)
}

fn no_processes_left(cfg: &Path) {
    for role in ["hal", "controller", "logger"] {
        assert_eq!(pid_of(role, cfg), None, "an afc {role} process of {} is left", cfg.display());
    }
}

/// The torque of each cycle the HAL's status reported, from the MCAP log the logger wrote.
fn logged_applied(path: &str) -> Vec<(u64, f64)> {
    let mut out = Vec::new();
    for m in afc_mcap::read(&std::fs::read(path).unwrap()).0 {
        let v: Value = m.value().unwrap();
        if let (Some(seq), Some(u)) = (v["seq"].as_u64(), v["applied_u"].as_f64()) {
            out.push((seq, u));
        }
    }
    out
}

#[test]
fn a_drawn_servo_is_identified_through_the_processes_within_5_percent() {
    let _g = serial();
    let servo = draw(17);
    let (cfg, out) = config("drawn", 0.001, servo, LIMITS, "");
    let (s, o) = finish(identify(&cfg, &out, &["--lockstep"]));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "afc identify failed: {stderr}");
    no_processes_left(&cfg);
    let id = s.identified.as_ref().expect("a fit");
    let j_err = (id.inertia.value / servo.inertia - 1.0).abs();
    eprintln!(
        "drawn {servo:?}: J {:?} ({:.3} % off), b {:?}, Fc {:?}, Fs {:?}; {} cycles in {:.2} s",
        id.inertia,
        100.0 * j_err,
        id.viscous,
        id.coulomb,
        id.breakaway,
        s.experiment.cycles,
        s.wall_s
    );
    assert!(j_err < 0.05, "J {:?} against {}", id.inertia, servo.inertia);
    assert!(id.inertia.covers(servo.inertia), "the 2 sigma interval {:?} misses {}", id.inertia, servo.inertia);
    // The simulator's delay convention: the command of cycle k acts one sample later.
    assert_eq!((id.delay.samples, s.backend_delay), (1, 1));
    assert!(matches!(s.experiment.end, IdentifyEnd::Done { .. }), "{:?}", s.experiment.end);
    assert_eq!(s.samples_filled, 0);
    assert_eq!(s.run.rt_allocations, 0, "allocation on a real-time path");
    assert_eq!(s.run.deadline_misses, 0);
    assert!(s.run.faults.is_empty(), "{:?}", s.run.faults);
    assert_eq!(s.run.tracking, None, "an experiment has no tracking figures");
    // The HAL ended its loop at the experiment's last cycle, by the experiment's mark.
    let hal: afc_report::HalReport = afc_report::read(&out.join("hal-report.json")).unwrap();
    assert_eq!(hal.end_of_run, Some(s.experiment.cycles - 1));
    assert_eq!(hal.stopped_by_signal, None);
    // The experiment's commands carry no tracking error: the HAL's own report has no figures.
    assert_eq!(hal.tracking, None, "tracking figures over an experiment");

    // The record's torque is the HAL's applied torque, cycle by cycle, as the logger logged it.
    let tape = read_record(Path::new(&s.files.record)).unwrap();
    assert_eq!(tape.len() as u64, s.experiment.cycles);
    let applied = logged_applied(s.files.log.as_deref().expect("a log"));
    assert_eq!(applied.len(), tape.len(), "the logger got every status in lockstep");
    // It could because nothing best-effort can starve it (a nice-0 load beside a test at nice
    // 10 did, with the logger SCHED_OTHER: it lost 16 466 samples of this run).
    let logger: afc_report::LoggerReport = afc_report::read(&out.join("logger-report-afc.json")).unwrap();
    assert_eq!((logger.sched_policy.as_str(), logger.sched_priority), ("SCHED_FIFO", 1));
    assert_eq!(logger.samples_lost, 0);
    for (seq, u) in applied {
        assert_eq!(tape[seq as usize].applied_u.to_bits(), u.to_bits(), "cycle {seq}");
    }
    // No progress display off a terminal.
    assert!(!stderr.contains('\r'), "progress drawn on a pipe: {stderr}");

    // The figure, and the fragment `afc sim --with` runs on the config it came from.
    assert!(Path::new(s.files.figure.as_deref().expect("a figure")).exists());
    let fragment = s.files.fragment.as_deref().expect("a fragment");
    let sim = afc()
        .args(["sim", "--json", "--no-plots", "--with", fragment, "--out"])
        .arg(out.with_file_name("rehearsal"))
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(sim.status.success(), "afc sim --with {fragment}: {}", String::from_utf8_lossy(&sim.stderr));
    let summary: Value = serde_json::from_slice(&sim.stdout).unwrap();
    let o = &summary["overrides"];
    assert_eq!(o["plant"]["inertia"].as_f64().map(|j| (j / id.inertia.value - 1.0).abs() < 1e-5), Some(true));
    assert_eq!(o["controller.g"].as_f64().map(|g| (g / id.g.value - 1.0).abs() < 1e-5), Some(true));
    assert_eq!(o["run.command_delay"].as_u64(), Some(1));
    assert!(summary["max_abs_e"].as_f64().is_some_and(f64::is_finite));
}

#[test]
fn in_real_time_at_50_hz_too() {
    let _g = serial();
    // The wall-clock period, with whatever this machine's late wake-ups make the HAL hold: the
    // fit reads the torque the HAL applied, so a held command is accounted for.
    let servo = draw(29);
    let (cfg, out) = config("realtime", 0.02, servo, LIMITS, HOLD_THROUGH_STALLS);
    let (s, o) = finish(identify(&cfg, &out, &[]));
    assert!(o.status.success(), "afc identify failed: {}", String::from_utf8_lossy(&o.stderr));
    no_processes_left(&cfg);
    let id = s.identified.as_ref().expect("a fit");
    let j_err = (id.inertia.value / servo.inertia - 1.0).abs();
    eprintln!(
        "real time at 50 Hz, drawn {servo:?}: J {:?} ({:.3} % off); misses {}, held {}, filled {}",
        id.inertia,
        100.0 * j_err,
        s.run.deadline_misses,
        s.experiment.commands_held,
        s.samples_filled
    );
    assert!(!s.lockstep);
    assert!(j_err < 0.05, "J {:?} against {}", id.inertia, servo.inertia);
    assert_eq!(id.delay.samples, 1);
    assert_eq!(s.run.rt_allocations, 0);
}

#[test]
fn an_excitation_that_reaches_a_travel_limit_stops_safely_and_says_so() {
    let _g = serial();
    // The experiment may move 3 rad from the start; the HAL's limit is at 0.5 rad.
    let (cfg, out) = config(
        "limit",
        0.001,
        draw(3),
        LIMITS,
        "[limits]\nposition_max = 0.5\nposition_min = -3.5\n[hal]\nsafe_reaction = \"quick_stop\"",
    );
    let (s, o) = finish(identify(&cfg, &out, &["--lockstep"]));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a stopped experiment is not a success");
    no_processes_left(&cfg);
    let e = s.error.as_deref().expect("a reason");
    assert!(e.contains("reached the travel limit limits.position_max = 0.5"), "{e}");
    assert!(e.contains("safe reaction (quick_stop)") && e.contains("nothing was identified"), "{e}");
    assert!(stderr.contains(e), "the reason is on stderr too: {stderr}");
    // The start warned that the travel reaches beyond the limit.
    assert!(s.experiment.warnings.iter().any(|w| w.contains("limits.position_max")), "{:?}", s.experiment.warnings);
    assert_eq!(s.identified, None);
    assert!(s.files.fragment.is_none() && s.files.figure.is_none());
    let IdentifyEnd::HalSafeReaction { at } = s.experiment.end else { panic!("{:?}", s.experiment.end) };
    let f = s.run.faults.first().expect("the HAL's fault");
    assert_eq!((f.cause, f.cycle), (Cause::UpperLimit, at));
    // The HAL reacted before the axis got there.
    let tape = read_record(Path::new(&s.files.record)).unwrap();
    let max = tape.iter().map(|x| x.position).fold(f64::NEG_INFINITY, f64::max);
    assert!(max < 0.5, "the axis reached {max} rad");
}

#[test]
fn an_axis_that_does_not_move_gives_a_clear_error_not_a_fit() {
    let _g = serial();
    // A brake, or a torque limit below the breakaway torque: 2 N m against 3 N m.
    let stuck = Servo { inertia: 0.05, viscous: 0.02, coulomb: 2.5, breakaway: 3.0 };
    let (cfg, out) = config("stuck", 0.001, stuck, LIMITS, "");
    let (s, o) = finish(identify(&cfg, &out, &["--lockstep"]));
    assert!(!o.status.success());
    no_processes_left(&cfg);
    let e = s.error.as_deref().expect("a reason");
    assert!(e.starts_with("the axis did not move: the largest torque applied was 2.0000 N m"), "{e}");
    assert!(e.contains("is a brake on, or is the torque limit below the breakaway torque?"), "{e}");
    assert!(matches!(s.experiment.end, IdentifyEnd::NoMotion { .. }), "{:?}", s.experiment.end);
    assert_eq!(s.identified, None);
    // It ended early: the ramps, not the whole plan.
    assert!(s.experiment.cycles < 10_000, "{}", s.experiment.cycles);
}

#[test]
fn a_malformed_identify_key_is_a_config_error_before_anything_starts() {
    let _g = serial();
    let (cfg, out) = config("badkey", 0.001, draw(5), &format!("{LIMITS}\ndither = 0.7"), "");
    let o = identify(&cfg, &out, &[]).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains(&format!("{}: identify.dither: must be in [0, 0.5), got 0.7", cfg.display())), "{stderr}");
    assert!(!out.exists(), "a run directory was made for a config that does not load");
    // And a key afc identify needs that the file leaves to nothing.
    let (cfg, out) = config("nospeed", 0.001, draw(5), "torque_limit = 2.0\ntravel = 1.0", "");
    let o = identify(&cfg, &out, &[]).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("identify.max_speed: required"), "{stderr}");
}

#[test]
fn ctrl_c_stops_the_experiment_with_the_hals_safe_stop() {
    let _g = serial();
    // In real time, so the experiment is still running when the signal comes; at 50 Hz, and
    // holding through this VM's stalls, so that the HAL's only reaction is to the signal.
    let (cfg, out) = config("sigint", 0.02, draw(7), LIMITS, HOLD_THROUGH_STALLS);
    let child = identify(&cfg, &out, &[]);
    // Wait until the HAL is running cycles: its state appears in the log's directory soon after.
    let t0 = Instant::now();
    while pid_of("hal", &cfg).is_none() {
        assert!(t0.elapsed() < Duration::from_secs(30), "no HAL process");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(common::kill(child.id() as i32, libc::SIGINT), 0);
    let (s, o) = finish(child);
    assert!(!o.status.success());
    no_processes_left(&cfg);
    let e = s.error.as_deref().expect("a reason");
    assert!(e.starts_with("stopped by signal 2 at cycle") && e.contains("the HAL made its safe stop"), "{e}");
    assert!(matches!(s.experiment.end, IdentifyEnd::Stopped { at: Some(_) }), "{:?}", s.experiment.end);
    let hal: afc_report::HalReport = afc_report::read(&out.join("hal-report.json")).unwrap();
    assert_eq!(hal.stopped_by_signal, Some(libc::SIGTERM), "the supervisor passes the stop on");
    assert_eq!(hal.end_of_run, None);
    assert!(s.run.shm_left.is_empty(), "{:?}", s.run.shm_left);
}
