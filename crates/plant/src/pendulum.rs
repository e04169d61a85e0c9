//! Example 1: an inverted pendulum (a rod of mass `m` and length `l` with a point load `m_load`
//! at its end) with stick-slip joint friction, eqs. (64)-(66):
//!
//! `q'' = k (t_e - b_v(q'))`, `k = 3 / ((m + 3 m_load) l^2)`, `t_e = tau + (m/2 + m_load) l g0 sin q`,
//! `b_v = tau_c sgn(q') + c_v q'` while sliding; while `q' = 0` the joint sticks
//! (`b_v = t_e`, so `q'' = 0`) as long as `|t_e| < tau_s`, and breaks away otherwise.
//!
//! # Integration
//! Friction is discontinuous at `q' = 0`, so a plain RK4 step across a velocity reversal would
//! smear it. Each RK4 step integrates a smooth segment with the sliding direction fixed; when
//! `q'` changes sign inside the step, the zero crossing is located (Illinois regula falsi on the
//! step length), the state is advanced to it with `q' = 0` exactly, and the stick condition
//! decides whether the joint sticks (held for the rest of the step: with `tau` held and `q`
//! frozen, `t_e` cannot change) or slides on in the direction of `t_e`.

use crate::{Plant, rk4};

/// The pendulum's physical parameters (defaults: the paper's).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PendulumParams {
    pub m: f64,
    pub l: f64,
    pub m_load: f64,
    /// Coulomb friction torque.
    pub tau_c: f64,
    /// Viscous friction coefficient.
    pub c_v: f64,
    /// Breakaway (static friction) torque.
    pub tau_s: f64,
    /// Gravitational acceleration.
    pub g0: f64,
}

impl Default for PendulumParams {
    fn default() -> Self {
        PendulumParams { m: 1.0, l: 1.0, m_load: 2.0 / 3.0, tau_c: 0.023, c_v: 0.001, tau_s: 0.035, g0: 9.8026 }
    }
}

impl PendulumParams {
    /// The gain `3 / ((m + 3 m_load) l^2)` from torque to acceleration: `g` of the control law.
    pub fn input_gain(&self) -> f64 {
        3.0 / ((self.m + 3.0 * self.m_load) * self.l * self.l)
    }
    /// `(m/2 + m_load) l g0`: the gravity torque at `sin q = 1`.
    pub fn gravity_torque(&self) -> f64 {
        (self.m / 2.0 + self.m_load) * self.l * self.g0
    }
}

/// Zero crossings handled within one RK4 step before the rest of the step is held.
const MAX_EVENTS: usize = 8;

#[derive(Clone, Debug)]
pub struct Pendulum {
    p: PendulumParams,
    k: f64,
    gravity: f64,
    x: [f64; 2],
    stuck: bool,
}

impl Pendulum {
    pub fn new(p: PendulumParams, initial: [f64; 2]) -> Self {
        Pendulum { k: p.input_gain(), gravity: p.gravity_torque(), p, x: initial, stuck: false }
    }

    /// Whether the joint was stuck at the end of the last step.
    pub fn is_stuck(&self) -> bool {
        self.stuck
    }

    pub fn params(&self) -> &PendulumParams {
        &self.p
    }

    fn substep(&mut self, u: f64, h: f64) {
        let mut remaining = h;
        self.stuck = false;
        for _ in 0..MAX_EVENTS {
            let dir = if self.x[1] == 0.0 {
                let te = u + self.gravity * self.x[0].sin();
                if te.abs() < self.p.tau_s {
                    self.stuck = true;
                    return;
                }
                te.signum()
            } else {
                self.x[1].signum()
            };
            let (k, gravity, tau_c, c_v) = (self.k, self.gravity, self.p.tau_c, self.p.c_v);
            let f = move |_t: f64, x: &[f64; 2]| [x[1], k * (u + gravity * x[0].sin() - tau_c * dir - c_v * x[1])];
            let end = rk4(f, 0.0, &self.x, remaining);
            if end[1] * dir > 0.0 {
                self.x = end;
                return;
            }
            let tau = crossing(|s| rk4(f, 0.0, &self.x, s)[1] * dir, self.x[1] * dir, end[1] * dir, remaining);
            let at = rk4(f, 0.0, &self.x, tau);
            self.x = [at[0], 0.0];
            remaining -= tau;
            if remaining <= 0.0 {
                // Ends exactly at rest: decide sticking for the report.
                self.stuck = (u + self.gravity * self.x[0].sin()).abs() < self.p.tau_s;
                return;
            }
        }
    }
}

