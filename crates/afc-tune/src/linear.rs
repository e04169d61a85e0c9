//! The sampled loop of a second-order axis under the AFCMAC, linearised in the boundary layer,
//! with its transport delay, as a matrix whose eigenvalues are its modes.
//!
//! # The loop
//! - The axis: `J theta'' = u - b theta'` (the identified inertia and viscous friction; Coulomb
//!   friction and a constant torque have no linear gain and are left to the compensator), its input
//!   held over each period (zero-order hold), discretised exactly ([`zoh`]).
//! - The delay: the command computed at sample `k` acts over `[k + d, k + d + 1]` (`d` =
//!   `run.command_delay`, 1 for a CiA 402 drive): `d` states `u_{k-1} .. u_{k-d}`, the `z^-d`.
//! - The controller inside its boundary layer, `|e_s| < beta`: `u_r = -D_hat e_s / beta` with
//!   `e_s = k_e e + k_v e'` (`g P b` of the design step), and the FCMAC's output `U = h^T A w_hat`
//!   at weights near zero, where the firing's dependence on `s1, s2` multiplies weights that are
//!   small: `U` then moves only by the adaptive law,
//!   `U_{k+1} = exp(-sigma1 T) U_k - gamma1 |A^T h|^2 (1 - exp(-sigma1 T)) / sigma1 e_s,k` (the
//!   controller's exact discretisation), a leaky integral of `e_s` whose gain `|A^T h|^2` lies
//!   between [`regressor_norm2_range`]'s bounds. `D_hat` is a parameter here (it moves at the rate
//!   `sigma2`, slowly against the loop): the check covers the range it can take.
//!
//! The modes are the eigenvalues `z` of the closed-loop matrix; each is given as its continuous
//! equivalent `s = ln(z) / T` too (decay rate, natural frequency, damping), which is how a control
//! engineer reads them whatever the sample rate.

use nalgebra::DMatrix;
use serde::Serialize;

/// The rigid axis as the linear loop sees it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Axis {
    /// J, kg m^2.
    pub inertia: f64,
    /// b, N m s/rad (>= 0).
    pub viscous: f64,
    /// Samples from a command to its effect.
    pub delay: u32,
}

/// The controller inside its boundary layer, at weights near zero.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Linearised {
    /// `e_s = k_e e + k_v e'`.
    pub k_e: f64,
    pub k_v: f64,
    /// `D_hat / beta`, N m per unit of `e_s`.
    pub kr: f64,
    pub gamma1: f64,
    pub sigma1: f64,
    /// `|A^T h|^2`, the FCMAC's gain on its own adaptation.
    pub a2: f64,
}

/// `(exp(-a t), (1 - exp(-a t)) / a)`, the latter `t` at `a = 0`, precise for small `a t`.
pub fn decay_and_gain(a: f64, t: f64) -> (f64, f64) {
    if a == 0.0 { (1.0, t) } else { ((-a * t).exp(), -(-a * t).exp_m1() / a) }
}

/// The exact zero-order-hold discretisation of `J theta'' = u - b theta'` over `t`:
/// `[theta, theta']_{k+1} = Phi [theta, theta']_k + Gamma u_k`.
pub fn zoh(axis: &Axis, t: f64) -> ([[f64; 2]; 2], [f64; 2]) {
    let j = axis.inertia;
    let a = axis.viscous / j;
    let (e, g) = decay_and_gain(a, t);
    // The position's response to a held unit torque: (t - g) / (a J), by its series for small a t.
    let pos = if a * t < 1e-5 { t * t / 2.0 - a * t * t * t / 6.0 } else { (t - g) / a };
    ([[1.0, g], [0.0, e]], [pos / j, g / j])
}

