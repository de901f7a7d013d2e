//! The network of the paper: f_σ → g_w (applied progressively) → g_τ(z_ω, ·) → f_τ(·, z_x),
//! with three readouts ([`Readout`]): the paper's MLPs; the learned lattice readout, which decodes
//! the latent into values on a fixed lattice and reads them with each ray's exact chords; and the
//! chord readout, the non-learned linear code ([`Model::linear_code`]) that is the baseline.
//!
//! - f_σ encodes each voxel's σ_t into `latent` features: [`Encoder::Linear`] keeps the code linear
//!   in σ (`σ·a`, and g_w a linear map), so the latent of a volume is a linear code of its grid —
//!   optical depth is linear in σ, and a design that keeps that structure can learn it rather than
//!   approximate it; [`Encoder::Mlp`] is the paper's nonlinear one (`MLP(σ)` and ReLU after g_w).
//! - g_w is one kernel-2/stride-2 3D convolution ([`crate::conv::conv2x2x2`]) with the same weights
//!   at every level, applied until one vector `w_n` is left, so any power-of-two N works —
//!   including sizes never trained on; N = 1 is the voxel's own code.
//! - z_ω = f_ω(φ, θ) and z_x = f_x(x): Fourier features (sin/cos of octaves of the direction vector
//!   and of the entry point) or, as the paper has them, learned MLPs of the raw inputs.
//! - g_τ(z_ω, w_n) → z_τ and f_τ(z_τ, z_x) → (optical depth ≥ 0, occlusion logit); the throughput
//!   is `τ̂ = exp(−optical depth)`, so it lies in (0, 1] by construction.
//!
//! Models are saved as safetensors with their configuration in the file's metadata, so a file is
//! self-describing and loading checks every tensor's name and shape against it ([`file`]).
//!
//! The files: `config` (the `[model]` table), `error`, `layers` (building blocks), `readout`
//! (the readouts' other entry points), `file`, and this one (building, encoding, predicting).

mod config;
mod error;
mod file;
mod layers;
mod readout;
#[cfg(test)]
pub(crate) mod tests;

pub(crate) use config::check as check_config_value;
pub use config::{Encoder, InputEncoding, ModelConfig, Readout};
pub use error::ModelError;
pub(crate) use file::{
    bad_model_file, load_weights, read_model_file, safetensors_metadata, save_weights,
};
pub use layers::MAX_WEIGHT;
use layers::*;

use crate::conv::conv2x2x2;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap, linear};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The network and its variables.
pub struct Model {
    /// The hyper-parameters it was built from.
    pub config: ModelConfig,
    vars: VarMap,
    device: Device,
    sigma_linear: Option<Tensor>,
    sigma_mlp: Option<Mlp>,
    conv_weight: Tensor,
    conv_bias: Option<Tensor>,
    angle_mlp: Option<Mlp>,
    head: Head,
}

/// g_τ and f_τ of the two readouts.
enum Head {
    Mlp {
        position_mlp: Option<Mlp>,
        g_tau: Mlp,
        f_tau: Mlp,
    },
    Chord {
        lattice: usize,
    },
    Lattice {
        lattice: usize,
        /// B, `[L³, D]`.
        decode: Tensor,
        /// U, `[L³, F]`.
        angle: Tensor,
        /// V, `[L³, D]`.
        mix: Tensor,
        occlusion: Mlp,
    },
}

/// One batch of predictions.
pub struct Prediction {
    /// Optical depth ≥ 0, `[Q]`.
    pub optical_depth: Tensor,
    /// The optical depth before it is clamped at zero, `[Q]`, where a readout clamps (the lattice
    /// readout): a loss on it still has a gradient where the clamp has none.
    pub raw_optical_depth: Option<Tensor>,
    /// Occlusion logit, `[Q]`.
    pub occlusion_logit: Tensor,
}

impl Prediction {
    /// τ̂ = exp(−optical depth) ∈ (0, 1].
    pub fn tau(&self) -> candle_core::Result<Tensor> {
        self.optical_depth.neg()?.exp()
    }

