use nalgebra::Vector3;

use super::*;
use crate::quadrotor::{QuadrotorParams, boxminus};

fn model() -> Quadrotor {
    Quadrotor::new(QuadrotorParams::default()).unwrap()
}

fn quiet(kind: ScenarioKind) -> ScenarioConfig {
    let mut cfg = ScenarioConfig::for_kind(kind);
    cfg.set_noise(0.0);
    cfg.set_disturbance(0.0);
    cfg
}

#[test]
fn noise_and_disturbance_stay_in_bounds_and_follow_the_seed() {
    let mut cfg = ScenarioConfig::default();
    // Distinct bounds per component so a swapped component would be caught.
    for i in 0..12 {
        cfg.noise[i] = 0.05 + 0.03 * i as f64;
        cfg.disturbance[i] = 0.1 + 0.07 * i as f64;
    }
    let n = 64;
    let m = model();
    let dt = m.params.dt_s;
    let mut rng = EnvRng::new(11, n);
    let mut env = BatchEnv::new(m.clone(), cfg.clone(), ResetMode::Train, n, false, &mut rng).unwrap();
    let u = vec![m.params.hover_input(); n];
    let mut out = vec![StepOutcome::default(); n];
    let mut max_noise = [0.0f64; 12];
    let mut max_dist = [0.0f64; 12];
    for _ in 0..20 {
        let before: Vec<State> = (0..n).map(|i| *env.state(i)).collect();
        env.step(&u, &mut rng, &mut out).unwrap();
        for i in 0..n {
            if out[i].terminated.is_some() {
                continue;
            }
            let nominal = m.step(&before[i], &u[i]);
            let d = boxminus(env.state(i), &nominal) / dt;
            let noise = boxminus(env.observed(i), env.state(i));
            for k in 0..12 {
                assert!(d[k].abs() <= cfg.disturbance[k] + 1e-9, "disturbance {k}: {} > {}", d[k], cfg.disturbance[k]);
                assert!(noise[k].abs() <= cfg.noise[k] + 1e-12, "noise {k}: {} > {}", noise[k], cfg.noise[k]);
                max_noise[k] = max_noise[k].max(noise[k].abs() / cfg.noise[k]);
                max_dist[k] = max_dist[k].max(d[k].abs() / cfg.disturbance[k]);
            }
        }
    }
    // The draws really span their ranges (a zero-noise bug would fail here).
    assert!(max_noise.iter().all(|r| *r > 0.9), "noise does not fill its bounds: {max_noise:?}");
    assert!(max_dist.iter().all(|r| *r > 0.9), "disturbance does not fill its bounds: {max_dist:?}");

    let run = |seed: u64| {
        let mut rng = EnvRng::new(seed, n);
        let mut env = BatchEnv::new(m.clone(), cfg.clone(), ResetMode::Train, n, true, &mut rng).unwrap();
        let mut out = vec![StepOutcome::default(); n];
        for _ in 0..30 {
            env.step(&u, &mut rng, &mut out).unwrap();
        }
        let mut h = vec![0f32; n * cfg.history_len * OBS_DIM];
        env.write_history(&mut h).unwrap();
        h
    };
    assert_eq!(run(3), run(3), "same seed, different observations");
    assert_ne!(run(3), run(4), "different seeds, same observations");
}

