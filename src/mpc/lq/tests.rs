use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::mpc::lq;
use crate::mpc::quadrotor::dims::{LqProblem, LqSolution, MatUU, MatUX, MatXX, NU, NX, VecU, VecX};

pub(crate) fn rand_mat<const R: usize, const C: usize>(rng: &mut ChaCha8Rng, scale: f64) -> SMatrix<f64, R, C> {
    SMatrix::<f64, R, C>::from_fn(|_, _| scale * (2.0 * rng.random::<f64>() - 1.0))
}

/// A random LQ problem with positive definite stage Hessians and A near the identity
/// (like a discretised plant), of any dimensions.
pub(crate) fn random_problem<const NX: usize, const NU: usize>(rng: &mut ChaCha8Rng, t: usize) -> lq::LqProblem<NX, NU> {
    let n = NX + NU;
    let costs = (0..=t)
        .map(|_| {
            let m = nalgebra::DMatrix::<f64>::from_fn(n, n, |_, _| 2.0 * rng.random::<f64>() - 1.0);
            let h = &m * m.transpose() * 0.2 + nalgebra::DMatrix::<f64>::identity(n, n) * 0.1;
            lq::StageCost {
                h_xx: SMatrix::from_fn(|r, c| h[(r, c)]),
                h_ux: SMatrix::from_fn(|r, c| h[(NX + r, c)]),
                h_uu: SMatrix::from_fn(|r, c| h[(NX + r, NX + c)]),
                g_x: rand_mat(rng, 1.0),
                g_u: rand_mat(rng, 1.0),
            }
        })
        .collect();
    let dynamics = (0..t)
        .map(|_| lq::StageDynamics { a: SMatrix::<f64, NX, NX>::identity() + rand_mat::<NX, NX>(rng, 0.1), b: rand_mat(rng, 0.3), c: rand_mat(rng, 0.1) })
        .collect();
    lq::LqProblem { costs, dynamics, x_init: rand_mat(rng, 1.0) }
}

pub(crate) fn rel(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}

fn flat<const NX: usize, const NU: usize>(s: &lq::LqSolution<NX, NU>) -> Vec<f64> {
    s.x.iter().flat_map(|v| v.iter().cloned()).chain(s.u.iter().flat_map(|v| v.iter().cloned())).collect()
}

#[test]
fn riccati_matches_dense_kkt() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for t in [1, 3, 10] {
        for _ in 0..5 {
            let p: LqProblem = random_problem(&mut rng, t);
            let f = factorize(&p, Regularisation::default()).unwrap();
            assert_eq!(f.regularised_stages, 0);
            let s = solve_with(&f, &p);
            let d = dense_kkt_solve(&p);
            let e = rel(&flat(&s), &flat(&d));
            assert!(e <= 1e-9, "T={t}: primal rel err {e:e}");
            let l: Vec<f64> = s.lambda.iter().flat_map(|v| v.iter().cloned()).collect();
            let ld: Vec<f64> = d.lambda.iter().flat_map(|v| v.iter().cloned()).collect();
            assert!(rel(&l, &ld) <= 1e-9, "T={t}: costate rel err {:e}", rel(&l, &ld));
        }
    }
}

#[test]
fn riccati_matches_dense_kkt_on_the_plants_structured_jacobians() {
    // The block-sparse products must agree with dense algebra on the real A, B (zero and
    // identity blocks) as well as on random dense ones (test above).
    use crate::quadrotor::{Input, Quadrotor, QuadrotorParams, State, quat_exp};
    use nalgebra::Vector3;
    let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut p = random_problem(&mut rng, 10);
    let mut x = State { w: Vector3::new(0.5, -0.3, 0.8), q: quat_exp(&Vector3::new(0.2, 0.1, -0.4)), ..State::at_rest(Vector3::zeros(), 0.0) };
    let u = Input::new(15.0, 0.1, -0.2, 0.05);
    for d in p.dynamics.iter_mut() {
        let (a, b) = model.jacobians(&x, &u);
        assert!(a.iter().filter(|v| **v != 0.0).count() <= 54, "the plant's A should be block-sparse");
        assert!(b.iter().filter(|v| **v != 0.0).count() <= 9, "the plant's B should be block-sparse");
        d.a = a;
        d.b = b;
        x = model.step(&x, &u);
    }
    let f = factorize(&p, Regularisation::default()).unwrap();
    let e = rel(&flat(&solve_with(&f, &p)), &flat(&dense_kkt_solve(&p)));
    assert!(e <= 1e-9, "rel err {e:e}");
    // And the sparse products equal the dense ones (on the sparse and on a dense A).
    let v = MatXX::from_fn(|i, j| ((i * 5 + j * 3) % 7) as f64 - 3.0);
    let v = v + v.transpose();
    let (a, b) = (p.dynamics[3].a, p.dynamics[3].b);
    for a in [a, a + MatXX::from_element(1e-3)] {
        let sa = SparseCols::new(&a);
        assert!((sa.right_mul(&v) - v * a).amax() < 1e-12);
        assert!((sa.tr_mul(&v) - a.transpose() * v).amax() < 1e-12);
        assert!((sa.right_mul(&(v * a).transpose()) - a.transpose() * v * a).amax() < 1e-10);
    }
    let sb = SparseCols::new(&b);
    assert!((sb.right_mul(&v) - v * b).amax() < 1e-12);
    assert!((sb.tr_mul(&(v * a)) - b.transpose() * v * a).amax() < 1e-10);
}

