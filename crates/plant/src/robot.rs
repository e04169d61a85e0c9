//! Example 2: a one-link rigid robot, `m l^2 q'' + b q' + m l g_v cos q = u + d(t)` (eq. 73),
//! with `d` a square wave of magnitude 0.1 and period `2 pi` (positive first).

use crate::{Plant, rk4, square};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotParams {
    pub m: f64,
    pub l: f64,
    pub b: f64,
    pub g_v: f64,
    pub disturbance_magnitude: f64,
    pub disturbance_period: f64,
}

impl Default for RobotParams {
    fn default() -> Self {
        RobotParams {
            m: 1.0,
            l: 1.0,
            b: 1.0,
            g_v: 1.0,
            disturbance_magnitude: 0.1,
            disturbance_period: 2.0 * std::f64::consts::PI,
        }
    }
}

impl RobotParams {
    /// `g = 1 / (m l^2)`.
    pub fn input_gain(&self) -> f64 {
        1.0 / (self.m * self.l * self.l)
    }
}

#[derive(Clone, Debug)]
pub struct Robot {
    p: RobotParams,
    x: [f64; 2],
}

impl Robot {
    pub fn new(p: RobotParams, initial: [f64; 2]) -> Self {
        Robot { p, x: initial }
    }
    /// The disturbance `d(t)`.
    pub fn disturbance(&self, t: f64) -> f64 {
        square(t, self.p.disturbance_period, self.p.disturbance_magnitude)
    }
}

impl Plant for Robot {
    fn order(&self) -> usize {
        2
    }
    fn state(&self) -> &[f64] {
        &self.x
    }
    fn advance(&mut self, t: f64, u: f64, dt: f64, substeps: u32) {
        let n = substeps.max(1);
        let h = dt / n as f64;
        let p = self.p;
        let inertia = p.m * p.l * p.l;
        let f = |t: f64, x: &[f64; 2]| {
            let d = square(t, p.disturbance_period, p.disturbance_magnitude);
            [x[1], (u + d - p.b * x[1] - p.m * p.l * p.g_v * x[0].cos()) / inertia]
        };
        for i in 0..n {
            self.x = rk4(f, t + i as f64 * h, &self.x, h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hangs_at_rest_when_the_torque_balances_gravity_and_disturbance() {
        // q = 0: gravity torque m l g_v = 1; u = 1 - d(t) holds it.
        let mut r = Robot::new(RobotParams { disturbance_magnitude: 0.0, ..Default::default() }, [0.0, 0.0]);
        for k in 0..1000 {
            r.advance(k as f64 * 1e-3, 1.0, 1e-3, 1);
        }
        assert!(r.state()[0].abs() < 1e-12 && r.state()[1].abs() < 1e-12);
    }

    #[test]
    fn disturbance_is_a_square_wave_of_period_two_pi() {
        let r = Robot::new(RobotParams::default(), [0.0, 0.0]);
        assert_eq!(r.disturbance(0.1), 0.1);
        assert_eq!(r.disturbance(std::f64::consts::PI + 0.1), -0.1);
        assert_eq!(r.disturbance(2.0 * std::f64::consts::PI + 0.1), 0.1);
    }
}
