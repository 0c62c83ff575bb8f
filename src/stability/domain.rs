//! The stated domain X̃ of the certificate (`[stability.domain]`) and the
//! observation's gain over it.
//!
//! X̃ is a set of *observed* states x̃ (the network's input; in Fig. 1's loop the plant
//! state plus the noise): tilt(x̃) ≤ θ̄ < 90° and |ψ(x̃) − ψ_d| ≤ ψ̄ < π, with ψ the yaw and
//! ψ_d the target's. Positions, velocities and rates enter the observation linearly, so
//! they need no box for the gain; the MPC side's constants are still evaluated at sampled
//! states, which is why every verdict says how many it covers.
//!
//! *The observation's gain on X̃.* The observation has four groups of chart blocks
//! ([`crate::env::observe`]): p − p_d and c − p on δp, v on δv, the attitude error and the
//! yaw error on δθ, ω on δω. On δθ (a right perturbation x̃ ⊞ δθ):
//! - the attitude error θ_e = 2 sgn(w_e) vec(q_e), q_e = q_d⁻¹ q, has ∂θ_e/∂δθ =
//!   sgn(w_e)(w_e I + [vec q_e]×), whose singular values are |w_e| and 1: it is 1-Lipschitz
//!   where w_e ≠ 0 (it flips sign at w_e = 0, a rotation by π from q_d);
//! - the yaw ψ (ZYX) has ∂ψ/∂δθ = (0, sin φ, cos φ)/cos ϑ in the body frame (φ roll, ϑ pitch),
//!   of norm 1/|cos ϑ|; since cos(tilt) = cos φ cos ϑ, |cos ϑ| ≥ cos(tilt), so
//!   |∂ψ/∂δθ|₂ ≤ sec(tilt). The wrapped yaw error wrap(ψ − ψ_d) is continuous only where
//!   |ψ − ψ_d| < π.
//!
//! So on X̃ ‖∂[θ_e; ψ_e]/∂δθ‖₂ ≤ √(1 + sec²θ̄) (σ_max([A; b]) ≤ √(‖A‖² + ‖b‖²)), the δp block
//! has two 1-Lipschitz groups (√2) and δv, δω one each:
//! ```text
//! ‖δo‖₂ ≤ √(1 + sec²θ̄) ‖δx̃‖₂   (≥ √2, its value at zero tilt)
//! ```
//! at every x̃ ∈ X̃. With tilt + |ψ_e| < π on X̃ (θ̄ < π/2, ψ̄ < π/2), w_e > 0 (the rotation
//! from q_d is by less than π), the yaw error's shortest arc between two states of X̃
//! stays in X̃, and the bound is a Lipschitz constant along any chart segment within X̃.
//! Without the tilt factor the bound is exceeded as soon as the vehicle tilts: at 89° the
//! yaw error's slope is 57.

use serde::{Deserialize, Serialize};

use crate::env::Target;
use crate::error::{ConfigError, field_check};
use crate::quadrotor::{State, wrap_angle, yaw_of};

/// `[stability.domain]`: the observed states the certificate covers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CertDomain {
    /// θ̄: the largest tilt of x̃ (angle between the body and world z axes) \[rad\], < π/2.
    pub tilt_max_rad: f64,
    /// ψ̄: the largest |yaw error| of x̃ \[rad\], < π/2 (the module doc says why).
    pub yaw_error_max_rad: f64,
    /// r: the target's neighbourhood X̃_near = {x ∈ X̃ : |p − p_d| ≤ r, |v| ≤ v̄} \[m\] in
    /// which `stac certify` checks the flown loop's small gain in one common metric
    /// ([`super::common_metric`]; the flown step is not Schur stable on the approach).
    pub near_radius_m: f64,
    /// v̄: the largest speed of X̃_near [m/s] (a pass through the target at speed is still
    /// the approach).
    pub near_speed_max_m_s: f64,
}

