//! Plant models: the three examples of Wu, Tsai, Chang and Wang (2006) and the fixed-step RK4
//! integrator they share.
//!
//! A [`Plant`] holds its state `x = [y, y', ..., y^(n-1)]` and advances it over a period with the
//! input held (zero-order hold). The same models serve the offline simulator, the HAL's simulator
//! backend and the virtual servo, so they never allocate, read a clock or panic after
//! construction.
//!
//! - [`Pendulum`]: Example 1, an inverted pendulum with stick-slip joint friction (eq. 64-66).
//! - [`Robot`]: Example 2, a one-link robot with a square-wave disturbance (eq. 73-74).
//! - [`ThirdOrder`]: Example 3, a third-order nonlinear system (eq. 78).
//! - [`Servo`]: a geared servo axis with friction and encoder quantisation (the virtual CAN servo's motor).

mod pendulum;
mod rk4;
mod robot;
mod servo;
mod third_order;

pub use pendulum::{Pendulum, PendulumParams};
pub use rk4::rk4;
pub use robot::{Robot, RobotParams};
pub use servo::{Servo, ServoParams};
pub use third_order::{ExpTerm, ThirdOrder};

/// A plant of order `n`: `x^(n) = f(x, t) + g(x) u`.
pub trait Plant {
    /// `n`, the number of state entries.
    fn order(&self) -> usize;
    /// `[y, y', ..., y^(n-1)]`.
    fn state(&self) -> &[f64];
    /// Advances the state from `t` to `t + dt` with `u` held, in `substeps` RK4 steps.
    fn advance(&mut self, t: f64, u: f64, dt: f64, substeps: u32);
}

/// A square wave of amplitude `magnitude`: `+magnitude` for the first half of each period.
pub fn square(t: f64, period: f64, magnitude: f64) -> f64 {
    if (t / period).rem_euclid(1.0) < 0.5 { magnitude } else { -magnitude }
}

/// A transport delay of whole samples (a CiA 402 drive applies a command one SYNC later).
/// What is pushed at sample `k` comes out at `k + delay`; until then zero comes out.
#[derive(Clone, Debug)]
pub struct DelayLine {
    buf: Vec<f64>,
    head: usize,
}

impl DelayLine {
    pub fn new(delay: u32) -> Self {
        DelayLine { buf: vec![0.0; delay as usize + 1], head: 0 }
    }
    /// Pushes this sample's command and returns the one to apply now.
    pub fn push(&mut self, u: f64) -> f64 {
        let len = self.buf.len();
        self.buf[self.head] = u;
        let out = self.buf[(self.head + 1) % len];
        self.head = (self.head + 1) % len;
        out
    }
}

/// The plants the configuration can name, behind one type for static dispatch.
#[derive(Clone, Debug)]
pub enum PlantModel {
    Pendulum(Pendulum),
    Robot(Robot),
    ThirdOrder(ThirdOrder),
    Servo(Servo),
}

impl Plant for PlantModel {
    fn order(&self) -> usize {
        match self {
            PlantModel::Pendulum(p) => p.order(),
            PlantModel::Robot(p) => p.order(),
            PlantModel::ThirdOrder(p) => p.order(),
            PlantModel::Servo(p) => p.order(),
        }
    }
    fn state(&self) -> &[f64] {
        match self {
            PlantModel::Pendulum(p) => p.state(),
            PlantModel::Robot(p) => p.state(),
            PlantModel::ThirdOrder(p) => p.state(),
            PlantModel::Servo(p) => p.state(),
        }
    }
    fn advance(&mut self, t: f64, u: f64, dt: f64, substeps: u32) {
        match self {
            PlantModel::Pendulum(p) => p.advance(t, u, dt, substeps),
            PlantModel::Robot(p) => p.advance(t, u, dt, substeps),
            PlantModel::ThirdOrder(p) => p.advance(t, u, dt, substeps),
            PlantModel::Servo(p) => p.advance(t, u, dt, substeps),
        }
    }
}
