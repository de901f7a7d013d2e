//! The learned level-of-detail model: a latent per cell of `2^l` voxels, aggregated level by
//! level from the voxels, and a decoder that writes a cell's shadow maps for a direction.
//!
//! Why this shape (measured in BENCHMARKS.md, "Transmittance at a level of detail"):
//! - **The paper's encoder, per cell.** `f_σ` maps each voxel's optical depth `x = σ_t · h` to
//!   [`FEATURES`] numbers (a linear map of `[1, x, 1 − e^−x, 1 − e^−4x, 1 − e^−x/4]`), and one
//!   learned 2×2×2 aggregation `g_w` (a linear map of the eight children's latents, then tanh)
//!   builds each level from the one below: `w_l = g_w(w_{l−1})`, for levels 1 to [`TOP_LEVEL`].
//!   Each level's latent is rounded to 8 bits before the next level reads it, as stored, so a
//!   file that keeps one level can build the coarser ones exactly as memory does.
//! - **Beside it, what is exact.** Each cell also keeps its mean optical depth per voxel, the mean
//!   of its square and its occupied fraction ([`CellCode`]); they aggregate exactly.
//! - **A decoder conditioned on the direction, answering positions.** `f_τ` writes the cell's
//!   two maps across [`MAP`] × [`MAP`] texels of its shadow for the direction's frame (dominant
//!   axis and shears, [`ground_truth::shadow::Frame`]): a factor on the optical depth of the lines
//!   through each texel, and the clear fraction of those lines. It is bilinear, as projection is:
//!   a content network reads the latent, the statistics and the level into `H` features of the
//!   cell (independent of the direction), a frame network reads the frame and the level into an
//!   `(H + 1) × 128` matrix (independent of the cell), and the maps are their product. So a
//!   direction costs one frame network and one matrix product over all cells, and a beam's entry
//!   position and width select texels ([`ground_truth::shadow`]): one decode per cell and
//!   direction serves every beam of a view.
//! - **Exact where the cell is uniform.** The decoder corrects a non-learned baseline: a uniform
//!   cell's optical depth along each texel's mean chord. The correction of the depth is
//!   `exp(η · r)`, `η = 1 − mean² / mean square` (0 for a uniform cell), and the clear fraction is
//!   `(1 − occupied) · sigmoid(·)`, so a uniform cell — a solid's interior, a cloud's plateau —
//!   is answered by the baseline whatever the network says, and errors cannot pile up along the
//!   many uniform cells a long line crosses.

pub mod train;

use crate::brick::{Mlp3, PlainMlp3};
use crate::model::ModelError;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap, linear};
use ground_truth::shadow::{Frame, MAP, MAP_VALUES};
use ndarray::{Array1, Array2};
use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

/// Learned latent numbers per cell.
pub const FEATURES: usize = 16;
/// The coarsest level the model encodes (cells of 16³ voxels); wider beams walk it.
pub const TOP_LEVEL: u32 = 4;
/// Features `f_σ` reads per voxel.
const SIGMA_FEATURES: usize = 5;
/// What the content network reads of a cell: the latent, three statistics, the level (one-hot).
const CONTENT_INPUT: usize = FEATURES + 3 + TOP_LEVEL as usize;
/// Frequencies of the shears' Fourier features.
const FOURIER: usize = 4;
/// What the frame network reads of a direction and a level: the dominant axis (one-hot), the
/// level (one-hot), the shears and their magnitudes, and `sin, cos(π k s)` of each shear.
const FRAME_INPUT: usize = 3 + TOP_LEVEL as usize + 4 + 4 * FOURIER;
/// The bound of the depth correction's exponent.
const CORRECTION: f32 = 10.0;
/// Numbers per decoded cell ([`LodModel::decode`]): its optical depth per cell edge, then per
/// texel the factor on the depth along a line, then per texel the clear fraction of the lines
/// that meet it.
pub const CELL_VALUES: usize = 1 + MAP_VALUES;
/// The file format tag.
const FORMAT: &str = "voxtau-lod-model-1";

/// What a level keeps of one occupied cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellCode {
    /// Mean optical depth per voxel (σ_t × voxel edge) over the cell's voxels (padding 0).
    pub mean: f32,
    /// The mean of its square.
    pub mean_square: f32,
    /// The fraction of the cell's voxels with σ_t > 0.
    pub occupied: f32,
    /// The learned latent, as stored (8 bits each, in [−1, 1]).
    pub latent: [f32; FEATURES],
}

