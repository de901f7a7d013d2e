//! Training the level-of-detail model: AdamW on the error of the shadow maps of cells drawn from
//! the brick corpus, at random levels, optical thicknesses, symmetries and directions, against
//! the exact maps of their voxels ([`ground_truth::shadow::exact_maps`]).
//!
//! The loss per texel is `|T̂ − T| + |Ĉ − C|`, the absolute errors of the transmittance and of
//! the clear fraction: a line multiplying its cells' texels is off by at most the sum of their
//! transmittance errors, so this bounds what a beam accumulates.

use super::{
    CONTENT_INPUT, CORRECTION, FEATURES, FRAME_INPUT, LodModel, TOP_LEVEL, clear_gate,
    content_input, frame_input, morton, sigma_features,
};
use crate::brick::corpus::{self, WINDOW, WINDOW_VOXELS};
use crate::brick::train::symmetry;
use crate::train::TrainError;
use candle_core::{Device, Tensor};
use candle_nn::Optimizer;
use ground_truth::DVec3;
use ground_truth::shadow::{Frame, MAP, exact_maps, texel_chords};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
use voxel_grid::random::{SplitMix64, mix64};

/// The `[lod_model]` table of a config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LodTrainingConfig {
    /// Width of the decoder's hidden layers.
    pub hidden: usize,
    /// Optimiser steps.
    pub steps: usize,
    /// Cells per step.
    pub batch_cells: usize,
    /// AdamW's peak learning rate.
    pub learning_rate: f64,
    /// The learning rate at the last step (cosine decay after the warm-up).
    pub final_learning_rate: f64,
    /// Steps of linear warm-up.
    pub warmup_steps: usize,
    /// Windows (16³ voxels) in the training corpus.
    pub corpus_windows: usize,
    /// Smallest and largest optical depth per voxel of a window's densest voxel.
    pub scale_range: [f64; 2],
    /// Relative frequency of levels 1 to 4 among the cells drawn.
    pub level_weights: [f64; 4],
    /// Lines per texel axis of the exact target maps.
    pub target_lines: usize,
    /// Global gradient-norm clip.
    pub clip_norm: f64,
    /// Steps between validation reports.
    pub report_every: usize,
    /// Seed of the corpus, the draws and the initial weights.
    pub seed: u64,
}

/// A config file: one `[lod_model]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LodConfigFile {
    /// How the level-of-detail model is built and trained.
    pub lod_model: LodTrainingConfig,
}

