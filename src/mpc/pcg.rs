//! Preconditioned conjugate gradients on the KKT system of the LQ subproblem (to be written).
