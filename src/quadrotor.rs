//! Quadrotor rigid-body model: parameters, the paper's second-order discretisation Φ,
//! the 12-D tangent-space chart (⊞ / ⊟ with the quaternion exponential map), the
//! attitude error θ(q; q_d) and the chart Jacobians A = ∂x⁺/∂δx (12×12), B = ∂x⁺/∂u (12×4).
//!
//! State x = [p, v, q, ω] ∈ R¹³ (world position \[m\], world velocity [m/s], unit quaternion
//! [w, x, y, z] body→world, body angular velocity [rad/s]); input u = [f, τx, τy, τz]
//! (collective thrust \[N\], body torques [N m]).
//!
//! Discretisation (paper §Validation, step Δt):
//! ```text
//! a  = −g e3 + (f/m) R(q) e3
//! p⁺ = p + v Δt + a Δt²/2        v⁺ = v + a Δt
//! q⁺ = q ⊗ Exp(ω Δt)             ω⁺ = ω + Δt J⁻¹ (τ − ω × Jω)
//! ```
//! `Exp(φ)` is the unit quaternion [cos(|φ|/2), sin(|φ|/2) φ/|φ|] (the paper's
//! exp([0, Δt ω / 2])); `Log` is its inverse with the rotation angle in [0, π].
//!
//! Tangent chart: δx = [δp, δv, δθ, δω] with x ⊞ δx = [p + δp, v + δv, q ⊗ Exp(δθ), ω + δω]
//! and y ⊟ x = [p_y − p_x, v_y − v_x, Log(q_x⁻¹ ⊗ q_y), ω_y − ω_x].
//!
//! Jacobians (analytic, tested against central differences in the chart): with
//! R = R(q), R_ω = R(Exp(ω Δt)), J_r the right Jacobian of SO(3) and [·]× the skew matrix,
//! ```text
//! ∂a/∂δθ = −(f/m) R [e3]×          ∂a/∂f = R e3 / m
//! ∂δθ⁺/∂δθ = R_ωᵀ                  ∂δθ⁺/∂δω = Δt J_r(ω Δt)
//! ∂ω⁺/∂δω = I + Δt J⁻¹([Jω]× − [ω]× J)    ∂ω⁺/∂τ = Δt J⁻¹
//! ```
//! The model never clamps its input: the simulator saturates actuators
//! ([`QuadrotorParams::clamp_input`]); the MPC sees the smooth model.

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Quaternion, Vector3, Vector4};
use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, field_check};

/// Tangent-space vector δx = [δp, δv, δθ, δω].
pub type Tangent = SVector<f64, 12>;
/// Input u = [f, τx, τy, τz] in [N, N m, N m, N m].
pub type Input = Vector4<f64>;
/// A = ∂x⁺/∂δx in the tangent chart.
pub type MatA = SMatrix<f64, 12, 12>;
/// B = ∂x⁺/∂u in the tangent chart.
pub type MatB = SMatrix<f64, 12, 4>;


/// Physical parameters of the quadrotor. Defaults are the authors' public code
/// ("Mikrokopter" model; docs/design.md, "Vehicle and tangent chart").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadrotorParams {
    /// Mass m \[kg\].
    pub mass_kg: f64,
    /// Principal moments of inertia diag(Jxx, Jyy, Jzz) [kg m²].
    pub inertia_kg_m2: [f64; 3],
    /// Gravitational acceleration g [m/s²], acting along −e3.
    pub gravity_m_s2: f64,
    /// Sampling time Δt \[s\] of the discretisation.
    pub dt_s: f64,
    /// Lower bound of the collective thrust f \[N\].
    pub thrust_min_n: f64,
    /// Upper bound of the collective thrust f \[N\].
    pub thrust_max_n: f64,
    /// Bound |τx|, |τy| ≤ this [N m].
    pub torque_xy_max_nm: f64,
    /// Bound |τz| ≤ this [N m].
    pub torque_z_max_nm: f64,
}