#[test]
fn small_cholesky_matches_nalgebra() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..20 {
        let m: MatUU = rand_mat(&mut rng, 1.0);
        let m = m * m.transpose() + MatUU::identity() * 0.01;
        let b: VecU = rand_mat(&mut rng, 1.0);
        let ours = Chol::new(&m).unwrap().solve(&b);
        let theirs = nalgebra::Cholesky::new(m).unwrap().solve(&b);
        assert!((ours - theirs).amax() <= 1e-9 * theirs.amax(), "{ours} vs {theirs}");
    }
    assert!(Chol::new(&MatUU::from_diagonal(&VecU::new(1.0, 1.0, 0.0, 1.0))).is_none());
    assert!(Chol::new(&(MatUU::identity() * f64::NAN)).is_none());
}

/// ℓ(z*) = wᵀ u_0 + Σ_i w_iᵀ x_i: a loss that sees the first input (as the MPC op does)
/// and the whole state trajectory.
struct Loss {
    w_u0: VecU,
    w_x: Vec<VecX>,
}

impl Loss {
    fn eval(&self, s: &LqSolution) -> f64 {
        self.w_u0.dot(&s.u[0]) + s.x.iter().zip(&self.w_x).map(|(x, w)| w.dot(x)).sum::<f64>()
    }
}

#[test]
fn ift_gradients_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let t = 4;
    let p = random_problem(&mut rng, t);
    let loss = Loss { w_u0: rand_mat(&mut rng, 1.0), w_x: (0..=t).map(|_| rand_mat(&mut rng, 1.0)).collect() };
    let f = factorize(&p, Regularisation::default()).unwrap();
    let s = solve_with(&f, &p);
    let mut dl_du = vec![VecU::zeros(); t + 1];
    dl_du[0] = loss.w_u0;
    let g = backward(&f, &p, &s, &loss.w_x, &dl_du);
    let value = |q: &LqProblem| loss.eval(&solve_with(&factorize(q, Regularisation::default()).unwrap(), q));
    let h = 1e-6;
    let fd = |perturb: &dyn Fn(&mut LqProblem, f64)| {
        let mut a = p.clone();
        perturb(&mut a, h);
        let mut b = p.clone();
        perturb(&mut b, -h);
        (value(&a) - value(&b)) / (2.0 * h)
    };
    let mut analytic = Vec::new();
    let mut numeric = Vec::new();
    for i in [0, 2, t] {
        for j in [0, 5, 11] {
            analytic.push(g.g_x[i][j]);
            numeric.push(fd(&|q, e| q.costs[i].g_x[j] += e));
            // symmetric perturbation of H_xx (j, (j + 3) % 12)
            let k = (j + 3) % NX;
            analytic.push(2.0 * g.h_xx[i][(j, k)]);
            numeric.push(fd(&|q, e| {
                q.costs[i].h_xx[(j, k)] += e;
                q.costs[i].h_xx[(k, j)] += e;
            }));
        }
        for j in 0..NU {
            analytic.push(g.g_u[i][j]);
            numeric.push(fd(&|q, e| q.costs[i].g_u[j] += e));
            analytic.push(g.h_ux[i][(j, 7)]);
            numeric.push(fd(&|q, e| q.costs[i].h_ux[(j, 7)] += e));
            analytic.push(g.h_uu[i][(j, j)]);
            numeric.push(fd(&|q, e| q.costs[i].h_uu[(j, j)] += e));
        }
    }
    for i in [0, t - 1] {
        for (r, c) in [(0, 0), (3, 7), (11, 2)] {
            analytic.push(g.a[i][(r, c)]);
            numeric.push(fd(&|q, e| q.dynamics[i].a[(r, c)] += e));
        }
        for (r, c) in [(0, 0), (9, 3)] {
            analytic.push(g.b[i][(r, c)]);
            numeric.push(fd(&|q, e| q.dynamics[i].b[(r, c)] += e));
        }
        analytic.push(g.c[i][4]);
        numeric.push(fd(&|q, e| q.dynamics[i].c[4] += e));
    }
    for j in 0..NX {
        analytic.push(g.x_init[j]);
        numeric.push(fd(&|q, e| q.x_init[j] += e));
    }
    for (k, (a, n)) in analytic.iter().zip(&numeric).enumerate() {
        assert!((a - n).abs() <= 1e-6 * (1.0 + n.abs()), "entry {k}: IFT {a} vs FD {n}");
    }
    assert!(rel(&analytic, &numeric) <= 1e-6, "rel err {:e}", rel(&analytic, &numeric));
}

