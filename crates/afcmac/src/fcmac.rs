//! The fuzzy CMAC of section 2.2: two inputs, a P/N fuzzy pair on each, four rules and the
//! association matrix `A` (eq. 9, Table 1). Its output is `u_FCMAC = h^T A w`.

/// Number of fuzzy rules: (P,P), (N,P), (N,N), (P,N), in that order.
pub const RULES: usize = 4;
/// Number of CMAC weights (the hypercubes Aa .. Ff).
pub const WEIGHTS: usize = 12;

/// The association matrix `A` of eq. (9): row `i` is the association vector of rule `i`.
pub const ASSOCIATION: [[f64; WEIGHTS]; RULES] = [
    [1., 1., 1., 1., 0., 0., 0., 1., 1., 1., 1., 1.],
    [1., 1., 0., 0., 0., 1., 0., 1., 1., 1., 1., 1.],
    [1., 0., 0., 0., 1., 1., 1., 1., 1., 1., 1., 1.],
    [1., 0., 1., 1., 0., 0., 1., 1., 1., 1., 1., 1.],
];

/// The pair of membership functions (positive, negative) put on each FCMAC input.
///
/// The paper's Fig. 1 is not in the text, so the pair is a configuration choice.
/// The firing strengths only ever enter normalised (`h_i = v_i / sum v`), and because
/// `v_i = mu(s1) mu(s2)` factorises, `h` depends only on each input's normalised grade
/// `p = mu_P / (mu_P + mu_N)`. [`Membership::positive_share`] computes that share in a
/// form that never divides by zero, even where both grades underflow.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Membership {
    /// `mu_P = 1 / (1 + exp(-slope s))`, `mu_N = 1 - mu_P` (the default, slope 1).
    Sigmoid { slope: f64 },
    /// `mu_P = exp(-(s - center)^2 / (2 width^2))`, `mu_N` the mirror image about zero.
    Gaussian { center: f64, width: f64 },
    /// `mu_P` rises linearly from 0 at `-half_width` to 1 at `+half_width`; `mu_N = 1 - mu_P`.
    Linear { half_width: f64 },
}

impl Default for Membership {
    fn default() -> Self {
        Membership::Sigmoid { slope: 1.0 }
    }
}

impl Membership {
    /// The raw grades `(mu_P(s), mu_N(s))`.
    pub fn grades(&self, s: f64) -> (f64, f64) {
        match *self {
            Membership::Sigmoid { slope } => {
                let p = logistic(slope * s);
                (p, 1.0 - p)
            }
            Membership::Gaussian { center, width } => {
                let a = (s - center) / width;
                let b = (s + center) / width;
                ((-0.5 * a * a).exp(), (-0.5 * b * b).exp())
            }
            Membership::Linear { half_width } => {
                let p = ((s + half_width) / (2.0 * half_width)).clamp(0.0, 1.0);
                (p, 1.0 - p)
            }
        }
    }

    /// `mu_P / (mu_P + mu_N)`, in `[0, 1]`, finite for every finite `s`.
    pub fn positive_share(&self, s: f64) -> f64 {
        match *self {
            Membership::Sigmoid { slope } => logistic(slope * s),
            // ln mu_N - ln mu_P = -2 center s / width^2: the normalised Gaussian pair is a
            // logistic function, computed so that neither grade has to be representable.
            Membership::Gaussian { center, width } => logistic(2.0 * center * s / (width * width)),
            Membership::Linear { .. } => self.grades(s).0,
        }
    }
}

fn logistic(z: f64) -> f64 {
    // Written so that exp never overflows into inf/inf.
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let ez = z.exp();
        ez / (1.0 + ez)
    }
}

/// The normalised firing vector `h` for inputs `(s1, s2)`, rules in the order
/// (P,P), (N,P), (N,N), (P,N). Its entries are in `[0, 1]` and sum to 1.
pub fn firing(m: &Membership, s1: f64, s2: f64) -> [f64; RULES] {
    let p1 = m.positive_share(s1);
    let p2 = m.positive_share(s2);
    let n1 = 1.0 - p1;
    let n2 = 1.0 - p2;
    [p1 * p2, n1 * p2, n1 * n2, p1 * n2]
}

/// `A^T h`: the regressor through which the weights enter the output.
pub fn regressor(h: &[f64; RULES]) -> [f64; WEIGHTS] {
    let mut a = [0.0; WEIGHTS];
    for (hi, row) in h.iter().zip(ASSOCIATION.iter()) {
        for (aj, rij) in a.iter_mut().zip(row.iter()) {
            *aj += hi * rij;
        }
    }
    a
}

