//! Cascaded position/attitude PD controller: the classical baseline that flies the
//! simulator before any MPC exists, and a comparison row later.
//!
//! Outer loop (position, world frame), from the observed state x̃:
//! ```text
//! a_des = Kp ⊙ (p_d − p) − Kd ⊙ v + g e3,  horizontal part clipped to tan(max_tilt)·a_des,z
//! f     = m a_des · (R e3)                  (thrust along the current body z)
//! ```
//! Inner loop (attitude, body frame): the desired frame has z_b = a_des/|a_des| and the
//! target yaw ψ_d (x_c = [cos ψ_d, sin ψ_d, 0], y_b = z_b × x_c / |·|, x_b = y_b × z_b);
//! with e_R = ½ vee(R_dᵀR − RᵀR_d),
//! ```text
//! τ = J (−K_R ⊙ e_R − K_ω ⊙ ω) + ω × Jω
//! ```
//! The input is then saturated to the box. The controller does not know the obstacle:
//! it flies the straight line to the target, so in the `obstacle` evaluation (obstacle
//! on that line) it collides unless noise pushes it around.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::Controller;
use crate::env::{BatchEnv, Target};
use crate::error::{ConfigError, field_check};
use crate::quadrotor::{Input, QuadrotorParams, State};

/// Gains of the cascaded PD controller (default: position loop ω_n ≈ 2.5 rad/s with
/// ζ ≈ 0.9; attitude loop ω_n = 15 rad/s with ζ = 0.8, well inside the 50 Hz step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PdGains {
    /// Position gain Kp per world axis [1/s²].
    pub kp_pos: [f64; 3],
    /// Velocity gain Kd per world axis [1/s].
    pub kd_pos: [f64; 3],
    /// Attitude gain K_R per body axis [1/s²] (multiplied by J).
    pub kp_att: [f64; 3],
    /// Angular-rate gain K_ω per body axis [1/s] (multiplied by J).
    pub kd_att: [f64; 3],
    /// Largest commanded tilt \[rad\] (clips the horizontal acceleration).
    pub max_tilt_rad: f64,
}

impl Default for PdGains {
    fn default() -> Self {
        Self {
            kp_pos: [6.0, 6.0, 8.0],
            kd_pos: [4.5, 4.5, 5.0],
            kp_att: [225.0, 225.0, 100.0],
            kd_att: [24.0, 24.0, 16.0],
            max_tilt_rad: 0.6,
        }
    }
}

impl PdGains {
    /// Checks signs and the tilt limit; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ok = |a: &[f64; 3]| a.iter().all(|g| *g >= 0.0 && g.is_finite());
        field_check("pd.kp_pos", ok(&self.kp_pos), "gains must be finite and ≥ 0")?;
        field_check("pd.kd_pos", ok(&self.kd_pos), "gains must be finite and ≥ 0")?;
        field_check("pd.kp_att", ok(&self.kp_att), "gains must be finite and ≥ 0")?;
        field_check("pd.kd_att", ok(&self.kd_att), "gains must be finite and ≥ 0")?;
        field_check(
            "pd.max_tilt_rad",
            self.max_tilt_rad > 0.0 && self.max_tilt_rad < std::f64::consts::FRAC_PI_2,
            "must lie in (0, π/2)",
        )
    }
}

/// The PD law for one vehicle: input for observed state `x` and `target`.
pub fn pd_input(params: &QuadrotorParams, gains: &PdGains, x: &State, target: &Target) -> Input {
    let g = params.gravity_m_s2;
    let kp = Vector3::from(gains.kp_pos);
    let kd = Vector3::from(gains.kd_pos);
    let mut a_des = kp.component_mul(&(target.p - x.p)) - kd.component_mul(&x.v) + Vector3::z() * g;
    // Keep some upward acceleration so the desired frame is defined.
    a_des.z = a_des.z.max(0.2 * g);
    let horiz = a_des.xy().norm();
    let max_horiz = gains.max_tilt_rad.tan() * a_des.z;
    if horiz > max_horiz {
        let s = max_horiz / horiz;
        a_des.x *= s;
        a_des.y *= s;
    }
    let r = x.q.to_rotation_matrix().into_inner();
    let f = params.mass_kg * a_des.dot(&(r * Vector3::z()));

    let z_b = a_des.normalize();
    let x_c = Vector3::new(target.yaw_rad.cos(), target.yaw_rad.sin(), 0.0);
    let y_b = z_b.cross(&x_c).normalize();
    let x_b = y_b.cross(&z_b);
    let r_d = Matrix3::from_columns(&[x_b, y_b, z_b]);
    let e_mat = (r_d.transpose() * r - r.transpose() * r_d) * 0.5;
    let e_r = Vector3::new(e_mat[(2, 1)], e_mat[(0, 2)], e_mat[(1, 0)]);
    let j = Vector3::from(params.inertia_kg_m2);
    let ang = -Vector3::from(gains.kp_att).component_mul(&e_r) - Vector3::from(gains.kd_att).component_mul(&x.w);
    let tau = j.component_mul(&ang) + x.w.cross(&j.component_mul(&x.w));
    params.clamp_input(&Input::new(f, tau.x, tau.y, tau.z))
}

/// The cascaded PD controller over a batch (acts on the observed states).
#[derive(Clone, Debug, Default)]
pub struct PdController {
    /// Its gains.
    pub gains: PdGains,
}

impl Controller for PdController {
    fn name(&self) -> &str {
        "pd"
    }

    fn act(&mut self, env: &BatchEnv, out: &mut [Input]) {
        let params = &env.model().params;
        for (i, u) in out.iter_mut().enumerate() {
            *u = pd_input(params, &self.gains, env.controller_state(i), env.target(i));
        }
    }
}