#[test]
fn indefinite_input_hessian_is_regularised_and_counted() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut p = random_problem(&mut rng, 2);
    // Terminal stage: make H_uu indefinite (it meets no dynamics, so nothing fixes it).
    p.costs[2].h_uu = MatUU::from_diagonal(&VecU::new(1.0, 1.0, 1.0, -1e-3));
    p.costs[2].h_ux = MatUX::zeros();
    let f = factorize(&p, Regularisation::default()).unwrap();
    assert_eq!(f.regularised_stages, 1);
    p.costs[2].h_uu[(3, 3)] = -1e6;
    assert!(matches!(factorize(&p, Regularisation::default()), Err(LqError::NotPositiveDefinite { stage: 2, .. })));
    p.costs[2].h_uu[(3, 3)] = f64::NAN;
    assert!(factorize(&p, Regularisation::default()).is_err());
}

/// Bit patterns of a factorisation: gains, Cholesky factors, regularised count.
fn factor_bits<const NX: usize, const NU: usize>(f: &lq::RiccatiFactor<NX, NU>) -> Vec<u64> {
    let mut out = vec![f.regularised_stages as u64];
    for s in &f.stages {
        out.extend(s.gain.iter().map(|v| v.to_bits()));
        out.extend(s.chol.l.iter().flatten().chain(&s.chol.inv_diag).map(|v| v.to_bits()));
    }
    out
}