/// Bytes of a stored [`CellCode`]: the mean as f32, the spread and the occupied fraction as
/// bytes, and the latent's bytes.
pub const STORED_BYTES: usize = 4 + 1 + 1 + FEATURES;

impl CellCode {
    /// The code as a file stores it ([`STORED_BYTES`], little endian).
    pub fn to_bytes(&self) -> [u8; STORED_BYTES] {
        let mut out = [0u8; STORED_BYTES];
        out[..4].copy_from_slice(&self.mean.to_le_bytes());
        out[4] = (self.spread() * 255.0).round() as u8;
        out[5] = (self.occupied.clamp(0.0, 1.0) * 255.0).round() as u8;
        for (o, &z) in out[6..].iter_mut().zip(&self.latent) {
            *o = latent_byte(z);
        }
        out
    }

    /// A code from its stored bytes, or `None` when its mean is not a finite number > 0.
    pub fn from_bytes(bytes: &[u8; STORED_BYTES]) -> Option<CellCode> {
        let mean = f32::from_le_bytes(bytes[..4].try_into().expect("4 bytes"));
        if !(mean > 0.0 && mean.is_finite()) {
            return None;
        }
        let spread = bytes[4] as f32 / 255.0;
        let mean_square = if spread >= 1.0 {
            f32::MAX
        } else {
            ((mean as f64).powi(2) / (1.0 - spread as f64)).min(f32::MAX as f64) as f32
        };
        Some(CellCode {
            mean,
            mean_square,
            occupied: bytes[5] as f32 / 255.0,
            latent: std::array::from_fn(|f| latent_of_byte(bytes[6 + f])),
        })
    }

    /// The code rounded as a file stores it, so memory and files answer alike.
    pub fn stored(&self) -> CellCode {
        Self::from_bytes(&self.to_bytes()).unwrap_or(*self)
    }

    /// `1 − mean² / mean square` in [0, 1]: 0 for a uniform cell (below 10⁻⁵, the rounding of
    /// the two means, it is 0), `1 − occupied` for a cell of one σ.
    pub fn spread(&self) -> f32 {
        if self.mean_square <= 0.0 {
            return 0.0;
        }
        let m = self.mean as f64;
        let s = (1.0 - m * m / self.mean_square as f64).clamp(0.0, 1.0);
        if s < 1e-5 { 0.0 } else { s as f32 }
    }
}

/// The features `f_σ` reads of a voxel of optical depth `x` (σ_t × voxel edge): zeros for an
/// empty voxel.
pub fn sigma_features(x: f32) -> [f32; SIGMA_FEATURES] {
    if x.is_nan() || x <= 0.0 {
        return [0.0; SIGMA_FEATURES];
    }
    [
        1.0,
        x,
        -(-x).exp_m1(),
        -(-4.0 * x).exp_m1(),
        -(-0.25 * x).exp_m1(),
    ]
}

/// A latent number as stored: 8 bits over [−1, 1].
pub fn quantise(z: f32) -> f32 {
    ((z.clamp(-1.0, 1.0) + 1.0) * 127.5).round() / 127.5 - 1.0
}

