//! What a solve reports: its statistics, its fallback and the derivative its backward
//! takes.

use super::{MpcProblem, Solution};

/// Which derivative the backward computes for a problem (decided by the forward, from the
/// solve's own convergence measure; see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GradientPath {
    /// The iterations that ran, differentiated one by one: each LQ step by its IFT, chained
    /// backward through the iterates (exact for the computation that ran; with one
    /// iteration, the IFT of the single LQ step).
    Unrolled,
    /// The IFT of the converged fixed point of the SQP map (the solve met
    /// [`super::SqpOptions::fixed_point_tol`]).
    FixedPoint,
    /// The solve fell back to the plant's nominal input: the output does not depend on Q, P
    /// or x̃ and the gradient is zero.
    Zero,
}

/// How many problems of a batch took each gradient path.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GradientPathCounts {
    /// Problems differentiated through their iterations ([`GradientPath::Unrolled`]).
    pub unrolled: usize,
    /// Converged problems differentiated by the fixed-point IFT.
    pub fixed_point: usize,
    /// Fallbacks (zero gradient).
    pub zero: usize,
}

impl GradientPathCounts {
    /// Adds another batch's counts.
    pub fn add(&mut self, other: &Self) {
        self.unrolled += other.unrolled;
        self.fixed_point += other.fixed_point;
        self.zero += other.zero;
    }
}

/// Counts the gradient path of every solution.
pub fn gradient_path_counts<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(solutions: &[Solution<M, NX, NU>]) -> GradientPathCounts {
    let mut c = GradientPathCounts::default();
    for s in solutions {
        match s.stats.gradient_path {
            GradientPath::Unrolled => c.unrolled += 1,
            GradientPath::FixedPoint => c.fixed_point += 1,
            GradientPath::Zero => c.zero += 1,
        }
    }
    c
}

/// Why a solve fell back to the plant's nominal input ([`super::super::Plant::nominal_input`];
/// the quadrotor's is hover).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fallback {
    /// x̃, Q or P held a non-finite number.
    NonFiniteInput,
    /// Q_uu stayed indefinite after regularisation.
    Indefinite,
    /// The solution was not finite.
    NonFiniteOutput,
}

/// What the solver did.
#[derive(Clone, Debug, PartialEq)]
pub struct SolveStats {
    /// SQP iterations run (LQ solves).
    pub iterations: usize,
    /// ‖∇_u J‖∞ at the last nominal trajectory.
    pub kkt_residual: f64,
    /// ‖∇_u J‖∞ at the initial guess (the reference of [`super::SqpOptions::fixed_point_tol`]).
    pub initial_kkt_residual: f64,
    /// Stages whose Q_uu needed regularisation (summed over iterations).
    pub regularised_stages: usize,
    /// Line searches that found no decrease.
    pub stalled: usize,
    /// Set when the output is the nominal-input fallback.
    pub fallback: Option<Fallback>,
    /// With PCG: the last forward solve's relative residual ‖γ − Sλ‖/‖γ‖ (NaN with Riccati).
    pub pcg_residual: f64,
    /// The derivative the backward takes for this problem.
    pub gradient_path: GradientPath,
}
