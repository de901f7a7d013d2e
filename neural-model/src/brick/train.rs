//! Training the brick model: AdamW on the wMAPE of τ over random lines through corpus windows
//! (2×2×2 bricks each, so lines composite several bricks and blocks read neighbours across brick
//! faces), with 8-bit rounding of the latents and the hard occupancy gate on the forward pass.

use super::corpus::{self, WINDOW, WINDOW_VOXELS};
use super::{
    BrickModel, DECODER_OUTPUT, ENCODER_INPUT, Encoder, LATENT, SCATTER, Scene, VOXELS, log_scale,
    stored_mean,
};
use crate::model::ModelError;
use crate::train::TrainError;
use candle_core::{DType, Tensor};
use candle_nn::Optimizer;
use serde::{Deserialize, Serialize};
use std::path::Path;
use voxel_grid::random::{SplitMix64, mix64};

/// The `[brick_model]` table of a brick config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrickTrainingConfig {
    /// Width of the hidden layers of the encoder and the decoder.
    pub hidden: usize,
    /// Optimiser steps.
    pub steps: usize,
    /// Windows (2×2×2 bricks of the corpus) per step.
    pub batch_windows: usize,
    /// Random lines per window per step.
    pub rays_per_window: usize,
    /// AdamW's peak learning rate.
    pub learning_rate: f64,
    /// The learning rate at the last step (cosine decay after the warm-up).
    pub final_learning_rate: f64,
    /// Steps of linear warm-up.
    pub warmup_steps: usize,
    /// Weight of the per-voxel occupancy cross-entropy beside the wMAPE of τ.
    pub occupancy_weight: f64,
    /// Windows in the training corpus.
    pub corpus_windows: usize,
    /// Smallest and largest σ scale (σ_local of a brick's densest voxel, 1/brick edge).
    pub scale_range: [f64; 2],
    /// Global gradient-norm clip.
    pub clip_norm: f64,
    /// Steps between validation reports.
    pub report_every: usize,
    /// Seed of the corpus, the batches, the lines and the initial weights.
    pub seed: u64,
    /// What chooses the numbers: a learned encoder (`"learned"`, the default) or each block's
    /// mean (`"block-mean"`, only the decoder is trained).
    #[serde(default)]
    pub encoder: Encoder,
}

/// A brick config file: one `[brick_model]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrickConfigFile {
    /// How the brick model is built and trained.
    pub brick_model: BrickTrainingConfig,
}

