//! Training: AdamW on L1(τ) + w·BCE(M), with gradient clipping, a NaN guard, a validation split
//! and checkpoints.
//!
//! - **Loss.** The mean absolute error of τ — the metric the model is judged by (wMAPE is a
//!   weighted L1) and, unlike a squared error, not dominated by the few opaque rays where τ ≈ 0
//!   or the clear ones where τ ≈ 1, so small τ still pull — plus `occlusion_weight` times the
//!   binary cross-entropy of the occlusion logit.
//! - **Weight decay** is a choice, not candle's 0.01 default: the config says it (the shipped
//!   configs use 0, because the latent is a code of the grid and shrinking it biases every optical
//!   depth low).
//! - **Batches.** Each step takes one cube size in turn, `batch_volumes` training volumes of it
//!   and `queries_per_volume` of each volume's queries, all drawn from a generator seeded by
//!   `(seed, step)`: a run is deterministic for a seed and thread count, and a resumed run sees the
//!   same batches from its step on (Adam's moments restart; the checkpoint keeps weights and step).
//! - **Validation.** Volumes whose global index has `index % 100 < validation_percent` are never
//!   trained on; the validation loss is the same loss over all their queries.

use crate::dataset::{DatasetError, SizeBlock, read_shard};
use crate::model::{Model, ModelConfig, ModelError};
use candle_core::{Tensor, Var};
use candle_nn::Optimizer;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use voxel_grid::random::{SplitMix64, mix64};