#[test]
fn collision_terminates_and_timeout_truncates() {
    let m = model();
    // Collision: eval obstacle at (0, 0, 0.5), r = 0.2; fly into it.
    let cfg = quiet(ScenarioKind::Obstacle);
    let mut rng = EnvRng::new(0, 1);
    let mut env = BatchEnv::new(m.clone(), cfg, ResetMode::Eval, 1, false, &mut rng).unwrap();
    let mut x = State::at_rest(Vector3::new(0.0, -0.25, 0.5), 0.0);
    x.v = Vector3::new(0.0, 4.0, 0.0);
    env.set_state(0, x);
    let mut out = [StepOutcome::default()];
    env.step(&[m.params.hover_input()], &mut rng, &mut out).unwrap();
    assert_eq!(out[0].terminated, Some(Termination::Collision));
    assert!(!out[0].truncated);
    assert!(env.is_done(0));
    // A finished environment is frozen without auto-reset.
    env.step(&[m.params.hover_input()], &mut rng, &mut out).unwrap();
    assert_eq!(out[0], StepOutcome::default());

    // Time-out: hover at the target for the whole episode.
    let cfg = quiet(ScenarioKind::Reach);
    let steps = cfg.episode_steps;
    let mut env = BatchEnv::new(m.clone(), cfg.clone(), ResetMode::Eval, 1, false, &mut rng).unwrap();
    env.set_state(0, State::at_rest(Vector3::from(cfg.eval_target_m), cfg.eval_yaw_rad));
    for k in 1..=steps {
        env.step(&[m.params.hover_input()], &mut rng, &mut out).unwrap();
        assert_eq!(out[0].terminated, None);
        assert_eq!(out[0].truncated, k == steps, "step {k}");
        // At the target, at rest, hovering: the table's maximum.
        assert!((out[0].reward - 11.2).abs() < 1e-9, "reward {}", out[0].reward);
    }
    assert!(env.is_done(0));
}

#[test]
fn leaving_the_box_tilting_and_nan_terminate() {
    let m = model();
    let cfg = quiet(ScenarioKind::Reach);
    let mut rng = EnvRng::new(0, 3);
    let mut env = BatchEnv::new(m.clone(), cfg, ResetMode::Train, 3, false, &mut rng).unwrap();
    env.set_state(0, State::at_rest(Vector3::new(3.05, 0.0, 0.5), 0.0));
    let mut tilted = State::at_rest(Vector3::new(0.0, 0.0, 0.5), 0.0);
    tilted.q = crate::quadrotor::quat_exp(&Vector3::new(1.7, 0.0, 0.0));
    env.set_state(1, tilted);
    let mut broken = State::at_rest(Vector3::new(0.0, 0.0, 0.5), 0.0);
    broken.v.x = f64::NAN;
    env.set_state(2, broken);
    let mut out = vec![StepOutcome::default(); 3];
    let u = vec![m.params.hover_input(); 3];
    env.step(&u, &mut rng, &mut out).unwrap();
    assert_eq!(out[0].terminated, Some(Termination::LeftSafetyBox));
    assert_eq!(out[1].terminated, Some(Termination::Tilt));
    assert_eq!(out[2].terminated, Some(Termination::NonFinite));
    assert_eq!(out[2].reward, 0.0);
    let mut h = vec![0f32; 3 * env.history_len() * OBS_DIM];
    env.write_history(&mut h).unwrap();
    assert!(h.iter().all(|v| v.is_finite()), "a NaN state leaked into the observations");
}