impl BrickTrainingConfig {
    /// Reads and checks a brick config file.
    pub fn read(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::ConfigRead {
            path: path.to_owned(),
            source,
        })?;
        let file: BrickConfigFile =
            toml::from_str(&text).map_err(|source| TrainError::ConfigSyntax {
                path: path.to_owned(),
                source: Box::new(source),
            })?;
        // A value out of range is the config file's fault: the error names it.
        file.brick_model.validate().map_err(|e| match e {
            TrainError::Model(source) => TrainError::ConfigModel {
                path: path.to_owned(),
                source: Box::new(source),
            },
            other => other,
        })?;
        Ok(file.brick_model)
    }

    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), TrainError> {
        let check = |ok, field, value, requirement| {
            crate::model::check_config_value(ok, field, value, requirement)
                .map_err(TrainError::Model)
        };
        check(
            (1..=1024).contains(&self.hidden),
            "hidden",
            self.hidden.to_string(),
            "it must lie in 1..=1024",
        )?;
        check(
            (1..=10_000_000).contains(&self.steps),
            "steps",
            self.steps.to_string(),
            "it must lie in 1..=10000000",
        )?;
        check(
            (1..=4096).contains(&self.batch_windows),
            "batch_windows",
            self.batch_windows.to_string(),
            "it must lie in 1..=4096",
        )?;
        check(
            (1..=1024).contains(&self.rays_per_window),
            "rays_per_window",
            self.rays_per_window.to_string(),
            "it must lie in 1..=1024",
        )?;
        crate::train::check_warmup_cosine(
            self.learning_rate,
            self.final_learning_rate,
            self.warmup_steps,
            self.steps,
        )?;
        check(
            self.occupancy_weight.is_finite() && (0.0..=100.0).contains(&self.occupancy_weight),
            "occupancy_weight",
            self.occupancy_weight.to_string(),
            "it must lie in [0, 100]",
        )?;
        check(
            (1..=4_000_000).contains(&self.corpus_windows),
            "corpus_windows",
            self.corpus_windows.to_string(),
            "it must lie in 1..=4000000",
        )?;
        let [lo, hi] = self.scale_range;
        check(
            lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 1e4,
            "scale_range",
            format!("{:?}", self.scale_range),
            "it must be [lo, hi] with 0 < lo ≤ hi ≤ 10000",
        )?;
        check(
            self.clip_norm.is_finite() && self.clip_norm > 0.0,
            "clip_norm",
            self.clip_norm.to_string(),
            "it must be positive",
        )?;
        check(
            self.report_every >= 1,
            "report_every",
            self.report_every.to_string(),
            "it must be at least 1",
        )?;
        Ok(())
    }

    /// The learning rate at `step`: linear warm-up, then cosine decay to the final rate.
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        crate::train::warmup_cosine(
            step,
            self.steps,
            self.warmup_steps,
            self.learning_rate,
            self.final_learning_rate,
        )
    }
}

impl crate::train::Schedule for BrickTrainingConfig {
    fn clip_norm(&self) -> f64 {
        self.clip_norm
    }
    fn learning_rate_at(&self, step: usize) -> f64 {
        BrickTrainingConfig::learning_rate_at(self, step)
    }
}

/// Windows of bricks with the exact chords and τ of lines through them.
pub struct BrickSet {
    /// σ_local (1/brick edge) per window, `n × 4096`.
    pub sigma: Vec<f32>,
    /// Per line: its window and its chords (voxel, length in brick edges).
    pub lines: Vec<(usize, Vec<(u32, f64)>)>,
}

impl BrickSet {
    /// `count` held-out corpus windows (their own seed stream) at log-uniform scales in
    /// `scale_range`, `lines` random lines each.
    pub fn held_out(seed: u64, count: usize, lines: usize, scale_range: [f64; 2]) -> Self {
        let patterns = corpus::patterns(mix64(seed ^ 0x4e1d_0017), count);
        let mut r = SplitMix64::new(mix64(seed ^ 0x11e5));
        let mut sigma = Vec::with_capacity(patterns.len());
        let mut all = Vec::new();
        for (b, p) in patterns.chunks(WINDOW_VOXELS).enumerate() {
            let s = log_uniform(&mut r, scale_range);
            sigma.extend(p.iter().map(|v| v * s as f32));
            for _ in 0..lines {
                all.push((b, random_line(&mut r)));
            }
        }
        Self { sigma, lines: all }
    }

    /// `Σ|τ − τ̂| / Σ τ` over the lines of σ fields `estimate` (windows) against the set's own.
    pub fn wmape(&self, estimate: &[f32]) -> f64 {
        let (mut err, mut total) = (0.0, 0.0);
        for (w, chords) in &self.lines {
            let truth = (-optical_depth(&self.sigma, *w, chords)).exp();
            err += (truth - (-optical_depth(estimate, *w, chords)).exp()).abs();
            total += truth;
        }
        err / total
    }

    /// Fraction of lines whose occlusion (crosses a voxel with σ > 0) agrees with the set's.
    pub fn occlusion_agreement(&self, estimate: &[f32]) -> f64 {
        let hit = |field: &[f32], w: usize, chords: &[(u32, f64)]| {
            chords
                .iter()
                .any(|&(c, _)| field[w * WINDOW_VOXELS + c as usize] > 0.0)
        };
        let agree = self
            .lines
            .iter()
            .filter(|(w, c)| hit(&self.sigma, *w, c) == hit(estimate, *w, c))
            .count();
        agree as f64 / self.lines.len().max(1) as f64
    }