/// Errors from training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("cannot read config '{path}': {source}")]
    /// The config file cannot be read.
    ConfigRead {
        /// The file.
        path: PathBuf,
        #[source]
        /// The cause.
        source: std::io::Error,
    },
    #[error("config '{path}' is not a valid config file: {source}")]
    /// The config file is not valid TOML of the expected tables.
    ConfigSyntax {
        /// The file.
        path: PathBuf,
        #[source]
        /// The parser's error.
        source: Box<toml::de::Error>,
    },
    #[error("config '{path}': [training] {field} = {value} is invalid: {requirement}")]
    /// A `[training]` value out of its range.
    ConfigValue {
        /// The file.
        path: PathBuf,
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        requirement: &'static str,
    },
    #[error("config '{path}': {source}")]
    /// The `[model]` table is invalid.
    ConfigModel {
        /// The file.
        path: PathBuf,
        #[source]
        /// Why.
        source: Box<ModelError>,
    },
    #[error(
        "checkpoint '{checkpoint}' was made with another [{table}] table than the config's; resume with the config it was made with, or start afresh without --resume"
    )]
    /// `--resume` with a config the checkpoint was not made with.
    ResumeMismatch {
        /// The checkpoint.
        checkpoint: PathBuf,
        /// The table that differs.
        table: &'static str,
    },
    #[error("'{path}' holds no finished dataset shard (folders with a manifest.json)")]
    /// A folder without finished shards.
    NoData {
        /// The file or folder.
        path: PathBuf,
    },
    #[error("the dataset has no {what} volumes; change validation_percent or generate more")]
    /// The validation split leaves one side empty.
    EmptySplit {
        /// What it counts.
        what: &'static str,
    },
    #[error("training diverged at step {step}: the {what} is {value}")]
    /// The loss or the gradient stopped being finite.
    Diverged {
        /// The step.
        step: usize,
        /// Which quantity.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    #[error(
        "the {readout} readout has nothing to train: it is the non-learned linear code (use it with --method linear; train the lattice or mlp readout)"
    )]
    /// A config whose model has no trainable weights.
    NothingToTrain {
        /// The readout.
        readout: &'static str,
    },
    #[error(transparent)]
    /// A dataset error.
    Dataset(#[from] DatasetError),
    #[error("a dataset volume is not a valid grid: {0}")]
    /// A dataset volume that is not a valid grid.
    Grid(#[from] voxel_grid::GridError),
    #[error("scoring failed: {0}")]
    /// Scoring failed.
    Metric(#[from] metrics::MetricError),
    #[error(transparent)]
    /// A model error.
    Model(#[from] ModelError),
}

impl TrainError {
    /// Whether the input (a config, a dataset, a checkpoint) is at fault. A run that diverges
    /// from valid input is not.
    pub fn is_bad_input(&self) -> bool {
        match self {
            TrainError::Diverged { .. } | TrainError::Metric(_) => false,
            TrainError::Dataset(e) => e.is_bad_input(),
            TrainError::Model(e) => e.is_bad_input(),
            _ => true,
        }
    }
}

impl From<candle_core::Error> for TrainError {
    fn from(e: candle_core::Error) -> Self {
        TrainError::Model(ModelError::Candle(e))
    }
}

/// The `[training]` table of a config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// AdamW's learning rate.
    pub learning_rate: f64,
    /// AdamW's weight decay.
    pub weight_decay: f64,
    /// Volumes per batch.
    pub batch_volumes: usize,
    /// Queries per volume per batch.
    pub queries_per_volume: usize,
    /// Percent of volumes (by global index) held out for validation.
    pub validation_percent: u64,
    /// Largest global gradient norm; larger gradients are scaled down to it.
    pub clip_norm: f64,
    /// Weight of the occlusion loss beside L1(τ).
    pub occlusion_weight: f64,
    /// Steps between validation and checkpoints.
    pub checkpoint_every: usize,
    /// Seed of the initial weights and of every batch.
    pub seed: u64,
    /// Weight of a loss on the optical depth beside L1(τ): the mean squared relative error
    /// `((od̂ − od)/(1 + od))²` of the unclamped optical depth, where the readout has one. L1(τ)
    /// alone has a gradient of constant size at its optimum, and Adam random-walks there.
    #[serde(default)]
    pub optical_depth_weight: f64,
    /// Steps over which the learning rate rises linearly from zero.
    #[serde(default)]
    pub warmup_steps: usize,
    /// The learning rate at the last step, reached by a cosine decay after the warm-up; the
    /// rate stays constant when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_learning_rate: Option<f64>,
    /// Weight of the lattice readout's self-consistency term ([`Model::consistency_loss`]) over
    /// `batch_volumes` composites of eight random latents of the batch.
    #[serde(default)]
    pub consistency_weight: f64,
}

/// What an optimiser step reads from a training config.
pub(crate) trait Schedule {
    /// The global gradient norm steps clip to.
    fn clip_norm(&self) -> f64;
    /// The learning rate at `step`.
    fn learning_rate_at(&self, step: usize) -> f64;
}

/// The learning rate at `step` of `steps`: linear warm-up over `warmup` steps to `start`, then
/// cosine decay to `end`.
pub(crate) fn warmup_cosine(step: usize, steps: usize, warmup: usize, start: f64, end: f64) -> f64 {
    if step < warmup {
        return start * (step + 1) as f64 / warmup as f64;
    }
    let span = steps.saturating_sub(warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    end + 0.5 * (start - end) * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// Checks the values of a [`warmup_cosine`] schedule a config file gives: a peak learning rate
/// in (0, 1], a final one in (0, peak], and a warm-up shorter than the run.
pub(crate) fn check_warmup_cosine(
    learning_rate: f64,
    final_learning_rate: f64,
    warmup_steps: usize,
    steps: usize,
) -> Result<(), TrainError> {
    let check = |ok, field, value: String, requirement| {
        crate::model::check_config_value(ok, field, value, requirement).map_err(TrainError::Model)
    };
    check(
        learning_rate.is_finite() && learning_rate > 0.0 && learning_rate <= 1.0,
        "learning_rate",
        learning_rate.to_string(),
        "it must lie in (0, 1]",
    )?;
    check(
        final_learning_rate.is_finite()
            && final_learning_rate > 0.0
            && final_learning_rate <= learning_rate,
        "final_learning_rate",
        final_learning_rate.to_string(),
        "it must lie in (0, learning_rate]",
    )?;
    check(
        warmup_steps < steps,
        "warmup_steps",
        warmup_steps.to_string(),
        "it must be below steps",
    )
}

impl TrainingConfig {
    /// The learning rate at `step`: linear warm-up, then cosine decay to the final rate (or
    /// constant without one).
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        let end = self.final_learning_rate.unwrap_or(self.learning_rate);
        warmup_cosine(step, self.steps, self.warmup_steps, self.learning_rate, end)
    }
}

impl Schedule for TrainingConfig {
    fn clip_norm(&self) -> f64 {
        self.clip_norm
    }
    fn learning_rate_at(&self, step: usize) -> f64 {
        TrainingConfig::learning_rate_at(self, step)
    }
}

/// A config file: `[model]` and `[training]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    /// The network.
    pub model: ModelConfig,
    /// How it is trained.
    pub training: TrainingConfig,
}

/// Reads and checks a TOML config file: the `[model]` table ([`ModelConfig::validate`]) and every
/// `[training]` value against its range.
pub fn read_config(path: &Path) -> Result<ConfigFile, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|source| TrainError::ConfigRead {
        path: path.to_owned(),
        source,
    })?;
    let config: ConfigFile = toml::from_str(&text).map_err(|source| TrainError::ConfigSyntax {
        path: path.to_owned(),
        source: Box::new(source),
    })?;
    config
        .model
        .validate()
        .map_err(|source| TrainError::ConfigModel {
            path: path.to_owned(),
            source: Box::new(source),
        })?;
    if config.model.readout == crate::model::Readout::Chord {
        return Err(TrainError::NothingToTrain { readout: "chord" });
    }
    config.training.validate(path)?;
    Ok(config)
}

