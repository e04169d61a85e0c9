//! The file format as serde sees it: every table rejects unknown keys. Defaults live here and
//! are documented in configs/README.md.

use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct File {
    pub run: Run,
    pub plant: Plant,
    pub reference: Reference,
    pub controller: Controller,
    /// What the paper reports for this run, to compare against (documentation, not control).
    #[serde(default)]
    pub paper: Vec<PaperResult>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperResult {
    pub figure: String,
    pub metric: String,
    pub value: f64,
    pub note: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Run {
    pub duration: f64,
    pub sample_period: f64,
    #[serde(default = "one")]
    pub substeps: u32,
    #[serde(default)]
    pub command_delay: u32,
}

fn one() -> u32 {
    1
}

#[derive(Debug, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum Plant {
    Pendulum {
        initial_state: Vec<f64>,
        m: Option<f64>,
        l: Option<f64>,
        m_load: Option<f64>,
        tau_c: Option<f64>,
        c_v: Option<f64>,
        tau_s: Option<f64>,
        g0: Option<f64>,
    },
    Robot {
        initial_state: Vec<f64>,
        m: Option<f64>,
        l: Option<f64>,
        b: Option<f64>,
        g_v: Option<f64>,
        disturbance_magnitude: Option<f64>,
        disturbance_period: Option<f64>,
    },
    ThirdOrder {
        initial_state: Vec<f64>,
        #[serde(default)]
        exp_term: ExpTerm,
    },
}

#[derive(Debug, Deserialize, Default, Clone, Copy)]
#[serde(rename_all = "snake_case")]
pub enum ExpTerm {
    #[default]
    Abs,
    Square,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    pub coefficients: Vec<f64>,
    pub gain: f64,
    pub initial_state: Option<Vec<f64>>,
    pub signal: Signal,
}

#[derive(Debug, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Signal {
    Constant {
        value: f64,
    },
    Square {
        period: f64,
        low: f64,
        high: f64,
        #[serde(default = "half")]
        duty: f64,
    },
    Step {
        at: f64,
        before: f64,
        after: f64,
    },
    Piecewise {
        durations: Vec<f64>,
        values: Vec<f64>,
    },
    Sine {
        amplitude: f64,
        frequency: f64,
        #[serde(default)]
        phase: f64,
        #[serde(default)]
        offset: f64,
    },
}

fn half() -> f64 {
    0.5
}

#[derive(Debug, Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Compensation {
    Switching,
    Smooth,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Controller {
    pub compensation: Compensation,
    pub c: Vec<f64>,
    pub q: Vec<Vec<f64>>,
    pub d: Vec<f64>,
    #[serde(default = "unit")]
    pub g: f64,
    pub gamma1: f64,
    pub gamma2: f64,
    pub d_hat0: f64,
    pub sigma1: Option<f64>,
    pub sigma2: Option<f64>,
    pub beta: Option<f64>,
    pub w0: Option<Vec<f64>>,
    #[serde(default)]
    pub membership: Membership,
    #[serde(default)]
    pub s2_estimate: S2Estimate,
    pub output_limit: Option<f64>,
    #[serde(default)]
    pub saturation_mode: SaturationMode,
}

fn unit() -> f64 {
    1.0
}

#[derive(Debug, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Membership {
    Sigmoid {
        #[serde(default = "unit")]
        slope: f64,
    },
    Gaussian {
        #[serde(default = "unit")]
        center: f64,
        #[serde(default = "unit")]
        width: f64,
    },
    Linear {
        #[serde(default = "two")]
        half_width: f64,
    },
}

fn two() -> f64 {
    2.0
}

impl Default for Membership {
    fn default() -> Self {
        Membership::Sigmoid { slope: 1.0 }
    }
}

#[derive(Debug, Deserialize, Default, Clone, Copy)]
#[serde(rename_all = "snake_case")]
pub enum S2Estimate {
    #[default]
    Mixed,
    BackwardDifference,
    OmitHighest,
}

#[derive(Debug, Deserialize, Default, Clone, Copy)]
#[serde(rename_all = "snake_case")]
pub enum SaturationMode {
    #[default]
    Freeze,
    Project,
}
