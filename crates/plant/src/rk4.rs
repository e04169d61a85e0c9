//! The classical fourth-order Runge-Kutta step on fixed-size states.

/// One RK4 step of `x' = f(t, x)` from `(t, x)` over `h`.
#[inline]
pub fn rk4<const N: usize>(f: impl Fn(f64, &[f64; N]) -> [f64; N], t: f64, x: &[f64; N], h: f64) -> [f64; N] {
    let k1 = f(t, x);
    let k2 = f(t + 0.5 * h, &axpy(x, 0.5 * h, &k1));
    let k3 = f(t + 0.5 * h, &axpy(x, 0.5 * h, &k2));
    let k4 = f(t + h, &axpy(x, h, &k3));
    core::array::from_fn(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

#[inline]
fn axpy<const N: usize>(x: &[f64; N], a: f64, k: &[f64; N]) -> [f64; N] {
    core::array::from_fn(|i| x[i] + a * k[i])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourth_order_convergence_on_a_harmonic_oscillator() {
        let f = |_t: f64, x: &[f64; 2]| [x[1], -x[0]];
        let err = |steps: usize| {
            let h = 1.0 / steps as f64;
            let mut x = [1.0, 0.0];
            for k in 0..steps {
                x = rk4(f, k as f64 * h, &x, h);
            }
            (x[0] - 1f64.cos()).abs()
        };
        let ratio = err(10) / err(20);
        assert!((12.0..20.0).contains(&ratio), "error ratio {ratio} is not ~16");
    }
}