impl TrainingConfig {
    /// Checks every value against its range; `path` names the config in errors.
    pub fn validate(&self, path: &Path) -> Result<(), TrainError> {
        let check = |ok: bool, field: &'static str, value: String, requirement: &'static str| {
            if ok {
                Ok(())
            } else {
                Err(TrainError::ConfigValue {
                    path: path.to_owned(),
                    field,
                    value,
                    requirement,
                })
            }
        };
        check(
            (1..=1_000_000_000).contains(&self.steps),
            "steps",
            self.steps.to_string(),
            "it must lie in 1..=1e9",
        )?;
        check(
            self.learning_rate > 0.0 && self.learning_rate <= 1.0,
            "learning_rate",
            self.learning_rate.to_string(),
            "it must lie in (0, 1]",
        )?;
        check(
            (0.0..=1.0).contains(&self.weight_decay),
            "weight_decay",
            self.weight_decay.to_string(),
            "it must lie in [0, 1]",
        )?;
        check(
            (1..=MAX_BATCH_VOLUMES).contains(&self.batch_volumes),
            "batch_volumes",
            self.batch_volumes.to_string(),
            "it must lie in 1..=4096",
        )?;
        check(
            (1..=65_536).contains(&self.queries_per_volume),
            "queries_per_volume",
            self.queries_per_volume.to_string(),
            "it must lie in 1..=65536",
        )?;
        check(
            self.validation_percent < 100,
            "validation_percent",
            self.validation_percent.to_string(),
            "it must be below 100",
        )?;
        check(
            self.clip_norm > 0.0 && self.clip_norm <= 1e6,
            "clip_norm",
            self.clip_norm.to_string(),
            "it must lie in (0, 1e6]",
        )?;
        check(
            (0.0..=1000.0).contains(&self.occlusion_weight),
            "occlusion_weight",
            self.occlusion_weight.to_string(),
            "it must lie in [0, 1000]",
        )?;
        check(
            self.checkpoint_every >= 1,
            "checkpoint_every",
            self.checkpoint_every.to_string(),
            "it must be at least 1",
        )?;
        check(
            (0.0..=1000.0).contains(&self.optical_depth_weight),
            "optical_depth_weight",
            self.optical_depth_weight.to_string(),
            "it must lie in [0, 1000]",
        )?;
        check(
            (0.0..=1000.0).contains(&self.consistency_weight),
            "consistency_weight",
            self.consistency_weight.to_string(),
            "it must lie in [0, 1000]",
        )?;
        check(
            self.warmup_steps <= self.steps,
            "warmup_steps",
            self.warmup_steps.to_string(),
            "it must be at most steps",
        )?;
        if let Some(last) = self.final_learning_rate {
            check(
                last > 0.0 && last <= self.learning_rate,
                "final_learning_rate",
                last.to_string(),
                "it must lie in (0, learning_rate]",
            )?;
        }
        Ok(())
    }
}

