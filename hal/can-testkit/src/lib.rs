//! Time budgets for the tests that run on a CAN bus, scaled by how fast the machine runs now.
//!
//! The CAN tests run natively where the kernel has vcan, and otherwise in the qemu guest of
//! `tools/vcan-run`, whose software emulation is tens of times slower than the host and slower
//! again when the host is busy. A wait written for the idle guest (its *nominal* budget) is
//! stretched by the [`Speed`] factor: how much longer a fixed workload takes now than it takes in
//! the idle guest ([`REFERENCE_MS`]). The factor is measured when the guest boots (`tools/vcan-run`
//! exports it as `AFC_GUEST_CALIBRATION_MS`) and again when each test starts, so load that began
//! later counts; the larger of the two is used, never less than 1 and never more than [`CAP`], so
//! a real hang still fails. Every budget's failure message names the factor ([`Speed::describe`]).
//!
//! The workload is a start of `/bin/busybox` (the host's busybox-static, seen by the guest's
//! chroot) running the shell's own loop, timed from outside, at the boot as in each test: it does
//! not depend on how this project was built, and it counts a process start, which the guest's
//! file system and emulation slow down as they slow the stack's processes.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The calibration workload: a shell loop of this many iterations.
pub const ITERATIONS: u32 = 5000;

/// What [`ITERATIONS`] take in the idle guest of `tools/vcan-run` on this project's 2-vCPU
/// development VM (qemu TCG, 2 vCPUs, multi-threaded), idle: the speed every nominal budget of
/// the CAN tests is written for. Measured 2026-12-22: 100-160 ms at four idle boots; 436 ms
/// with a whole test run beside the guest; 335-506 ms in an earlier session's boots.
pub const REFERENCE_MS: f64 = 150.0;

/// The largest factor a budget is stretched by: a wait four times its nominal budget is a hang.
pub const CAP: f64 = 4.0;

/// The shell that runs the workload.
const BUSYBOX: &str = "/bin/busybox";

/// How fast the machine runs, against the idle guest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Speed {
    /// The workload's time at the guest's boot (ms), where `tools/vcan-run` measured it.
    pub boot_ms: Option<f64>,
    /// The workload's time when this test started (ms), where it could be measured.
    pub now_ms: Option<f64>,
}

impl Speed {
    /// Measures now (once per call; [`this_test`] keeps one per test) and reads the boot's figure.
    pub fn measure() -> Speed {
        let boot_ms = std::env::var("AFC_GUEST_CALIBRATION_MS").ok().and_then(|v| v.trim().parse::<f64>().ok());
        Speed { boot_ms: boot_ms.filter(|v| v.is_finite() && *v > 0.0), now_ms: workload_ms() }
    }

    /// The factor every nominal budget is multiplied by: the slower of boot and now against
    /// [`REFERENCE_MS`], within 1..=[`CAP`].
    pub fn factor(&self) -> f64 {
        let slowest = self.boot_ms.into_iter().chain(self.now_ms).fold(0.0f64, f64::max);
        (slowest / REFERENCE_MS).clamp(1.0, CAP)
    }

    /// `nominal` stretched by [`Speed::factor`].
    pub fn budget(&self, nominal: Duration) -> Duration {
        nominal.mul_f64(self.factor())
    }

    /// For a failure message: "budgets x1.30 (calibration 195 ms now, 160 ms at boot, idle guest
    /// 150 ms, cap x4)".
    pub fn describe(&self) -> String {
        let ms = |v: Option<f64>| v.map_or_else(|| "not measured".to_string(), |v| format!("{v:.0} ms"));
        format!(
            "budgets x{:.2} (calibration {} now, {} at boot, idle guest {REFERENCE_MS:.0} ms, cap x{CAP:.0})",
            self.factor(),
            ms(self.now_ms),
            ms(self.boot_ms)
        )
    }
}

thread_local! {
    /// The running test's speed: libtest runs each test on a thread of its own, so this is
    /// measured once per test, at its first use.
    static THIS_TEST: Speed = Speed::measure();
}

/// The running test's [`Speed`] (measured at the first call on its thread).
pub fn this_test() -> Speed {
    THIS_TEST.with(|s| *s)
}

/// `nominal` (a budget for the idle guest) stretched by the running test's [`Speed`].
pub fn budget(nominal: Duration) -> Duration {
    this_test().budget(nominal)
}

/// The workload's wall time now (ms), or `None` where busybox is missing.
fn workload_ms() -> Option<f64> {
    let script = format!("i=0; while [ $i -lt {ITERATIONS} ]; do i=$((i+1)); done");
    let t = Instant::now();
    let status = Command::new(BUSYBOX)
        .args(["sh", "-c", &script])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .ok()?;
    status.success().then(|| t.elapsed().as_secs_f64() * 1e3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_factor_is_the_slower_measurement_within_its_bounds() {
        let s = |boot_ms, now_ms| Speed { boot_ms, now_ms };
        let r = REFERENCE_MS;
        assert_eq!(s(None, None).factor(), 1.0, "nothing measured: nominal");
        assert_eq!(s(Some(0.5 * r), Some(0.1 * r)).factor(), 1.0, "faster than the idle guest: never below nominal");
        assert_eq!(s(Some(1.5 * r), Some(r)).factor(), 1.5, "the boot's, slower");
        assert_eq!(s(Some(r), Some(2.0 * r)).factor(), 2.0, "load that began after the boot counts");
        assert_eq!(s(None, Some(1e6 * r)).factor(), CAP, "a stall does not stretch a budget without bound");
        assert_eq!(s(Some(2.0 * r), None).budget(Duration::from_secs(10)), Duration::from_secs(20));
        assert!(s(Some(2.0 * r), None).describe().contains("x2.00"), "{}", s(Some(2.0 * r), None).describe());
    }

    #[test]
    fn the_workload_runs_here() {
        // tools/test installs busybox-static for the guest, so the host has it too.
        let ms = workload_ms().expect("/bin/busybox (busybox-static) runs the calibration workload");
        assert!(ms > 0.0);
    }
}
