//! The learned brick model: 8³ bricks stored as one number per 2×2×2 block and a learned decoder
//! that writes σ on the brick's own voxels, read by exact ray walks — the compositor's default
//! representation.
//!
//! Why this shape (measured in BENCHMARKS.md, "The learned brick model"):
//! - **One byte per 2×2×2 block.** A brick of 8³ voxels is stored as 64 numbers (8-bit) and one
//!   f32 σ scale: the bytes of the 4³ linear code. The default model's numbers are the blocks'
//!   mean σ ([`Encoder::BlockMean`]): the code then holds each block's σ mass exactly (to 8
//!   bits), which the compositor's occupancy masks put on the right voxels. A learned encoder
//!   ([`Encoder::Learned`], an MLP over the 4³ voxels around each block) decodes better on its own
//!   but loses that mass, and lost to block means once the compositor refines.
//! - **A learned decoder over the neighbours.** An MLP over the 3³ neighbouring numbers (across
//!   brick faces) writes the block's eight voxels, starting from trilinear interpolation and
//!   learning where the surface or the wisp sits — the residual on top of the linear code.
//! - **The decoder writes a field, not an answer per ray.** Its output is σ on the 8³ voxels
//!   (an occupancy logit and a density per voxel: σ = scale × density where the logit is
//!   positive, exactly zero elsewhere), so τ = exp(−ℓ·σ) along exact chords and M = "crosses a
//!   decoded voxel with σ > 0" are right for every direction by construction, and a brick is
//!   decoded once per scene, not once per ray.
//! - **Trained on what is measured.** The loss is the wMAPE of τ over random lines through
//!   bricks of the corpus ([`corpus`]) at σ scales spanning optically thin to opaque (σ_local
//!   0.02–100 per brick edge), with the numbers at 8 bits and the occupancy gate hard on the
//!   forward pass (straight-through gradients), plus a small occupancy cross-entropy; not a σ
//!   reconstruction error, which weighs every voxel alike.
//! - **Interpolation beside it.** [`interpolated_fields`] is the decoder's starting point alone
//!   (no learning) and [`conserve_block_mass`] scales a field to the masses block-mean codes
//!   store: the compositor reads each octant from whichever of the two answers its probe lines
//!   better, since on smooth media the decoder is no better than the interpolation.
//! - **Scale apart.** Patterns are normalised to peak 1 and the scale enters the networks as
//!   `ln σ_scale`, so one model covers every optical thickness; there is no domain to leave.

pub mod corpus;
pub mod train;

use crate::model::ModelError;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap, linear};
use ndarray::{Array1, Array2};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::LazyLock;

/// Voxels per brick edge.
pub const BRICK: usize = 8;
/// Voxels per brick.
pub const VOXELS: usize = BRICK * BRICK * BRICK;
/// Latent numbers per brick: one per 2×2×2 block.
pub const LATENT: usize = 64;
/// Bytes of one stored brick at `bits` per latent number: the numbers and the f32 σ scale.
pub fn code_bytes(bits: u8) -> usize {
    LATENT * bits as usize / 8 + 4
}

const ENCODER_INPUT: usize = 64 + 1;
const DECODER_INPUT: usize = 27 + 27 + 1;
const DECODER_OUTPUT: usize = 16;
/// `ln σ_scale` enters the networks divided by this.
const LOG_SCALE_UNIT: f64 = 4.0;
/// What the decoder writes on a scene's bricks (`n × 512`, slot order, voxels x fastest).
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedFields {
    /// σ_local (1/brick edge) of each voxel were it occupied: `scale × density`, finite, > 0.
    pub density: Vec<f32>,
    /// Whether the decoder calls the voxel occupied (its occupancy logit is positive).
    pub occupied: Vec<bool>,
}

impl DecodedFields {
    /// σ_local where the decoder calls a voxel occupied, exactly 0 elsewhere.
    pub fn gated(&self) -> Vec<f32> {
        self.density
            .iter()
            .zip(&self.occupied)
            .map(|(&d, &o)| if o { d } else { 0.0 })
            .collect()
    }
}

/// The file format tag.
const FORMAT: &str = "voxtau-brick-model-1";

/// Per voxel of a brick (x fastest), its place in the decoder's output order (block, then
/// x-fastest sub-voxel).
static SCATTER: LazyLock<Vec<u32>> = LazyLock::new(|| {
    (0..VOXELS)
        .map(|v| {
            let (x, y, z) = (v % 8, (v / 8) % 8, v / 64);
            let block = x / 2 + 4 * (y / 2 + 4 * (z / 2));
            let sub = (x & 1) + 2 * (y & 1) + 4 * (z & 1);
            (8 * block + sub) as u32
        })
        .collect()
});

/// A block's coordinates inside its brick, blocks x fastest.
fn block_coords(k: usize) -> [usize; 3] {
    [k % 4, (k / 4) % 4, k / 16]
}

/// The bricks of a scene as the networks read them: which bricks of the lattice are occupied (in
/// slot order) and each one's σ scale. Blocks read their neighbours across brick faces — the
/// encoder the voxels around each block, the decoder the numbers of the 3³ blocks around it
/// (converted to its own brick's scale); an empty brick reads as zeros, outside the lattice as
/// "outside" (a mask input).
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Bricks per axis.
    pub bricks: [usize; 3],
    /// Per brick of the lattice (x fastest), its slot, or `u32::MAX` when empty.
    pub slot: Vec<u32>,
    /// The occupied bricks' lattice indices, in slot order.
    pub occupied: Vec<usize>,
    /// Per slot, σ_local of the brick's densest voxel.
    pub scales: Vec<f32>,
}

