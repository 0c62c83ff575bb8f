//! Generalised Advantage Estimation (Schulman et al. 2016, eq. 16) over a rollout of T
//! steps of N environments, stored time-major: entry `[t, n]` of a flat slice is at
//! `t * N + n`.
//!
//! For step t of environment n, with V_t = V(s_t) the value of the state the action was
//! taken in, the next-state value and the continuation flag are
//! ```text
//! terminated_t:                  V_next = 0                   c_t = 0
//! truncated_t (not terminated):  V_next = final_values_t      c_t = 0
//! otherwise, t < T−1:            V_next = V_{t+1}             c_t = 1
//! otherwise, t = T−1:            V_next = last_values         c_t = 1
//! ```
//! (`final_values_t` = V(s_final) of the episode that ended at step t: after a truncation
//! or an automatic reset, s_{t+1} is the first state of a new episode, so V_{t+1} must not
//! be used). Then, backwards from t = T−1,
//! ```text
//! δ_t = r_t + γ V_next − V_t        A_t = δ_t + γλ c_t A_{t+1}   (A_T = 0)
//! R_t = A_t + V_t
//! ```
//! so A_t = Σ_{k=t}^{e} (γλ)^{k−t} δ_k, summed to the step e where the episode (or the
//! rollout) ends. R_t is the λ-return, the value target of CleanRL and SB3
//! (`returns = advantages + values`). A step both terminated and truncated counts as
//! terminated. Sums run in f64.

use serde::{Deserialize, Serialize};

use super::{ShapeError, check_len};

/// Discount and trace parameters of GAE.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaeConfig {
    /// Discount factor γ per step.
    pub gamma: f64,
    /// GAE trace parameter λ (0: one-step TD advantage; 1: Monte-Carlo return minus V).
    pub lambda: f64,
}

impl Default for GaeConfig {
    /// γ = 0.99, λ = 0.95 (CleanRL and SB3 defaults).
    fn default() -> Self {
        Self { gamma: 0.99, lambda: 0.95 }
    }
}

/// A rollout of `steps` × `envs` transitions, time-major (`[t, n]` at `t * envs + n`).
#[derive(Clone, Copy, Debug)]
pub struct Rollout<'a> {
    /// T, steps per environment.
    pub steps: usize,
    /// N, environments.
    pub envs: usize,
    /// r_t `[T, N]`.
    pub rewards: &'a [f32],
    /// V(s_t) `[T, N]`, the value of the state each action was taken in.
    pub values: &'a [f32],
    /// The episode ended at step t by a true termination (no bootstrap) `[T, N]`.
    pub terminated: &'a [bool],
    /// The episode ended at step t by truncation (time limit, or any end that should
    /// bootstrap) `[T, N]`.
    pub truncated: &'a [bool],
    /// V(s_final) of the episode that ended at step t `[T, N]`; read only where
    /// `truncated` (and not `terminated`), anything elsewhere.
    pub final_values: &'a [f32],
    /// V(s_T) `[N]`, the value of the state after the last step (read where step T−1
    /// did not end the episode).
    pub last_values: &'a [f32],
}

impl Rollout<'_> {
    /// Checks every slice length against `steps` and `envs`.
    pub fn check(&self) -> Result<(), ShapeError> {
        let (t, n) = (self.steps, self.envs);
        let tn = || format!("[T, N] = [{t}, {n}]");
        check_len("rewards", tn, t * n, self.rewards.len())?;
        check_len("values", tn, t * n, self.values.len())?;
        check_len("terminated", tn, t * n, self.terminated.len())?;
        check_len("truncated", tn, t * n, self.truncated.len())?;
        check_len("final_values", tn, t * n, self.final_values.len())?;
        check_len("last_values", || format!("[N] = [{n}]"), n, self.last_values.len())
    }
}

/// Advantages and value targets, `[T, N]` time-major like the rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct Advantages {
    /// A_t `[T, N]`.
    pub advantages: Vec<f32>,
    /// R_t = A_t + V_t `[T, N]`.
    pub returns: Vec<f32>,
}