impl Default for CertDomain {
    fn default() -> Self {
        // 60° and 80°: see docs/certificate.md for the share of the flown loop's sampled
        // states they hold.
        // 0.15 m and 0.5 m/s: docs/certificate.md (the flown step of stac-certified-obstacle-cpu
        // is Schur stable at every sampled state that close and that slow).
        Self { tilt_max_rad: std::f64::consts::FRAC_PI_3, yaw_error_max_rad: 80f64.to_radians(), near_radius_m: 0.15, near_speed_max_m_s: 0.5 }
    }
}

/// Why a state lies outside X̃.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outside {
    /// tilt > θ̄.
    Tilt,
    /// |yaw error| > ψ̄.
    Yaw,
}

impl CertDomain {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let half_pi = std::f64::consts::FRAC_PI_2;
        field_check(
            "stability.domain.tilt_max_rad",
            self.tilt_max_rad > 0.0 && self.tilt_max_rad < half_pi,
            "must lie in (0, π/2): the yaw error's slope sec(tilt) is unbounded at 90°",
        )?;
        field_check(
            "stability.domain.yaw_error_max_rad",
            self.yaw_error_max_rad > 0.0 && self.yaw_error_max_rad < half_pi,
            "must lie in (0, π/2): the yaw error wraps at ±π, and the shortest arc between two states must stay inside",
        )?;
        field_check("stability.domain.near_radius_m", self.near_radius_m > 0.0 && self.near_radius_m.is_finite(), "must be > 0 [m]")?;
        field_check("stability.domain.near_speed_max_m_s", self.near_speed_max_m_s > 0.0 && self.near_speed_max_m_s.is_finite(), "must be > 0 [m/s]")
    }

    /// ‖δo‖₂ / ‖δx̃‖₂ of the raw observation at every x̃ ∈ X̃: √(1 + sec²θ̄) (module doc).
    pub fn obs_state_gain_l2(&self) -> f64 {
        (1.0 + 1.0 / self.tilt_max_rad.cos().powi(2)).sqrt()
    }

    /// The ∞-norm input gains of the sound column's L_Γ over X̃: `mask_gains` (the 0/1
    /// mask times the normaliser's 1/σ_j, [`crate::nets::policy::observation_gains`]) with
    /// each entry's own sensitivity: |δθ_e,j| ≤ √3 |δθ|∞ (a row of w_e I + [vec q_e]× has
    /// ℓ2 norm 1, so ℓ1 norm ≤ √3) and |δψ_e| ≤ √2 sec θ̄ |δθ|∞ (‖(0, sin φ, cos φ)‖₁ ≤ √2).
    pub fn sound_entry_gains(&self, mask_gains: &[f32]) -> Vec<f32> {
        let yaw = std::f64::consts::SQRT_2 / self.tilt_max_rad.cos();
        let attitude = 3f64.sqrt();
        mask_gains
            .iter()
            .enumerate()
            .map(|(j, g)| match j {
                6..=8 => (*g as f64 * attitude) as f32,
                12 => (*g as f64 * yaw) as f32,
                _ => *g,
            })
            .collect()
    }

    /// None if `observed` (with `target`) lies in X̃, else the first reason it does not.
    pub fn outside(&self, observed: &State, target: &Target) -> Option<Outside> {
        if tilt(observed) > self.tilt_max_rad {
            Some(Outside::Tilt)
        } else if wrap_angle(yaw_of(&observed.q) - target.yaw_rad).abs() > self.yaw_error_max_rad {
            Some(Outside::Yaw)
        } else {
            None
        }
    }

    /// None if every row of a raw observation history (rows of [`crate::env::OBS_DIM`],
    /// [`crate::env::observe`]'s layout, before normalisation) lies in X̃. The tilt is read
    /// from the attitude error (a yaw rotation does not tilt): with θ_e = 2 vec(q_e),
    /// cos(tilt) = 1 − (θ_e,x² + θ_e,y²)/2; the yaw error is entry 12.
    pub fn outside_history(&self, rows: &[f32]) -> Option<Outside> {
        let cos_max = self.tilt_max_rad.cos();
        rows.chunks(crate::env::OBS_DIM).find_map(|o| {
            let (tx, ty) = (o[6] as f64, o[7] as f64);
            if 1.0 - 0.5 * (tx * tx + ty * ty) < cos_max {
                Some(Outside::Tilt)
            } else if (o[12] as f64).abs() > self.yaw_error_max_rad {
                Some(Outside::Yaw)
            } else {
                None
            }
        })
    }

    /// One line naming X̃.
    pub fn describe(&self) -> String {
        format!(
            "X̃ = {{x̃: tilt ≤ {:.0}°, |yaw error| ≤ {:.0}°}} (observation gain √(1 + sec²θ̄) = {:.4})",
            self.tilt_max_rad.to_degrees(),
            self.yaw_error_max_rad.to_degrees(),
            self.obs_state_gain_l2()
        )
    }
}