    /// M̂ = sigmoid(logit).
    pub fn occlusion(&self) -> candle_core::Result<Tensor> {
        candle_nn::ops::sigmoid(&self.occlusion_logit)
    }
}

impl Model {
    /// A freshly initialised model on the CPU, the same for the same `config` and `seed` on every
    /// machine (candle's CPU generator cannot be seeded, so every variable is drawn here, in name
    /// order, from a seeded generator): weights normal with variance 2/fan-in, biases zero, and
    /// g_w the block mean of each channel plus a little noise, so an untrained model already reads
    /// a sensible coarse grid.
    pub fn new(config: ModelConfig, seed: u64) -> Result<Self, ModelError> {
        let model = Self::build(config)?;
        let mut rng = voxel_grid::random::SplitMix64::new(seed);
        let mut normal = move || {
            // Box–Muller.
            let (u, v) = (1.0 - rng.next_f64(), rng.next_f64());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let d = model.config.latent;
        let chord = match &model.head {
            Head::Chord { lattice, .. } => Some(*lattice),
            Head::Mlp { .. } | Head::Lattice { .. } => None,
        };
        let learned_lattice = matches!(model.head, Head::Lattice { .. });
        for (name, var) in model.sorted_vars() {
            let dims = var.dims().to_vec();
            let count: usize = dims.iter().product();
            let values: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; count]
            } else if chord.is_some() && name == "f_sigma.weight" {
                vec![1.0; count]
            } else if let (Some(l), "g_w.weight") = (chord, name.as_str()) {
                chord_coarsening_weight(l, seed)
            } else if learned_lattice && name == "g_w.weight" {
                // Random: each output the sum of 8·D inputs, variance 1/(8·D) keeps the scale.
                let std = (1.0 / (8 * d) as f64).sqrt();
                (0..count).map(|_| (std * normal()) as f32).collect()
            } else if learned_lattice && name == "f_sigma.weight" {
                (0..count).map(|_| normal() as f32).collect()
            } else if learned_lattice && name.starts_with("g_tau.") {
                // `[L³, K]`: each cell a sum of K inputs.
                let std = (1.0 / dims[1] as f64).sqrt();
                (0..count).map(|_| (std * normal()) as f32).collect()
            } else if name == "g_w.weight" {
                (0..count)
                    .map(|i| {
                        let (row, col) = (i / d, i % d);
                        let mean = if row % d == col { 0.125 } else { 0.0 };
                        (mean + 0.01 * normal()) as f32
                    })
                    .collect()
            } else {
                let fan_in = if dims.len() == 2 { dims[1] } else { 1 } as f64;
                let std = (2.0 / fan_in).sqrt();
                (0..count).map(|_| (std * normal()) as f32).collect()
            };
            var.set(&Tensor::from_vec(values, dims, &model.device)?)?;
        }
        Ok(model)
    }

    /// The network with variables in place but not yet initialised.
    fn build(config: ModelConfig) -> Result<Self, ModelError> {
        config.validate()?;
        let device = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &device);
        let d = config.latent;
        let (sigma_linear, sigma_mlp) = match config.encoder {
            Encoder::Linear => (
                Some(vb.get_with_hints(
                    (1, d),
                    "f_sigma.weight",
                    candle_nn::init::DEFAULT_KAIMING_NORMAL,
                )?),
                None,
            ),
            Encoder::Mlp => (None, Some(Mlp::new(1, d, d, vb.pp("f_sigma"))?)),
        };
        let conv_weight =
            vb.get_with_hints((8 * d, d), "g_w.weight", candle_nn::Init::Const(0.0))?;
        // The chord and lattice codes stay linear in σ: no bias.
        let conv_bias = match config.readout {
            Readout::Mlp => Some(vb.get_with_hints(d, "g_w.bias", candle_nn::Init::Const(0.0))?),
            Readout::Chord | Readout::Lattice => None,
        };
        let angle_width = config.encoded_width(config.angle_encoding, 3);
        let position_width = config.encoded_width(config.position_encoding, 3);
        // The chord and lattice readouts read the direction through the chords (and Fourier
        // features): no learned f_ω.
        let angle_mlp = match (config.readout, config.angle_encoding) {
            (Readout::Mlp, InputEncoding::Learned) => {
                Some(Mlp::new(2, config.hidden, config.hidden, vb.pp("f_omega"))?)
            }
            _ => None,
        };
        let head = match config.readout {
            Readout::Mlp => Head::Mlp {
                position_mlp: match config.position_encoding {
                    InputEncoding::Learned => {
                        Some(Mlp::new(3, config.hidden, config.hidden, vb.pp("f_x"))?)
                    }
                    InputEncoding::Fourier => None,
                },
                g_tau: Mlp::new(
                    d + angle_width,
                    config.hidden,
                    config.hidden,
                    vb.pp("g_tau"),
                )?,
                f_tau: Mlp::new(
                    config.hidden + position_width,
                    config.hidden,
                    2,
                    vb.pp("f_tau"),
                )?,
            },
            Readout::Chord => Head::Chord {
                lattice: config.lattice().expect("validated"),
            },
            Readout::Lattice => {
                let l = config.lattice().expect("validated");
                let cells = l * l * l;
                let zero = candle_nn::Init::Const(0.0);
                Head::Lattice {
                    lattice: l,
                    decode: vb.get_with_hints((cells, d), "g_tau.decode", zero)?,
                    angle: vb.get_with_hints((cells, angle_width), "g_tau.angle", zero)?,
                    mix: vb.get_with_hints((cells, d), "g_tau.mix", zero)?,
                    occlusion: Mlp::new(3, config.hidden, 1, vb.pp("f_tau"))?,
                }
            }
        };
        Ok(Self {
            config,
            vars,
            device,
            sigma_linear,
            sigma_mlp,
            conv_weight,
            conv_bias,
            angle_mlp,
            head,
        })
    }

    /// The variables training updates, sorted by name: every one of the MLP and lattice readouts,
    /// none of the chord readout (the linear code is set in closed form).
    pub fn trainable_vars(&self) -> Vec<candle_core::Var> {
        if self.is_chord() {
            return Vec::new();
        }
        self.sorted_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// The non-learned baseline: the least-squares linear code of the grid on a 4³ lattice
    /// (64 numbers), read exactly along each ray's chords, with M̂ the rule "the ray crosses a
    /// cell with a positive code" — derived from ray geometry alone, no training, no file.
    pub fn linear_code() -> Result<Self, ModelError> {
        Self::new(ModelConfig::chord(64), LINEAR_CODE_SEED)
    }

    /// Bytes of decoder weights a user of this model must store beside the latents (f32): every
    /// variable of a trained model; none for the linear code, whose weights follow from ray
    /// geometry alone ([`Model::linear_code`] rebuilds them).
    pub fn stored_weight_bytes(&self) -> usize {
        if self.is_chord() {
            return 0;
        }
        self.sorted_vars()
            .iter()
            .map(|(_, v)| v.as_tensor().elem_count() * 4)
            .sum()
    }

    /// The model's variables, sorted by name (VarMap hands them out in hash order).
    pub fn sorted_vars(&self) -> Vec<(String, candle_core::Var)> {
        let data = self.vars.data().lock().expect("not poisoned");
        let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The device tensors live on (the CPU).
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The latents w_n `[B, D]` of `B` volumes of `n³` voxels each (σ_t values x fastest).
    pub fn encode(&self, sigma: &[f32], n: usize) -> Result<Tensor, ModelError> {
        if !n.is_power_of_two() || n > 1024 {
            return Err(ModelError::InvalidSize { size: n });
        }
        let voxels = n * n * n;
        if sigma.is_empty() || !sigma.len().is_multiple_of(voxels) {
            return Err(ModelError::NotWholeVolumes {
                values: sigma.len(),
                size: n,
            });
        }
        let b = sigma.len() / voxels;
        let x = Tensor::from_slice(sigma, (b, n, n, n, 1), &self.device)?;
        let mut w = match (&self.sigma_linear, &self.sigma_mlp) {
            (Some(a), _) => x.broadcast_mul(&a.reshape((1, 1, 1, 1, self.config.latent))?)?,
            (None, Some(mlp)) => mlp.forward(&x.reshape((b * voxels, 1))?)?.reshape((
                b,
                n,
                n,
                n,
                self.config.latent,
            ))?,
            _ => unreachable!("one encoder"),
        };
        let mut size = n;
        while size > 1 {
            w = conv2x2x2(&w, &self.conv_weight, self.conv_bias.as_ref())?;
            if self.config.encoder == Encoder::Mlp {
                w = w.relu()?;
            }
            size /= 2;
        }
        Ok(w.reshape((b, self.config.latent))?)
    }

    fn fourier(&self, v: &Tensor) -> candle_core::Result<Tensor> {
        let mut parts = vec![v.clone()];
        for k in 0..self.config.frequencies {
            let scaled = v.affine(std::f64::consts::PI * 2f64.powi(k as i32), 0.0)?;
            parts.push(scaled.sin()?);
            parts.push(scaled.cos()?);
        }
        Tensor::cat(&parts, 1)
    }

    /// Predictions for queries: `latents` `[B, D]`, `volume` `[Q]` (u32 index into the batch),
    /// `angles` `[Q, 2]` (φ, θ radians), `entry` `[Q, 3]`.
    pub fn predict(
        &self,
        latents: &Tensor,
        volume: &Tensor,
        angles: &Tensor,
        entry: &Tensor,
    ) -> Result<Prediction, ModelError> {
        let w = latents.index_select(volume, 0)?;
        match &self.head {
            Head::Mlp {
                position_mlp,
                g_tau,
                f_tau,
            } => {
                let z_omega = match &self.angle_mlp {
                    Some(mlp) => mlp.forward(angles)?.relu()?,
                    None => self.fourier(&self.light_direction(angles)?)?,
                };
                let z_tau = g_tau.forward(&Tensor::cat(&[&w, &z_omega], 1)?)?.relu()?;
                self.mlp_readout(position_mlp.as_ref(), f_tau, &z_tau, entry)
            }
            Head::Chord { lattice } => {
                // The direction enters through the ray's chords ℓ(x, ω), exactly. Nothing is
                // trainable, so it is computed outside the graph, sparsely (at most 3L − 2 cells
                // per ray).
                let (od, crossed) = self.chord_reading(*lattice, latents, volume, angles, entry)?;
                let q = od.len();
                let optical_depth = Tensor::from_vec(od, q, &self.device)?;
                let logit: Vec<f32> = crossed
                    .iter()
                    .map(|&c| if c { CERTAIN_LOGIT } else { -CERTAIN_LOGIT })
                    .collect();
                let occlusion_logit = Tensor::from_vec(logit, q, &self.device)?;
                Ok(Prediction {
                    optical_depth,
                    raw_optical_depth: None,
                    occlusion_logit,
                })
            }
            Head::Lattice {
                lattice,
                decode,
                angle,
                mix,
                occlusion,
            } => {
                let z_omega = self.fourier(&self.light_direction(angles)?)?;
                let z_tau = lattice_latent(&w, &z_omega, decode, angle, mix)?;
                let ell = self.chord_matrix(*lattice, angles, entry)?;
                lattice_readout(&z_tau, &ell, occlusion)
            }
        }
    }

    /// The unit vector towards the light, `[Q, 3]`, from `[Q, 2]` angles `(φ, θ)`.
    fn light_direction(&self, angles: &Tensor) -> candle_core::Result<Tensor> {
        let phi = angles.narrow(1, 0, 1)?;
        let theta = angles.narrow(1, 1, 1)?;
        Tensor::cat(
            &[
                (theta.sin()? * phi.cos()?)?,
                (theta.sin()? * phi.sin()?)?,
                theta.cos()?,
            ],
            1,
        )
    }
}