/// The closed-loop matrix of the state `[theta, theta', U, u_{k-1}, .., u_{k-d}]` (the error
/// is the state: the reference drops out of a linear loop's stability).
pub fn closed_loop(axis: &Axis, c: &Linearised, t: f64) -> DMatrix<f64> {
    let d = axis.delay as usize;
    let n = 3 + d;
    let (phi, gamma) = zoh(axis, t);
    let (w_decay, w_gain) = decay_and_gain(c.sigma1, t);
    let ki = c.gamma1 * c.a2 * w_gain;
    let mut m = DMatrix::zeros(n, n);
    // u_k = U_k - kr (k_e theta + k_v theta'): the row of u_k over the state.
    let mut u_row = vec![0.0; n];
    u_row[0] = -c.kr * c.k_e;
    u_row[1] = -c.kr * c.k_v;
    u_row[2] = 1.0;
    for i in 0..2 {
        for jx in 0..2 {
            m[(i, jx)] = phi[i][jx];
        }
        if d == 0 {
            for (jx, v) in u_row.iter().enumerate() {
                m[(i, jx)] += gamma[i] * v;
            }
        } else {
            m[(i, 2 + d)] = gamma[i];
        }
    }
    m[(2, 0)] = -ki * c.k_e;
    m[(2, 1)] = -ki * c.k_v;
    m[(2, 2)] = w_decay;
    if d > 0 {
        for (jx, v) in u_row.iter().enumerate() {
            m[(3, jx)] = *v;
        }
        for i in 4..n {
            m[(i, i - 1)] = 1.0;
        }
    }
    m
}

/// The error of the linear loop when the axis must follow a reference whose torque demand at
/// sample `k` is `demand[k]` (`J yd'' + b yd' + Fc sgn yd'`: the tracking error sees it as a
/// torque disturbance, since the AFCMAC has no feedforward): the largest |e| from sample `from` on.
pub fn tracking_error(axis: &Axis, c: &Linearised, t: f64, demand: &[f64], from: usize) -> f64 {
    let m = closed_loop(axis, c, t);
    let (_, gamma) = zoh(axis, t);
    let n = m.nrows();
    // Row-major, for a plain loop.
    let rows: Vec<f64> = (0..n * n).map(|i| m[(i / n, i % n)]).collect();
    let mut x = vec![0.0; n];
    let mut next = vec![0.0; n];
    let mut worst = 0.0f64;
    for (k, w) in demand.iter().enumerate() {
        for (i, row) in rows.chunks_exact(n).enumerate() {
            next[i] = row.iter().zip(&x).map(|(a, b)| a * b).sum();
        }
        next[0] -= gamma[0] * w;
        next[1] -= gamma[1] * w;
        std::mem::swap(&mut x, &mut next);
        if k >= from {
            worst = worst.max(x[0].abs());
        }
        if !x[0].is_finite() {
            return f64::INFINITY;
        }
    }
    worst
}

/// One mode of the sampled loop: its eigenvalue and the continuous equivalent `s = ln(z) / T`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Mode {
    pub re: f64,
    pub im: f64,
    /// |z|: below 1 the mode decays.
    pub modulus: f64,
    /// -Re s, 1/s (infinite for z = 0).
    pub decay: f64,
    /// |s|, rad/s.
    pub frequency: f64,
    /// -Re s / |s| (1 for a real, decaying mode).
    pub damping: f64,
}

impl Mode {
    pub fn of(re: f64, im: f64, t: f64) -> Mode {
        let modulus = re.hypot(im);
        if modulus < 1e-300 {
            return Mode { re, im, modulus, decay: f64::INFINITY, frequency: f64::INFINITY, damping: 1.0 };
        }
        let sr = modulus.ln() / t;
        let si = im.atan2(re).abs() / t;
        let frequency = sr.hypot(si);
        let damping = if frequency > 0.0 { -sr / frequency } else { 1.0 };
        Mode { re, im, modulus, decay: -sr, frequency, damping }
    }
}

/// The modes of the loop, slowest-decaying first.
pub fn modes(axis: &Axis, c: &Linearised, t: f64) -> Vec<Mode> {
    let mut v: Vec<Mode> =
        closed_loop(axis, c, t).complex_eigenvalues().iter().map(|z| Mode::of(z.re, z.im, t)).collect();
    v.sort_by(|a, b| b.modulus.total_cmp(&a.modulus));
    v
}

