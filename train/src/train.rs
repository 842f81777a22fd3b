//! Training: patches around the recorded starts, the dihedral augmentations, noise and
//! dropout, Adam, and a held-out split to report on.
//!
//! Deterministic for a seed whatever the thread count: per-sample gradients are computed in
//! parallel and summed in sample order.

use grasp_learned::input::CHANNELS;
use grasp_learned::net::Fcn;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::dataset::{Dataset, SceneRecord, StartRecord};
use crate::fcn::{Gradients, gradients, predict};

/// Training settings.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// Passes over the training samples.
    pub epochs: usize,
    /// Samples per step.
    pub batch: usize,
    /// Adam's step size.
    pub learning_rate: f32,
    /// Seed of initialisation, shuffling and augmentation.
    pub seed: u64,
    /// Channels of the hidden layers of a network trained from scratch (a fine-tuned one
    /// keeps its own).
    pub hidden: usize,
    /// Every this-many-th scene is held out for validation (0 = none).
    pub validate_every: usize,
    /// Gaussian noise added to normalised heights.
    pub height_noise: f32,
    /// Probability that a seen pixel is dropped (as a sensor drops it).
    pub dropout: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 30,
            batch: 64,
            learning_rate: 2e-3,
            seed: 1,
            hidden: Fcn::HIDDEN,
            validate_every: 8,
            height_noise: 0.02,
            dropout: 0.05,
        }
    }
}

/// One epoch's figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochReport {
    /// The epoch (1-based).
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f32,
    /// Mean validation loss (`NaN` without a validation split).
    pub validation_loss: f32,
    /// Validation ranking quality: the probability that a positive start scores above a
    /// negative one (ROC AUC; `NaN` without both).
    pub validation_auc: f32,
}

/// A sample: a scene and one of its starts.
#[derive(Debug, Clone, Copy)]
struct Sample {
    scene: usize,
    start: usize,
}

/// The 8 symmetries of the square, as integer 2 × 2 matrices `[a, b, c, d]`:
/// `(x, y) → (a·x + b·y, c·x + d·y)`.
const DIHEDRAL: [[i32; 4]; 8] = [
    [1, 0, 0, 1],
    [0, -1, 1, 0],
    [-1, 0, 0, -1],
    [0, 1, -1, 0],
    [-1, 0, 0, 1],
    [1, 0, 0, -1],
    [0, 1, 1, 0],
    [0, -1, -1, 0],
];

/// The patch around a start, `[pixel][channel]`, one receptive field wide, turned by the
/// symmetry `t` (normals turned with it), with noise and dropout from `rng` (none when `rng`
/// is `None`).
fn patch(
    scene: &SceneRecord,
    start: &StartRecord,
    size: usize,
    t: usize,
    config: &TrainConfig,
    rng: Option<&mut ChaCha8Rng>,
) -> Vec<f32> {
    let (w, h) = (i64::from(scene.width_px), i64::from(scene.height_px));
    let n = (w * h) as usize;
    let half = (size / 2) as i64;
    let [a, b, c, d] = DIHEDRAL[t].map(i64::from);
    let mut out = vec![0.0f32; size * size * CHANNELS];
    let mut rng = rng;
    for py in 0..size as i64 {
        for px in 0..size as i64 {
            let (x, y) = (px - half, py - half);
            // The output pixel (x, y) shows the source pixel M⁻¹(x, y) = Mᵀ(x, y).
            let (sx, sy) = (a * x + c * y, b * x + d * y);
            let (u, v) = (i64::from(start.u) + sx, i64::from(start.v) + sy);
            if u < 0 || v < 0 || u >= w || v >= h {
                continue;
            }
            let i = (v * w + u) as usize;
            if scene.channels[n + i] == 0.0 {
                continue;
            }
            let (mut height, mut dropped) = (scene.channels[i], false);
            if let Some(r) = rng.as_deref_mut() {
                dropped = r.random_bool(config.dropout);
                height += config.height_noise * gaussian(r);
            }
            if dropped {
                continue;
            }
            let (nu, nv) = (scene.channels[2 * n + i], scene.channels[3 * n + i]);
            let o = ((py * size as i64 + px) as usize) * CHANNELS;
            out[o] = height;
            out[o + 1] = 1.0;
            out[o + 2] = a as f32 * nu + b as f32 * nv;
            out[o + 3] = c as f32 * nu + d as f32 * nv;
        }
    }
    out
}

/// The start's targets under symmetry `t`: label, cos 2φ, sin 2φ, width.
fn targets(start: &StartRecord, t: usize) -> [f32; 4] {
    let [a, b, c, d] = DIHEDRAL[t].map(|v| v as f32);
    let (cx, cy) = (start.jaw_angle_rad.cos(), start.jaw_angle_rad.sin());
    let phi = (c * cx + d * cy).atan2(a * cx + b * cy);
    [
        f32::from(u8::from(start.positive())),
        (2.0 * phi).cos(),
        (2.0 * phi).sin(),
        start.width_fraction,
    ]
}

