//! [`check_plant`]: a plant's first- and second-order terms against central differences of
//! the functions they differentiate, for a user's own [`Plant`] (call it in a test).

use super::plant::{Matrix, Plant, Vector, unit};

/// One term checked by [`check_plant`]: its name, the largest relative error
/// |got − fd| / max(1, |fd|) over its entries, and where.
#[derive(Clone, Debug, PartialEq)]
pub struct TermCheck {
    /// The method (and the part of its output) checked.
    pub term: String,
    /// The largest relative error over the entries.
    pub error: f64,
    /// The entry (row, column) where it occurs, and the two values there.
    pub worst: (usize, usize, f64, f64),
}

/// What [`check_plant`] measured: every term, in order.
#[derive(Clone, Debug, PartialEq)]
pub struct PlantCheck {
    pub terms: Vec<TermCheck>,
}

impl std::fmt::Display for PlantCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for t in &self.terms {
            writeln!(f, "{:<40} {:.1e}", t.term, t.error)?;
        }
        Ok(())
    }
}

/// The terms [`check_plant`] found wrong, each with what it got and what central
/// differences give.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}", describe(.0))]
pub struct PlantCheckError(pub Vec<TermCheck>, pub f64);

fn describe(terms: &[TermCheck]) -> String {
    terms
        .iter()
        .map(|t| {
            let (r, c, got, fd) = t.worst;
            format!("{} is wrong: entry ({r}, {c}) is {got:.6e}, central differences give {fd:.6e} (relative error {:.1e})", t.term, t.error)
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// The worst of `entries` ((row, column), got, central differences) by relative error
/// (a NaN counts as the worst).
fn worst_of(term: impl Into<String>, entries: impl IntoIterator<Item = ((usize, usize), f64, f64)>) -> TermCheck {
    let mut worst: Option<(f64, (usize, usize, f64, f64))> = None;
    for ((r, c), got, fd) in entries {
        let e = (got - fd).abs() / fd.abs().max(1.0);
        let e = if e.is_nan() { f64::INFINITY } else { e };
        if worst.is_none_or(|(w, _)| e > w) {
            worst = Some((e, (r, c, got, fd)));
        }
    }
    let (error, worst) = worst.unwrap_or((0.0, (0, 0, 0.0, 0.0)));
    TermCheck { term: term.into(), error, worst }
}

fn compare<const R: usize, const C: usize>(term: impl Into<String>, got: &Matrix<R, C>, fd: &Matrix<R, C>) -> TermCheck {
    worst_of(term, (0..R).flat_map(|r| (0..C).map(move |c| (r, c))).map(|(r, c)| ((r, c), got[(r, c)], fd[(r, c)])))
}

/// Checks a plant at the point (x, u) and reference r against central differences of its
/// own functions (step h = 1e-6 for first-order terms, 1e-4 for second-order ones):
///
/// - the chart: boxminus(boxplus(x, d), x) = d;
/// - `jacobians` against differences of `step` in the chart;
/// - `error_jacobian` against differences of `error`;
/// - `d_jacobians` and `d_jacobians_du` in every chart and input direction against
///   differences of `jacobians`; `d_error_jacobian` against differences of
///   `error_jacobian`;
/// - `boxminus_jacobians` (at y = step(x, u)) against differences of `boxminus`;
/// - `gradient_to_flat` against ⟨g, δx⟩ for flat perturbations of the state, where
///   `flat` is x in the op's flat layout (a plant's own `to_flat`; give None to skip).
///
/// Returns every term's error when each is at most `tol`, otherwise an error naming each
/// term that is not, with its worst entry. The defaults of the [`Plant`] trait (central
/// differences themselves) pass at 1e-6.
pub fn check_plant<P: Plant<NX, NU>, const NX: usize, const NU: usize>(
    plant: &P,
    x: &P::State,
    u: &Vector<NU>,
    r: &P::Reference,
    flat: Option<&[f64]>,
    tol: f64,
) -> Result<PlantCheck, PlantCheckError> {
    let h1 = 1e-6;
    let h2 = 1e-4;
    let mut terms = Vec::new();
    // The chart.
    let d = Vector::<NX>::from_fn(|k, _| 1e-3 * (1.0 + k as f64 * 0.37).sin());
    let back = plant.boxminus(&plant.boxplus(x, &d), x);
    terms.push(compare("boxminus(boxplus(x, d), x) = d", &back, &d));
    // First order.
    let y = plant.step(x, u);
    let (a, b) = plant.jacobians(x, u);
    let step_chart = |dx: &Vector<NX>| plant.boxminus(&plant.step(&plant.boxplus(x, dx), u), &y);
    let a_fd = Matrix::<NX, NX>::from_fn(|row, j| {
        let e = unit::<NX>(j) * h1;
        (step_chart(&e) - step_chart(&-e))[row] / (2.0 * h1)
    });
    terms.push(compare("jacobians: A", &a, &a_fd));
    let b_fd = Matrix::<NX, NU>::from_fn(|row, j| {
        let e = unit::<NU>(j) * h1;
        (plant.boxminus(&plant.step(x, &(u + e)), &y) - plant.boxminus(&plant.step(x, &(u - e)), &y))[row] / (2.0 * h1)
    });
    terms.push(compare("jacobians: B", &b, &b_fd));
    let e_jac = plant.error_jacobian(x, r);
    let e_fd = Matrix::<NX, NX>::from_fn(|row, j| {
        let e = unit::<NX>(j) * h1;
        (plant.error(&plant.boxplus(x, &e), r) - plant.error(&plant.boxplus(x, &-e), r))[row] / (2.0 * h1)
    });
    terms.push(compare("error_jacobian", &e_jac, &e_fd));
    // Second order, direction by direction.
    for j in 0..NX {
        let dj = unit::<NX>(j);
        let (da, db) = plant.d_jacobians(x, u, &dj);
        let (ap, bp) = plant.jacobians(&plant.boxplus(x, &(dj * h2)), u);
        let (am, bm) = plant.jacobians(&plant.boxplus(x, &(dj * -h2)), u);
        terms.push(compare(format!("d_jacobians (δx_{j}): dA"), &da, &((ap - am) / (2.0 * h2))));
        terms.push(compare(format!("d_jacobians (δx_{j}): dB"), &db, &((bp - bm) / (2.0 * h2))));
        let de = plant.d_error_jacobian(x, r, &dj);
        let de_fd = (plant.error_jacobian(&plant.boxplus(x, &(dj * h2)), r) - plant.error_jacobian(&plant.boxplus(x, &(dj * -h2)), r)) / (2.0 * h2);
        terms.push(compare(format!("d_error_jacobian (δx_{j})"), &de, &de_fd));
    }
    for k in 0..NU {
        let dk = unit::<NU>(k);
        let (da, db) = plant.d_jacobians_du(x, u, &dk);
        let (ap, bp) = plant.jacobians(x, &(u + dk * h2));
        let (am, bm) = plant.jacobians(x, &(u - dk * h2));
        terms.push(compare(format!("d_jacobians_du (δu_{k}): dA"), &da, &((ap - am) / (2.0 * h2))));
        terms.push(compare(format!("d_jacobians_du (δu_{k}): dB"), &db, &((bp - bm) / (2.0 * h2))));
    }
    let (jy, jx) = plant.boxminus_jacobians(&y, x);
    let jy_fd = Matrix::<NX, NX>::from_fn(|row, j| {
        let e = unit::<NX>(j) * h1;
        (plant.boxminus(&plant.boxplus(&y, &e), x) - plant.boxminus(&plant.boxplus(&y, &-e), x))[row] / (2.0 * h1)
    });
    let jx_fd = Matrix::<NX, NX>::from_fn(|row, j| {
        let e = unit::<NX>(j) * h1;
        (plant.boxminus(&y, &plant.boxplus(x, &e)) - plant.boxminus(&y, &plant.boxplus(x, &-e)))[row] / (2.0 * h1)
    });
    terms.push(compare("boxminus_jacobians: ∂/∂y", &jy, &jy_fd));
    terms.push(compare("boxminus_jacobians: ∂/∂x", &jx, &jx_fd));
    if let Some(flat) = flat {
        let n = P::STATE_LEN;
        assert_eq!(flat.len(), n, "check_plant: `flat` has {} values, the plant's STATE_LEN is {n}", flat.len());
        let g = Vector::<NX>::from_fn(|k, _| 0.3 + 0.1 * k as f64);
        let mut grad = vec![0.0; n];
        plant.gradient_to_flat(x, &g, &mut grad);
        let fd = |i: usize| {
            let at = |s: f64| {
                let mut v = flat.to_vec();
                v[i] += s * h1;
                let xi = plant.state_from_flat(&v).expect("check_plant: a perturbed flat state is not a state");
                g.dot(&plant.boxminus(&xi, x))
            };
            (at(1.0) - at(-1.0)) / (2.0 * h1)
        };
        terms.push(worst_of("gradient_to_flat", (0..n).map(|i| ((0, i), grad[i], fd(i)))));
    }
    let wrong: Vec<TermCheck> = terms.iter().filter(|t| !(t.error <= tol)).cloned().collect();
    if wrong.is_empty() { Ok(PlantCheck { terms }) } else { Err(PlantCheckError(wrong, tol)) }
}