#[test]
fn observation_layout_and_history_order() {
    let m = model();
    let cfg = quiet(ScenarioKind::Obstacle);
    let l = cfg.history_len;
    let mut rng = EnvRng::new(0, 1);
    let mut env = BatchEnv::new(m.clone(), cfg.clone(), ResetMode::Eval, 1, false, &mut rng).unwrap();
    // At reset the history is L copies of the first observation at the eval start.
    let mut h = vec![0f32; l * OBS_DIM];
    env.write_history(&mut h).unwrap();
    let start = Vector3::from(cfg.eval_start_m.expect("obstacle eval has a fixed start"));
    let first = &h[..OBS_DIM];
    let expect_dp = start - Vector3::from(cfg.eval_target_m);
    assert!((first[0] as f64 - expect_dp.x).abs() < 1e-6 && (first[1] as f64 - expect_dp.y).abs() < 1e-6);
    // yaw error: level start (yaw 0) against the eval yaw.
    assert!((first[12] as f64 + cfg.eval_yaw_rad).abs() < 1e-6);
    let rel = Vector3::from(cfg.obstacle.eval_centre_m) - start;
    assert!((first[14] as f64 - rel.y).abs() < 1e-6 && (first[16] as f64 - cfg.obstacle.radius_m).abs() < 1e-6);
    for k in 1..l {
        assert_eq!(&h[k * OBS_DIM..(k + 1) * OBS_DIM], first);
    }
    // After one step with extra thrust the newest observation is last and differs.
    let u = m.params.hover_input() + Input::new(3.0, 0.0, 0.0, 0.0);
    let mut out = [StepOutcome::default()];
    env.step(&[u], &mut rng, &mut out).unwrap();
    env.write_history(&mut h).unwrap();
    assert_eq!(&h[..OBS_DIM], &h[(l - 2) * OBS_DIM..(l - 1) * OBS_DIM]);
    let newest = &h[(l - 1) * OBS_DIM..];
    let vz = env.state(0).v.z;
    assert!(vz > 0.0 && (newest[5] as f64 - vz).abs() < 1e-6, "newest v_z {} vs {vz}", newest[5]);
}

#[test]
fn auto_reset_keeps_the_final_history() {
    let m = model();
    let mut cfg = quiet(ScenarioKind::Reach);
    cfg.episode_steps = 5;
    let l = cfg.history_len;
    let mut rng = EnvRng::new(5, 2);
    let mut env = BatchEnv::new(m.clone(), cfg, ResetMode::Train, 2, true, &mut rng).unwrap();
    let u = vec![m.params.hover_input() + Input::new(1.0, 0.0, 0.0, 0.0); 2];
    let mut out = vec![StepOutcome::default(); 2];
    let mut before = vec![0f32; 2 * l * OBS_DIM];
    for k in 1..=5 {
        env.write_history(&mut before).unwrap();
        env.step(&u, &mut rng, &mut out).unwrap();
        assert_eq!(out[0].truncated, k == 5);
    }
    assert_eq!(env.episode_step(0), 0, "not reset");
    assert!(!env.is_done(0));
    let mut fin = vec![0f32; l * OBS_DIM];
    env.write_final_history(0, &mut fin);
    // The final history is the pre-step history shifted by one, plus the last observation.
    assert_eq!(&fin[..(l - 1) * OBS_DIM], &before[OBS_DIM..l * OBS_DIM]);
    let mut now = vec![0f32; 2 * l * OBS_DIM];
    env.write_history(&mut now).unwrap();
    assert_ne!(&fin[..], &now[..l * OBS_DIM]);
}

#[test]
fn shapes_are_checked() {
    let m = model();
    let mut rng = EnvRng::new(0, 2);
    let mut env = BatchEnv::new(m.clone(), ScenarioConfig::default(), ResetMode::Train, 2, false, &mut rng).unwrap();
    let mut out = vec![StepOutcome::default(); 2];
    let err = env.step(&[m.params.hover_input()], &mut rng, &mut out).unwrap_err();
    assert!(err.to_string().contains("expected 2"), "{err}");
    assert!(BatchEnv::new(m, ScenarioConfig::default(), ResetMode::Train, 3, false, &mut rng).is_err());
}