/// The most volumes in one training batch.
pub const MAX_BATCH_VOLUMES: usize = 4096;

/// The files a dataset folder's finished shards consist of (what [`load_dataset`] reads), so a
/// caller can make sure it writes none of them.
pub fn dataset_files(root: &Path) -> Result<Vec<PathBuf>, TrainError> {
    let mut files = Vec::new();
    for dir in shard_dirs(root)? {
        if let Ok(entries) = std::fs::read_dir(&dir) {
            files.extend(entries.flatten().map(|e| e.path()).filter(|p| p.is_file()));
        }
    }
    Ok(files)
}

/// The finished shard folders of a dataset folder (or the folder itself, if it is one), sorted.
fn shard_dirs(root: &Path) -> Result<Vec<PathBuf>, TrainError> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|_| TrainError::NoData {
            path: root.to_owned(),
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("manifest.json").is_file())
        .collect();
    if root.join("manifest.json").is_file() {
        dirs.push(root.to_owned());
    }
    dirs.sort();
    if dirs.is_empty() {
        return Err(TrainError::NoData {
            path: root.to_owned(),
        });
    }
    Ok(dirs)
}

/// All finished shards under a folder, merged by cube size.
pub fn load_dataset(root: &Path) -> Result<Vec<SizeBlock>, TrainError> {
    let mut merged: Vec<SizeBlock> = Vec::new();
    for dir in shard_dirs(root)? {
        let (_, blocks) = read_shard(&dir)?;
        for b in blocks {
            match merged.iter_mut().find(|m| m.size == b.size) {
                Some(m) => {
                    m.meta.extend(b.meta);
                    m.volumes.extend(b.volumes);
                    m.queries.extend(b.queries);
                    m.labels.extend(b.labels);
                }
                None => merged.push(b),
            }
        }
    }
    merged.sort_by_key(|b| b.size);
    Ok(merged)
}

/// Is the volume with this global index in the validation split?
pub fn is_validation(index: usize, percent: u64) -> bool {
    mix64(index as u64 ^ 0x7a11_da7e) % 100 < percent
}

/// A batch as tensors.
struct Batch {
    sigma: Vec<f32>,
    size: usize,
    volume: Tensor,
    angles: Tensor,
    entry: Tensor,
    tau: Tensor,
    occluded: Tensor,
}

fn batch(
    block: &SizeBlock,
    volumes: &[usize],
    queries: &[Vec<usize>],
    device: &candle_core::Device,
) -> candle_core::Result<Batch> {
    let n3 = block.size.pow(3);
    let q_per = block.queries.len() / block.meta.len();
    let mut sigma = Vec::with_capacity(volumes.len() * n3);
    let (mut vol, mut ang, mut ent, mut tau, mut occ) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (slot, (&v, qs)) in volumes.iter().zip(queries).enumerate() {
        sigma.extend_from_slice(&block.volumes[v * n3..(v + 1) * n3]);
        for &q in qs {
            let query = &block.queries[v * q_per + q];
            let (t, m) = block.labels[v * q_per + q];
            vol.push(slot as u32);
            ang.extend([query.phi as f32, query.theta as f32]);
            ent.extend([
                query.entry.x as f32,
                query.entry.y as f32,
                query.entry.z as f32,
            ]);
            tau.push(t);
            occ.push(m as u8 as f32);
        }
    }
    let q = vol.len();
    Ok(Batch {
        sigma,
        size: block.size,
        volume: Tensor::from_vec(vol, q, device)?,
        angles: Tensor::from_vec(ang, (q, 2), device)?,
        entry: Tensor::from_vec(ent, (q, 3), device)?,
        tau: Tensor::from_vec(tau, q, device)?,
        occluded: Tensor::from_vec(occ, q, device)?,
    })
}