    /// The windows as `model` stores and decodes them at `bits`.
    pub fn decoded(&self, model: &BrickModel, bits: u8) -> Result<Vec<f32>, ModelError> {
        let mut out = vec![0.0f32; self.sigma.len()];
        for (window, field) in self
            .sigma
            .chunks(WINDOW_VOXELS)
            .zip(out.chunks_mut(WINDOW_VOXELS))
        {
            let res = [WINDOW; 3];
            let scene = Scene::of(res, window);
            let codes = model.encode(&scene, res, window, bits)?;
            let bricks = model.decode(&scene, &codes)?;
            place(&scene, &bricks, field);
        }
        Ok(out)
    }
}

/// Optical depth of a line (chords in brick edges) through window `w` of `field`.
fn optical_depth(field: &[f32], w: usize, chords: &[(u32, f64)]) -> f64 {
    chords
        .iter()
        .map(|&(c, l)| l * field[w * WINDOW_VOXELS + c as usize] as f64)
        .sum()
}

/// Writes decoded bricks (slot order, 512 each) into a window's voxels.
fn place(scene: &Scene, bricks: &[f32], window: &mut [f32]) {
    for (slot, &b) in scene.occupied.iter().enumerate() {
        let at = [b % 2, (b / 2) % 2, b / 4].map(|c| 8 * c);
        for v in 0..VOXELS {
            let (x, y, z) = (at[0] + v % 8, at[1] + (v / 8) % 8, at[2] + v / 64);
            window[x + WINDOW * (y + WINDOW * z)] = bricks[slot * VOXELS + v];
        }
    }
}

/// Each 2×2×2 block of each window replaced by its mean (the 64-number-per-brick block-mean grid).
pub fn block_mean(sigma: &[f32]) -> Vec<f32> {
    let n = WINDOW;
    let mut out = vec![0.0f32; sigma.len()];
    for (window, field) in sigma
        .chunks(WINDOW_VOXELS)
        .zip(out.chunks_mut(WINDOW_VOXELS))
    {
        for (v, value) in field.iter_mut().enumerate() {
            let (x, y, z) = ((v % n) & !1, ((v / n) % n) & !1, (v / (n * n)) & !1);
            let mut sum = 0.0;
            for k in 0..8 {
                sum += window[(x + (k & 1)) + n * ((y + ((k >> 1) & 1)) + n * (z + (k >> 2)))];
            }
            *value = sum / 8.0;
        }
    }
    out
}

fn log_uniform(r: &mut SplitMix64, [lo, hi]: [f64; 2]) -> f64 {
    (lo.ln() + (hi.ln() - lo.ln()) * r.next_f64()).exp()
}

/// A uniformly random line through a window ([`crate::lattice::random_line`] over its 16³
/// voxels), lengths in brick edges (half the window's edge).
pub fn random_line(r: &mut SplitMix64) -> Vec<(u32, f64)> {
    let mut line = crate::lattice::random_line(r, WINDOW);
    for c in &mut line {
        c.1 *= 2.0;
    }
    line
}

/// One of the 48 symmetries of the cube applied to a window: axes permuted, then flipped.
pub(crate) fn symmetry(pattern: &[f32], code: u64) -> Vec<f32> {
    const PERMS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let n = WINDOW;
    let perm = PERMS[(code % 6) as usize];
    let flips = code / 6;
    let mut out = vec![0.0f32; WINDOW_VOXELS];
    for (v, o) in out.iter_mut().enumerate() {
        let c = [v % n, (v / n) % n, v / (n * n)];
        let mut src = [c[perm[0]], c[perm[1]], c[perm[2]]];
        for (a, s) in src.iter_mut().enumerate() {
            if flips >> a & 1 == 1 {
                *s = n - 1 - *s;
            }
        }
        *o = pattern[src[0] + n * (src[1] + n * src[2])];
    }
    out
}