#[test]
fn mpc_state_gives_the_controllers_the_plant_state_or_the_observed_one() {
    use crate::control::{Controller, FixedMpcController, PdController, PdGains};
    use crate::nets::policy::mpc_start_rows;
    let m = model();
    let n = 12;
    for mode in [MpcState::True, MpcState::Observed] {
        let mut cfg = ScenarioConfig::for_kind(ScenarioKind::Obstacle);
        cfg.mpc_state = mode;
        let mut rng = EnvRng::new(5, n);
        let mut env = BatchEnv::new(m.clone(), cfg, ResetMode::Train, n, true, &mut rng).unwrap();
        let mut out = vec![StepOutcome::default(); n];
        for _ in 0..3 {
            env.step(&vec![m.params.hover_input(); n], &mut rng, &mut out).unwrap();
        }
        let rows = mpc_start_rows(&env);
        let mut differs = 0;
        for i in 0..n {
            let want = match mode {
                MpcState::True => env.state(i),
                MpcState::Observed => env.observed(i),
            };
            let got: Vec<f32> = rows[i * 13..(i + 1) * 13].to_vec();
            assert_eq!(got, want.to_array().map(|v| v as f32).to_vec(), "{mode:?}, env {i}");
            differs += ((env.state(i).p - env.observed(i).p).norm() > 1e-3) as usize;
        }
        assert!(differs > n / 2, "the noise is on: x̃ ≠ x");
    }
    // In the true loop the baselines never see the observation noise: their flights are
    // the same with and without it (same starts and disturbances from the same seed).
    let fly = |noise: f64, mode: MpcState, ctrl: &mut dyn Controller| {
        let mut cfg = ScenarioConfig::for_kind(ScenarioKind::Reach);
        cfg.episode_steps = 30;
        cfg.set_noise(noise);
        cfg.mpc_state = mode;
        crate::eval::run_episodes(&m, &cfg, ctrl, 4, 9).unwrap().into_iter().map(|t| t.states).collect::<Vec<_>>()
    };
    let mut pd = PdController { gains: PdGains::default() };
    assert_eq!(fly(0.4, MpcState::True, &mut pd), fly(0.0, MpcState::True, &mut pd));
    assert_ne!(fly(0.4, MpcState::Observed, &mut pd), fly(0.0, MpcState::Observed, &mut pd));
    let mut mpc = FixedMpcController::new(crate::mpc::MpcConfig::default(), &crate::quadrotor::QuadrotorParams::default());
    assert_eq!(fly(0.4, MpcState::True, &mut mpc), fly(0.0, MpcState::True, &mut mpc));
}

#[test]
fn a_fraction_of_training_resets_poses_the_evaluation_geometry() {
    let m = model();
    let n = 400;
    let is_eval = |env: &BatchEnv, cfg: &ScenarioConfig, i: usize| {
        let eval_start = Vector3::from(cfg.eval_start_m.unwrap());
        let at_start = (env.state(i).p - eval_start).norm() < 1e-12;
        let at_target = (env.target(i).p - Vector3::from(cfg.eval_target_m)).norm() < 1e-12 && env.target(i).yaw_rad == cfg.eval_yaw_rad;
        let sphere = env.obstacle(i).map(|s| (s.centre - Vector3::from(cfg.obstacle.eval_centre_m)).norm() < 1e-12);
        // All of the evaluation geometry or none of it.
        assert_eq!(at_start, at_target, "env {i}: start and target disagree on the reset's kind");
        assert_eq!(Some(at_start), sphere, "env {i}: the obstacle disagrees with the start");
        at_start
    };
    let count = |fraction: f64, seed: u64| {
        let mut cfg = quiet(ScenarioKind::Obstacle);
        cfg.train_eval_fraction = fraction;
        let env = BatchEnv::new(m.clone(), cfg.clone(), ResetMode::Train, n, false, &mut EnvRng::new(seed, n)).unwrap();
        (0..n).filter(|i| is_eval(&env, &cfg, *i)).count()
    };
    assert_eq!(count(0.0, 3), 0);
    assert_eq!(count(1.0, 3), n);
    // Binomial(400, 0.25): mean 100, sd 8.7; outside [60, 140] has probability < 1e-5.
    let quarter = count(0.25, 3);
    assert!((60..=140).contains(&quarter), "{quarter} of {n} resets posed the evaluation geometry at fraction 0.25");
    assert_eq!(quarter, count(0.25, 3), "the mix does not follow the seed");
    // Outside [0, 1] the preset is refused, naming the field.
    let mut cfg = ScenarioConfig::for_kind(ScenarioKind::Obstacle);
    cfg.train_eval_fraction = 1.5;
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("train_eval_fraction"), "{err}");
}