/// Binary cross-entropy of logits `x` against 0/1 targets `t`, as
/// `max(x, 0) − x·t + ln(1 + e^−|x|)`: finite for any logit (candle's version takes the log of a
/// saturated sigmoid and returns NaN once the model grows confident).
fn stable_bce_with_logits(x: &Tensor, t: &Tensor) -> candle_core::Result<Tensor> {
    let log_term = x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?;
    ((x.relu()? - (x * t)?)? + log_term)?.mean_all()
}

/// The loss of a batch: mean |τ̂ − τ| + w·BCE(M̂, M), and its two parts.
fn loss(
    model: &Model,
    b: &Batch,
    config: &TrainingConfig,
    children: &[u32],
) -> Result<(Tensor, f64, f64), TrainError> {
    let latents = model.encode(&b.sigma, b.size)?;
    let p = model.predict(&latents, &b.volume, &b.angles, &b.entry)?;
    let l1 = (p.tau()? - &b.tau)?.abs()?.mean_all()?;
    let bce = stable_bce_with_logits(&p.occlusion_logit, &b.occluded)?;
    let mut total = (&l1 + bce.affine(config.occlusion_weight, 0.0)?)?;
    if let (Some(raw), true) = (&p.raw_optical_depth, config.optical_depth_weight > 0.0) {
        // od = −ln τ of the labels (τ ≥ e^−28 in the domain, so finite).
        let od = b.tau.clamp(1e-30f32, 1.0f32)?.log()?.neg()?;
        let relative = ((raw - &od)? / od.affine(1.0, 1.0)?)?;
        let term = relative.sqr()?.mean_all()?;
        total = (total + term.affine(config.optical_depth_weight, 0.0)?)?;
    }
    if config.consistency_weight > 0.0
        && let Some(term) = model.consistency_loss(&latents, children)?
    {
        total = (total + term.affine(config.consistency_weight, 0.0)?)?;
    }
    Ok((
        total,
        l1.to_scalar::<f32>()? as f64,
        bce.to_scalar::<f32>()? as f64,
    ))
}

/// The mean |τ̂ − τ| over every query of the validation volumes (NaN when there are none).
pub fn validation_l1(
    model: &Model,
    config: &TrainingConfig,
    data: &[SizeBlock],
) -> Result<f64, TrainError> {
    let device = model.device().clone();
    let (mut sum, mut count) = (0.0, 0usize);
    for b in data {
        let vols: Vec<usize> = (0..b.meta.len())
            .filter(|&v| is_validation(b.meta[v].0, config.validation_percent))
            .collect();
        let q_per = b.queries.len() / b.meta.len();
        for chunk in vols.chunks(64) {
            let qs: Vec<Vec<usize>> = chunk.iter().map(|_| (0..q_per).collect()).collect();
            let batch = batch(b, chunk, &qs, &device)?;
            let (_, l1, _) = loss(model, &batch, config, &[])?;
            let n = chunk.len() * q_per;
            sum += l1 * n as f64;
            count += n;
        }
    }
    Ok(if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    })
}

/// What a training run reports per evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Steps done.
    pub step: usize,
    /// The last batch's L1(τ).
    pub train_l1: f64,
    /// L1(τ) over the validation volumes.
    pub validation_l1: f64,
}

/// One optimiser step on `loss`: refuses a non-finite loss or gradient norm
/// ([`TrainError::Diverged`]), clips the gradients to a global norm of `clip_norm` (candle has no
/// clipping built in) and steps at `learning_rate`.
pub(crate) fn clipped_step(
    opt: &mut candle_nn::AdamW,
    vars: &[Var],
    loss: &Tensor,
    schedule: &impl Schedule,
    step: usize,
) -> Result<(), TrainError> {
    let (clip_norm, learning_rate) = (schedule.clip_norm(), schedule.learning_rate_at(step));
    let value = loss.to_scalar::<f32>()? as f64;
    if !value.is_finite() {
        return Err(TrainError::Diverged {
            step,
            what: "loss",
            value,
        });
    }
    let mut grads = loss.backward()?;
    let mut norm2 = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            norm2 += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = norm2.sqrt();
    if !norm.is_finite() {
        return Err(TrainError::Diverged {
            step,
            what: "gradient norm",
            value: norm,
        });
    }
    if norm > clip_norm {
        let scale = clip_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), g.affine(scale, 0.0)?);
            }
        }
    }
    opt.set_learning_rate(learning_rate);
    opt.step(&grads)?;
    Ok(())
}