/// One validation report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BrickProgress {
    /// Steps done.
    pub step: usize,
    /// The last step's training loss (wMAPE of τ on the batch).
    pub train_wmape: f64,
    /// wMAPE of τ on the held-out bricks, latents at 8 bits.
    pub validation_wmape: f64,
    /// The same for the 2×2×2 block mean (64 numbers per brick, f32), for scale.
    pub block_mean_wmape: f64,
    /// Fraction of held-out lines whose occlusion agrees.
    pub occlusion_agreement: f64,
}

/// The held-out set's seed offset (patterns never drawn for training).
const VALIDATION_STREAM: u64 = 0x7a11_da7e;
/// The most voxels a line crosses in a window (3 × 16).
const LINE_CELLS: usize = 3 * WINDOW;
/// Windows in the held-out set.
const VALIDATION_WINDOWS: usize = 200;

/// One training batch, laid out for the networks.
struct Batch {
    /// Encoder rows of every occupied brick of every window.
    encoder_rows: Vec<f32>,
    /// The decoder's gather over all of them (indices offset per window).
    gather: (Vec<u32>, Vec<f32>, Vec<f32>),
    /// `ln scale / unit` per block.
    log_scales: Vec<f32>,
    /// The brick scale per voxel, in the decoder's order.
    voxel_scales: Vec<f32>,
    /// Occupancy (σ > 0) per voxel, in the decoder's order.
    occupied: Vec<f32>,
    /// Per line, the decoded voxels it crosses (`LINE_CELLS` each, padded with the index of an
    /// appended zero).
    cells: Vec<u32>,
    /// Their chord lengths, brick edges (0 for padding).
    lengths: Vec<f32>,
    /// Exact τ per line.
    tau: Vec<f32>,
}