impl Scene {
    /// The scene of σ_local (1/brick edge) on voxels `res` (x fastest), padded with empty voxels
    /// to whole bricks.
    pub fn of(res: [usize; 3], sigma: &[f32]) -> Self {
        let bricks = res.map(|n| n.div_ceil(BRICK));
        // One layer of bricks at a time, in parallel.
        let peak: Vec<f32> = (0..bricks[2])
            .into_par_iter()
            .flat_map_iter(|bz| {
                let mut layer = vec![0.0f32; bricks[0] * bricks[1]];
                for z in bz * BRICK..((bz + 1) * BRICK).min(res[2]) {
                    for y in 0..res[1] {
                        let row = &sigma[res[0] * (y + res[1] * z)..][..res[0]];
                        for (x, &v) in row.iter().enumerate() {
                            if v > 0.0 {
                                let b = x / BRICK + bricks[0] * (y / BRICK);
                                layer[b] = layer[b].max(v);
                            }
                        }
                    }
                }
                layer
            })
            .collect();
        Self::from_scales(bricks, &peak)
    }

    /// The scene of a brick index: per brick of the lattice its σ scale, 0 when empty.
    pub fn from_scales(bricks: [usize; 3], peak: &[f32]) -> Self {
        let mut slot = vec![u32::MAX; peak.len()];
        let (mut occupied, mut scales) = (Vec::new(), Vec::new());
        for (b, &p) in peak.iter().enumerate() {
            if p > 0.0 {
                slot[b] = occupied.len() as u32;
                occupied.push(b);
                scales.push(p);
            }
        }
        Self {
            bricks,
            slot,
            occupied,
            scales,
        }
    }

    fn brick_coords(&self, b: usize) -> [usize; 3] {
        let n = self.bricks;
        [b % n[0], (b / n[0]) % n[1], b / (n[0] * n[1])]
    }

    /// Encoder rows `[(len·64), 65]` of the slots `slots`: per block the 4³ voxels from one
    /// before to one after it over `sigma` (on voxels `res`), divided by the brick's scale, and
    /// the brick's `ln scale / unit`.
    fn encoder_rows(
        &self,
        res: [usize; 3],
        sigma: &[f32],
        slots: std::ops::Range<usize>,
    ) -> Vec<f32> {
        let mut rows = Vec::with_capacity(slots.len() * LATENT * ENCODER_INPUT);
        // The brick and a one-voxel ring around it, divided by its scale (0 outside the grid).
        const PAD: usize = BRICK + 2;
        let mut around = [0.0f32; PAD * PAD * PAD];
        for i in slots {
            let b = self.brick_coords(self.occupied[i]);
            let s = self.scales[i];
            for z in 0..PAD {
                for y in 0..PAD {
                    for x in 0..PAD {
                        let v = [x, y, z];
                        let g: [i64; 3] = std::array::from_fn(|a| (BRICK * b[a] + v[a]) as i64 - 1);
                        let inside = (0..3).all(|a| g[a] >= 0 && (g[a] as usize) < res[a]);
                        around[x + PAD * (y + PAD * z)] = if inside {
                            let (gx, gy, gz) = (g[0] as usize, g[1] as usize, g[2] as usize);
                            sigma[gx + res[0] * (gy + res[1] * gz)] / s
                        } else {
                            0.0
                        };
                    }
                }
            }
            for k in 0..LATENT {
                let c = block_coords(k);
                for dz in 0..4 {
                    for dy in 0..4 {
                        let row = 2 * c[0] + PAD * (2 * c[1] + dy + PAD * (2 * c[2] + dz));
                        rows.extend_from_slice(&around[row..row + 4]);
                    }
                }
                rows.push(log_scale(s));
            }
        }
        rows
    }

    /// The decoder's gather for the slots `slots`: per (brick, block) the indices of its 3³
    /// neighbouring blocks into all slots' numbers (`occupied·64` for none), the factors that
    /// convert their numbers to its brick's scale, and whether each lies inside the lattice.
    fn decoder_gather(&self, slots: std::ops::Range<usize>) -> (Vec<u32>, Vec<f32>, Vec<f32>) {
        let pad = (self.occupied.len() * LATENT) as u32;
        let blocks = self.bricks.map(|n| (4 * n) as i64);
        let (mut index, mut factor, mut inside) = (Vec::new(), Vec::new(), Vec::new());
        for i in slots {
            let b = self.brick_coords(self.occupied[i]);
            for k in 0..LATENT {
                let c = block_coords(k);
                for dz in -1..2 {
                    for dy in -1..2 {
                        for dx in -1..2 {
                            let d = [dx, dy, dz];
                            let g: [i64; 3] =
                                std::array::from_fn(|a| (4 * b[a] + c[a]) as i64 + d[a]);
                            if (0..3).any(|a| g[a] < 0 || g[a] >= blocks[a]) {
                                index.push(pad);
                                factor.push(0.0);
                                inside.push(0.0);
                                continue;
                            }
                            let g = g.map(|v| v as usize);
                            let nb = g[0] / 4
                                + self.bricks[0] * (g[1] / 4 + self.bricks[1] * (g[2] / 4));
                            inside.push(1.0);
                            match self.slot[nb] {
                                u32::MAX => {
                                    index.push(pad);
                                    factor.push(0.0);
                                }
                                j => {
                                    let local = g[0] % 4 + 4 * (g[1] % 4 + 4 * (g[2] % 4));
                                    index.push(j * LATENT as u32 + local as u32);
                                    factor.push(self.scales[j as usize] / self.scales[i]);
                                }
                            }
                        }
                    }
                }
            }
        }
        (index, factor, inside)
    }
}
/// A three-layer perceptron with ReLU between layers.
pub(crate) struct Mlp3 {
    layers: [Linear; 3],
}