/// The byte a latent number is stored as.
pub fn latent_byte(z: f32) -> u8 {
    ((z.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as u8
}

/// The latent number a stored byte holds.
pub fn latent_of_byte(b: u8) -> f32 {
    b as f32 / 127.5 - 1.0
}

/// The position of voxel `v` (cell-local) in the Morton order of a cell of `2^level` voxels:
/// the lowest three bits pick the voxel in its 2×2×2 block (x fastest), the next three the
/// block in its parent, and so on, so each level's children are consecutive.
pub fn morton(v: [usize; 3], level: u32) -> usize {
    let mut m = 0;
    for k in 0..level {
        let bit = |c: usize| (c >> k) & 1;
        m |= (bit(v[0]) | bit(v[1]) << 1 | bit(v[2]) << 2) << (3 * k);
    }
    m
}

/// The learned level-of-detail model and its variables.
pub struct LodModel {
    /// Width of the decoder's hidden layers.
    pub hidden: usize,
    vars: VarMap,
    device: Device,
    sigma: Linear,
    aggregate: Linear,
    content: Mlp3,
    frames: Mlp3,
    plain: OnceLock<Plain>,
}

/// The weights as plain matrices, for inference without tensors.
struct Plain {
    sigma: (Array2<f32>, Array1<f32>),
    aggregate: (Array2<f32>, Array1<f32>),
    content: PlainMlp3,
    frames: PlainMlp3,
    /// Per level (index 0 = level 1), the latent of an empty cell.
    empty: Vec<[f32; FEATURES]>,
}

fn plain_linear(l: &Linear) -> candle_core::Result<(Array2<f32>, Array1<f32>)> {
    let (out, input) = l.weight().dims2()?;
    let w = l
        .weight()
        .t()?
        .contiguous()?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let b = match l.bias() {
        Some(b) => b.to_vec1::<f32>()?,
        None => vec![0.0; out],
    };
    let w = Array2::from_shape_vec((input, out), w)
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    Ok((w, Array1::from(b)))
}

/// A decoder's raw outputs (`raw`, [`MAP_VALUES`] numbers) as a decoded cell (`out`,
/// [`CELL_VALUES`]): the cell's optical depth per cell edge `depth`; per texel the factor
/// `e^(η·r)` on it (`r` bounded by ±10, `η` the cell's spread); per texel the clear fraction
/// `g·sigmoid(r')` of the lines that meet the cell (`g` the clear gate, [`clear_gate`]). A line of
/// chord `ℓ` (cell edges) through the cell then transmits `exp(−depth·ℓ·factor)`, and is clear
/// with the clear fraction (both 1 for a line that misses the cell).
fn finish_cell(raw: &[f32], out: &mut [f32], depth: f32, spread: f32, gate: f32) {
    let n = MAP * MAP;
    out[0] = depth;
    for t in 0..n {
        let r = CORRECTION * (raw[t] / CORRECTION).tanh();
        out[1 + t] = (spread * r).exp();
        out[1 + n + t] = gate / (1.0 + (-raw[n + t]).exp());
    }
}

impl LodModel {
    fn build(hidden: usize) -> Result<Self, ModelError> {
        if !(1..=1024).contains(&hidden) {
            return Err(ModelError::InvalidConfig {
                field: "hidden",
                value: hidden.to_string(),
                requirement: "it must lie in 1..=1024",
            });
        }
        let vars = VarMap::new();
        let device = Device::Cpu;
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &device);
        let sigma = linear(SIGMA_FEATURES, FEATURES, vb.pp("f_sigma"))?;
        let aggregate = linear(8 * FEATURES, FEATURES, vb.pp("g_w"))?;
        let content = Mlp3::new([CONTENT_INPUT, hidden, hidden], vb.pp("f_tau_content"))?;
        let frames = Mlp3::new(
            [FRAME_INPUT, hidden, (hidden + 1) * MAP_VALUES],
            vb.pp("f_tau_frame"),
        )?;
        Ok(Self {
            hidden,
            vars,
            device,
            sigma,
            aggregate,
            content,
            frames,
            plain: OnceLock::new(),
        })
    }

    /// A freshly initialised model, the same for the same `hidden` and `seed` everywhere: weights
    /// normal with variance 2/fan-in (a seeded generator in name order), biases zero, and `g_w`
    /// the mean of the eight children's latents plus that noise scaled by 0.1.
    pub fn new(hidden: usize, seed: u64) -> Result<Self, ModelError> {
        let model = Self::build(hidden)?;
        let mut rng = voxel_grid::random::SplitMix64::new(seed);
        for (name, var) in model.sorted_vars() {
            let dims = var.dims().to_vec();
            let count: usize = dims.iter().product();
            let mut values: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; count]
            } else {
                let std = (2.0 / dims[1] as f64).sqrt();
                (0..count)
                    .map(|_| {
                        let (u, v) = (1.0 - rng.next_f64(), rng.next_f64());
                        (std * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
                    })
                    .collect()
            };
            if name == "g_w.weight" {
                // [out F, in 8F]: child k's feature f at column k·F + f.
                for (i, w) in values.iter_mut().enumerate() {
                    let (out, input) = (i / (8 * FEATURES), i % (8 * FEATURES));
                    *w = 0.1 * *w
                        + if input % FEATURES == out {
                            1.0 / 8.0
                        } else {
                            0.0
                        };
                }
            }
            var.set(&Tensor::from_vec(values, dims, &model.device)?)?;
        }
        Ok(model)
    }

    fn sorted_vars(&self) -> Vec<(String, candle_core::Var)> {
        crate::brick::sorted_vars(&self.vars)
    }

    /// The trainable variables.
    pub(crate) fn vars(&self) -> Vec<candle_core::Var> {
        self.sorted_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// A hash of the weights (their names, shapes and f32 bits): what a file's stored codes name
    /// as the model that can read them.
    pub fn hash(&self) -> Result<u64, ModelError> {
        let mut h = 0x6c6f_645f_6d6f_6465u64;
        for (name, var) in self.sorted_vars() {
            for b in name.bytes() {
                h = voxel_grid::random::mix64(h ^ b as u64);
            }
            for v in var.as_tensor().flatten_all()?.to_vec1::<f32>()? {
                h = voxel_grid::random::mix64(h ^ v.to_bits() as u64);
            }
        }
        Ok(h)
    }

    /// Bytes of the stored weights (f32).
    pub fn weight_bytes(&self) -> usize {
        self.sorted_vars()
            .iter()
            .map(|(_, v)| v.elem_count() * 4)
            .sum()
    }

    /// The latents `[n, F]` of `n` cells of level `level` from the features of their voxels in
    /// Morton order (`[n · 8^level, 5]`), each level rounded to 8 bits on the forward pass (the
    /// identity on the backward one).
    pub(crate) fn encode_tensor(
        &self,
        features: &Tensor,
        level: u32,
    ) -> candle_core::Result<Tensor> {
        let mut h = self.sigma.forward(features)?;
        for _ in 0..level {
            let rows = h.dims()[0] / 8;
            h = self
                .aggregate
                .forward(&h.reshape((rows, 8 * FEATURES))?)?
                .tanh()?;
            let stored = ((h.affine(127.5, 127.5)?.round()?.affine(1.0 / 127.5, -1.0))? - &h)?;
            h = (stored.detach() + &h)?;
        }
        Ok(h)
    }

    /// The decoder's raw outputs `[n, 128]` from the content `[n, CONTENT_INPUT]` and frame
    /// `[n, FRAME_INPUT]` inputs of each row.
    pub(crate) fn decode_tensor(
        &self,
        content: &Tensor,
        frames: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let n = content.dims()[0];
        let h = self.content.forward(content)?;
        let h = Tensor::cat(&[&h, &Tensor::ones((n, 1), DType::F32, &self.device)?], 1)?;
        let k = self
            .frames
            .forward(frames)?
            .reshape((n, self.hidden + 1, MAP_VALUES))?;
        h.unsqueeze(1)?.matmul(&k)?.squeeze(1)
    }

    fn plain(&self) -> Result<&Plain, ModelError> {
        if let Some(p) = self.plain.get() {
            return Ok(p);
        }
        let sigma = plain_linear(&self.sigma)?;
        let aggregate = plain_linear(&self.aggregate)?;
        let content = self.content.plain()?;
        let frames = self.frames.plain()?;
        // The latent of an empty cell, level by level.
        let mut empty = Vec::new();
        let mut below = sigma.1.to_vec();
        for _ in 1..=TOP_LEVEL {
            let children: Vec<f32> = (0..8).flat_map(|_| below.iter().copied()).collect();
            let z = aggregate_row(&aggregate, &children);
            empty.push(z);
            below = z.to_vec();
        }
        let _ = self.plain.set(Plain {
            sigma,
            aggregate,
            content,
            frames,
            empty,
        });
        Ok(self.plain.get().expect("just set"))
    }

    /// The latent of an empty cell of `level` (1 ..= [`TOP_LEVEL`]).
    pub fn empty_latent(&self, level: u32) -> Result<[f32; FEATURES], ModelError> {
        Ok(self.plain()?.empty[level as usize - 1])
    }

    /// The codes of level-1 cells from their eight voxels' optical depths (σ_t × voxel edge, x
    /// fastest in the 2×2×2 block).
    pub fn encode_voxels(&self, cells: &[[f32; 8]]) -> Result<Vec<CellCode>, ModelError> {
        let p = self.plain()?;
        Ok(cells
            .iter()
            .map(|voxels| {
                let mut children = [0.0f32; 8 * FEATURES];
                for (k, &x) in voxels.iter().enumerate() {
                    let phi = sigma_features(x);
                    for f in 0..FEATURES {
                        let mut v = p.sigma.1[f];
                        for (i, &q) in phi.iter().enumerate() {
                            v += q * p.sigma.0[[i, f]];
                        }
                        children[k * FEATURES + f] = v;
                    }
                }
                let n = 8.0;
                CellCode {
                    mean: voxels.iter().sum::<f32>() / n,
                    mean_square: voxels.iter().map(|x| x * x).sum::<f32>() / n,
                    occupied: voxels.iter().filter(|&&x| x > 0.0).count() as f32 / n,
                    latent: aggregate_row(&p.aggregate, &children),
                }
            })
            .collect())
    }

    /// The code of a cell from its eight children's (x fastest; `None` for an empty child) at
    /// `level − 1`, for `level` in 2 ..= [`TOP_LEVEL`].
    pub fn aggregate(
        &self,
        level: u32,
        children: &[Option<CellCode>; 8],
    ) -> Result<CellCode, ModelError> {
        let p = self.plain()?;
        let empty = p.empty[level as usize - 2];
        let mut rows = [0.0f32; 8 * FEATURES];
        let (mut mean, mut square, mut occupied) = (0.0f32, 0.0f32, 0.0f32);
        for (k, c) in children.iter().enumerate() {
            let latent = match c {
                Some(c) => {
                    mean += c.mean;
                    square += c.mean_square;
                    occupied += c.occupied;
                    c.latent
                }
                None => empty,
            };
            rows[k * FEATURES..][..FEATURES].copy_from_slice(&latent);
        }
        Ok(CellCode {
            mean: mean / 8.0,
            mean_square: square / 8.0,
            occupied: occupied / 8.0,
            latent: aggregate_row(&p.aggregate, &rows),
        })
    }

    /// The decoded cells of `codes` (cells of `level`) for `frame`: [`CELL_VALUES`] numbers
    /// each ([`finish_cell`]).
    pub fn decode(
        &self,
        level: u32,
        frame: &Frame,
        codes: &[CellCode],
    ) -> Result<Vec<f32>, ModelError> {
        let p = self.plain()?;
        let mut rows = Vec::with_capacity(codes.len() * CONTENT_INPUT);
        for c in codes {
            rows.extend_from_slice(&content_input(c, level));
        }
        let h = p.content.forward(rows, CONTENT_INPUT);
        // The frame network's matrix: `hidden` rows of weights, then the bias row.
        let mut k = p
            .frames
            .forward(frame_input(frame, level).to_vec(), FRAME_INPUT);
        let b = Array1::from(k.split_off(self.hidden * MAP_VALUES));
        let w = Array2::from_shape_vec((self.hidden, MAP_VALUES), k)
            .expect("the frame network writes (hidden + 1) × 128 numbers");
        let h = Array2::from_shape_vec((codes.len(), self.hidden), h)
            .expect("the content network writes hidden numbers per cell");
        let raw = (h.dot(&w) + b).into_raw_vec_and_offset().0;
        let edge = (1u32 << level) as f32;
        let mut out = vec![0.0f32; codes.len() * CELL_VALUES];
        for ((raw, cell), c) in raw
            .chunks(MAP_VALUES)
            .zip(out.chunks_mut(CELL_VALUES))
            .zip(codes)
        {
            finish_cell(raw, cell, c.mean * edge, c.spread(), clear_gate(c.occupied));
        }
        if let Some(bad) = out.iter().find(|v| !v.is_finite()) {
            return Err(ModelError::NonFiniteOutput {
                optical_depth: *bad,
                logit: f32::NAN,
            });
        }
        Ok(out)
    }

    /// Saves the weights to a safetensors file (tagged as a level-of-detail model), atomically.
    pub fn save(&self, path: &Path, extra: &[(&str, String)]) -> Result<(), ModelError> {
        let vars = self.sorted_vars();
        let mut metadata = HashMap::from([
            ("format".to_owned(), FORMAT.to_owned()),
            ("hidden".to_owned(), self.hidden.to_string()),
            ("features".to_owned(), FEATURES.to_string()),
        ]);
        for (k, v) in extra {
            metadata.insert((*k).to_owned(), v.clone());
        }
        crate::model::save_weights(path, &vars, metadata)
    }

    /// Loads a file written by [`LodModel::save`].
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let bytes = crate::model::read_model_file(path)?;
        Self::from_bytes(&bytes, path)
    }

    /// A model from the bytes of a saved file; `path` names it in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, ModelError> {
        let bad = crate::model::bad_model_file(path);
        let info = crate::model::safetensors_metadata(bytes, &bad)?;
        if info.get("format").map(String::as_str) != Some(FORMAT) {
            return Err(bad(format!("no {FORMAT} format tag in its metadata")));
        }
        let hidden: usize = info
            .get("hidden")
            .and_then(|h| h.parse().ok())
            .ok_or_else(|| bad("no hidden width in its metadata".to_owned()))?;
        if info.get("features").and_then(|f| f.parse::<usize>().ok()) != Some(FEATURES) {
            return Err(bad(format!(
                "its latent is not of the {FEATURES} numbers this build reads"
            )));
        }
        let model = Self::build(hidden).map_err(|e| bad(e.to_string()))?;
        crate::model::load_weights(
            bytes,
            &model.device,
            model.sorted_vars(),
            "a level-of-detail model",
            hidden,
            &bad,
        )?;
        Ok(model)
    }
}