impl Batch {
    fn draw(
        patterns: &[f32],
        count: usize,
        windows: usize,
        rays: usize,
        scale_range: [f64; 2],
        r: &mut SplitMix64,
    ) -> Batch {
        let res = [WINDOW; 3];
        let mut sigma_all = Vec::with_capacity(windows * WINDOW_VOXELS);
        let mut scenes = Vec::with_capacity(windows);
        for _ in 0..windows {
            let i = r.below(count as u64) as usize;
            let s = log_uniform(r, scale_range) as f32;
            let window: Vec<f32> =
                symmetry(&patterns[i * WINDOW_VOXELS..][..WINDOW_VOXELS], r.below(48))
                    .into_iter()
                    .map(|v| v * s)
                    .collect();
            scenes.push(Scene::of(res, &window));
            sigma_all.push(window);
        }
        let total: usize = scenes.iter().map(|s| s.occupied.len()).sum();
        let pad = (total * LATENT) as u32;
        let mut batch = Batch {
            encoder_rows: Vec::new(),
            gather: (Vec::new(), Vec::new(), Vec::new()),
            log_scales: Vec::new(),
            voxel_scales: Vec::new(),
            occupied: Vec::new(),
            cells: Vec::with_capacity(windows * rays * LINE_CELLS),
            lengths: Vec::with_capacity(windows * rays * LINE_CELLS),
            tau: Vec::with_capacity(windows * rays),
        };
        let mut offset = 0usize;
        for (scene, window) in scenes.iter().zip(&sigma_all) {
            let n = scene.occupied.len();
            batch
                .encoder_rows
                .extend(scene.encoder_rows(res, window, 0..n));
            let (index, factor, inside) = scene.decoder_gather(0..n);
            let local_pad = (n * LATENT) as u32;
            batch.gather.0.extend(index.into_iter().map(|i| {
                if i == local_pad {
                    pad
                } else {
                    i + (offset * LATENT) as u32
                }
            }));
            batch.gather.1.extend(factor);
            batch.gather.2.extend(inside);
            for (slot, &brick) in scene.occupied.iter().enumerate() {
                let s = scene.scales[slot];
                batch
                    .log_scales
                    .extend(std::iter::repeat_n(log_scale(s), LATENT));
                batch.voxel_scales.extend(std::iter::repeat_n(s, VOXELS));
                let at = [brick % 2, (brick / 2) % 2, brick / 4].map(|c| 8 * c);
                let mut occupied = vec![0.0f32; VOXELS];
                for v in 0..VOXELS {
                    let (x, y, z) = (at[0] + v % 8, at[1] + (v / 8) % 8, at[2] + v / 64);
                    if window[x + WINDOW * (y + WINDOW * z)] > 0.0 {
                        occupied[SCATTER[v] as usize] = 1.0;
                    }
                }
                batch.occupied.extend(occupied);
            }
            // Where each window voxel sits among the decoded voxels.
            let place = |v: usize| {
                let (x, y, z) = (v % WINDOW, (v / WINDOW) % WINDOW, v / (WINDOW * WINDOW));
                let brick = x / 8 + 2 * (y / 8 + 2 * (z / 8));
                let local = x % 8 + 8 * (y % 8 + 8 * (z % 8));
                match scene.slot[brick] {
                    u32::MAX => (total * VOXELS) as u32,
                    slot => ((offset + slot as usize) * VOXELS) as u32 + SCATTER[local],
                }
            };
            for _ in 0..rays {
                let line = random_line(r);
                let mut od = 0.0f64;
                for &(c, l) in &line {
                    batch.cells.push(place(c as usize));
                    batch.lengths.push(l as f32);
                    od += l * window[c as usize] as f64;
                }
                for _ in line.len()..LINE_CELLS {
                    batch.cells.push((total * VOXELS) as u32);
                    batch.lengths.push(0.0);
                }
                batch.tau.push((-od).exp() as f32);
            }
            offset += n;
        }
        batch
    }
}