/// The smallest and largest `|A^T h|^2` over every firing the FCMAC's membership pairs can give
/// (`h = [p1 p2, n1 p2, n1 n2, p1 n2]` for shares `p1, p2` in [0, 1]), on a grid fine enough
/// for the quadratic: at the centre it is 117/16, with one rule firing alone 8 or 9.
pub fn regressor_norm2_range() -> [f64; 2] {
    static RANGE: std::sync::OnceLock<[f64; 2]> = std::sync::OnceLock::new();
    *RANGE.get_or_init(regressor_norm2_grid)
}

fn regressor_norm2_grid() -> [f64; 2] {
    let steps = 100;
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for i in 0..=steps {
        for j in 0..=steps {
            let (p1, p2) = (i as f64 / steps as f64, j as f64 / steps as f64);
            let (n1, n2) = (1.0 - p1, 1.0 - p2);
            let h = [p1 * p2, n1 * p2, n1 * n2, p1 * n2];
            let a = afcmac::fcmac::regressor(&h);
            let v: f64 = a.iter().map(|x| x * x).sum();
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    [lo, hi]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zoh_equals_the_integrated_axis() {
        for (j, b) in [(0.05, 0.02), (0.2, 0.0), (0.02, 0.1)] {
            let axis = Axis { inertia: j, viscous: b, delay: 0 };
            let t = 0.01;
            let (phi, gamma) = zoh(&axis, t);
            // The servo plant without Coulomb friction, from [0.3, -1.0] under a held 0.7 N m.
            let p = plant::ServoParams {
                inertia: j,
                viscous: b,
                coulomb: 0.0,
                breakaway: 0.0,
                encoder_counts: 0,
                ..Default::default()
            };
            let mut s = plant::Servo::new(p, [0.3, -1.0]);
            plant::Plant::advance(&mut s, 0.0, 0.7, t, 200);
            let x = s.true_state();
            for i in 0..2 {
                let expect = phi[i][0] * 0.3 - phi[i][1] + gamma[i] * 0.7;
                assert!((x[i] - expect).abs() < 1e-9, "J {j} b {b} state {i}: {} against {expect}", x[i]);
            }
        }
    }

    #[test]
    fn the_matrix_steps_as_the_loop_does() {
        // The closed-loop matrix against the loop written out sample by sample.
        let axis = Axis { inertia: 0.05, viscous: 0.02, delay: 2 };
        let c = Linearised { k_e: 5.0, k_v: 1.0, kr: 0.4, gamma1: 0.3, sigma1: 0.05, a2: 7.3125 };
        let t = 0.01;
        let m = closed_loop(&axis, &c, t);
        let (phi, gamma) = zoh(&axis, t);
        let (wd, wg) = decay_and_gain(c.sigma1, t);
        let mut x = nalgebra::DVector::from_vec(vec![0.1, -0.2, 0.05, 0.01, -0.03]);
        let (mut th, mut om, mut uf, mut q) = (0.1, -0.2, 0.05, [0.01, -0.03]);
        for _ in 0..50 {
            let es = c.k_e * th + c.k_v * om;
            let u = uf - c.kr * es;
            let applied = q[1];
            let th2 = phi[0][0] * th + phi[0][1] * om + gamma[0] * applied;
            let om2 = phi[1][0] * th + phi[1][1] * om + gamma[1] * applied;
            uf = wd * uf - wg * c.gamma1 * c.a2 * es;
            q = [u, q[0]];
            (th, om) = (th2, om2);
            x = &m * x;
            for (a, b) in x.iter().zip([th, om, uf, q[0], q[1]]) {
                assert!((a - b).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn a_mode_reads_as_its_continuous_equivalent() {
        let t = 0.001;
        // s = -3 +- 4j.
        let z = nalgebra::Complex::new(-3.0 * t, 4.0 * t).exp();
        let m = Mode::of(z.re, z.im, t);
        assert!((m.decay - 3.0).abs() < 1e-9 && (m.frequency - 5.0).abs() < 1e-9 && (m.damping - 0.6).abs() < 1e-9);
    }

    #[test]
    fn regressor_gain_spans_the_centre_and_the_single_rules() {
        let [lo, hi] = regressor_norm2_range();
        assert!(lo <= 117.0 / 16.0 + 1e-12 && (hi - 9.0).abs() < 1e-12, "{lo} {hi}");
    }
}