/// How far a cell's lines may pass clear: 0 for a full cell (every line meets medium), 1 once
/// a 64th of it is empty.
pub fn clear_gate(occupied: f32) -> f32 {
    (64.0 * (1.0 - occupied)).clamp(0.0, 1.0)
}

/// `g_w` on one row of eight children's latents: tanh of the linear map, rounded to 8 bits.
fn aggregate_row(aggregate: &(Array2<f32>, Array1<f32>), children: &[f32]) -> [f32; FEATURES] {
    let mut out = [0.0f32; FEATURES];
    for (f, o) in out.iter_mut().enumerate() {
        let mut v = aggregate.1[f];
        for (i, &c) in children.iter().enumerate() {
            v += c * aggregate.0[[i, f]];
        }
        *o = quantise(v.tanh());
    }
    out
}

/// The content network's inputs for a cell of `level`.
fn content_input(c: &CellCode, level: u32) -> [f32; CONTENT_INPUT] {
    let mut row = [0.0f32; CONTENT_INPUT];
    row[..FEATURES].copy_from_slice(&c.latent);
    let edge = (1u32 << level) as f32;
    row[FEATURES] = (c.mean * edge).max(1e-12).ln() / 4.0;
    row[FEATURES + 1] = c.occupied;
    row[FEATURES + 2] = c.spread();
    row[FEATURES + 3 + level as usize - 1] = 1.0;
    row
}