/// `h^T A w`.
pub fn output(h: &[f64; RULES], w: &[f64; WEIGHTS]) -> f64 {
    dot(&regressor(h), w)
}

pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAIRS: [Membership; 3] = [
        Membership::Sigmoid { slope: 1.0 },
        Membership::Gaussian { center: 1.0, width: 1.0 },
        Membership::Linear { half_width: 2.0 },
    ];

    #[test]
    fn association_matrix_matches_table_1() {
        // a_1 of the text: the OR of the nine (P,P) blocks.
        assert_eq!(ASSOCIATION[0], [1., 1., 1., 1., 0., 0., 0., 1., 1., 1., 1., 1.]);
        // Every rule uses the always-on hypercubes Aa and Dd..Ff.
        for row in ASSOCIATION {
            assert_eq!(row[0], 1.0);
            assert!(row[7..].iter().all(|&v| v == 1.0));
            assert!(row.iter().all(|&v| v == 0.0 || v == 1.0));
        }
        // Rows are distinct: each rule has its own association vector.
        for i in 0..RULES {
            for j in i + 1..RULES {
                assert_ne!(ASSOCIATION[i], ASSOCIATION[j]);
            }
        }
        let column_sums: Vec<f64> = (0..WEIGHTS).map(|j| ASSOCIATION.iter().map(|r| r[j]).sum()).collect();
        assert_eq!(column_sums, vec![4., 2., 2., 2., 1., 2., 2., 4., 4., 4., 4., 4.]);
    }

    #[test]
    fn firing_vector_is_a_partition_of_unity() {
        let inputs = [-1e300, -50.0, -3.0, -0.5, 0.0, 1e-9, 0.7, 4.0, 80.0, 1e300];
        for m in PAIRS {
            for &s1 in &inputs {
                for &s2 in &inputs {
                    let h = firing(&m, s1, s2);
                    let sum: f64 = h.iter().sum();
                    assert!((sum - 1.0).abs() < 1e-12, "{m:?} ({s1}, {s2}): sum {sum}");
                    assert!(h.iter().all(|&v| (0.0..=1.0).contains(&v)));
                }
            }
        }
    }

    #[test]
    fn firing_vector_equals_the_normalised_products_of_the_raw_grades() {
        for m in PAIRS {
            for &(s1, s2) in &[(0.3, -0.2), (-1.5, 0.9), (2.2, 1.1), (-0.1, -2.0)] {
                let (p1, n1) = m.grades(s1);
                let (p2, n2) = m.grades(s2);
                let v = [p1 * p2, n1 * p2, n1 * n2, p1 * n2];
                let total: f64 = v.iter().sum();
                let h = firing(&m, s1, s2);
                for i in 0..RULES {
                    assert!((h[i] - v[i] / total).abs() < 1e-12, "{m:?} rule {i}");
                }
            }
        }
    }

    #[test]
    fn rules_fire_in_the_papers_order() {
        let m = Membership::default();
        // Large positive s1 and s2: (P,P) dominates; (N,N) for both negative, and so on.
        let cases = [((9.0, 9.0), 0), ((-9.0, 9.0), 1), ((-9.0, -9.0), 2), ((9.0, -9.0), 3)];
        for ((s1, s2), rule) in cases {
            let h = firing(&m, s1, s2);
            assert!(h[rule] > 0.99, "({s1}, {s2}) -> {h:?}");
        }
    }

    #[test]
    fn at_the_origin_each_rule_fires_a_quarter_and_the_regressor_norm_is_117_16() {
        for m in PAIRS {
            let h = firing(&m, 0.0, 0.0);
            assert!(h.iter().all(|&v| (v - 0.25).abs() < 1e-15));
            let a = regressor(&h);
            let norm2: f64 = a.iter().map(|x| x * x).sum();
            assert!((norm2 - 117.0 / 16.0).abs() < 1e-12);
        }
    }

    #[test]
    fn output_is_h_transpose_a_w() {
        let h = [0.1, 0.2, 0.3, 0.4];
        let w: [f64; WEIGHTS] = core::array::from_fn(|j| j as f64 - 5.5);
        let mut expected = 0.0;
        for i in 0..RULES {
            for j in 0..WEIGHTS {
                expected += h[i] * ASSOCIATION[i][j] * w[j];
            }
        }
        assert!((output(&h, &w) - expected).abs() < 1e-12);
    }
}