/// GAE advantages and λ-returns of `rollout` (see the module doc for the recursion).
pub fn gae(cfg: &GaeConfig, rollout: &Rollout) -> Result<Advantages, ShapeError> {
    rollout.check()?;
    let (steps, envs) = (rollout.steps, rollout.envs);
    let mut advantages = vec![0f32; steps * envs];
    let mut returns = vec![0f32; steps * envs];
    for n in 0..envs {
        let mut next_advantage = 0f64;
        for t in (0..steps).rev() {
            let i = t * envs + n;
            let value = rollout.values[i] as f64;
            let (next_value, continues) = if rollout.terminated[i] {
                (0.0, false)
            } else if rollout.truncated[i] {
                (rollout.final_values[i] as f64, false)
            } else if t + 1 < steps {
                (rollout.values[i + envs] as f64, true)
            } else {
                (rollout.last_values[n] as f64, true)
            };
            let delta = rollout.rewards[i] as f64 + cfg.gamma * next_value - value;
            let trace = if continues { cfg.gamma * cfg.lambda * next_advantage } else { 0.0 };
            let advantage = delta + trace;
            advantages[i] = advantage as f32;
            returns[i] = (advantage + value) as f32;
            next_advantage = advantage;
        }
    }
    Ok(Advantages { advantages, returns })
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// An owned random rollout with terminations and truncations in the middle and at
    /// the last step.
    struct Data {
        steps: usize,
        envs: usize,
        rewards: Vec<f32>,
        values: Vec<f32>,
        terminated: Vec<bool>,
        truncated: Vec<bool>,
        final_values: Vec<f32>,
        last_values: Vec<f32>,
    }

    impl Data {
        fn random(seed: u64, steps: usize, envs: usize) -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let tn = steps * envs;
            let mut uniform = |lo: f32, hi: f32| (0..tn).map(|_| rng.random_range(lo..hi)).collect::<Vec<f32>>();
            let rewards = uniform(-1.0, 1.0);
            let values = uniform(-5.0, 5.0);
            let final_values = uniform(-5.0, 5.0);
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
            let mut terminated: Vec<bool> = (0..tn).map(|_| rng.random_bool(0.12)).collect();
            let mut truncated: Vec<bool> = (0..tn).map(|_| rng.random_bool(0.12)).collect();
            let last_values = (0..envs).map(|_| rng.random_range(-5.0..5.0)).collect();
            // Pin the interesting cases at the last step and in the middle.
            let last = (steps - 1) * envs;
            let mid = (steps / 2) * envs;
            terminated[last] = true; // env 0 terminates at the last step,
            truncated[last] = false;
            terminated[last + 1] = false; // env 1 is truncated there,
            truncated[last + 1] = true;
            terminated[last + 2] = false; // env 2 runs on past the rollout,
            truncated[last + 2] = false;
            terminated[mid + 3] = true; // env 3 is both terminated and truncated mid-way,
            truncated[mid + 3] = true;
            terminated[mid + 1] = false; // env 1 is truncated mid-way too.
            truncated[mid + 1] = true;
            Self { steps, envs, rewards, values, terminated, truncated, final_values, last_values }
        }

        fn rollout(&self) -> Rollout<'_> {
            Rollout {
                steps: self.steps,
                envs: self.envs,
                rewards: &self.rewards,
                values: &self.values,
                terminated: &self.terminated,
                truncated: &self.truncated,
                final_values: &self.final_values,
                last_values: &self.last_values,
            }
        }

        /// Per environment, the episodes as inclusive step ranges [start, end] and the
        /// value that bootstraps after `end` (0 for a termination).
        fn episodes(&self, n: usize) -> Vec<(usize, usize, f64)> {
            let mut out = Vec::new();
            let mut start = 0;
            for t in 0..self.steps {
                let i = t * self.envs + n;
                if self.terminated[i] {
                    out.push((start, t, 0.0));
                    start = t + 1;
                } else if self.truncated[i] {
                    out.push((start, t, self.final_values[i] as f64));
                    start = t + 1;
                }
            }
            if start < self.steps {
                out.push((start, self.steps - 1, self.last_values[n] as f64));
            }
            out
        }

        fn at(&self, v: &[f32], t: usize, n: usize) -> f64 {
            v[t * self.envs + n] as f64
        }
    }

    /// Reference: per episode, the TD residuals of its steps (bootstrapping the last from
    /// the episode's end value), then A_t as an explicit forward sum Σ_k (γλ)^{k−t} δ_k.
    fn reference_gae(cfg: &GaeConfig, d: &Data) -> (Vec<f64>, Vec<f64>) {
        let mut adv = vec![0.0; d.steps * d.envs];
        let mut ret = vec![0.0; d.steps * d.envs];
        for n in 0..d.envs {
            for (start, end, bootstrap) in d.episodes(n) {
                let delta: Vec<f64> = (start..=end)
                    .map(|t| {
                        let next = if t == end { bootstrap } else { d.at(&d.values, t + 1, n) };
                        d.at(&d.rewards, t, n) + cfg.gamma * next - d.at(&d.values, t, n)
                    })
                    .collect();
                for t in start..=end {
                    let a: f64 =
                        (t..=end).map(|k| (cfg.gamma * cfg.lambda).powi((k - t) as i32) * delta[k - start]).sum();
                    adv[t * d.envs + n] = a;
                    ret[t * d.envs + n] = a + d.at(&d.values, t, n);
                }
            }
        }
        (adv, ret)
    }

    fn assert_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((*g as f64 - w).abs() <= tol * (1.0 + w.abs()), "{what}[{i}]: {g} vs {w}");
        }
    }

    #[test]
    fn gae_matches_per_episode_sums_of_td_residuals() {
        let d = Data::random(7, 40, 5);
        // The pinned cases are present: a termination and a truncation at the last step,
        // and episodes that end mid-rollout.
        assert!(d.terminated[39 * 5] && d.truncated[39 * 5 + 1]);
        assert!((0..5).all(|n| d.episodes(n).len() >= 2));
        for cfg in [GaeConfig::default(), GaeConfig { gamma: 0.9, lambda: 0.7 }] {
            let out = gae(&cfg, &d.rollout()).unwrap();
            let (adv, ret) = reference_gae(&cfg, &d);
            assert_close(&out.advantages, &adv, 1e-5, "advantage");
            assert_close(&out.returns, &ret, 1e-5, "return");
        }
    }

    /// λ = 1: R_t is the discounted Monte-Carlo return to the episode's end plus the
    /// discounted bootstrap; λ = 0: R_t is the one-step TD target.
    #[test]
    fn gae_limits_are_monte_carlo_and_td0() {
        let d = Data::random(11, 25, 4);
        let gamma = 0.97;
        let mc = gae(&GaeConfig { gamma, lambda: 1.0 }, &d.rollout()).unwrap();
        let td = gae(&GaeConfig { gamma, lambda: 0.0 }, &d.rollout()).unwrap();
        for n in 0..d.envs {
            for (start, end, bootstrap) in d.episodes(n) {
                for t in start..=end {
                    let discounted: f64 =
                        (t..=end).map(|k| gamma.powi((k - t) as i32) * d.at(&d.rewards, k, n)).sum();
                    let want_mc = discounted + gamma.powi((end + 1 - t) as i32) * bootstrap;
                    let next = if t == end { bootstrap } else { d.at(&d.values, t + 1, n) };
                    let want_td = d.at(&d.rewards, t, n) + gamma * next;
                    let i = t * d.envs + n;
                    assert!((mc.returns[i] as f64 - want_mc).abs() < 1e-4, "MC [{t}, {n}]");
                    assert!((td.returns[i] as f64 - want_td).abs() < 1e-5, "TD(0) [{t}, {n}]");
                }
            }
        }
    }

    /// A hand example: one environment, three steps, a truncation at step 1.
    #[test]
    fn gae_hand_example_with_truncation() {
        let cfg = GaeConfig { gamma: 0.5, lambda: 0.5 };
        let r = Rollout {
            steps: 3,
            envs: 1,
            rewards: &[1.0, 2.0, 3.0],
            values: &[0.0, 1.0, 2.0],
            terminated: &[false, false, false],
            truncated: &[false, true, false],
            final_values: &[99.0, 4.0, 99.0],
            last_values: &[8.0],
        };
        // δ_2 = 3 + 0.5·8 − 2 = 5; δ_1 = 2 + 0.5·4 − 1 = 3 (bootstrap from V(s_final),
        // trace cut); δ_0 = 1 + 0.5·1 − 0 = 1.5, A_0 = 1.5 + 0.25·3 = 2.25.
        let out = gae(&cfg, &r).unwrap();
        assert_eq!(out.advantages, vec![2.25, 3.0, 5.0]);
        assert_eq!(out.returns, vec![2.25, 4.0, 7.0]);
    }

    #[test]
    fn gae_rejects_wrong_lengths() {
        let d = Data::random(3, 4, 4);
        let mut r = d.rollout();
        r.last_values = &d.last_values[..3];
        assert!(matches!(gae(&GaeConfig::default(), &r), Err(ShapeError::Length { what: "last_values", .. })));
        let mut r = d.rollout();
        r.truncated = &d.truncated[1..];
        assert!(matches!(gae(&GaeConfig::default(), &r), Err(ShapeError::Length { what: "truncated", .. })));
    }
}