impl LodTrainingConfig {
    /// Reads and checks a config file.
    pub fn read(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::ConfigRead {
            path: path.to_owned(),
            source,
        })?;
        let file: LodConfigFile =
            toml::from_str(&text).map_err(|source| TrainError::ConfigSyntax {
                path: path.to_owned(),
                source: Box::new(source),
            })?;
        file.lod_model.validate().map_err(|e| match e {
            TrainError::Model(source) => TrainError::ConfigModel {
                path: path.to_owned(),
                source: Box::new(source),
            },
            other => other,
        })?;
        Ok(file.lod_model)
    }

    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), TrainError> {
        let check = |ok, field, value: String, requirement| {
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
            (1..=65536).contains(&self.batch_cells),
            "batch_cells",
            self.batch_cells.to_string(),
            "it must lie in 1..=65536",
        )?;
        crate::train::check_warmup_cosine(
            self.learning_rate,
            self.final_learning_rate,
            self.warmup_steps,
            self.steps,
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
            self.level_weights
                .iter()
                .all(|w| w.is_finite() && *w >= 0.0)
                && self.level_weights.iter().sum::<f64>() > 0.0,
            "level_weights",
            format!("{:?}", self.level_weights),
            "they must be finite, ≥ 0 and not all 0",
        )?;
        check(
            (1..=16).contains(&self.target_lines),
            "target_lines",
            self.target_lines.to_string(),
            "it must lie in 1..=16",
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
}

impl crate::train::Schedule for LodTrainingConfig {
    fn clip_norm(&self) -> f64 {
        self.clip_norm
    }
    fn learning_rate_at(&self, step: usize) -> f64 {
        crate::train::warmup_cosine(
            step,
            self.steps,
            self.warmup_steps,
            self.learning_rate,
            self.final_learning_rate,
        )
    }
}

/// One training cell: its voxels, a direction and the exact maps.
#[derive(Debug, Clone)]
pub struct CellSample {
    /// Cells are `2^level` voxels per edge.
    pub level: u32,
    /// Optical depth per voxel (σ_t × voxel edge), x fastest.
    pub voxels: Vec<f32>,
    /// The direction's frame.
    pub frame: Frame,
    /// The exact maps ([`ground_truth::shadow::MAP_VALUES`] numbers).
    pub target: Vec<f32>,
}

/// A cell drawn from `patterns` (`count` windows): a level by `weights`, a random symmetry of a
/// random window scaled by a log-uniform optical depth in `scale_range`, a random occupied cell
/// of that level in it, a direction uniform on the sphere, and its exact maps.
pub fn draw_cell(
    patterns: &[f32],
    count: usize,
    weights: &[f64; 4],
    scale_range: [f64; 2],
    target_lines: usize,
    r: &mut SplitMix64,
) -> CellSample {
    let total: f64 = weights.iter().sum();
    loop {
        let mut pick = r.next_f64() * total;
        let mut level = TOP_LEVEL;
        for (k, w) in weights.iter().enumerate() {
            if pick < *w {
                level = k as u32 + 1;
                break;
            }
            pick -= w;
        }
        let window = symmetry(
            &patterns[r.below(count as u64) as usize * WINDOW_VOXELS..][..WINDOW_VOXELS],
            r.below(48),
        );
        let scale = (scale_range[0].ln()
            + (scale_range[1].ln() - scale_range[0].ln()) * r.next_f64())
        .exp() as f32;
        let edge = 1usize << level;
        let per_axis = WINDOW / edge;
        let cell = [0; 3].map(|_| r.below(per_axis as u64) as usize * edge);
        let mut voxels = vec![0.0f32; edge * edge * edge];
        for z in 0..edge {
            for y in 0..edge {
                for x in 0..edge {
                    let g = (cell[0] + x) + WINDOW * ((cell[1] + y) + WINDOW * (cell[2] + z));
                    voxels[x + edge * (y + edge * z)] = window[g] * scale;
                }
            }
        }
        if voxels.iter().all(|&v| v <= 0.0) {
            continue;
        }
        let direction = random_direction(r);
        let frame = Frame::of(direction);
        let target = exact_maps(&voxels, edge, &frame, target_lines);
        return CellSample {
            level,
            voxels,
            frame,
            target,
        };
    }
}

/// A direction uniform on the unit sphere.
fn random_direction(r: &mut SplitMix64) -> DVec3 {
    let z = 2.0 * r.next_f64() - 1.0;
    let phi = std::f64::consts::TAU * r.next_f64();
    let s = (1.0 - z * z).max(0.0).sqrt();
    DVec3::new(s * phi.cos(), s * phi.sin(), z)
}

/// `count` cells drawn in parallel, each from its own stream of `seed`.
pub fn draw_cells(
    patterns: &[f32],
    config: &LodTrainingConfig,
    seed: u64,
    count: usize,
) -> Vec<CellSample> {
    let windows = patterns.len() / WINDOW_VOXELS;
    (0..count)
        .into_par_iter()
        .map(|i| {
            let mut r = SplitMix64::new(mix64(seed ^ mix64(i as u64 ^ 0x10d)));
            draw_cell(
                patterns,
                windows,
                &config.level_weights,
                config.scale_range,
                config.target_lines,
                &mut r,
            )
        })
        .collect()
}

/// One validation report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LodProgress {
    /// Steps done.
    pub step: usize,
    /// The last step's training loss.
    pub train_loss: f64,
    /// The loss on the held-out cells.
    pub validation_loss: f64,
    /// The same loss for the non-learned baseline (every cell read as uniform), for scale.
    pub baseline_loss: f64,
}