impl Default for QuadrotorParams {
    fn default() -> Self {
        Self {
            mass_kg: 1.4,
            inertia_kg_m2: [0.022, 0.022, 0.020],
            gravity_m_s2: 9.81,
            dt_s: 0.02,
            thrust_min_n: 4.0,
            thrust_max_n: 25.0,
            torque_xy_max_nm: 3.0,
            torque_z_max_nm: 1.0,
        }
    }
}

impl QuadrotorParams {
    /// Checks physical consistency; the error names the offending field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("quadrotor.mass_kg", self.mass_kg > 0.0 && self.mass_kg.is_finite(), "must be a positive number")?;
        field_check(
            "quadrotor.inertia_kg_m2",
            self.inertia_kg_m2.iter().all(|j| *j > 0.0 && j.is_finite()),
            "all three moments must be positive numbers",
        )?;
        field_check("quadrotor.gravity_m_s2", self.gravity_m_s2 >= 0.0 && self.gravity_m_s2.is_finite(), "must be ≥ 0")?;
        field_check("quadrotor.dt_s", self.dt_s > 0.0 && self.dt_s.is_finite(), "must be a positive number")?;
        field_check(
            "quadrotor.thrust_max_n",
            self.thrust_max_n > self.thrust_min_n && self.thrust_min_n >= 0.0,
            "need 0 ≤ thrust_min_n < thrust_max_n",
        )?;
        field_check(
            "quadrotor.thrust_max_n",
            self.hover_thrust_n() > self.thrust_min_n && self.hover_thrust_n() < self.thrust_max_n,
            "hover thrust m·g must lie strictly inside [thrust_min_n, thrust_max_n]",
        )?;
        field_check("quadrotor.torque_xy_max_nm", self.torque_xy_max_nm > 0.0, "must be positive")?;
        field_check("quadrotor.torque_z_max_nm", self.torque_z_max_nm > 0.0, "must be positive")?;
        Ok(())
    }

    /// Hover thrust m g \[N\].
    pub fn hover_thrust_n(&self) -> f64 {
        self.mass_kg * self.gravity_m_s2
    }

    /// Hover input u_h = [m g, 0, 0, 0].
    pub fn hover_input(&self) -> Input {
        Input::new(self.hover_thrust_n(), 0.0, 0.0, 0.0)
    }

    /// Lower corner of the input box.
    pub fn input_min(&self) -> Input {
        Input::new(self.thrust_min_n, -self.torque_xy_max_nm, -self.torque_xy_max_nm, -self.torque_z_max_nm)
    }

    /// Upper corner of the input box (also u_max of the reward's u_norm = u / u_max).
    pub fn input_max(&self) -> Input {
        Input::new(self.thrust_max_n, self.torque_xy_max_nm, self.torque_xy_max_nm, self.torque_z_max_nm)
    }

    /// Actuator saturation: clamps each component into the input box; a non-finite
    /// component becomes the hover value (so a broken controller cannot poison the plant).
    pub fn clamp_input(&self, u: &Input) -> Input {
        let (lo, hi, hover) = (self.input_min(), self.input_max(), self.hover_input());
        Input::from_fn(|i, _| if u[i].is_finite() { u[i].clamp(lo[i], hi[i]) } else { hover[i] })
    }

    fn inertia(&self) -> Vector3<f64> {
        Vector3::from(self.inertia_kg_m2)
    }
}

/// Full state x = [p, v, q, ω].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    /// World position \[m\].
    pub p: Vector3<f64>,
    /// World velocity [m/s].
    pub v: Vector3<f64>,
    /// Attitude, body→world.
    pub q: UnitQuaternion<f64>,
    /// Body angular velocity [rad/s].
    pub w: Vector3<f64>,
}

impl State {
    /// At rest at `p`, level, with yaw `yaw_rad`.
    pub fn at_rest(p: Vector3<f64>, yaw_rad: f64) -> Self {
        Self { p, v: Vector3::zeros(), q: yaw_quat(yaw_rad), w: Vector3::zeros() }
    }

