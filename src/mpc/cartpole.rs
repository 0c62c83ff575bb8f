//! The cart-pole (4 states, 1 input; the classic of mpc.pytorch and Gym), a second plant
//! with other dimensions than the quadrotor's: a vector-space state, so its chart is +
//! and −, analytic first-order Jacobians, and the second-order terms left to the
//! [`Plant`] trait's central-difference defaults.
//!
//! State x = [s, ṡ, θ, θ̇] (cart position [m] and velocity, pole angle from upright [rad]
//! and rate), input u = [f] (force on the cart [N]). With M = m_c + m_p, l the pole's
//! half length and
//! ```text
//! τ = (f + m_p l θ̇² sin θ)/M,   θ̈ = (g sin θ − cos θ τ) / (l (4/3 − m_p cos² θ / M)),
//! s̈ = τ − m_p l θ̈ cos θ / M
//! ```
//! (Barto, Sutton & Anderson 1983), stepped by explicit Euler, x⁺ = x + Δt [ṡ, s̈, θ̇, θ̈].

use nalgebra::{Matrix4, Vector1, Vector4};

use super::plant::{Matrix, Plant, Vector};

/// The cart-pole's parameters and its step.
#[derive(Clone, Debug, PartialEq)]
pub struct CartPole {
    /// Cart mass m_c \[kg\].
    pub cart_mass_kg: f64,
    /// Pole mass m_p \[kg\].
    pub pole_mass_kg: f64,
    /// Half the pole's length l \[m\].
    pub half_length_m: f64,
    /// Gravity g [m/s²].
    pub gravity_m_s2: f64,
    /// Step Δt \[s\].
    pub dt_s: f64,
    /// The force bound: u ∈ [−f_max, f_max] \[N\].
    pub max_force_n: f64,
}

impl Default for CartPole {
    /// Gym's CartPole-v1 parameters, with a force bound of 20 N.
    fn default() -> Self {
        Self { cart_mass_kg: 1.0, pole_mass_kg: 0.1, half_length_m: 0.5, gravity_m_s2: 9.8, dt_s: 0.02, max_force_n: 20.0 }
    }
}

impl CartPole {
    /// (s̈, θ̈) and their partial derivatives in (θ, θ̇, f): (value, ∂/∂θ, ∂/∂θ̇, ∂/∂f).
    fn accelerations(&self, x: &Vector4<f64>, f: f64) -> ([f64; 4], [f64; 4]) {
        let (mc, mp, l, g) = (self.cart_mass_kg, self.pole_mass_kg, self.half_length_m, self.gravity_m_s2);
        let m = mc + mp;
        let (th, w) = (x[2], x[3]);
        let (s, c) = th.sin_cos();
        let tau = (f + mp * l * w * w * s) / m;
        let tau_d = [mp * l * w * w * c / m, 2.0 * mp * l * w * s / m, 1.0 / m];
        let den = l * (4.0 / 3.0 - mp * c * c / m);
        let den_th = l * 2.0 * mp * c * s / m;
        let num = g * s - c * tau;
        let num_d = [g * c + s * tau - c * tau_d[0], -c * tau_d[1], -c * tau_d[2]];
        let th_dd = num / den;
        let th_dd_d = [(num_d[0] * den - num * den_th) / (den * den), num_d[1] / den, num_d[2] / den];
        let k = mp * l / m;
        let s_dd = tau - k * th_dd * c;
        let s_dd_d = [tau_d[0] - k * (th_dd_d[0] * c - th_dd * s), tau_d[1] - k * th_dd_d[1] * c, tau_d[2] - k * th_dd_d[2] * c];
        ([s_dd, s_dd_d[0], s_dd_d[1], s_dd_d[2]], [th_dd, th_dd_d[0], th_dd_d[1], th_dd_d[2]])
    }
}

impl Plant<4, 1> for CartPole {
    type State = Vector4<f64>;
    /// The target state (upright at a cart position: [s_d, 0, 0, 0]).
    type Reference = Vector4<f64>;

    const STATE_LEN: usize = 4;

    fn state_from_flat(&self, flat: &[f64]) -> Option<Vector4<f64>> {
        (flat.len() == 4).then(|| Vector4::from_column_slice(flat))
    }

    fn is_finite(&self, x: &Vector4<f64>) -> bool {
        x.iter().all(|v| v.is_finite())
    }

    fn step(&self, x: &Vector4<f64>, u: &Vector1<f64>) -> Vector4<f64> {
        let (s_dd, th_dd) = self.accelerations(x, u[0]);
        x + Vector4::new(x[1], s_dd[0], x[3], th_dd[0]) * self.dt_s
    }

    fn jacobians(&self, x: &Vector4<f64>, u: &Vector1<f64>) -> (Matrix<4, 4>, Matrix<4, 1>) {
        let (s_dd, th_dd) = self.accelerations(x, u[0]);
        let dt = self.dt_s;
        #[rustfmt::skip]
        let a = Matrix4::new(
            1.0, dt, 0.0, 0.0,
            0.0, 1.0, dt * s_dd[1], dt * s_dd[2],
            0.0, 0.0, 1.0, dt,
            0.0, 0.0, dt * th_dd[1], 1.0 + dt * th_dd[2],
        );
        (a, Vector4::new(0.0, dt * s_dd[3], 0.0, dt * th_dd[3]))
    }

    fn boxplus(&self, x: &Vector4<f64>, d: &Vector<4>) -> Vector4<f64> {
        x + d
    }

    fn boxminus(&self, y: &Vector4<f64>, x: &Vector4<f64>) -> Vector<4> {
        y - x
    }

    fn nominal_input(&self) -> Vector<1> {
        Vector1::zeros()
    }

    fn input_bounds(&self) -> (Vector<1>, Vector<1>) {
        (Vector1::new(-self.max_force_n), Vector1::new(self.max_force_n))
    }

    fn error(&self, x: &Vector4<f64>, r: &Vector4<f64>) -> Vector<4> {
        x - r
    }

    /// e = x − r is the identity in the chart.
    fn error_jacobian(&self, _x: &Vector4<f64>, _r: &Vector4<f64>) -> Matrix<4, 4> {
        Matrix4::identity()
    }

    fn d_error_jacobian(&self, _x: &Vector4<f64>, _r: &Vector4<f64>, _d: &Vector<4>) -> Matrix<4, 4> {
        Matrix4::zeros()
    }

    fn boxminus_jacobians(&self, _y: &Vector4<f64>, _x: &Vector4<f64>) -> (Matrix<4, 4>, Matrix<4, 4>) {
        (Matrix4::identity(), -Matrix4::identity())
    }
}

#[cfg(test)]
mod tests;