impl Mlp3 {
    /// Layers `input → hidden → hidden → output`, their variables `0`, `1` and `2` under `vb`.
    pub(crate) fn new(
        [input, hidden, output]: [usize; 3],
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let widths = [input, hidden, hidden, output];
        let layer = |k: usize| linear(widths[k], widths[k + 1], vb.pp(k.to_string()));
        Ok(Self {
            layers: [layer(0)?, layer(1)?, layer(2)?],
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.layers[0].forward(x)?.relu()?;
        let h = self.layers[1].forward(&h)?.relu()?;
        self.layers[2].forward(&h)
    }

    /// The weights as plain matrices, transposed (`[in, out]`), for inference without tensors.
    pub(crate) fn plain(&self) -> candle_core::Result<PlainMlp3> {
        let layer = |l: &Linear| -> candle_core::Result<(Array2<f32>, Array1<f32>)> {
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
        };
        Ok(PlainMlp3 {
            layers: [
                layer(&self.layers[0])?,
                layer(&self.layers[1])?,
                layer(&self.layers[2])?,
            ],
        })
    }
}

/// [`Mlp3`] as plain matrices (per layer the transposed weights `[in, out]` and the bias), for
/// batched inference with ndarray's matrix product (runtime-detected SIMD kernels, no tensors).
pub(crate) struct PlainMlp3 {
    layers: [(Array2<f32>, Array1<f32>); 3],
}

impl PlainMlp3 {
    /// The outputs of `rows` (each `input` wide), row-major.
    pub(crate) fn forward(&self, rows: Vec<f32>, input: usize) -> Vec<f32> {
        let m = rows.len() / input;
        let mut x = Array2::from_shape_vec((m, input), rows).expect("whole rows");
        for (k, (w, b)) in self.layers.iter().enumerate() {
            let mut y = x.dot(w) + b;
            if k < 2 {
                y.mapv_inplace(|v| v.max(0.0));
            }
            x = y;
        }
        x.into_raw_vec_and_offset().0
    }
}

/// One stored brick: the σ scale (σ_local of its densest voxel, 1/brick edge) and the 64 block
/// numbers in [0, 1] as stored (rounded to the stored bits).
#[derive(Debug, Clone, PartialEq)]
pub struct BrickCode {
    /// σ_local of the brick's densest voxel (0 for an empty brick).
    pub scale: f32,
    /// The block numbers, blocks x fastest.
    pub latent: [f32; LATENT],
}

/// What chooses a brick's 64 numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Encoder {
    /// A learned MLP over the 4³ voxels around each block, starting from the block mean.
    #[default]
    Learned,
    /// Each block's mean σ over the brick's scale (a positive mean at least one step): the
    /// numbers of the linear code, so the code stores each block's σ mass and only the decoder
    /// is learned.
    BlockMean,
}

impl Encoder {
    fn tag(self) -> &'static str {
        match self {
            Encoder::Learned => "learned",
            Encoder::BlockMean => "block-mean",
        }
    }
}

/// The learned brick autoencoder and its variables.
pub struct BrickModel {
    /// Width of the hidden layers of both networks.
    pub hidden: usize,
    vars: VarMap,
    device: Device,
    /// The learned encoder, or `None` when the numbers are block means.
    encoder: Option<Mlp3>,
    decoder: Mlp3,
}

impl BrickModel {
    fn build(hidden: usize, encoder: Encoder) -> Result<Self, ModelError> {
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
        let encoder = match encoder {
            Encoder::Learned => Some(Mlp3::new([ENCODER_INPUT, hidden, 1], vb.pp("encoder"))?),
            Encoder::BlockMean => None,
        };
        let decoder = Mlp3::new([DECODER_INPUT, hidden, DECODER_OUTPUT], vb.pp("decoder"))?;
        Ok(Self {
            hidden,
            vars,
            device,
            encoder,
            decoder,
        })
    }