    /// The 13 numbers [p, v, q_w, q_x, q_y, q_z, ω].
    pub fn to_array(&self) -> [f64; 13] {
        let q = self.q.quaternion();
        [
            self.p.x, self.p.y, self.p.z, self.v.x, self.v.y, self.v.z, q.w, q.i, q.j, q.k, self.w.x, self.w.y,
            self.w.z,
        ]
    }

    /// Inverse of [`State::to_array`]; the quaternion is normalised. `None` if any entry
    /// is non-finite or the quaternion is (numerically) zero.
    pub fn from_array(a: &[f64; 13]) -> Option<Self> {
        if a.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let q = Quaternion::new(a[6], a[7], a[8], a[9]);
        if q.norm() < 1e-9 {
            return None;
        }
        Some(Self {
            p: Vector3::new(a[0], a[1], a[2]),
            v: Vector3::new(a[3], a[4], a[5]),
            q: UnitQuaternion::from_quaternion(q),
            w: Vector3::new(a[10], a[11], a[12]),
        })
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|x| x.is_finite())
    }
}

/// Skew-symmetric matrix \[v\]× with \[v\]× w = v × w.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Quaternion exponential map Exp(φ) = [cos(|φ|/2), sin(|φ|/2) φ/|φ|] (series near 0).
pub fn quat_exp(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    let angle = phi.norm();
    let half = 0.5 * angle;
    // sin(|φ|/2)/|φ|, with its Taylor series where the quotient loses precision.
    let s = if angle > 1e-6 { half.sin() / angle } else { 0.5 - angle * angle / 48.0 };
    UnitQuaternion::new_unchecked(Quaternion::new(half.cos(), s * phi.x, s * phi.y, s * phi.z))
}

/// Quaternion logarithm Log(q): the rotation vector with angle in [0, π] (q and −q give
/// the same result).
pub fn quat_log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let qq = q.quaternion();
    let (w, v) = if qq.w < 0.0 { (-qq.w, -qq.vector().into_owned()) } else { (qq.w, qq.vector().into_owned()) };
    let n = v.norm();
    // angle/n = 2 atan2(n, w)/n, series for small n (w ≈ 1 there).
    let scale = if n > 1e-6 { 2.0 * n.atan2(w) / n } else { 2.0 / w * (1.0 - n * n / (3.0 * w * w)) };
    v * scale
}

/// Right Jacobian of SO(3): Exp(φ + δ) ≈ Exp(φ) Exp(J_r(φ) δ).
pub fn right_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let a = phi.norm();
    // Below 1e-2 the closed forms lose digits to cancellation; the series are exact to
    // machine precision there.
    let (c1, c2) = if a > 1e-2 {
        ((1.0 - a.cos()) / (a * a), (a - a.sin()) / (a * a * a))
    } else {
        let a2 = a * a;
        (0.5 - a2 / 24.0 + a2 * a2 / 720.0, 1.0 / 6.0 - a2 / 120.0 + a2 * a2 / 5040.0)
    };
    let k = skew(phi);
    Matrix3::identity() - k * c1 + k * k * c2
}

/// Yaw-only attitude Exp(ψ e3).
pub fn yaw_quat(yaw_rad: f64) -> UnitQuaternion<f64> {
    quat_exp(&Vector3::new(0.0, 0.0, yaw_rad))
}

/// ZYX yaw angle of q \[rad\] in (−π, π].
pub fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    let q = q.quaternion();
    (2.0 * (q.w * q.k + q.i * q.j)).atan2(1.0 - 2.0 * (q.j * q.j + q.k * q.k))
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI { r + two_pi } else { r }
}

/// Attitude error θ(q; q_d) = 2 sgn(w_e) v_e with q_e = q_d⁻¹ ⊗ q = [w_e, v_e] (sgn 0 → +1).
/// Hemisphere-consistent: q and −q give the same θ.
pub fn attitude_error(q: &UnitQuaternion<f64>, q_d: &UnitQuaternion<f64>) -> Vector3<f64> {
    let qe = (q_d.inverse() * q).into_inner();
    let sgn = if qe.w >= 0.0 { 1.0 } else { -1.0 };
    qe.vector().into_owned() * (2.0 * sgn)
}

