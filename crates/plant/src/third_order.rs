//! Example 3: `x''' = -4 x''^2 - 3 exp(-|x'|) - 2 sin x + u` (eq. 78). The OCR leaves open
//! whether the exponential's argument is `-|x'|` or `-x'^2`; [`ExpTerm`] selects the reading.

use crate::{Plant, rk4};

/// The reading of the exponential term of eq. (78).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ExpTerm {
    /// `exp(-|x'|)` (the default).
    #[default]
    Abs,
    /// `exp(-x'^2)`.
    Square,
}

#[derive(Clone, Debug)]
pub struct ThirdOrder {
    exp_term: ExpTerm,
    x: [f64; 3],
}

impl ThirdOrder {
    pub fn new(exp_term: ExpTerm, initial: [f64; 3]) -> Self {
        ThirdOrder { exp_term, x: initial }
    }

    /// `f(x)` of eq. (78).
    pub fn f(exp_term: ExpTerm, x: &[f64; 3]) -> f64 {
        let arg = match exp_term {
            ExpTerm::Abs => x[1].abs(),
            ExpTerm::Square => x[1] * x[1],
        };
        -4.0 * x[2] * x[2] - 3.0 * (-arg).exp() - 2.0 * x[0].sin()
    }
}

impl Plant for ThirdOrder {
    fn order(&self) -> usize {
        3
    }
    fn state(&self) -> &[f64] {
        &self.x
    }
    fn advance(&mut self, t: f64, u: f64, dt: f64, substeps: u32) {
        let n = substeps.max(1);
        let h = dt / n as f64;
        let e = self.exp_term;
        let f = |_t: f64, x: &[f64; 3]| [x[1], x[2], ThirdOrder::f(e, x) + u];
        for i in 0..n {
            self.x = rk4(f, t + i as f64 * h, &self.x, h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equilibrium_holds_under_the_balancing_input() {
        // At x = [0.5, 0, 0]: f = -3 - 2 sin 0.5, so u = -f keeps it at rest.
        for e in [ExpTerm::Abs, ExpTerm::Square] {
            let x0 = [0.5, 0.0, 0.0];
            let u = -ThirdOrder::f(e, &x0);
            let mut p = ThirdOrder::new(e, x0);
            for k in 0..1000 {
                p.advance(k as f64 * 1e-3, u, 1e-3, 1);
            }
            assert!((p.state()[0] - 0.5).abs() < 1e-12 && p.state()[1].abs() < 1e-12);
        }
        assert_ne!(ThirdOrder::f(ExpTerm::Abs, &[0.0, 2.0, 0.0]), ThirdOrder::f(ExpTerm::Square, &[0.0, 2.0, 0.0]));
    }
}