/// Every lane's result equals the scalar `factorize` of its problem bit for bit, also
/// when the stages are built in recycled buffers (of other lengths, holding NaN, or none).
fn assert_lanes_equal_scalar<const NX: usize, const NU: usize>(problems: &[lq::LqProblem<NX, NU>], what: &str) {
    let reg = Regularisation::default();
    let nan_stage = lq::RiccatiStage { gain: SMatrix::<f64, NU, NX>::repeat(f64::NAN), chol: Chol { l: [[f64::NAN; NU]; NU], inv_diag: [f64::NAN; NU] } };
    for group in problems.chunks(LANES) {
        let refs: Vec<&lq::LqProblem<NX, NU>> = group.iter().collect();
        let mut spare = vec![vec![nan_stage; 3], Vec::new(), vec![nan_stage; 40]];
        for (how, lanes) in [("fresh", factorize_lanes(&refs, reg)), ("recycled", factorize_lanes_reusing(&refs, reg, &mut spare))] {
            assert_eq!(lanes.len(), group.len(), "{what}: one result per problem");
            for (k, (lane, p)) in lanes.iter().zip(group).enumerate() {
                match (lane, factorize(p, reg)) {
                    (Ok(l), Ok(s)) => assert!(factor_bits(l) == factor_bits(&s), "{what}, {how}: lane {k} differs from the scalar factor"),
                    (Err(l), Err(s)) => assert_eq!(*l, s, "{what}, {how}: lane {k}"),
                    (l, s) => panic!("{what}, {how}: lane {k}: {:?} against the scalar {:?}", l.is_ok(), s.is_ok()),
                }
            }
        }
        // With the solve: the same factors, each solution the scalar `solve_states` of its
        // problem, each KKT residual its `reduced_gradient_norm` and each first-input
        // response the scalar one (buffers reused from a call on other problems, response
        // buffers of other lengths holding NaN).
        let mut buffers = lq::LaneSolveBuffers::default();
        let _ = factorize_solve_lanes(&[&random_problem(&mut ChaCha8Rng::seed_from_u64(1), 13)], reg, &mut [], &mut buffers, None);
        let mut responses: Vec<Vec<lq::StageResponse<NX, NU>>> = (0..group.len()).map(|l| vec![lq::StageResponse { x: [[f64::NAN; NU]; NX], u: [[f64::NAN; NU]; NU] }; 3 * l]).collect();
        let solved = factorize_solve_lanes(&refs, reg, &mut spare, &mut buffers, Some(&mut responses));
        assert_eq!(solved.len(), group.len(), "{what}: one solve per problem");
        for (k, (lane, p)) in solved.iter().zip(group).enumerate() {
            assert_eq!(lane.kkt_residual.to_bits(), reduced_gradient_norm(p).to_bits(), "{what}: lane {k}'s KKT residual");
            match (&lane.first, factorize(p, reg)) {
                (Ok((lf, ls)), Ok(s)) => {
                    assert!(factor_bits(lf) == factor_bits(&s), "{what}, solved: lane {k} differs from the scalar factor");
                    let scalar = solve_states(&s, p);
                    assert!(ls.lambda.is_empty() && ls.x.len() == scalar.x.len() && ls.u.len() == scalar.u.len(), "{what}: lane {k}'s solution shape");
                    assert!(solution_bits(ls) == solution_bits(&scalar), "{what}: lane {k}'s solution differs from the scalar solve_states");
                    let mut response = Vec::new();
                    first_input_response_into(&s, p, &mut response);
                    let bits = |r: &[lq::StageResponse<NX, NU>]| r.iter().flat_map(|z| z.x.iter().chain(&z.u)).flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert!(bits(&responses[k]) == bits(&response), "{what}: lane {k}'s response differs from the scalar one");
                }
                (Err(l), Err(s)) => assert_eq!(*l, s, "{what}, solved: lane {k}"),
                (l, s) => panic!("{what}, solved: lane {k}: {:?} against the scalar {:?}", l.is_ok(), s.is_ok()),
            }
        }
    }
}

/// Bit patterns of an LQ solution's x and u.
fn solution_bits<const NX: usize, const NU: usize>(s: &lq::LqSolution<NX, NU>) -> Vec<u64> {
    s.x.iter().flat_map(|v| v.iter()).chain(s.u.iter().flat_map(|v| v.iter())).map(|v| v.to_bits()).collect()
}