/// Loss at the outputs `out` for `target`: binary cross-entropy on the quality logit, and for
/// a positive the squared errors of the angle and width maps.
fn loss(out: &[f32], target: &[f32; 4]) -> (f32, Vec<f32>) {
    let z = out[0];
    let p = 1.0 / (1.0 + (-z).exp());
    let softplus = if z > 0.0 {
        z + (-z).exp().ln_1p()
    } else {
        z.exp().ln_1p()
    };
    let mut value = softplus - target[0] * z;
    let mut grad = vec![p - target[0], 0.0, 0.0, 0.0];
    if target[0] > 0.5 {
        for k in 1..4 {
            let e = out[k] - target[k];
            value += 0.5 * e * e;
            grad[k] = e;
        }
    }
    (value, grad)
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let (u1, u2): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// He-initialised standard network of `hidden` channels.
fn initial(seed: u64, hidden: usize) -> Fcn {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut net = Fcn::standard_with(hidden);
    for layer in &mut net.layers {
        let fan_in = (layer.in_channels * layer.kernel * layer.kernel) as f32;
        let std = (2.0 / fan_in).sqrt();
        layer
            .weights
            .iter_mut()
            .for_each(|w| *w = std * gaussian(&mut rng));
    }
    net
}

/// Adam's moment estimates.
struct Adam {
    m: Gradients,
    v: Gradients,
    step: i32,
}

impl Adam {
    const BETA1: f32 = 0.9;
    const BETA2: f32 = 0.999;
    const EPS: f32 = 1e-8;

    fn apply(&mut self, net: &mut Fcn, grads: &Gradients, scale: f32, lr: f32) {
        self.step += 1;
        let (c1, c2) = (
            1.0 - Self::BETA1.powi(self.step),
            1.0 - Self::BETA2.powi(self.step),
        );
        for (l, layer) in net.layers.iter_mut().enumerate() {
            let params = [&mut layer.weights, &mut layer.bias];
            let (gw, gb) = &grads.layers[l];
            let (mw, mb) = &mut self.m.layers[l];
            let (vw, vb) = &mut self.v.layers[l];
            for (p, (g, (m, v))) in params.into_iter().zip([(gw, (mw, vw)), (gb, (mb, vb))]) {
                for i in 0..p.len() {
                    let gi = g[i] * scale;
                    m[i] = Self::BETA1 * m[i] + (1.0 - Self::BETA1) * gi;
                    v[i] = Self::BETA2 * v[i] + (1.0 - Self::BETA2) * gi * gi;
                    p[i] -= lr * (m[i] / c1) / ((v[i] / c2).sqrt() + Self::EPS);
                }
            }
        }
    }
}

/// Trains a network on `data`, from `start` (fine-tuning) or from scratch, calling `progress`
/// after every epoch. With a validation split, the network returned is the one of the epoch
/// with the best validation AUC (the last epoch's without one).
pub fn train(
    data: &Dataset,
    start: Option<Fcn>,
    config: &TrainConfig,
    progress: &mut dyn FnMut(&EpochReport),
) -> anyhow::Result<(Fcn, Vec<EpochReport>)> {
    anyhow::ensure!(
        config.batch > 0 && config.epochs > 0,
        "batch and epochs must be positive"
    );
    let mut net = start.unwrap_or_else(|| initial(config.seed, config.hidden));
    let size = net.receptive_field_px();
    let (mut train_set, mut validation) = (Vec::new(), Vec::new());
    for (s, scene) in data.scenes.iter().enumerate() {
        let held_out =
            config.validate_every > 0 && s % config.validate_every == config.validate_every - 1;
        for start in 0..scene.starts.len() {
            let sample = Sample { scene: s, start };
            if held_out {
                validation.push(sample);
            } else {
                train_set.push(sample);
            }
        }
    }
    anyhow::ensure!(
        !train_set.is_empty(),
        "the dataset holds no training starts"
    );
    let mut adam = Adam {
        m: Gradients::zeros(&net),
        v: Gradients::zeros(&net),
        step: 0,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x7EA1);
    let mut reports = Vec::new();
    let mut best: Option<(f32, Fcn)> = None;
    for epoch in 1..=config.epochs {
        // Fisher–Yates with the run's generator: the same order for the same seed.
        for i in (1..train_set.len()).rev() {
            train_set.swap(i, rng.random_range(0..=i));
        }
        let mut total = 0.0f64;
        for (b, batch) in train_set.chunks(config.batch).enumerate() {
            let batch_seed = config.seed ^ ((epoch as u64) << 32) ^ b as u64;
            let results: Vec<(f32, Gradients)> = batch
                .par_iter()
                .enumerate()
                .map(|(i, s)| {
                    let mut r = ChaCha8Rng::seed_from_u64(batch_seed.wrapping_mul(31) ^ i as u64);
                    let t = r.random_range(0..DIHEDRAL.len());
                    let scene = &data.scenes[s.scene];
                    let start = &scene.starts[s.start];
                    let x = patch(scene, start, size, t, config, Some(&mut r));
                    let target = targets(start, t);
                    gradients(&net, &x, size, |out| loss(out, &target))
                })
                .collect();
            let mut sum = Gradients::zeros(&net);
            for (l, g) in &results {
                total += f64::from(*l);
                sum.add(g);
            }
            adam.apply(
                &mut net,
                &sum,
                1.0 / batch.len() as f32,
                config.learning_rate,
            );
        }
        let (validation_loss, validation_auc) = evaluate(&net, data, &validation, config);
        let report = EpochReport {
            epoch,
            train_loss: (total / train_set.len() as f64) as f32,
            validation_loss,
            validation_auc,
        };
        progress(&report);
        reports.push(report);
        if !validation_auc.is_nan() && best.as_ref().is_none_or(|(auc, _)| validation_auc > *auc) {
            best = Some((validation_auc, net.clone()));
        }
    }
    Ok((best.map_or(net, |(_, n)| n), reports))
}

/// Mean loss and ROC AUC over `samples`, unaugmented.
fn evaluate(net: &Fcn, data: &Dataset, samples: &[Sample], config: &TrainConfig) -> (f32, f32) {
    if samples.is_empty() {
        return (f32::NAN, f32::NAN);
    }
    let size = net.receptive_field_px();
    let scored: Vec<(f32, f32, bool)> = samples
        .par_iter()
        .map(|s| {
            let scene = &data.scenes[s.scene];
            let start = &scene.starts[s.start];
            let out = predict(net, &patch(scene, start, size, 0, config, None), size);
            let target = targets(start, 0);
            (loss(&out, &target).0, out[0], start.positive())
        })
        .collect();
    let mean = scored.iter().map(|s| s.0).sum::<f32>() / scored.len() as f32;
    (
        mean,
        auc(&scored.iter().map(|s| (s.1, s.2)).collect::<Vec<_>>()),
    )
}

/// ROC AUC of `(score, positive)` pairs (ties count half); `NaN` without both classes.
#[must_use]
pub fn auc(scored: &[(f32, bool)]) -> f32 {
    let mut sorted = scored.to_vec();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let positives = sorted.iter().filter(|s| s.1).count();
    let negatives = sorted.len() - positives;
    if positives == 0 || negatives == 0 {
        return f32::NAN;
    }
    // Rank sum of the positives, ties given their mean rank.
    let mut rank_sum = 0.0f64;
    let mut i = 0;
    while i < sorted.len() {
        let mut j = i;
        // Exact ties share a rank (the scores are compared, not measured).
        while j + 1 < sorted.len() && sorted[j + 1].0.total_cmp(&sorted[i].0).is_eq() {
            j += 1;
        }
        let mean_rank = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += mean_rank * sorted[i..=j].iter().filter(|s| s.1).count() as f64;
        i = j + 1;
    }
    let p = positives as f64;
    ((rank_sum - p * (p + 1.0) / 2.0) / (p * negatives as f64)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_orders_and_ties() {
        let close = |a: f32, b: f32| (a - b).abs() < 1e-6;
        assert!(close(auc(&[(0.1, false), (0.9, true)]), 1.0));
        assert!(close(auc(&[(0.9, false), (0.1, true)]), 0.0));
        assert!(close(auc(&[(0.5, false), (0.5, true)]), 0.5));
        assert!(auc(&[(0.5, true)]).is_nan());
    }

    #[test]
    fn every_symmetry_turns_the_jaw_with_the_image() {
        // A jaw along +u under the quarter turn [0, −1; 1, 0] points along +v: φ = 90°, so
        // cos 2φ = −1.
        let start = StartRecord {
            u: 0,
            v: 0,
            outcome: crate::dataset::RunOutcome::Accepted,
            lifted: Some(true),
            jaw_angle_rad: 0.0,
            width_fraction: 0.5,
        };
        let t = targets(&start, 1);
        assert!((t[1] + 1.0).abs() < 1e-6 && t[2].abs() < 1e-6);
        for m in DIHEDRAL {
            assert_eq!((m[0] * m[3] - m[1] * m[2]).abs(), 1, "{m:?} is a symmetry");
        }
    }
}