/// A batch laid out for the networks: cells in level order.
struct Batch {
    /// Per level present, the features of its cells' voxels in Morton order.
    features: Vec<(u32, Vec<f32>, usize)>,
    /// The content network's inputs besides the latent, `[n, CONTENT_INPUT − FEATURES]`.
    rest: Vec<f32>,
    /// The frame network's inputs, `[n, FRAME_INPUT]`.
    frames: Vec<f32>,
    /// Per cell: the uniform cell's optical depth per cell edge, the spread and the clear gate.
    depth: Vec<f32>,
    spread: Vec<f32>,
    gate: Vec<f32>,
    /// Lines per texel of the targets.
    lines: usize,
    /// Per cell, texel and line: the line's chord through the cell (cell edges).
    chords: Vec<f32>,
    /// Per cell and texel: the fraction of its lines that meet the cell.
    cover: Vec<f32>,
    /// Per cell, the exact transmittance and clear maps.
    tau: Vec<f32>,
    clear: Vec<f32>,
}

impl Batch {
    fn of(model: &LodModel, cells: &[&CellSample], lines: usize) -> Result<Batch, TrainError> {
        let mut sorted: Vec<&CellSample> = cells.to_vec();
        sorted.sort_by_key(|c| c.level);
        let mut features: Vec<(u32, Vec<f32>, usize)> = Vec::new();
        let mut b = Batch {
            features: Vec::new(),
            rest: Vec::new(),
            frames: Vec::new(),
            depth: Vec::new(),
            spread: Vec::new(),
            gate: Vec::new(),
            lines: lines * lines,
            chords: Vec::new(),
            cover: Vec::new(),
            tau: Vec::new(),
            clear: Vec::new(),
        };
        for c in &sorted {
            let edge = 1usize << c.level;
            let n = edge * edge * edge;
            if features.last().map(|f| f.0) != Some(c.level) {
                features.push((c.level, Vec::new(), 0));
            }
            let slot = features.last_mut().expect("just pushed");
            let start = slot.1.len();
            slot.1.resize(start + n * 5, 0.0);
            for z in 0..edge {
                for y in 0..edge {
                    for x in 0..edge {
                        let m = morton([x, y, z], c.level);
                        let phi = sigma_features(c.voxels[x + edge * (y + edge * z)]);
                        slot.1[start + 5 * m..][..5].copy_from_slice(&phi);
                    }
                }
            }
            slot.2 += 1;
            let code = cell_statistics(&c.voxels);
            let row = content_input(&code, c.level);
            b.rest.extend_from_slice(&row[FEATURES..]);
            b.frames.extend_from_slice(&frame_input(&c.frame, c.level));
            b.depth.push(code.mean * edge as f32);
            b.spread.push(code.spread());
            b.gate.push(clear_gate(code.occupied));
            let chords = texel_chords(&c.frame, lines);
            b.cover.extend(
                chords.chunks(lines * lines).map(|l| {
                    l.iter().filter(|&&x| x > 0.0).count() as f32 / (lines * lines) as f32
                }),
            );
            b.chords.extend(chords);
            b.tau.extend_from_slice(&c.target[..MAP * MAP]);
            b.clear.extend_from_slice(&c.target[MAP * MAP..]);
        }
        let _ = model;
        b.features = features;
        Ok(b)
    }

