//! The adaptive fuzzy CMAC (AFCMAC) control law of Wu, Tsai, Chang and Wang,
//! "Adaptive fuzzy CMAC control for a class of nonlinear systems with smooth compensation"
//! (IEE Proc. Control Theory Appl., 2006).
//!
//! - [`fcmac`]: the two-input fuzzy CMAC: membership pairs, the four rules, the association
//!   matrix `A` of eq. (9) and the normalised firing vector `h`.
//! - [`design`]: the design step: the companion matrix `F`, `P` from the Lyapunov equation,
//!   the Hurwitz and positive-definiteness checks and Theorem 2's condition on sigma.
//! - [`controller`]: [`Afcmac`], the discrete-time controller with switching (Theorem 1) or
//!   smooth (Theorem 2) compensation, an optional output limit and anti-windup.
//! - [`reference`](mod@reference): the linear reference model that produces `yd` and its derivatives.
//!
//! Architecture invariant: nothing in this crate does I/O or reads a clock, and after
//! construction no method allocates or panics. Construction (which may allocate and may fail)
//! and stepping (which may do neither) are separate.

pub mod controller;
pub mod design;
pub mod fcmac;
pub mod reference;

pub use controller::{
    Afcmac, AfcmacParams, Compensation, Gains, OutputLimit, S2Estimate, SaturationMode, StepOutput, flags,
};
pub use design::{Design, DesignError, Theorem2};
pub use fcmac::{Membership, RULES, WEIGHTS};
pub use reference::{ReferenceModel, Signal};

/// The highest plant order the fixed-capacity, allocation-free step supports.
pub const MAX_ORDER: usize = 8;