/// The angle between the body z axis and the world z axis \[rad\].
pub fn tilt(x: &State) -> f64 {
    let z = x.q * nalgebra::Vector3::z();
    z.z.clamp(-1.0, 1.0).acos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::observe;
    use crate::quadrotor::{Tangent, boxplus, yaw_quat};
    use nalgebra::{DMatrix, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// ∂o/∂δx̃ of the raw observation at `x` by central differences (12 columns).
    fn observation_jacobian(x: &State, target: &Target) -> DMatrix<f64> {
        let h = 1e-3; // f32 observations: rounding ~6e-8 / h, truncation ~h²
        let o = |d: &Tangent| observe(&boxplus(x, d), target, None).map(|v| v as f64);
        let mut j = DMatrix::zeros(crate::env::OBS_DIM, 12);
        for c in 0..12 {
            let mut d = Tangent::zeros();
            d[c] = h;
            let (plus, minus) = (o(&d), o(&-d));
            for r in 0..crate::env::OBS_DIM {
                j[(r, c)] = (plus[r] - minus[r]) / (2.0 * h);
            }
        }
        j
    }

    /// A state of the given tilt and yaw error (ZYX: yaw, then pitch ϑ and roll φ with
    /// cos φ cos ϑ = cos(tilt)); `roll_share` ∈ [0, 1] puts that share of the tilt in the
    /// roll (0: pure pitch, where the yaw error's slope sec ϑ is largest).
    fn tilted_with(rng: &mut ChaCha8Rng, tilt_rad: f64, yaw_err: f64, roll_share: f64) -> (State, Target) {
        let target_yaw = rng.random_range(-3.0..3.0);
        let roll = roll_share * tilt_rad * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let pitch = (tilt_rad.cos() / roll.cos()).clamp(-1.0, 1.0).acos() * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let q = yaw_quat(wrap_angle(target_yaw + yaw_err)) * nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
        let x = State { p: Vector3::new(0.3, -0.2, 0.5), v: Vector3::zeros(), q, w: Vector3::zeros() };
        (x, Target::new(Vector3::new(0.0, 0.0, 0.5), target_yaw))
    }

    /// [`tilted_with`] with a random split between roll and pitch.
    fn tilted(rng: &mut ChaCha8Rng, tilt_rad: f64, yaw_err: f64) -> (State, Target) {
        let share = rng.random_range(0.0..1.0);
        tilted_with(rng, tilt_rad, yaw_err, share)
    }

    #[test]
    fn the_observation_gain_bounds_dense_samples_of_the_domain_and_is_reached_near_its_edge() {
        // Central differences of f32 observations (h = 1e-3) are good to ~1e-4: tolerance 1e-3.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for tilt_deg in [10.0, 45.0, 60.0, 80.0, 88.0] {
            let domain = CertDomain { tilt_max_rad: f64::to_radians(tilt_deg), yaw_error_max_rad: 1.5, ..CertDomain::default() };
            let bound = domain.obs_state_gain_l2();
            let mut worst: f64 = 0.0;
            for _ in 0..300 {
                let t = rng.random_range(0.0..domain.tilt_max_rad);
                let yaw_err = rng.random_range(-1.5..1.5);
                let (x, target) = tilted(&mut rng, t, yaw_err);
                assert!(domain.outside(&x, &target).is_none());
                worst = worst.max(observation_jacobian(&x, &target).singular_values().max());
            }
            // Adversarial: at the edge, all of the tilt in the pitch (the yaw slope's worst).
            for k in 0..64 {
                let (x, target) = tilted_with(&mut rng, domain.tilt_max_rad * (1.0 - 1e-9), (k as f64 / 64.0 - 0.5) * 3.0, 0.0);
                worst = worst.max(observation_jacobian(&x, &target).singular_values().max());
            }
            assert!(worst <= bound * (1.0 + 1e-3), "tilt ≤ {tilt_deg}°: measured gain {worst} above the bound {bound}");
            // Reached within a factor: the bound is not loose by more than √2 at the edge.
            assert!(worst >= bound / std::f64::consts::SQRT_2, "tilt ≤ {tilt_deg}°: measured {worst}, bound {bound}");
        }
    }

    #[test]
    fn without_the_tilt_factor_the_gain_is_exceeded_near_ninety_degrees() {
        // The zero-tilt value √2 is exceeded far inside
        // a large-tilt domain; at 89° the yaw error's slope alone is about 57.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (x, target) = tilted_with(&mut rng, 89f64.to_radians(), 0.2, 0.0);
        let measured = observation_jacobian(&x, &target).singular_values().max();
        assert!(measured > 40.0 * std::f64::consts::SQRT_2, "at 89°: {measured}");
        let domain = CertDomain { tilt_max_rad: 89.5f64.to_radians(), yaw_error_max_rad: 1.0, ..CertDomain::default() };
        assert!(domain.obs_state_gain_l2() >= measured);
    }

    #[test]
    fn the_yaw_wrap_is_outside_the_domain_and_the_observation_jumps_there() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (a, target) = tilted(&mut rng, 0.1, std::f64::consts::PI - 1e-4);
        let b = boxplus(&a, &Tangent::from_fn(|i, _| if i == 8 { 2e-4 } else { 0.0 }));
        let (oa, ob) = (observe(&a, &target, None), observe(&b, &target, None));
        // The yaw error entry jumps by ~2π for a 2e-4 rad rotation.
        assert!((oa[12] - ob[12]).abs() > 6.0, "{} vs {}", oa[12], ob[12]);
        let domain = CertDomain::default();
        assert_eq!(domain.outside(&a, &target), Some(Outside::Yaw));
        assert_eq!(domain.outside(&b, &target), Some(Outside::Yaw));
        let (c, target) = tilted(&mut rng, domain.tilt_max_rad + 0.01, 0.0);
        assert_eq!(domain.outside(&c, &target), Some(Outside::Tilt));
        // The history test reads the same from the observations.
        let (inside, t_in) = tilted(&mut rng, domain.tilt_max_rad - 0.01, domain.yaw_error_max_rad - 0.01);
        let rows: Vec<f32> = [observe(&inside, &t_in, None), observe(&c, &target, None)].concat();
        assert_eq!(domain.outside_history(&rows[..crate::env::OBS_DIM]), None);
        assert_eq!(domain.outside_history(&rows), Some(Outside::Tilt));
        assert_eq!(domain.outside_history(&observe(&a, &target, None)), Some(Outside::Yaw));
    }

    #[test]
    fn a_domain_at_or_beyond_ninety_degrees_or_the_wrap_is_refused() {
        let ok = CertDomain::default();
        assert!(ok.validate().is_ok());
        for bad in [
            CertDomain { tilt_max_rad: std::f64::consts::FRAC_PI_2, ..ok },
            CertDomain { tilt_max_rad: 0.0, ..ok },
            CertDomain { yaw_error_max_rad: 2.0, ..ok },
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains("stability.domain"), "{err}");
        }
    }
}