    /// The loss of `model` on the batch (and, with `baseline`, of the uniform-cell maps).
    fn loss(&self, model: &LodModel, baseline: bool) -> Result<Tensor, TrainError> {
        let device = Device::Cpu;
        let n = self.depth.len();
        let t = MAP * MAP;
        let mut latents = Vec::new();
        for (level, features, cells) in &self.features {
            let edge = 1usize << level;
            let x = Tensor::from_slice(features, (cells * edge * edge * edge, 5), &device)?;
            latents.push(model.encode_tensor(&x, *level)?);
        }
        let latent = Tensor::cat(&latents, 0)?;
        let rest = Tensor::from_slice(&self.rest, (n, CONTENT_INPUT - FEATURES), &device)?;
        let content = Tensor::cat(&[&latent, &rest], 1)?;
        let frames = Tensor::from_slice(&self.frames, (n, FRAME_INPUT), &device)?;
        let raw = model.decode_tensor(&content, &frames)?;
        let column = |v: &[f32]| Tensor::from_slice(v, (n, 1), &device);
        let map = |v: &[f32]| Tensor::from_slice(v, (n, t), &device);
        let cover = map(&self.cover)?;
        let r = if baseline {
            Tensor::zeros((n, t), candle_core::DType::F32, &device)?
        } else {
            (raw.narrow(1, 0, t)?
                .affine(1.0 / CORRECTION as f64, 0.0)?
                .tanh()?)
            .affine(CORRECTION as f64, 0.0)?
        };
        // Each line of each texel: exp(−depth·chord·e^(η·r)), averaged over the texel's lines.
        let factor = r.broadcast_mul(&column(&self.spread)?)?.exp()?;
        let scale = factor.broadcast_mul(&column(&self.depth)?)?.unsqueeze(2)?;
        let chords = Tensor::from_slice(&self.chords, (n, t, self.lines), &device)?;
        let tau = chords.broadcast_mul(&scale)?.neg()?.exp()?.mean(2)?;
        let clear_in = if baseline {
            Tensor::zeros((n, t), candle_core::DType::F32, &device)?
        } else {
            candle_nn::ops::sigmoid(&raw.narrow(1, t, t)?)?.broadcast_mul(&column(&self.gate)?)?
        };
        let clear = (cover.mul(&clear_in.affine(-1.0, 1.0)?)?).affine(-1.0, 1.0)?;
        let want_tau = map(&self.tau)?;
        let want_clear = map(&self.clear)?;
        let tau_err = (tau - want_tau)?.abs()?.mean_all()?;
        let clear_err = (clear - want_clear)?.abs()?.mean_all()?;
        Ok((tau_err + clear_err)?)
    }
}

/// The statistics of a cell's voxels (optical depth per voxel), with no latent.
fn cell_statistics(voxels: &[f32]) -> super::CellCode {
    let n = voxels.len() as f32;
    super::CellCode {
        mean: voxels.iter().sum::<f32>() / n,
        mean_square: voxels.iter().map(|x| x * x).sum::<f32>() / n,
        occupied: voxels.iter().filter(|&&x| x > 0.0).count() as f32 / n,
        latent: [0.0; FEATURES],
    }
}

/// The held-out cells' seed offset.
const VALIDATION_STREAM: u64 = 0x10d_7a11;
/// Held-out cells.
const VALIDATION_CELLS: usize = 2048;