/// The frame network's inputs for a frame and a level.
fn frame_input(frame: &Frame, level: u32) -> [f32; FRAME_INPUT] {
    let mut row = [0.0f32; FRAME_INPUT];
    row[frame.axis] = 1.0;
    row[3 + level as usize - 1] = 1.0;
    let mut at = 3 + TOP_LEVEL as usize;
    for s in frame.shear {
        row[at] = s as f32;
        row[at + 1] = s.abs() as f32;
        at += 2;
    }
    for s in frame.shear {
        for k in 1..=FOURIER {
            let a = std::f64::consts::PI * k as f64 * s;
            row[at] = a.sin() as f32;
            row[at + 1] = a.cos() as f32;
            at += 2;
        }
    }
    row
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_order_keeps_children_together() {
        assert_eq!(morton([1, 0, 0], 1), 1);
        assert_eq!(morton([0, 1, 1], 1), 6);
        assert_eq!(morton([2, 0, 0], 2), 8);
        assert_eq!(morton([3, 3, 3], 2), 63);
        let mut seen = vec![false; 512];
        for z in 0..8 {
            for y in 0..8 {
                for x in 0..8 {
                    seen[morton([x, y, z], 3)] = true;
                }
            }
        }
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn quantisation_is_eight_bits_and_round_trips() {
        for b in 0..=255u8 {
            assert_eq!(latent_byte(latent_of_byte(b)), b);
            assert_eq!(quantise(latent_of_byte(b)), latent_of_byte(b));
        }
        assert_eq!(quantise(2.0), 1.0);
    }

    #[test]
    fn a_uniform_cell_is_answered_by_the_baseline_whatever_the_network_says() {
        // A full uniform cell: every line transmits e^(−σ·chord) and none is clear.
        let model = LodModel::new(16, 3).unwrap();
        let frame = Frame::of(ground_truth::DVec3::new(0.3, -0.4, 0.87).normalize());
        let cells = vec![[0.02f32; 8]; 2];
        let codes = model.encode_voxels(&cells).unwrap();
        assert_eq!(codes[0].spread(), 0.0);
        let cell = model.decode(1, &frame, &codes).unwrap();
        assert!((cell[0] - 0.04).abs() < 1e-8);
        assert!(cell[1..1 + MAP * MAP].iter().all(|&f| f == 1.0));
        assert!(cell[1 + MAP * MAP..CELL_VALUES].iter().all(|&c| c == 0.0));
    }
}