/// Trains `model` from step `start` to `config.steps`. `report` sees each step's training L1;
/// `checkpoint` is called every `checkpoint_every` steps and at the end with the validation L1.
pub fn train(
    model: &Model,
    config: &TrainingConfig,
    data: &[SizeBlock],
    start: usize,
    mut report: impl FnMut(usize, f64),
    mut checkpoint: impl FnMut(&Model, Progress) -> Result<(), TrainError>,
) -> Result<Progress, TrainError> {
    let split = |val: bool| -> Vec<Vec<usize>> {
        data.iter()
            .map(|b| {
                (0..b.meta.len())
                    .filter(|&v| is_validation(b.meta[v].0, config.validation_percent) == val)
                    .collect()
            })
            .collect()
    };
    let (train_sets, val_sets) = (split(false), split(true));
    // A batch's σ_t and its activations through g_w, with gradients, per level: ~16 copies.
    let largest = data.iter().map(|b| b.size.pow(3)).max().unwrap_or(1) as u128;
    voxel_grid::budget::check(
        format!("a training batch of {} volumes", config.batch_volumes),
        config.batch_volumes as u128 * largest * model.config.latent as u128 * 4 * 16,
    )
    .map_err(ModelError::from)?;
    let usable: Vec<usize> = (0..data.len())
        .filter(|&i| !train_sets[i].is_empty())
        .collect();
    if usable.is_empty() {
        return Err(TrainError::EmptySplit { what: "training" });
    }
    if config.validation_percent > 0 && val_sets.iter().all(|v| v.is_empty()) {
        return Err(TrainError::EmptySplit { what: "validation" });
    }
    let vars: Vec<Var> = model.trainable_vars();
    if vars.is_empty() {
        return Err(TrainError::NothingToTrain { readout: "chord" });
    }
    let mut opt = candle_nn::AdamW::new(
        vars.clone(),
        candle_nn::ParamsAdamW {
            lr: config.learning_rate,
            weight_decay: config.weight_decay,
            ..Default::default()
        },
    )?;
    let device = model.device().clone();
    let validate = |model: &Model| validation_l1(model, config, data);
    let mut last = Progress {
        step: start,
        train_l1: f64::NAN,
        validation_l1: f64::NAN,
    };
    for step in start..config.steps {
        let mut rng = SplitMix64::new(mix64(config.seed ^ mix64(step as u64)));
        let block_index = usable[step % usable.len()];
        let block = &data[block_index];
        let pool = &train_sets[block_index];
        let q_per = block.queries.len() / block.meta.len();
        let volumes: Vec<usize> = (0..config.batch_volumes)
            .map(|_| pool[rng.below(pool.len() as u64) as usize])
            .collect();
        let queries: Vec<Vec<usize>> = volumes
            .iter()
            .map(|_| {
                (0..config.queries_per_volume)
                    .map(|_| rng.below(q_per as u64) as usize)
                    .collect()
            })
            .collect();
        let b = batch(block, &volumes, &queries, &device)?;
        let children: Vec<u32> = (0..8 * config.batch_volumes)
            .map(|_| rng.below(config.batch_volumes as u64) as u32)
            .collect();
        let (total, l1, _) = loss(model, &b, config, &children)?;
        clipped_step(&mut opt, &vars, &total, config, step)?;
        report(step + 1, l1);
        last.train_l1 = l1;
        if (step + 1) % config.checkpoint_every == 0 || step + 1 == config.steps {
            last = Progress {
                step: step + 1,
                train_l1: l1,
                validation_l1: validate(model)?,
            };
            checkpoint(model, last)?;
        }
    }
    Ok(last)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetSpec, generate_shard};
    use crate::model::{Encoder, InputEncoding, Readout};

    fn tiny() -> ConfigFile {
        ConfigFile {
            model: ModelConfig {
                latent: 8,
                hidden: 32,
                encoder: Encoder::Linear,
                angle_encoding: InputEncoding::Fourier,
                position_encoding: InputEncoding::Fourier,
                frequencies: 3,
                readout: Readout::Mlp,
                lattice: None,
            },
            training: TrainingConfig {
                steps: 150,
                learning_rate: 3e-3,
                weight_decay: 0.0,
                batch_volumes: 8,
                queries_per_volume: 16,
                validation_percent: 20,
                clip_norm: 1.0,
                occlusion_weight: 0.1,
                checkpoint_every: 50,
                seed: 9,
                optical_depth_weight: 0.0,
                warmup_steps: 0,
                final_learning_rate: None,
                consistency_weight: 0.0,
            },
        }
    }

    #[test]
    fn training_lowers_the_validation_loss_deterministically() -> Result<(), TrainError> {
        let spec = DatasetSpec {
            sizes: vec![1, 2],
            volumes: 64,
            queries_per_volume: 32,
            seed: 2,
        };
        let data = generate_shard(&spec, (0, 1), &|_| {})?;
        let cfg = tiny();
        let untrained = validation_l1(
            &Model::new(cfg.model.clone(), cfg.training.seed)?,
            &cfg.training,
            &data,
        )?;
        let run = || -> Result<Vec<Progress>, TrainError> {
            let model = Model::new(cfg.model.clone(), cfg.training.seed)?;
            let mut seen = Vec::new();
            train(
                &model,
                &cfg.training,
                &data,
                0,
                |_, _| {},
                |_, p| {
                    seen.push(p);
                    Ok(())
                },
            )?;
            Ok(seen)
        };
        let first = run()?;
        assert_eq!(first.len(), 3);
        assert!(
            first[2].validation_l1 < 0.8 * untrained,
            "{untrained} → {first:?}"
        );
        assert_eq!(first, run()?, "same seed, same run");
        Ok(())
    }

    #[test]
    fn a_learned_lattice_model_beats_its_untrained_self_on_held_out_seeds_and_reloads_exactly()
    -> Result<(), TrainError> {
        // Every weight random at the start (linear f_σ and g_w, lattice readout), a few hundred
        // steps on sizes 1, 2 and 4 of seed 11, scored on seed 12 (never trained on).
        let spec = |seed| DatasetSpec {
            sizes: vec![1, 2, 4],
            volumes: 96,
            queries_per_volume: 32,
            seed,
        };
        let data = generate_shard(&spec(11), (0, 1), &|_| {})?;
        let held_out = generate_shard(&spec(12), (0, 1), &|_| {})?;
        let mut cfg = tiny();
        cfg.model = crate::model::tests::lattice_config(8, 2);
        cfg.training.steps = 300;
        cfg.training.checkpoint_every = 300;
        cfg.training.optical_depth_weight = 1.0;
        cfg.training.consistency_weight = 1.0;
        cfg.training.warmup_steps = 30;
        cfg.training.final_learning_rate = Some(1e-4);
        let held_out_wmape = |model: &Model| -> Result<Vec<f64>, TrainError> {
            let by_size = crate::eval::wmape_by_size(model, &held_out, |_| true)?;
            Ok(by_size.into_iter().map(|(_, w)| w).collect())
        };
        let model = Model::new(cfg.model.clone(), cfg.training.seed)?;
        let before = held_out_wmape(&model)?;
        train(&model, &cfg.training, &data, 0, |_, _| {}, |_, _| Ok(()))?;
        let after = held_out_wmape(&model)?;
        assert_eq!(before.len(), 3);
        // The stated margin: at least a third lower at every size (an 8-number code cannot hold
        // a 4³ grid, so size 4 falls least), and less than half on average.
        for (b, a) in before.iter().zip(&after) {
            assert!(*a < 0.65 * b, "held-out wMAPE {before:?} → {after:?}");
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(mean(&after) < 0.5 * mean(&before), "{before:?} → {after:?}");
        let dir = std::env::temp_dir().join(format!("voxtau-learned-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("learned.safetensors");
        model.save(&path)?;
        let back = Model::load(&path)?;
        for block in &held_out {
            assert_eq!(
                crate::eval::predictions(&model, block)?,
                crate::eval::predictions(&back, block)?
            );
        }
        Ok(())
    }

    #[test]
    fn the_chord_readout_is_refused_for_training() {
        let dir = std::env::temp_dir().join(format!("voxtau-chord-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("chord.toml");
        let text = toml::to_string(&tiny())
            .unwrap()
            .replace("readout = \"mlp\"", "readout = \"chord\"");
        assert!(text.contains("chord"));
        std::fs::write(&path, text).unwrap();
        assert!(matches!(
            read_config(&path),
            Err(TrainError::NothingToTrain { .. })
        ));
    }

    #[test]
    fn bce_is_finite_and_right_for_extreme_logits() -> candle_core::Result<()> {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[100f32, -100.0, 0.0, 2.0], &dev)?;
        let t = Tensor::new(&[1f32, 0.0, 1.0, 0.0], &dev)?;
        let got = stable_bce_with_logits(&x, &t)?.to_scalar::<f32>()?;
        // −ln σ(100) ≈ 0, −ln(1 − σ(−100)) ≈ 0, −ln σ(0) = ln 2, −ln(1 − σ(2)) = ln(1 + e²).
        let expected = ((2f32).ln() + (1.0 + 2f32.exp()).ln()) / 4.0;
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
        Ok(())
    }

    #[test]
    fn configs_are_checked() {
        let dir = std::env::temp_dir().join(format!("voxtau-train-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("good.toml");
        std::fs::write(&good, toml::to_string(&tiny()).unwrap()).unwrap();
        assert_eq!(read_config(&good).unwrap(), tiny());
        let bad = dir.join("bad.toml");
        std::fs::write(
            &bad,
            toml::to_string(&tiny())
                .unwrap()
                .replace("latent = 8", "latent = 0"),
        )
        .unwrap();
        assert!(matches!(
            read_config(&bad),
            Err(TrainError::ConfigModel { source, .. })
                if matches!(*source, ModelError::InvalidConfig { field: "latent", .. })
        ));
        // Every [training] value has a range, hostile values among them.
        for (from, to, field) in [
            (
                "occlusion_weight = 0.1",
                "occlusion_weight = -1.0",
                "occlusion_weight",
            ),
            (
                "learning_rate = 0.003",
                "learning_rate = 1e30",
                "learning_rate",
            ),
            (
                "learning_rate = 0.003",
                "learning_rate = nan",
                "learning_rate",
            ),
            (
                "batch_volumes = 8",
                "batch_volumes = 1000000",
                "batch_volumes",
            ),
            ("clip_norm = 1.0", "clip_norm = inf", "clip_norm"),
            ("steps = 150", "steps = 0", "steps"),
            ("weight_decay = 0.0", "weight_decay = -0.5", "weight_decay"),
        ] {
            let text = toml::to_string(&tiny()).unwrap();
            assert!(text.contains(from), "{from} in {text}");
            let p = dir.join(format!("{field}.toml"));
            std::fs::write(&p, text.replace(from, to)).unwrap();
            match read_config(&p) {
                Err(TrainError::ConfigValue { field: f, .. }) => assert_eq!(f, field, "{to}"),
                other => panic!("{to}: {other:?}"),
            }
        }
        let unknown = dir.join("unknown.toml");
        std::fs::write(
            &unknown,
            toml::to_string(&tiny()).unwrap() + "\n[extra]\nx = 1\n",
        )
        .unwrap();
        assert!(matches!(
            read_config(&unknown),
            Err(TrainError::ConfigSyntax { .. })
        ));
    }
}