/// x ⊞ δx.
pub fn boxplus(x: &State, d: &Tangent) -> State {
    State {
        p: x.p + d.fixed_rows::<3>(0),
        v: x.v + d.fixed_rows::<3>(3),
        q: x.q * quat_exp(&d.fixed_rows::<3>(6).into_owned()),
        w: x.w + d.fixed_rows::<3>(9),
    }
}

/// y ⊟ x, the δx with x ⊞ δx = y.
pub fn boxminus(y: &State, x: &State) -> Tangent {
    let mut d = Tangent::zeros();
    d.fixed_rows_mut::<3>(0).copy_from(&(y.p - x.p));
    d.fixed_rows_mut::<3>(3).copy_from(&(y.v - x.v));
    d.fixed_rows_mut::<3>(6).copy_from(&quat_log(&(x.q.inverse() * y.q)));
    d.fixed_rows_mut::<3>(9).copy_from(&(y.w - x.w));
    d
}

/// The discrete-time model Φ and its chart Jacobians.
#[derive(Clone, Debug)]
pub struct Quadrotor {
    /// Physical parameters.
    pub params: QuadrotorParams,
    inertia: Vector3<f64>,
    inertia_inv: Vector3<f64>,
}

impl Quadrotor {
    /// Builds the model (parameters are validated).
    pub fn new(params: QuadrotorParams) -> Result<Self, ConfigError> {
        params.validate()?;
        let inertia = params.inertia();
        Ok(Self { inertia_inv: inertia.map(|j| 1.0 / j), inertia, params })
    }

    fn accel(&self, x: &State, f: f64) -> Vector3<f64> {
        let z_body = x.q * Vector3::z();
        z_body * (f / self.params.mass_kg) - Vector3::z() * self.params.gravity_m_s2
    }

    /// One step x⁺ = Φ(x, u) (no input saturation).
    pub fn step(&self, x: &State, u: &Input) -> State {
        let dt = self.params.dt_s;
        let a = self.accel(x, u[0]);
        let tau = Vector3::new(u[1], u[2], u[3]);
        let jw = self.inertia.component_mul(&x.w);
        let w_dot = self.inertia_inv.component_mul(&(tau - x.w.cross(&jw)));
        let q_next = x.q * quat_exp(&(x.w * dt));
        State {
            p: x.p + x.v * dt + a * (0.5 * dt * dt),
            v: x.v + a * dt,
            // Re-normalise: keeps |q| = 1 to machine precision over long rollouts.
            q: UnitQuaternion::new_normalize(q_next.into_inner()),
            w: x.w + w_dot * dt,
        }
    }

