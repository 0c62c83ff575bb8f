//! The empirical block check of `stac certify` (see [`super::certify`]'s module doc): the
//! block f(z, p) on random input pairs against the δISS bound of its constants.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use burn::tensor::{Device, Tensor, TensorData};

use super::report::{BlockCheck, TightBlockCheck};
use crate::nets::DissBlock;


/// Runs the empirical block check (see the module doc) with `bounds` = [[A_δ paper, A_δ
/// sound], [B_δ paper, B_δ sound]] in |·|_max and, when given, `tight` = [A_δ, B_δ] in
/// |·|_{2,∞} (the largest row ℓ2 norm), each ratio in its constants' own norm.
pub fn check_block(block: &DissBlock, seq_len: usize, bounds: [[f64; 2]; 2], tight: Option<[f64; 2]>, pairs: usize, seed: u64, device: &Device) -> BlockCheck {
    check_block_scaled(block, seq_len, bounds, tight, pairs, seed, 1.0, device)
}

/// [`check_block`] for inputs with entries in [−r, r] (the token scale r).
#[allow(clippy::too_many_arguments)]
pub fn check_block_scaled(block: &DissBlock, seq_len: usize, bounds: [[f64; 2]; 2], tight: Option<[f64; 2]>, pairs: usize, seed: u64, r_in: f32, device: &Device) -> BlockCheck {
    let d = block.d_model();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xB10C);
    let n = pairs.max(1);
    let per = seq_len * d;
    let (mut z1, mut p1, mut z2, mut p2) = (vec![0f32; n * per], vec![0f32; n * per], vec![0f32; n * per], vec![0f32; n * per]);
    let scales = [1e-3f32, 1e-2, 1e-1, 0.5, 1.0];
    for k in 0..n {
        let flat = k % 2 == 1; // nearly constant rows
        let which = k % 3; // 0: z, 1: p, 2: both
        let r = scales[(k / 6) % scales.len()];
        let range = k * per..(k + 1) * per;
        for row in 0..seq_len {
            let (cz, cp) = (rng.random_range(-0.9f32..0.9), rng.random_range(-0.9f32..0.9));
            for j in 0..d {
                let idx = range.start + row * d + j;
                let draw = |rng: &mut ChaCha8Rng, c: f32| if flat { c + rng.random_range(-0.01f32..0.01) } else { rng.random_range(-1f32..1.0) };
                z1[idx] = draw(&mut rng, cz);
                p1[idx] = draw(&mut rng, cp);
                let sign = |rng: &mut ChaCha8Rng| if rng.random_bool(0.5) { r } else { -r };
                let dz = if which != 1 { sign(&mut rng) * rng.random_range(0.5f32..1.0) } else { 0.0 };
                let dp = if which != 0 { sign(&mut rng) * rng.random_range(0.5f32..1.0) } else { 0.0 };
                z2[idx] = (z1[idx] + dz).clamp(-1.0, 1.0);
                p2[idx] = (p1[idx] + dp).clamp(-1.0, 1.0);
            }
        }
    }
    for v in [&mut z1, &mut p1, &mut z2, &mut p2] {
        v.iter_mut().for_each(|x| *x *= r_in);
    }
    let t = |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [n, seq_len, d]), device);
    let f1: Vec<f32> = block.forward(t(&z1), t(&p1)).into_data().iter::<f32>().collect();
    let f2: Vec<f32> = block.forward(t(&z2), t(&p2)).into_data().iter::<f32>().collect();
    let maxdiff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).fold(0.0, f64::max);
    // |a − b|_{2,∞}: the largest ℓ2 norm of a row (a token) of the difference.
    let rowdiff = |a: &[f32], b: &[f32]| {
        a.chunks(d).zip(b.chunks(d)).map(|(x, y)| x.iter().zip(y).map(|(u, v)| (*u as f64 - *v as f64).powi(2)).sum::<f64>().sqrt()).fold(0.0, f64::max)
    };
    let mut check = BlockCheck { pairs: n, tight: tight.map(|_| TightBlockCheck::default()), ..Default::default() };
    for k in 0..n {
        let r = k * per..(k + 1) * per;
        let (dz, dp) = (maxdiff(&z1[r.clone()], &z2[r.clone()]), maxdiff(&p1[r.clone()], &p2[r.clone()]));
        let df = maxdiff(&f1[r.clone()], &f2[r.clone()]);
        if dz + dp == 0.0 {
            continue;
        }
        if let (Some([a_t, b_t]), Some(t)) = (tight, check.tight.as_mut()) {
            let (dz2, dp2, df2) = (rowdiff(&z1[r.clone()], &z2[r.clone()]), rowdiff(&p1[r.clone()], &p2[r.clone()]), rowdiff(&f1[r.clone()], &f2[r.clone()]));
            t.max_ratio = t.max_ratio.max(df2 / (a_t * dz2 + b_t * dp2));
            if dp == 0.0 {
                t.empirical_a = t.empirical_a.max(df2 / dz2);
            }
            if dz == 0.0 {
                t.empirical_b = t.empirical_b.max(df2 / dp2);
            }
        }
        let [[a_paper, a_sound], [b_paper, b_sound]] = bounds;
        check.max_ratio_sound = check.max_ratio_sound.max(df / (a_sound * dz + b_sound * dp));
        check.max_ratio_paper = check.max_ratio_paper.max(df / (a_paper * dz + b_paper * dp));
        if dp == 0.0 {
            check.empirical_a = check.empirical_a.max(df / dz);
        }
        if dz == 0.0 {
            check.empirical_b = check.empirical_b.max(df / dp);
        }
    }
    check
}