/// The step length in `(0, h]` at which `v` (positive at 0 or zero at a breakaway, `<= 0` at
/// `h`) reaches zero: Illinois regula falsi, falling back to bisection where the secant says
/// nothing. Returns the upper end of the final bracket, where `v <= 0`.
fn crossing(v: impl Fn(f64) -> f64, v0: f64, vh: f64, h: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, h);
    let (mut flo, mut fhi) = (v0, vh);
    let mut last_side = 0i8;
    for _ in 0..64 {
        let mut s = if flo > 0.0 && fhi < 0.0 { lo + flo * (hi - lo) / (flo - fhi) } else { 0.5 * (lo + hi) };
        if !(s > lo && s < hi) {
            s = 0.5 * (lo + hi);
        }
        let fs = v(s);
        if fs > 0.0 {
            lo = s;
            flo = fs;
            if last_side == -1 {
                fhi *= 0.5;
            }
            last_side = -1;
        } else {
            hi = s;
            fhi = fs;
            if last_side == 1 {
                flo *= 0.5;
            }
            last_side = 1;
            if fs == 0.0 {
                break;
            }
        }
        if hi - lo <= 1e-14 * h {
            break;
        }
    }
    hi
}

impl Plant for Pendulum {
    fn order(&self) -> usize {
        2
    }
    fn state(&self) -> &[f64] {
        &self.x
    }
    fn advance(&mut self, _t: f64, u: f64, dt: f64, substeps: u32) {
        let n = substeps.max(1);
        let h = dt / n as f64;
        for _ in 0..n {
            self.substep(u, h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn energy_free(p: &PendulumParams, x: &[f64]) -> f64 {
        // With tau = 0 and no friction: (1/2) q'^2 / k + gravity (cos q) is conserved.
        0.5 * x[1] * x[1] / p.input_gain() + p.gravity_torque() * x[0].cos()
    }

    #[test]
    fn gravity_constants_match_the_paper() {
        let p = PendulumParams::default();
        assert!((p.input_gain() - 1.0).abs() < 1e-15);
        let expected = 3.0 * (1.0 + 4.0 / 3.0) * 9.8026 / (2.0 * 3.0);
        assert!((p.input_gain() * p.gravity_torque() - expected).abs() < 1e-12);
    }

    #[test]
    fn sticks_while_the_torque_is_below_breakaway() {
        let mut pend = Pendulum::new(PendulumParams::default(), [0.0, 0.0]);
        pend.advance(0.0, 0.03, 1.0, 1000);
        assert_eq!(pend.state(), &[0.0, 0.0]);
        assert!(pend.is_stuck());
        pend.advance(1.0, 0.036, 0.01, 10);
        assert!(pend.state()[1] > 0.0 && !pend.is_stuck());
    }

    #[test]
    fn comes_to_rest_exactly_and_sticks() {
        // Hanging down (q = pi, the stable equilibrium) and given a push: friction damps the
        // swing until the velocity reaches zero where gravity is below breakaway; from then on
        // the joint must stay exactly at rest, with no chatter around zero velocity.
        let p = PendulumParams::default();
        let mut pend = Pendulum::new(p, [std::f64::consts::PI, 0.05]);
        let mut stopped_at = None;
        for k in 0..20000 {
            pend.advance(k as f64 * 1e-3, 0.0, 1e-3, 1);
            if pend.is_stuck() && stopped_at.is_none() {
                stopped_at = Some(pend.state()[0]);
            }
        }
        let q_stop = stopped_at.expect("the joint never stuck");
        assert!(pend.is_stuck());
        assert_eq!(pend.state(), &[q_stop, 0.0]);
        assert!((p.gravity_torque() * q_stop.sin()).abs() < p.tau_s);
        assert!(q_stop != std::f64::consts::PI, "it never moved");
    }

    #[test]
    fn velocity_reversal_is_located_inside_the_step() {
        // Falling back under gravity after an upward push: the velocity crosses zero once and the
        // pendulum slides back (the breakaway condition holds). A single coarse step and a fine
        // reference must agree.
        let p = PendulumParams { tau_s: 0.035, ..Default::default() };
        let run = |substeps: u32| {
            let mut pend = Pendulum::new(p, [-0.5, 1.0]);
            pend.advance(0.0, 0.0, 0.5, substeps);
            [pend.state()[0], pend.state()[1]]
        };
        let coarse = run(50);
        let fine = run(20000);
        assert!((coarse[0] - fine[0]).abs() < 1e-6, "{coarse:?} vs {fine:?}");
        assert!((coarse[1] - fine[1]).abs() < 1e-5);
    }

    #[test]
    fn frictionless_energy_is_conserved() {
        let p = PendulumParams { tau_c: 0.0, c_v: 0.0, tau_s: 0.0, ..Default::default() };
        let mut pend = Pendulum::new(p, [3.0, 0.0]);
        let e0 = energy_free(&p, pend.state());
        for k in 0..2000 {
            pend.advance(k as f64 * 1e-3, 0.0, 1e-3, 1);
        }
        assert!((energy_free(&p, pend.state()) - e0).abs() < 1e-8);
    }
}