    /// A freshly initialised model, the same for the same `hidden` and `seed` everywhere: weights
    /// normal with variance 2/fan-in (drawn from a seeded generator in name order; candle's CPU
    /// generator cannot be seeded), biases zero.
    pub fn new(hidden: usize, encoder: Encoder, seed: u64) -> Result<Self, ModelError> {
        let model = Self::build(hidden, encoder)?;
        let mut rng = voxel_grid::random::SplitMix64::new(seed);
        for (name, var) in model.sorted_vars() {
            let dims = var.dims().to_vec();
            let count: usize = dims.iter().product();
            let values: Vec<f32> = if name.ends_with(".bias") {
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
            var.set(&Tensor::from_vec(values, dims, &model.device)?)?;
        }
        Ok(model)
    }

    fn sorted_vars(&self) -> Vec<(String, candle_core::Var)> {
        sorted_vars(&self.vars)
    }

    /// The trainable variables.
    pub(crate) fn vars(&self) -> Vec<candle_core::Var> {
        self.sorted_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// Bytes of the stored weights (f32): what a reader needs besides the per-volume codes.
    pub fn weight_bytes(&self) -> usize {
        self.sorted_vars()
            .iter()
            .map(|(_, v)| v.elem_count() * 4)
            .sum()
    }

    /// Block numbers in (0, 1), `[m]`, from encoder rows `[m, 65]`.
    pub(crate) fn encode_rows(&self, rows: &Tensor) -> candle_core::Result<Tensor> {
        let own = Tensor::from_slice(&OWN_BLOCK, 8, &self.device)?;
        let mean = rows.index_select(&own, 1)?.mean_keepdim(1)?;
        match &self.encoder {
            Some(encoder) => {
                candle_nn::ops::sigmoid(&(encoder.forward(rows)? + logit_tensor(&mean)?)?)?
                    .squeeze(1)
            }
            None => mean.squeeze(1),
        }
    }

    /// What chooses the numbers.
    pub fn encoder(&self) -> Encoder {
        if self.encoder.is_some() {
            Encoder::Learned
        } else {
            Encoder::BlockMean
        }
    }

    /// Decoder outputs `[m, 16]` (eight occupancy logits, eight density pre-activations per
    /// block) from all slots' numbers `[N]` and the gather of m blocks (27 per block) with each
    /// block's `ln scale / unit`.
    pub(crate) fn decode_rows(
        &self,
        numbers: &Tensor,
        gather: &(Vec<u32>, Vec<f32>, Vec<f32>),
        log_scales: &[f32],
    ) -> candle_core::Result<Tensor> {
        let m = log_scales.len();
        let (index, factor, inside) = gather;
        let padded = Tensor::cat(&[numbers, &Tensor::zeros(1, DType::F32, &self.device)?], 0)?;
        let index = Tensor::from_slice(index, index.len(), &self.device)?;
        let around = (padded.index_select(&index, 0)?.reshape((m, 27))?
            * Tensor::from_slice(factor, (m, 27), &self.device)?)?;
        let input = Tensor::cat(
            &[
                &around,
                &Tensor::from_slice(inside, (m, 27), &self.device)?,
                &Tensor::from_slice(log_scales, (m, 1), &self.device)?,
            ],
            1,
        )?;
        let out = self.decoder.forward(&input)?;
        let trilinear = Tensor::from_slice(&TRILINEAR, (27, 8), &self.device)?;
        let base = logit_tensor(&around.matmul(&trilinear)?)?;
        Tensor::cat(&[out.narrow(1, 0, 8)?, (out.narrow(1, 8, 8)? + base)?], 1)
    }

    /// Encodes the occupied bricks of σ_local (1/brick edge, on voxels `res`, x fastest, each
    /// ≥ 0 and finite) whose scene is `scene` (from [`Scene::of`] on the same values), storing each
    /// block number at `bits` (8: rounded to k/255; 32: as computed). One code per slot.
    pub fn encode(
        &self,
        scene: &Scene,
        res: [usize; 3],
        sigma: &[f32],
        bits: u8,
    ) -> Result<Vec<BrickCode>, ModelError> {
        if sigma.len() != res.iter().product::<usize>() {
            return Err(ModelError::NotWholeVolumes {
                values: sigma.len(),
                size: BRICK,
            });
        }
        let encoder = self.encoder.as_ref().map(Mlp3::plain).transpose()?;
        let n = scene.occupied.len();
        let codes = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .flat_map_iter(|c| {
                let slots = c * CHUNK..((c + 1) * CHUNK).min(n);
                let rows = scene.encoder_rows(res, sigma, slots.clone());
                let mean: Vec<f32> = rows
                    .chunks(ENCODER_INPUT)
                    .map(|r| OWN_BLOCK.iter().map(|&i| r[i as usize]).sum::<f32>() / 8.0)
                    .collect();
                let z = encoder.as_ref().map(|e| e.forward(rows, ENCODER_INPUT));
                slots
                    .enumerate()
                    .map(|(j, i)| BrickCode {
                        scale: scene.scales[i],
                        latent: std::array::from_fn(|k| {
                            let r = j * LATENT + k;
                            match &z {
                                Some(z) => quantise(sigmoid(z[r] + logit(mean[r])), bits),
                                None => stored_mean(mean[r], bits),
                            }
                        }),
                    })
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<_>>();
        Ok(codes)
    }

    /// Decodes a scene's stored bricks (one code per slot) into σ_local on their voxels (`n ×
    /// 512`, slot order, voxels x fastest): `scale × density` where the occupancy logit is
    /// positive, exactly 0 elsewhere.
    pub fn decode(&self, scene: &Scene, codes: &[BrickCode]) -> Result<Vec<f32>, ModelError> {
        Ok(self.decode_fields(scene, codes)?.gated())
    }

    /// The decoder's two fields on a scene's stored bricks (one code per slot; `n × 512`, slot
    /// order, voxels x fastest): σ_local where a voxel is occupied, and whether the decoder
    /// calls it occupied. [`BrickModel::decode`] is their product; an occupancy mask stored
    /// beside the code replaces the second.
    pub fn decode_fields(
        &self,
        scene: &Scene,
        codes: &[BrickCode],
    ) -> Result<DecodedFields, ModelError> {
        let n = scene.occupied.len();
        if codes.len() != n {
            return Err(ModelError::VolumeOutOfRange {
                volume: codes.len() as u32,
                latents: n,
            });
        }
        let numbers: Vec<f32> = codes.iter().flat_map(|c| c.latent).collect();
        let decoder = self.decoder.plain()?;
        let chunks = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|c| {
                let slots = c * CHUNK..((c + 1) * CHUNK).min(n);
                let (index, factor, inside) = scene.decoder_gather(slots.clone());
                let mut rows = Vec::with_capacity(slots.len() * LATENT * DECODER_INPUT);
                for (j, i) in slots.clone().enumerate() {
                    let ls = log_scale(scene.scales[i]);
                    for k in 0..LATENT {
                        let at = (j * LATENT + k) * 27..(j * LATENT + k + 1) * 27;
                        rows.extend(
                            index[at.clone()]
                                .iter()
                                .zip(&factor[at.clone()])
                                .map(|(&g, &f)| numbers.get(g as usize).map_or(0.0, |z| z * f)),
                        );
                        rows.extend_from_slice(&inside[at]);
                        rows.push(ls);
                    }
                }
                let mut base = Vec::with_capacity(rows.len() / DECODER_INPUT * 8);
                for r in rows.chunks(DECODER_INPUT) {
                    for taps in TRILINEAR_TAPS.iter() {
                        base.push(logit(taps.iter().map(|&(n, w)| r[n] * w).sum::<f32>()));
                    }
                }
                let mut raw = decoder.forward(rows, DECODER_INPUT);
                for (row, b) in raw.chunks_mut(DECODER_OUTPUT).zip(base.chunks(8)) {
                    for k in 0..8 {
                        row[8 + k] += b[k];
                    }
                }
                let mut density = vec![0.0f32; slots.len() * VOXELS];
                let mut occupied = vec![false; slots.len() * VOXELS];
                for (j, i) in slots.enumerate() {
                    let scale = codes[i].scale;
                    for v in 0..VOXELS {
                        let p = SCATTER[v] as usize;
                        let row = (j * LATENT + p / 8) * DECODER_OUTPUT;
                        let (logit, pre) = (raw[row + p % 8], raw[row + 8 + p % 8]);
                        let value = scale * sigmoid(pre);
                        if !value.is_finite() {
                            return Err(ModelError::NonFiniteOutput {
                                optical_depth: value,
                                logit,
                            });
                        }
                        density[j * VOXELS + v] = value;
                        occupied[j * VOXELS + v] = logit > 0.0;
                    }
                }
                Ok((density, occupied))
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        let (density, occupied): (Vec<_>, Vec<_>) = chunks.into_iter().unzip();
        Ok(DecodedFields {
            density: density.concat(),
            occupied: occupied.concat(),
        })
    }

    /// Saves the weights to a safetensors file (tagged as a brick model), atomically.
    pub fn save(&self, path: &Path, extra: &[(&str, String)]) -> Result<(), ModelError> {
        let vars = self.sorted_vars();
        let mut metadata = HashMap::from([
            ("format".to_owned(), FORMAT.to_owned()),
            ("hidden".to_owned(), self.hidden.to_string()),
            ("encoder".to_owned(), self.encoder().tag().to_owned()),
        ]);
        for (k, v) in extra {
            metadata.insert((*k).to_owned(), v.clone());
        }
        crate::model::save_weights(path, &vars, metadata)
    }

    /// Whether `bytes` are a brick-model file (by its format tag), without reading the tensors.
    pub fn is_brick_model(bytes: &[u8]) -> bool {
        safetensors::SafeTensors::read_metadata(bytes)
            .ok()
            .and_then(|(_, m)| m.metadata().clone())
            .and_then(|m| m.get("format").cloned())
            .as_deref()
            == Some(FORMAT)
    }

    /// Loads a file written by [`BrickModel::save`].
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
        let encoder = match info.get("encoder").map(String::as_str) {
            None | Some("learned") => Encoder::Learned,
            Some("block-mean") => Encoder::BlockMean,
            Some(other) => return Err(bad(format!("unknown encoder {other:?} in its metadata"))),
        };
        let model = Self::build(hidden, encoder).map_err(|e| bad(e.to_string()))?;
        crate::model::load_weights(
            bytes,
            &model.device,
            model.sorted_vars(),
            "a brick model",
            hidden,
            &bad,
        )?;
        Ok(model)
    }
}

/// The decoder's starting point without the learning: each voxel's σ_local interpolated
/// trilinearly between the numbers of its block and its neighbours (across brick faces, as the
/// decoder reads them), occupied where positive — the non-learned control for the decoder.
pub fn interpolated_fields(scene: &Scene, codes: &[BrickCode]) -> DecodedFields {
    // Every block's σ_local on the block lattice (0 for empty bricks).
    let dims = scene.bricks.map(|n| 4 * n);
    let mut blocks = vec![0.0f32; dims.iter().product()];
    for (i, code) in codes.iter().enumerate() {
        let b = scene.brick_coords(scene.occupied[i]);
        for (k, &number) in code.latent.iter().enumerate() {
            let c = block_coords(k);
            let g: [usize; 3] = std::array::from_fn(|a| 4 * b[a] + c[a]);
            blocks[g[0] + dims[0] * (g[1] + dims[1] * g[2])] = number * code.scale;
        }
    }
    // A voxel sits a quarter block from its block's centre: 3/4 of its block and 1/4 of the
    // neighbour on its side, per axis (outside the lattice reads 0, as a zero weight).
    let taps = |g: usize, side: usize, n: usize| -> [(usize, f32); 2] {
        match (side, g) {
            (1, g) if g + 1 < n => [(g, 0.75), (g + 1, 0.25)],
            (0, g) if g > 0 => [(g, 0.75), (g - 1, 0.25)],
            _ => [(g, 0.75), (g, 0.0)],
        }
    };
    let mut density = vec![0.0f32; scene.occupied.len() * VOXELS];
    density
        .par_chunks_mut(VOXELS)
        .zip(&scene.occupied)
        .for_each(|(out, &brick)| {
            let b = scene.brick_coords(brick);
            let axis: [[[(usize, f32); 2]; BRICK]; 3] = std::array::from_fn(|a| {
                std::array::from_fn(|p| taps(4 * b[a] + p / 2, p % 2, dims[a]))
            });
            for (v, value) in out.iter_mut().enumerate() {
                let (x, y, z) = (v % BRICK, (v / BRICK) % BRICK, v / (BRICK * BRICK));
                let mut sum = 0.0;
                for (gz, wz) in axis[2][z] {
                    for (gy, wy) in axis[1][y] {
                        let row = dims[0] * (gy + dims[1] * gz);
                        for (gx, wx) in axis[0][x] {
                            sum += wx * wy * wz * blocks[gx + row];
                        }
                    }
                }
                *value = sum;
            }
        });
    let occupied = density.iter().map(|&d| d > 0.0).collect();
    DecodedFields { density, occupied }
}

/// The voxels (x fastest in the 8³ brick) of block `k` (blocks x fastest in the 4³).
pub fn block_voxels(k: usize) -> [usize; 8] {
    let [bx, by, bz] = block_coords(k).map(|c| 2 * c);
    std::array::from_fn(|s| {
        (bx + (s & 1)) + BRICK * ((by + ((s >> 1) & 1)) + BRICK * (bz + (s >> 2)))
    })
}

/// Scales each 2×2×2 block's decoded density so that the voxels called occupied hold the σ
/// mass its code stores (8 × number × scale, for codes of block means): the decoder says where
/// in the block σ sits, the code how much. A block with mass but no voxel called occupied is
/// occupied whole (its density spread as decoded); a block of zero mass is emptied.
pub fn conserve_block_mass(fields: &mut DecodedFields, codes: &[BrickCode]) {
    fields
        .density
        .par_chunks_mut(VOXELS)
        .zip(fields.occupied.par_chunks_mut(VOXELS))
        .zip(codes.par_iter())
        .for_each(|((density, occupied), code)| {
            for (k, &number) in code.latent.iter().enumerate() {
                let voxels = block_voxels(k);
                let mass = 8.0 * number * code.scale;
                if mass <= 0.0 {
                    voxels.iter().for_each(|&v| occupied[v] = false);
                    continue;
                }
                if voxels.iter().all(|&v| !occupied[v]) {
                    voxels.iter().for_each(|&v| occupied[v] = true);
                }
                let held: f32 = voxels
                    .iter()
                    .filter(|&&v| occupied[v])
                    .map(|&v| density[v])
                    .sum();
                if held > 0.0 && held.is_finite() {
                    voxels.iter().for_each(|&v| density[v] *= mass / held);
                }
            }
        });
}

/// A block's mean (over its brick's scale, in [0, 1]) as stored at `bits`: 8 rounds to the
/// nearest k/255 and keeps a positive mean at least one step, so the block stays occupied.
pub fn stored_mean(mean: f32, bits: u8) -> f32 {
    if bits == 8 && mean > 0.0 {
        quantise(mean, 8).max(1.0 / 255.0)
    } else {
        mean
    }
}

/// A block number as stored at `bits`: 8 rounds to the nearest k/255.
pub fn quantise(value: f32, bits: u8) -> f32 {
    if bits == 8 {
        (value.clamp(0.0, 1.0) * 255.0).round() / 255.0
    } else {
        value
    }
}

/// `ln σ_scale / unit` of a brick's scale (0 for an empty one).
pub(crate) fn log_scale(scale: f32) -> f32 {
    if scale > 0.0 {
        ((scale as f64).ln() / LOG_SCALE_UNIT) as f32
    } else {
        0.0
    }
}

/// Bricks per batch through the networks at inference.
const CHUNK: usize = 16;

/// The encoder's window positions (of its 4³) that are the block's own eight voxels: its number
/// starts from their mean.
const OWN_BLOCK: [u32; 8] = [21, 22, 25, 26, 37, 38, 41, 42];

/// Trilinear weights `[27, 8]` from a block's 3³ neighbourhood of numbers to its eight
/// sub-voxel centres (a quarter block from its centre): the decoder's densities start from this
/// interpolation of the numbers and learn the rest.
static TRILINEAR: LazyLock<Vec<f32>> = LazyLock::new(|| {
    let mut a = vec![0.0f32; 27 * 8];
    for k in 0..8 {
        let side = [k & 1, (k >> 1) & 1, k >> 2];
        for n in 0..27 {
            let d = [n % 3, (n / 3) % 3, n / 9];
            let w: f32 = (0..3)
                .map(|axis| match (d[axis], side[axis]) {
                    (1, _) => 0.75,
                    (0, 0) | (2, 1) => 0.25,
                    _ => 0.0,
                })
                .product();
            a[n * 8 + k] = w;
        }
    }
    a
});

/// [`TRILINEAR`] per sub-voxel as its eight non-zero taps `(neighbour, weight)`.
static TRILINEAR_TAPS: LazyLock<Vec<Vec<(usize, f32)>>> = LazyLock::new(|| {
    (0..8)
        .map(|k| {
            (0..27)
                .map(|n| (n, TRILINEAR[n * 8 + k]))
                .filter(|&(_, w)| w > 0.0)
                .collect()
        })
        .collect()
});

/// `ln(z / (1 − z))` with z kept within [10⁻³, 1 − 10⁻³].
fn logit(z: f32) -> f32 {
    let z = z.clamp(1e-3, 1.0 - 1e-3);
    (z / (1.0 - z)).ln()
}

/// [`logit`] of every element.
fn logit_tensor(z: &Tensor) -> candle_core::Result<Tensor> {
    let z = z.clamp(1e-3f32, 1.0f32 - 1e-3)?;
    z.log()? - z.affine(-1.0, 1.0)?.log()?
}

/// The logistic function.
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// A variable map's variables, sorted by name: the order weights are saved, hashed and optimised
/// in, the same on every run.
pub(crate) fn sorted_vars(vars: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = vars
        .data()
        .lock()
        .expect("the variable map is never poisoned");
    let mut vars: Vec<(String, candle_core::Var)> =
        data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_gathers_neighbours_across_brick_faces() {
        // 16×8×8 voxels: bricks 0 and 1 along x; only brick 1 occupied, at voxel (8, 0, 0).
        let res = [16, 8, 8];
        let mut sigma = vec![0.0f32; 16 * 64];
        sigma[8] = 2.0;
        sigma[9] = 0.5;
        let scene = Scene::of(res, &sigma);
        assert_eq!(scene.occupied, vec![1]);
        assert_eq!(scene.scales, vec![2.0]);
        // Block 0 of brick 1 (voxels 8–9): its encoder window starts at voxel 7 of brick 0.
        let rows = scene.encoder_rows(res, &sigma, 0..1);
        assert_eq!(rows.len(), LATENT * ENCODER_INPUT);
        // Window position (dx, dy, dz) = (1, 1, 1) is voxel (8, 0, 0): 2 / 2 = 1; (2, 1, 1) is 0.25.
        assert_eq!(rows[21], 1.0);
        assert_eq!(rows[22], 0.25);
        // Outside the grid (y = −1) reads 0; the last entry is ln(scale) / unit.
        assert_eq!(rows[0], 0.0);
        assert!((rows[64] - (2f64.ln() / LOG_SCALE_UNIT) as f32).abs() < 1e-7);
        let (index, factor, inside) = scene.decoder_gather(0..1);
        // Block 0's neighbour at dx = −1 lies in the empty brick 0: inside, no number.
        let n = 12; // (dx, dy, dz) = (−1, 0, 0): 0 + 3·1 + 9·1
        assert_eq!((index[n], factor[n], inside[n]), (64, 0.0, 1.0));
        // At dy = −1 it is outside the lattice.
        let n = 1 + 9;
        assert_eq!((index[n], inside[n]), (64, 0.0));
        // Its centre is itself.
        assert_eq!((index[13], factor[13], inside[13]), (0, 1.0, 1.0));
        // The scatter is a permutation; voxel (3, 0, 1) is block 1, sub-voxel 5.
        let mut sorted = SCATTER.clone();
        sorted.sort();
        assert_eq!(sorted, (0..VOXELS as u32).collect::<Vec<_>>());
        assert_eq!(SCATTER[3 + 64], 8 + 5);
    }

    #[test]
    fn trilinear_weights_reproduce_constant_and_linear_fields() {
        for k in 0..8 {
            let total: f32 = (0..27).map(|n| TRILINEAR[n * 8 + k]).sum();
            assert!((total - 1.0).abs() < 1e-6);
            // A field rising by 1 per block along x is read at the sub-voxel's x: ±0.25.
            let x: f32 = (0..27)
                .map(|n| ((n % 3) as f32 - 1.0) * TRILINEAR[n * 8 + k])
                .sum();
            let expected = if k & 1 == 1 { 0.25 } else { -0.25 };
            assert!((x - expected).abs() < 1e-6, "{k}: {x}");
        }
        assert_eq!(
            OWN_BLOCK.map(|i| [i % 4, (i / 4) % 4, i / 16]),
            [
                [1, 1, 1],
                [2, 1, 1],
                [1, 2, 1],
                [2, 2, 1],
                [1, 1, 2],
                [2, 1, 2],
                [1, 2, 2],
                [2, 2, 2]
            ]
        );
    }

    /// Random fields and block-mean codes for `n` bricks (some blocks empty, some with every
    /// gate shut).
    fn random_fields(n: usize, seed: u64) -> (DecodedFields, Vec<BrickCode>) {
        let mut r = voxel_grid::random::SplitMix64::new(seed);
        let codes: Vec<BrickCode> = (0..n)
            .map(|_| BrickCode {
                scale: (0.1 + 5.0 * r.next_f64()) as f32,
                latent: std::array::from_fn(|_| {
                    if r.next_f64() < 0.2 {
                        0.0
                    } else {
                        r.next_f64() as f32
                    }
                }),
            })
            .collect();
        let density = (0..n * VOXELS)
            .map(|_| (0.01 + 3.0 * r.next_f64()) as f32)
            .collect();
        let occupied = (0..n * VOXELS).map(|_| r.next_f64() < 0.3).collect();
        (DecodedFields { density, occupied }, codes)
    }

    #[test]
    fn conserved_blocks_hold_their_stored_mass_in_the_decoded_proportions() {
        let (before, codes) = random_fields(6, 3);
        let mut after = before.clone();
        conserve_block_mass(&mut after, &codes);
        let (mut shut, mut empty) = (0, 0);
        for (i, code) in codes.iter().enumerate() {
            for k in 0..LATENT {
                let voxels = block_voxels(k).map(|v| i * VOXELS + v);
                let mass = 8.0 * code.latent[k] * code.scale;
                let open: Vec<usize> = voxels
                    .iter()
                    .copied()
                    .filter(|&v| after.occupied[v])
                    .collect();
                if mass == 0.0 {
                    empty += 1;
                    assert!(open.is_empty());
                    continue;
                }
                if voxels.iter().all(|&v| !before.occupied[v]) {
                    shut += 1;
                    assert_eq!(open.len(), 8, "a shut block with mass opens whole");
                } else {
                    assert!(open.iter().all(|&v| before.occupied[v]));
                }
                let held: f32 = open.iter().map(|&v| after.density[v]).sum();
                assert!((held - mass).abs() <= 1e-5 * mass, "{held} vs {mass}");
                // One factor per block: the decoded proportions survive.
                let ratio = after.density[open[0]] / before.density[open[0]];
                for &v in &open {
                    let r = after.density[v] / before.density[v];
                    assert!((r - ratio).abs() <= 1e-5 * ratio);
                }
            }
        }
        assert!(shut > 0 && empty > 0, "both cases drawn: {shut}, {empty}");
    }

    #[test]
    fn interpolated_fields_read_neighbours_across_faces_at_their_own_scale() {
        // Bricks 0 and 1 along x hold the same σ_local 0.6 everywhere at different scales; the
        // interpolation is 0.6 on every voxel not next to the lattice's outer faces, including
        // those at the shared face.
        let res = [16, 8, 8];
        let scene = Scene::from_scales([2, 1, 1], &[1.0, 2.0]);
        let codes = [1.0f32, 2.0].map(|scale| BrickCode {
            scale,
            latent: [0.6 / scale; LATENT],
        });
        let fields = interpolated_fields(&scene, &codes);
        for (slot, at) in [(0usize, 0usize), (1, 8)] {
            for v in 0..VOXELS {
                let (x, y, z) = (at + v % 8, (v / 8) % 8, v / 64);
                let inner = |c: usize, n: usize| c > 0 && c + 1 < n;
                let got = fields.density[slot * VOXELS + v];
                assert!(fields.occupied[slot * VOXELS + v]);
                if inner(x, res[0]) && inner(y, res[1]) && inner(z, res[2]) {
                    assert!((got - 0.6).abs() < 1e-6, "voxel ({x}, {y}, {z}): {got}");
                } else {
                    // Outside the lattice reads 0: the faces fade, to 0.6 × 0.75 per face.
                    assert!(got < 0.6 && got >= 0.6 * 0.75f32.powi(3) - 1e-6, "{got}");
                }
            }
        }
    }

    #[test]
    fn quantised_numbers_are_within_half_a_step() {
        for k in 0..=1000 {
            let v = k as f32 / 1000.0;
            assert!((quantise(v, 8) - v).abs() <= 0.5 / 255.0 + 1e-7);
            assert_eq!(quantise(v, 32), v);
        }
        assert_eq!(quantise(-0.2, 8), 0.0);
        assert_eq!(code_bytes(8), 68);
    }

    /// A small random scene of 16×8×8 voxels.
    fn scene_values() -> ([usize; 3], Vec<f32>) {
        let mut r = voxel_grid::random::SplitMix64::new(5);
        let sigma = (0..16 * 64)
            .map(|_| {
                if r.next_f64() < 0.4 {
                    (3.0 * r.next_f64()) as f32
                } else {
                    0.0
                }
            })
            .collect();
        ([16, 8, 8], sigma)
    }

    #[test]
    fn plain_inference_equals_the_tensor_forward_used_in_training() -> Result<(), ModelError> {
        let model = BrickModel::new(16, Encoder::Learned, 9)?;
        let (res, sigma) = scene_values();
        let scene = Scene::of(res, &sigma);
        let n = scene.occupied.len();
        let codes = model.encode(&scene, res, &sigma, 32)?;
        let rows = scene.encoder_rows(res, &sigma, 0..n);
        let rows = Tensor::from_vec(rows, (n * LATENT, ENCODER_INPUT), &model.device)?;
        let z = model.encode_rows(&rows)?.to_vec1::<f32>()?;
        for (i, c) in codes.iter().enumerate() {
            for k in 0..LATENT {
                assert!((c.latent[k] - z[i * LATENT + k]).abs() < 1e-5);
            }
        }
        let decoded = model.decode(&scene, &codes)?;
        let numbers = Tensor::from_vec(z, n * LATENT, &model.device)?;
        let log_scales: Vec<f32> = (0..n)
            .flat_map(|i| std::iter::repeat_n(log_scale(scene.scales[i]), LATENT))
            .collect();
        let raw = model
            .decode_rows(&numbers, &scene.decoder_gather(0..n), &log_scales)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for i in 0..n {
            for v in 0..VOXELS {
                let p = SCATTER[v] as usize;
                let row = (i * LATENT + p / 8) * DECODER_OUTPUT;
                let expected = if raw[row + p % 8] > 0.0 {
                    scene.scales[i] * sigmoid(raw[row + 8 + p % 8])
                } else {
                    0.0
                };
                let got = decoded[i * VOXELS + v];
                assert!(
                    (got - expected).abs() < 1e-4 * expected.max(1.0),
                    "{got} vs {expected}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn save_load_round_trip() -> Result<(), ModelError> {
        let dir = std::env::temp_dir().join(format!("voxtau-brick-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let path = dir.join("m.safetensors");
        let (res, sigma) = scene_values();
        let scene = Scene::of(res, &sigma);
        for encoder in [Encoder::BlockMean, Encoder::Learned] {
            let model = BrickModel::new(8, encoder, 3)?;
            model.save(&path, &[])?;
            let again = BrickModel::load(&path)?;
            assert_eq!(again.encoder(), encoder);
            assert_eq!(again.weight_bytes(), model.weight_bytes());
            let a = model.encode(&scene, res, &sigma, 8)?;
            assert_eq!(a, again.encode(&scene, res, &sigma, 8)?);
            assert_eq!(model.decode(&scene, &a)?, again.decode(&scene, &a)?);
        }
        // Block-mean codes are each block's mean over the brick's peak, computed apart here.
        let means = BrickModel::new(8, Encoder::BlockMean, 3)?.encode(&scene, res, &sigma, 32)?;
        for (slot, code) in means.iter().enumerate() {
            let b = scene.occupied[slot];
            let nb = scene.bricks;
            let at = [b % nb[0], (b / nb[0]) % nb[1], b / (nb[0] * nb[1])].map(|c| c * BRICK);
            for (k, &number) in code.latent.iter().enumerate() {
                let c = block_coords(k);
                let mut sum = 0.0f32;
                for s in 0..8 {
                    let v = [0, 1, 2].map(|a| at[a] + 2 * c[a] + ((s >> a) & 1));
                    if v.iter().zip(&res).all(|(x, n)| x < n) {
                        sum += sigma[v[0] + res[0] * (v[1] + res[1] * v[2])];
                    }
                }
                let expected = sum / 8.0 / code.scale;
                assert!((number - expected).abs() < 1e-6, "{number} vs {expected}");
            }
        }
        let bytes = std::fs::read(&path).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        assert!(BrickModel::is_brick_model(&bytes));
        assert!(!BrickModel::is_brick_model(b"not a file"));
        // Truncated: a one-line error naming the file, not a panic.
        std::fs::write(&path, &bytes[..bytes.len() / 2])
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let e = BrickModel::load(&path)
            .err()
            .expect("a truncated file fails");
        assert!(
            e.is_bad_input() && e.to_string().contains("m.safetensors"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
        Ok(())
    }
}
