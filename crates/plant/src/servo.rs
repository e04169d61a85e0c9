//! A servo axis: a motor behind a gearbox driving an inertia, with viscous, Coulomb and
//! breakaway friction at the output and an incremental encoder on the motor shaft. The default
//! motor of the virtual CAN servo, and a simulator plant.
//!
//! `J theta'' = u - b theta' - friction`, with `u` the output torque in N m. Friction sticks and
//! slips as in Example 1 (the stick-slip integration of [`crate::Pendulum`], without gravity).
//! The measured state is `[theta_q, theta']` with `theta_q` the angle the encoder reports:
//! whole increments of `2 pi / (counts * gear_ratio)` at the output.

use crate::{Pendulum, PendulumParams, Plant};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ServoParams {
    /// Inertia at the output, kg m^2 (motor inertia times the gear ratio squared, plus the load).
    pub inertia: f64,
    /// Motor revolutions per output revolution.
    pub gear_ratio: f64,
    /// Viscous friction at the output, N m s.
    pub viscous: f64,
    /// Coulomb friction at the output, N m.
    pub coulomb: f64,
    /// Breakaway torque at the output, N m (>= coulomb).
    pub breakaway: f64,
    /// Encoder increments per motor revolution (0: no quantisation).
    pub encoder_counts: u32,
}

impl Default for ServoParams {
    fn default() -> Self {
        ServoParams {
            inertia: 0.05,
            gear_ratio: 10.0,
            viscous: 0.02,
            coulomb: 0.05,
            breakaway: 0.08,
            encoder_counts: 4096,
        }
    }
}

impl ServoParams {
    /// Output radians per encoder increment (0 without quantisation).
    pub fn resolution(&self) -> f64 {
        if self.encoder_counts == 0 {
            0.0
        } else {
            2.0 * std::f64::consts::PI / (self.encoder_counts as f64 * self.gear_ratio)
        }
    }
}

#[derive(Clone, Debug)]
pub struct Servo {
    p: ServoParams,
    axis: Pendulum,
    measured: [f64; 2],
}

impl Servo {
    pub fn new(p: ServoParams, initial: [f64; 2]) -> Self {
        // An inertia with friction is the pendulum's equation without gravity: choose m and l so
        // that 3 / ((m + 3 m_load) l^2) = 1 / J with m_load = 0, l = 1: m = 3 J.
        let core = PendulumParams {
            m: 3.0 * p.inertia,
            l: 1.0,
            m_load: 0.0,
            tau_c: p.coulomb,
            c_v: p.viscous,
            tau_s: p.breakaway,
            g0: 0.0,
        };
        let mut s = Servo { p, axis: Pendulum::new(core, initial), measured: [0.0; 2] };
        s.measure();
        s
    }

    pub fn params(&self) -> &ServoParams {
        &self.p
    }

    /// The exact state, `[theta, theta']` (the measurement is [`Plant::state`]).
    pub fn true_state(&self) -> &[f64] {
        self.axis.state()
    }

    fn measure(&mut self) {
        let x = self.axis.state();
        let r = self.p.resolution();
        let theta = if r > 0.0 { (x[0] / r).round() * r } else { x[0] };
        self.measured = [theta, x[1]];
    }
}

impl Plant for Servo {
    fn order(&self) -> usize {
        2
    }
    fn state(&self) -> &[f64] {
        &self.measured
    }
    fn advance(&mut self, t: f64, u: f64, dt: f64, substeps: u32) {
        self.axis.advance(t, u, dt, substeps);
        self.measure();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accelerates_as_torque_over_inertia_and_quantises_the_angle() {
        let p = ServoParams { viscous: 0.0, coulomb: 0.0, breakaway: 0.0, ..Default::default() };
        let mut s = Servo::new(p, [0.0, 0.0]);
        s.advance(0.0, 0.5, 1.0, 1000);
        let expected = 0.5 / p.inertia * 0.5; // theta = (u / J) t^2 / 2 at t = 1
        assert!((s.true_state()[0] - expected).abs() < 1e-9);
        let r = p.resolution();
        let q = s.state()[0];
        assert!((q / r - (q / r).round()).abs() < 1e-9, "not whole increments");
        assert!((q - expected).abs() <= r / 2.0 + 1e-12);
    }

    #[test]
    fn sticks_below_breakaway() {
        let mut s = Servo::new(ServoParams::default(), [0.0, 0.0]);
        s.advance(0.0, 0.07, 1.0, 100);
        assert_eq!(s.true_state(), &[0.0, 0.0]);
        s.advance(1.0, 0.09, 0.1, 10);
        assert!(s.true_state()[1] > 0.0);
    }
}