    /// Chart Jacobians (A, B) of Φ at (x, u): A = ∂(Φ(x ⊞ δx, u) ⊟ Φ(x, u))/∂δx and
    /// B = ∂(Φ(x, u + δu) ⊟ Φ(x, u))/∂δu at zero.
    #[inline]
    pub fn jacobians(&self, x: &State, u: &Input) -> (MatA, MatB) {
        let dt = self.params.dt_s;
        let m = self.params.mass_kg;
        let f = u[0];
        let r = x.q.to_rotation_matrix().into_inner();
        let e3 = Vector3::z();
        let da_dtheta = -(r * skew(&e3)) * (f / m);
        let da_df = r * e3 / m;
        let phi = x.w * dt;
        let r_w = quat_exp(&phi).to_rotation_matrix().into_inner();
        let j = Matrix3::from_diagonal(&self.inertia);
        let j_inv = Matrix3::from_diagonal(&self.inertia_inv);
        let jw = self.inertia.component_mul(&x.w);
        let dw_dw = Matrix3::identity() + j_inv * (skew(&jw) - skew(&x.w) * j) * dt;

        let mut a = MatA::zeros();
        let eye = Matrix3::identity();
        // δp⁺
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&eye);
        a.fixed_view_mut::<3, 3>(0, 3).copy_from(&(eye * dt));
        a.fixed_view_mut::<3, 3>(0, 6).copy_from(&(da_dtheta * (0.5 * dt * dt)));
        // δv⁺
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&eye);
        a.fixed_view_mut::<3, 3>(3, 6).copy_from(&(da_dtheta * dt));
        // δθ⁺
        a.fixed_view_mut::<3, 3>(6, 6).copy_from(&r_w.transpose());
        a.fixed_view_mut::<3, 3>(6, 9).copy_from(&(right_jacobian(&phi) * dt));
        // δω⁺
        a.fixed_view_mut::<3, 3>(9, 9).copy_from(&dw_dw);

        let mut b = MatB::zeros();
        b.fixed_view_mut::<3, 1>(0, 0).copy_from(&(da_df * (0.5 * dt * dt)));
        b.fixed_view_mut::<3, 1>(3, 0).copy_from(&(da_df * dt));
        b.fixed_view_mut::<3, 3>(9, 1).copy_from(&(j_inv * dt));
        (a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Quadrotor {
        Quadrotor::new(QuadrotorParams::default()).unwrap()
    }

    fn generic_state() -> State {
        State {
            p: Vector3::new(0.3, -0.2, 0.7),
            v: Vector3::new(0.5, -0.4, 0.2),
            q: quat_exp(&Vector3::new(0.3, -0.5, 1.1)),
            w: Vector3::new(1.2, -0.7, 0.9),
        }
    }

    #[test]
    fn hover_input_keeps_hover_state_fixed() {
        let m = model();
        let x0 = State::at_rest(Vector3::new(0.1, -0.3, 0.5), 0.0);
        let mut x = x0;
        for _ in 0..200 {
            x = m.step(&x, &m.params.hover_input());
        }
        let err = boxminus(&x, &x0).abs().max();
        assert!(err < 1e-12, "hover drifted by {err}");
    }

    #[test]
    fn free_fall_matches_closed_form() {
        let m = model();
        let v0 = Vector3::new(0.4, -0.2, 1.0);
        let p0 = Vector3::new(0.0, 0.5, 1.0);
        let mut x = State { v: v0, ..State::at_rest(p0, 0.3) };
        let zero = Input::zeros();
        let n = 100;
        for _ in 0..n {
            x = m.step(&x, &zero);
        }
        let t = n as f64 * m.params.dt_s;
        let g = Vector3::new(0.0, 0.0, -m.params.gravity_m_s2);
        let p_exact = p0 + v0 * t + g * (0.5 * t * t);
        let v_exact = v0 + g * t;
        assert!((x.p - p_exact).norm() < 1e-12, "p error {}", (x.p - p_exact).norm());
        assert!((x.v - v_exact).norm() < 1e-12, "v error {}", (x.v - v_exact).norm());
    }

    #[test]
    fn quaternion_stays_unit() {
        let m = model();
        let mut x = generic_state();
        let u = Input::new(14.0, 0.05, -0.03, 0.02);
        for _ in 0..2000 {
            x = m.step(&x, &u);
            assert!((x.q.quaternion().norm() - 1.0).abs() < 1e-14);
        }
    }

    #[test]
    fn pure_yaw_torque_spins_about_body_z_only() {
        let m = model();
        let mut x = State::at_rest(Vector3::new(0.0, 0.0, 0.5), 0.2);
        let u = Input::new(m.params.hover_thrust_n(), 0.0, 0.0, 0.1);
        let mut yaw_rate = 0.0;
        let mut yaw = 0.2;
        for _ in 0..50 {
            yaw += yaw_rate * m.params.dt_s;
            yaw_rate += 0.1 / m.params.inertia_kg_m2[2] * m.params.dt_s;
            x = m.step(&x, &u);
            assert!(x.w.x.abs() < 1e-15 && x.w.y.abs() < 1e-15);
            let z_body = x.q * Vector3::z();
            assert!((z_body - Vector3::z()).norm() < 1e-12, "body z tilted: {z_body:?}");
        }
        assert!((x.w.z - yaw_rate).abs() < 1e-12);
        assert!((wrap_angle(yaw_of(&x.q) - yaw)).abs() < 1e-12, "yaw {} vs {}", yaw_of(&x.q), yaw);
        assert!((x.p - Vector3::new(0.0, 0.0, 0.5)).norm() < 1e-12);
    }

    fn rel_err<const R: usize, const C: usize>(a: &SMatrix<f64, R, C>, b: &SMatrix<f64, R, C>) -> f64 {
        (a - b).norm() / a.norm().max(1e-12)
    }

    #[test]
    fn jacobians_match_central_differences() {
        let m = model();
        let states = [generic_state(), State::at_rest(Vector3::new(0.0, 0.0, 0.5), 0.0), State {
            q: quat_exp(&Vector3::new(2.5, 0.4, -1.0)),
            w: Vector3::new(-3.0, 2.0, 4.0),
            ..generic_state()
        }];
        let u = Input::new(16.0, 0.4, -0.2, 0.1);
        let h = 1e-6;
        for x in &states {
            let (a, b) = m.jacobians(x, &u);
            let base = m.step(x, &u);
            let mut a_fd = MatA::zeros();
            for j in 0..12 {
                let mut d = Tangent::zeros();
                d[j] = h;
                let plus = boxminus(&m.step(&boxplus(x, &d), &u), &base);
                let minus = boxminus(&m.step(&boxplus(x, &(-d)), &u), &base);
                a_fd.set_column(j, &((plus - minus) / (2.0 * h)));
            }
            let mut b_fd = MatB::zeros();
            for j in 0..4 {
                let mut du = Input::zeros();
                du[j] = h;
                let plus = boxminus(&m.step(x, &(u + du)), &base);
                let minus = boxminus(&m.step(x, &(u - du)), &base);
                b_fd.set_column(j, &((plus - minus) / (2.0 * h)));
            }
            assert!(rel_err(&a, &a_fd) <= 1e-6, "A rel err {}", rel_err(&a, &a_fd));
            assert!(rel_err(&b, &b_fd) <= 1e-6, "B rel err {}", rel_err(&b, &b_fd));
        }
    }

    #[test]
    fn boxplus_boxminus_round_trip() {
        let x = generic_state();
        let d = Tangent::from_fn(|i, _| 0.37 * ((i as f64) * 1.3).sin());
        let y = boxplus(&x, &d);
        let back = boxminus(&y, &x);
        assert!((back - d).abs().max() < 1e-12, "round trip error {}", (back - d).abs().max());
        // and the other direction: x ⊞ (y ⊟ x) = y
        let y2 = boxplus(&x, &boxminus(&y, &x));
        assert!(boxminus(&y2, &y).abs().max() < 1e-12);
    }

    #[test]
    fn attitude_error_is_hemisphere_consistent() {
        let q = quat_exp(&Vector3::new(0.4, -1.9, 2.2));
        let qd = yaw_quat(0.5);
        let neg = UnitQuaternion::new_unchecked(-q.into_inner());
        let t1 = attitude_error(&q, &qd);
        let t2 = attitude_error(&neg, &qd);
        assert!((t1 - t2).norm() < 1e-15);
        // Small rotations: θ ≈ rotation vector of q_d⁻¹ q.
        let small = qd * quat_exp(&Vector3::new(1e-3, -2e-3, 5e-4));
        let th = attitude_error(&small, &qd);
        assert!((th - Vector3::new(1e-3, -2e-3, 5e-4)).norm() < 1e-8);
    }

    #[test]
    fn clamp_input_saturates_and_replaces_nan() {
        let p = QuadrotorParams::default();
        let u = p.clamp_input(&Input::new(100.0, f64::NAN, -9.0, 0.5));
        assert_eq!(u, Input::new(25.0, 0.0, -3.0, 0.5));
    }
}