#[test]
fn lane_factorisation_equals_the_scalar_one_bit_for_bit() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // Dense random problems, in full groups and a short one (7 = 4 + 3), T = 10 and 1.
    let dense: Vec<LqProblem> = (0..7).map(|_| random_problem(&mut rng, 10)).collect();
    assert_lanes_equal_scalar(&dense, "dense");
    let short: Vec<LqProblem> = (0..2).map(|_| random_problem(&mut rng, 1)).collect();
    assert_lanes_equal_scalar(&short, "T = 1");
    // Without defects (the lanes solve them; with defects the scalar code does), one
    // lane's g zero from stage 6 on (the tail the scalar solve skips), one lane's last g
    // all zero, and one lane whose g holds a NaN (solved by the scalar code).
    let mut free = dense[..4].to_vec();
    for p in free.iter_mut() {
        p.dynamics.iter_mut().for_each(|d| d.c = VecX::zeros());
    }
    assert_lanes_equal_scalar(&free, "defect-free");
    for c in &mut free[1].costs[6..] {
        (c.g_x, c.g_u) = (VecX::zeros(), VecU::zeros());
    }
    (free[2].costs[10].g_x, free[2].costs[10].g_u) = (VecX::zeros(), VecU::zeros());
    free[3].costs[4].g_u[2] = f64::NAN;
    assert_lanes_equal_scalar(&free, "zero tails and a NaN");
    // The plant's block-sparse LQ subproblems (obstacle active), whose lanes' nonzero
    // patterns differ where an entry happens to vanish in one problem only.
    let (mut batch, q, p, x0) = crate::bench::mpc_training_problems(crate::env::ScenarioKind::Obstacle, 9, 1, 3, 2.0, Some(0.3));
    // With PCG the solutions keep their LQ subproblems' costs (the same subproblems).
    batch.opts.solver = crate::mpc::solver::LqSolver::Pcg;
    let plant: Vec<LqProblem> = crate::mpc::batch::solve_batch(&batch, &q, &p, &x0).into_iter().map(|s| s.lq).collect();
    assert!(plant.iter().all(|p| p.dynamics.len() == 10));
    assert_lanes_equal_scalar(&plant, "plant");
    // An entry that vanishes in one lane only: that lane adds 0·v where the scalar code
    // skips the term.
    let mut holes = plant[..4].to_vec();
    let (r, c) = (0, 6); // δp⁺ from δθ: nonzero in every plant A
    assert!(holes.iter().all(|p| p.dynamics[4].a[(r, c)] != 0.0));
    holes[1].dynamics[4].a[(r, c)] = 0.0;
    holes[2].dynamics[7].b[(2, 0)] = 0.0;
    assert_lanes_equal_scalar(&holes, "holes");
    // One lane regularised, one failing (at stage 2, and with a NaN): the others are
    // unaffected and the failures are the scalar ones.
    let mut mixed: Vec<LqProblem> = (0..4).map(|_| random_problem(&mut rng, 3)).collect();
    mixed[1].costs[3].h_uu = MatUU::from_diagonal(&VecU::new(1.0, 1.0, 1.0, -1e-3));
    mixed[1].costs[3].h_ux = MatUX::zeros();
    mixed[2].costs[2].h_uu[(3, 3)] = -1e6;
    mixed[2].costs[2].h_ux = MatUX::zeros();
    mixed[3].costs[0].h_uu[(0, 0)] = f64::NAN;
    let reg = Regularisation::default();
    let refs: Vec<&LqProblem> = mixed.iter().collect();
    let lanes = factorize_lanes(&refs, reg);
    assert_eq!(lanes[1].as_ref().unwrap().regularised_stages, 1);
    assert!(matches!(lanes[2], Err(LqError::NotPositiveDefinite { stage: 2, .. })), "{:?}", lanes[2].as_ref().err());
    assert!(lanes[3].is_err());
    assert_lanes_equal_scalar(&mixed, "mixed");
}

/// The LQ core at other dimensions than the quadrotor's: a cart-pole's 4 × 1, 3 × 2 (rows
/// not a multiple of the AVX transposes' 4), 6 × 3 and 20 × 5. At each, the Riccati solve
/// matches the dense KKT, the IFT gradients match central differences, the lanes equal the
/// scalar code bit for bit, and the first-input response equals the adjoint solve.
#[test]
fn lq_core_is_exact_at_other_dimensions() {
    check_dimensions::<4, 1>(21);
    check_dimensions::<3, 2>(22);
    check_dimensions::<6, 3>(23);
    check_dimensions::<20, 5>(24);
}