/// Trains a brick model from scratch; `report` sees every validation report.
pub fn train_bricks(
    config: &BrickTrainingConfig,
    mut report: impl FnMut(&BrickProgress),
) -> Result<BrickModel, TrainError> {
    config.validate()?;
    let model = BrickModel::new(config.hidden, config.encoder, config.seed)?;
    let patterns = corpus::patterns(config.seed, config.corpus_windows);
    let validation = BrickSet::held_out(
        config.seed ^ VALIDATION_STREAM,
        VALIDATION_WINDOWS,
        32,
        config.scale_range,
    );
    let block_mean_wmape = validation.wmape(&block_mean(&validation.sigma));
    let vars = model.vars();
    let mut opt = candle_nn::AdamW::new(
        vars.clone(),
        candle_nn::ParamsAdamW {
            lr: config.learning_rate,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let device = candle_core::Device::Cpu;
    let (b, rays) = (config.batch_windows, config.rays_per_window);
    let count = patterns.len() / WINDOW_VOXELS;
    for step in 0..config.steps {
        let mut r = SplitMix64::new(mix64(config.seed ^ mix64(step as u64 ^ 0x5e7)));
        let batch = Batch::draw(&patterns, count, b, rays, config.scale_range, &mut r);
        let total_slots = batch.log_scales.len() / LATENT;
        let rows = Tensor::from_vec(
            batch.encoder_rows,
            (total_slots * LATENT, ENCODER_INPUT),
            &device,
        )?;
        let z = model.encode_rows(&rows)?;
        let rounded = match model.encoder() {
            // 8-bit rounding on the forward pass, the identity on the backward one.
            Encoder::Learned => {
                ((z.affine(255.0, 0.0)?.round()?.affine(1.0 / 255.0, 0.0)? - &z)?.detach() + &z)?
            }
            // The numbers as stored; nothing to learn upstream of them.
            Encoder::BlockMean => {
                let stored: Vec<f32> = z
                    .to_vec1::<f32>()?
                    .into_iter()
                    .map(|m| stored_mean(m, 8))
                    .collect();
                Tensor::from_vec(stored, z.dims1()?, &device)?
            }
        };
        let out = model.decode_rows(&rounded, &batch.gather, &batch.log_scales)?;
        let out = out.reshape((total_slots * LATENT, DECODER_OUTPUT))?;
        let logits = out.narrow(1, 0, 8)?.contiguous()?.flatten_all()?;
        let density = candle_nn::ops::sigmoid(&out.narrow(1, 8, 8)?.contiguous()?.flatten_all()?)?;
        let soft = candle_nn::ops::sigmoid(&logits)?;
        let hard = logits.ge(0.0)?.to_dtype(DType::F32)?;
        let gate = ((hard - &soft)?.detach() + &soft)?;
        let scale = Tensor::from_vec(batch.voxel_scales, total_slots * VOXELS, &device)?;
        let sigma = ((gate * density)? * scale)?;
        // Each line's cells read from the decoded voxels (empty bricks and padding read the zero
        // appended at the end).
        let sigma = Tensor::cat(&[&sigma, &Tensor::zeros(1, DType::F32, &device)?], 0)?;
        let cells = Tensor::from_vec(batch.cells, b * rays * LINE_CELLS, &device)?;
        let lengths = Tensor::from_vec(batch.lengths, (b * rays, LINE_CELLS), &device)?;
        let along = sigma
            .index_select(&cells, 0)?
            .reshape((b * rays, LINE_CELLS))?;
        let tau_hat = (along * lengths)?
            .sum(1)?
            .reshape((b, rays))?
            .neg()?
            .exp()?;
        let tau = Tensor::from_vec(batch.tau, (b, rays), &device)?;
        let wmape =
            ((tau_hat - &tau)?.abs()?.sum_all()? / tau.sum_all()?.to_scalar::<f32>()? as f64)?;
        let occupied = Tensor::from_vec(batch.occupied, total_slots * VOXELS, &device)?;
        // Occupancy cross-entropy with logits, softplus(l) − y·l, over the occupied bricks' voxels
        // in the decoder's order.
        let l = &logits;
        let softplus = (l.relu()? + l.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
        let bce = (softplus - (occupied * l)?)?.mean_all()?;
        let total = (&wmape + bce.affine(config.occupancy_weight, 0.0)?)?;
        crate::train::clipped_step(&mut opt, &vars, &total, config, step)?;
        if (step + 1) % config.report_every == 0 || step + 1 == config.steps {
            let decoded = validation.decoded(&model, 8)?;
            report(&BrickProgress {
                step: step + 1,
                train_wmape: wmape.to_scalar::<f32>()? as f64,
                validation_wmape: validation.wmape(&decoded),
                block_mean_wmape,
                occlusion_agreement: validation.occlusion_agreement(&decoded),
            });
        }
    }
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_means_and_wmape_match_their_definitions() {
        // A linear field: each 2×2×2 block's mean is the field at the block's centre.
        let n = WINDOW;
        let field =
            |x: usize, y: usize, z: usize| 1.0 + x as f32 + 10.0 * y as f32 + 100.0 * z as f32;
        let sigma: Vec<f32> = (0..WINDOW_VOXELS)
            .map(|v| field(v % n, (v / n) % n, v / (n * n)))
            .collect();
        let means = block_mean(&sigma);
        for (v, &m) in means.iter().enumerate() {
            let (x, y, z) = ((v % n) & !1, ((v / n) % n) & !1, (v / (n * n)) & !1);
            let centre =
                1.0 + (x as f32 + 0.5) + 10.0 * (y as f32 + 0.5) + 100.0 * (z as f32 + 0.5);
            assert!(
                (m - centre).abs() <= 1e-4 * centre,
                "voxel {v}: {m} vs {centre}"
            );
        }
        let set = BrickSet::held_out(5, 8, 16, [0.5, 4.0]);
        // Σ|τ − τ̂| / Σ τ summed apart, with τ̂ from each line's true optical depth by `estimate`.
        let expected = |estimate: fn(f64) -> f64| {
            let (mut num, mut den) = (0.0, 0.0);
            for (b, chords) in &set.lines {
                let od: f64 = chords
                    .iter()
                    .map(|&(c, l)| l * set.sigma[b * WINDOW_VOXELS + c as usize] as f64)
                    .sum();
                num += ((-od).exp() - estimate(od)).abs();
                den += (-od).exp();
            }
            num / den
        };
        // A doubled estimate: τ̂ = τ².
        let doubled: Vec<f32> = set.sigma.iter().map(|v| 2.0 * v).collect();
        let want = expected(|od| (-2.0 * od).exp());
        assert!((set.wmape(&doubled) - want).abs() < 1e-9 * want);
        // An empty estimate: every τ̂ = 1.
        let zero = vec![0.0f32; set.sigma.len()];
        assert!((set.wmape(&zero) - expected(|_| 1.0)).abs() < 1e-12);
    }

    #[test]
    fn random_lines_cross_the_window_with_chords_summing_to_the_line_length() {
        let mut r = SplitMix64::new(3);
        for _ in 0..200 {
            let line = random_line(&mut r);
            let total: f64 = line.iter().map(|c| c.1).sum();
            // Lengths in brick edges: a window's diagonal is 2√3 of them.
            assert!(total > 0.0 && total <= 2.0 * 3f64.sqrt() + 1e-9);
            assert!(line.iter().all(|&(c, _)| (c as usize) < WINDOW_VOXELS));
            assert!(line.len() <= LINE_CELLS);
        }
    }

    #[test]
    fn symmetries_permute_voxels() {
        let p: Vec<f32> = (0..WINDOW_VOXELS).map(|v| v as f32).collect();
        for code in 0..48 {
            let mut s = symmetry(&p, code);
            s.sort_by(f32::total_cmp);
            assert_eq!(s, p);
        }
        assert_eq!(symmetry(&p, 0), p);
    }

    #[test]
    fn a_short_training_run_improves_on_the_untrained_model_and_is_deterministic() {
        for encoder in [Encoder::Learned, Encoder::BlockMean] {
            let config = BrickTrainingConfig {
                hidden: 16,
                steps: 80,
                batch_windows: 8,
                rays_per_window: 32,
                learning_rate: 3e-3,
                final_learning_rate: 1e-3,
                warmup_steps: 10,
                occupancy_weight: 0.05,
                corpus_windows: 200,
                scale_range: [0.1, 20.0],
                clip_norm: 1.0,
                report_every: 80,
                seed: 4,
                encoder,
            };
            let held_out = BrickSet::held_out(1234, 24, 16, config.scale_range);
            let untrained = BrickModel::new(config.hidden, config.encoder, config.seed).unwrap();
            let before = held_out.wmape(&held_out.decoded(&untrained, 8).unwrap());
            let mut reports = Vec::new();
            let trained = train_bricks(&config, |p| reports.push(*p)).unwrap();
            assert_eq!(trained.encoder(), encoder);
            let after = held_out.wmape(&held_out.decoded(&trained, 8).unwrap());
            assert!(
                after < 0.7 * before,
                "{encoder:?}: {after} vs untrained {before}"
            );
            assert_eq!(reports.len(), 1);
            assert_eq!(reports[0].step, 80);
            // The same config and seed give the same weights.
            let again = train_bricks(&config, |_| {}).unwrap();
            assert_eq!(
                held_out.decoded(&trained, 32).unwrap(),
                held_out.decoded(&again, 32).unwrap()
            );
        }
    }
}