/// Trains a level-of-detail model from scratch; `report` sees every validation report.
pub fn train_lod(
    config: &LodTrainingConfig,
    mut report: impl FnMut(&LodProgress),
) -> Result<LodModel, TrainError> {
    config.validate()?;
    let model = LodModel::new(config.hidden, config.seed)?;
    let patterns = corpus::patterns(config.seed, config.corpus_windows);
    let held_out_patterns = corpus::patterns(config.seed ^ VALIDATION_STREAM, 512);
    let validation = draw_cells(
        &held_out_patterns,
        config,
        config.seed ^ VALIDATION_STREAM,
        VALIDATION_CELLS,
    );
    let validation_refs: Vec<&CellSample> = validation.iter().collect();
    let validation_batches: Vec<Batch> = validation_refs
        .chunks(512)
        .map(|c| Batch::of(&model, c, config.target_lines))
        .collect::<Result<_, _>>()?;
    let mean_loss = |baseline: bool| -> Result<f64, TrainError> {
        let mut sum = 0.0;
        for b in &validation_batches {
            sum += b.loss(&model, baseline)?.to_scalar::<f32>()? as f64;
        }
        Ok(sum / validation_batches.len() as f64)
    };
    let baseline_loss = mean_loss(true)?;
    let vars = model.vars();
    let mut opt = candle_nn::AdamW::new(
        vars.clone(),
        candle_nn::ParamsAdamW {
            lr: config.learning_rate,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    for step in 0..config.steps {
        let cells = draw_cells(
            &patterns,
            config,
            mix64(config.seed ^ mix64(step as u64 ^ 0x5e7)),
            config.batch_cells,
        );
        let refs: Vec<&CellSample> = cells.iter().collect();
        let batch = Batch::of(&model, &refs, config.target_lines)?;
        let loss = batch.loss(&model, false)?;
        crate::train::clipped_step(&mut opt, &vars, &loss, config, step)?;
        if (step + 1) % config.report_every == 0 || step + 1 == config.steps {
            report(&LodProgress {
                step: step + 1,
                train_loss: loss.to_scalar::<f32>()? as f64,
                validation_loss: mean_loss(false)?,
                baseline_loss,
            });
        }
    }
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tensor_maps_equal_the_plain_ones() -> Result<(), TrainError> {
        // The training graph and the inference path compute the same maps from the same model.
        let model = LodModel::new(24, 7)?;
        let config = LodTrainingConfig {
            hidden: 24,
            steps: 1,
            batch_cells: 8,
            learning_rate: 1e-3,
            final_learning_rate: 1e-3,
            warmup_steps: 0,
            corpus_windows: 8,
            scale_range: [0.01, 1.0],
            level_weights: [1.0, 1.0, 1.0, 0.0],
            target_lines: 2,
            clip_norm: 1.0,
            report_every: 1,
            seed: 5,
        };
        let patterns = corpus::patterns(5, 8);
        let cells = draw_cells(&patterns, &config, 9, 6);
        for c in &cells {
            // The plain path: encode level 1 from voxels and aggregate up, decode, and average
            // each texel's lines as the training graph does.
            let code = plain_code(&model, c);
            let cell = model.decode(c.level, &c.frame, &[code])?;
            let lines = config.target_lines;
            let chords = texel_chords(&c.frame, lines);
            let per = lines * lines;
            let mut maps = vec![0.0f32; 2 * MAP * MAP];
            for tx in 0..MAP * MAP {
                let l = &chords[tx * per..][..per];
                maps[tx] = l
                    .iter()
                    .map(|&x| (-cell[0] * x * cell[1 + tx]).exp())
                    .sum::<f32>()
                    / per as f32;
                maps[MAP * MAP + tx] = l
                    .iter()
                    .map(|&x| {
                        if x > 0.0 {
                            cell[1 + MAP * MAP + tx]
                        } else {
                            1.0
                        }
                    })
                    .sum::<f32>()
                    / per as f32;
            }
            // The tensor path on this cell alone, with those maps as the target: zero loss.
            let mut with_target = c.clone();
            with_target.target = maps;
            let b = Batch::of(&model, &[&with_target], lines)?;
            let loss = b.loss(&model, false)?.to_scalar::<f32>()?;
            assert!(loss < 1e-4, "level {}: loss {loss}", c.level);
        }
        Ok(())
    }

    /// The code of a sample's cell by the inference path.
    fn plain_code(model: &LodModel, c: &CellSample) -> super::super::CellCode {
        let edge = 1usize << c.level;
        let at = |x: usize, y: usize, z: usize| c.voxels[x + edge * (y + edge * z)];
        // Level 1 codes on the grid of 2³ blocks, then up.
        let mut size = edge / 2;
        let mut codes: Vec<Option<super::super::CellCode>> = Vec::new();
        for bz in 0..size {
            for by in 0..size {
                for bx in 0..size {
                    let v: [f32; 8] = std::array::from_fn(|k| {
                        at(2 * bx + (k & 1), 2 * by + (k >> 1 & 1), 2 * bz + (k >> 2))
                    });
                    codes.push(if v.iter().any(|&x| x > 0.0) {
                        Some(model.encode_voxels(&[v]).unwrap()[0])
                    } else {
                        None
                    });
                }
            }
        }
        let mut level = 1;
        while size > 1 {
            level += 1;
            let half = size / 2;
            let mut up = Vec::new();
            for bz in 0..half {
                for by in 0..half {
                    for bx in 0..half {
                        let children: [Option<super::super::CellCode>; 8] =
                            std::array::from_fn(|k| {
                                codes[(2 * bx + (k & 1))
                                    + size * ((2 * by + (k >> 1 & 1)) + size * (2 * bz + (k >> 2)))]
                            });
                        up.push(if children.iter().any(Option::is_some) {
                            Some(model.aggregate(level, &children).unwrap())
                        } else {
                            None
                        });
                    }
                }
            }
            codes = up;
            size = half;
        }
        codes[0].expect("an occupied cell")
    }
}