fn check_dimensions<const NX: usize, const NU: usize>(seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let reg = Regularisation::default();
    for t in [1, 3, 10] {
        let p = random_problem::<NX, NU>(&mut rng, t);
        let s = solve_with(&factorize(&p, reg).unwrap(), &p);
        let d = dense_kkt_solve(&p);
        let e = rel(&flat(&s), &flat(&d));
        assert!(e <= 1e-9, "{NX}×{NU}, T = {t}: primal rel err {e:e}");
        let lambda = |s: &lq::LqSolution<NX, NU>| s.lambda.iter().flat_map(|v| v.iter().copied()).collect::<Vec<_>>();
        assert!(rel(&lambda(&s), &lambda(&d)) <= 1e-9, "{NX}×{NU}, T = {t}: costates");
    }
    // ℓ = wᵀu_0 + Σ w_iᵀx_i; every entry of g, c and x_init, and H, A, B entries spread over
    // their blocks, against central differences.
    let t = 4;
    let p = random_problem::<NX, NU>(&mut rng, t);
    let w_u0: SVector<f64, NU> = rand_mat(&mut rng, 1.0);
    let w_x: Vec<SVector<f64, NX>> = (0..=t).map(|_| rand_mat(&mut rng, 1.0)).collect();
    let value = |q: &lq::LqProblem<NX, NU>| {
        let s = solve_with(&factorize(q, reg).unwrap(), q);
        w_u0.dot(&s.u[0]) + s.x.iter().zip(&w_x).map(|(x, w)| w.dot(x)).sum::<f64>()
    };
    let f = factorize(&p, reg).unwrap();
    let mut dl_du = vec![SVector::<f64, NU>::zeros(); t + 1];
    dl_du[0] = w_u0;
    let g = backward(&f, &p, &solve_with(&f, &p), &w_x, &dl_du);
    let h = 1e-6;
    let fd = |perturb: &dyn Fn(&mut lq::LqProblem<NX, NU>, f64)| {
        let (mut a, mut b) = (p.clone(), p.clone());
        perturb(&mut a, h);
        perturb(&mut b, -h);
        (value(&a) - value(&b)) / (2.0 * h)
    };
    let (mut analytic, mut numeric) = (Vec::new(), Vec::new());
    for i in 0..=t {
        for j in 0..NX {
            analytic.push(g.g_x[i][j]);
            numeric.push(fd(&|q, e| q.costs[i].g_x[j] += e));
            let k = (j + 1) % NX;
            analytic.push(if j == k { g.h_xx[i][(j, j)] } else { 2.0 * g.h_xx[i][(j, k)] });
            numeric.push(fd(&|q, e| {
                q.costs[i].h_xx[(j, k)] += e;
                if j != k {
                    q.costs[i].h_xx[(k, j)] += e;
                }
            }));
        }
        for j in 0..NU {
            analytic.push(g.g_u[i][j]);
            numeric.push(fd(&|q, e| q.costs[i].g_u[j] += e));
            analytic.push(g.h_ux[i][(j, j % NX)]);
            numeric.push(fd(&|q, e| q.costs[i].h_ux[(j, j % NX)] += e));
            analytic.push(g.h_uu[i][(j, j)]);
            numeric.push(fd(&|q, e| q.costs[i].h_uu[(j, j)] += e));
        }
    }
    for i in 0..t {
        for r in 0..NX {
            let c = (r * 3 + i) % NX;
            analytic.push(g.a[i][(r, c)]);
            numeric.push(fd(&|q, e| q.dynamics[i].a[(r, c)] += e));
            analytic.push(g.b[i][(r, r % NU)]);
            numeric.push(fd(&|q, e| q.dynamics[i].b[(r, r % NU)] += e));
            analytic.push(g.c[i][r]);
            numeric.push(fd(&|q, e| q.dynamics[i].c[r] += e));
        }
    }
    for j in 0..NX {
        analytic.push(g.x_init[j]);
        numeric.push(fd(&|q, e| q.x_init[j] += e));
    }
    for (k, (a, n)) in analytic.iter().zip(&numeric).enumerate() {
        assert!((a - n).abs() <= 1e-6 * (1.0 + n.abs()), "{NX}×{NU}, entry {k}: IFT {a} vs FD {n}");
    }
    // The lanes (full and short groups) and the first-input response.
    let problems: Vec<lq::LqProblem<NX, NU>> = (0..7).map(|_| random_problem(&mut rng, 10)).collect();
    assert_lanes_equal_scalar(&problems, &format!("{NX}×{NU}"));
    for p in &problems[..2] {
        let f = factorize(p, reg).unwrap();
        let mut response = Vec::new();
        first_input_response_into(&f, p, &mut response);
        for j in 0..NU {
            let mut dl_du = vec![SVector::<f64, NU>::zeros(); p.costs.len()];
            dl_du[0][j] = 1.0;
            let adj = solve_adjoint_inputs(&f, p, &dl_du, false);
            let scale = adj.x.iter().flat_map(|v| v.iter()).chain(adj.u.iter().flat_map(|v| v.iter())).fold(0.0f64, |m, v| m.max(v.abs()));
            for (i, z) in response.iter().enumerate() {
                for k in 0..NX {
                    assert!((z.x[k][j] - adj.x[i][k]).abs() <= 1e-12 * scale, "{NX}×{NU}: X_{i}[{k}, {j}]");
                }
                for k in 0..NU {
                    assert!((z.u[k][j] - adj.u[i][k]).abs() <= 1e-12 * scale, "{NX}×{NU}: U_{i}[{k}, {j}]");
                }
            }
        }
    }
}
