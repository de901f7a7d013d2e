//! The network of the paper: f_σ → g_w (applied progressively) → g_τ(z_ω, ·) → f_τ(·, z_x),
//! with two readouts ([`Readout`]): the paper's MLPs, and the chord readout that reads a linear
//! lattice code with each ray's exact chord lengths (the default config).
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
//! - g_τ(z_ω, w_n) → z_τ and f_τ(z_τ, z_x) → (optical depth ≥ 0, occlusion logit): MLPs; the
//!   throughput is `τ̂ = exp(−softplus(·))`, so it lies in (0, 1] by construction.
//!
//! Models are saved as safetensors with their configuration in the file's metadata, so a file is
//! self-describing and loading checks every tensor's name and shape against it.

use crate::conv::conv2x2x2;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap, linear};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Errors from building, running, saving and loading models.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model configuration: {field} = {value} is invalid: {requirement}")]
    /// A config value out of its range, or a combination a readout cannot use.
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        requirement: &'static str,
    },
    #[error("cube size {size} is not a power of two from 1 to 1024")]
    /// A cube size the encoder cannot reduce to one latent.
    InvalidSize {
        /// The size given.
        size: usize,
    },
    #[error("{values} σ_t values are not whole {size}³ volumes")]
    /// σ_t values that do not fill whole volumes.
    NotWholeVolumes {
        /// σ_t values given.
        values: usize,
        /// The size given.
        size: usize,
    },
    #[error(
        "the model reads one N³ grid (N a power of two) in a cubic box; this grid is {}×{}×{} voxels over {:.6}×{:.6}×{:.6} world units",
        resolution[0], resolution[1], resolution[2], extent[0], extent[1], extent[2]
    )]
    /// A grid the model cannot read as one volume.
    UnsupportedGrid {
        /// Its resolution.
        resolution: [usize; 3],
        /// Its box's extent, world units.
        extent: [f64; 3],
    },
    #[error("a query names volume {volume}, but only {latents} latents were given")]
    /// A query names a volume with no latent.
    VolumeOutOfRange {
        /// The volume index.
        volume: u32,
        /// Latents given.
        latents: usize,
    },
    #[error("the {readout} readout has no {what}")]
    /// A readout lacks what was asked of it.
    NotInThisReadout {
        /// The readout.
        readout: &'static str,
        /// What it lacks.
        what: &'static str,
    },
    #[error("'{path}' is not a voxtau model: {reason}")]
    /// A file that is not a valid model.
    BadModelFile {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    #[error(
        "the model answered optical depth {optical_depth} (occlusion logit {logit}): its weights overflow on this input"
    )]
    /// The network's answer overflowed.
    NonFiniteOutput {
        /// The optical depth.
        optical_depth: f32,
        /// The occlusion logit.
        logit: f32,
    },
    #[error(transparent)]
    /// Encoding would exceed the memory budget.
    Memory(#[from] voxel_grid::budget::MemoryError),
    #[error(transparent)]
    /// Reading or writing the file failed.
    Io(#[from] voxel_grid::io::IoError),
    #[error("the model's configuration cannot be serialised: {0}")]
    /// The config cannot be written into the file's metadata.
    Serialise(#[from] toml::ser::Error),
    #[error("tensor computation failed: {0}")]
    /// A tensor operation failed.
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    /// Whether the input is at fault (a config, a model file, a grid, a size, a path) rather than
    /// the computation (a tensor operation, a caller's inconsistent arguments).
    pub fn is_bad_input(&self) -> bool {
        match self {
            ModelError::InvalidConfig { .. }
            | ModelError::InvalidSize { .. }
            | ModelError::NotWholeVolumes { .. }
            | ModelError::UnsupportedGrid { .. }
            | ModelError::NotInThisReadout { .. }
            | ModelError::BadModelFile { .. }
            | ModelError::NonFiniteOutput { .. }
            | ModelError::Memory(_) => true,
            ModelError::Io(e) => e.is_bad_input(),
            ModelError::VolumeOutOfRange { .. }
            | ModelError::Serialise(_)
            | ModelError::Candle(_) => false,
        }
    }
}

impl From<voxel_grid::files::WriteError> for ModelError {
    fn from(e: voxel_grid::files::WriteError) -> Self {
        ModelError::Io(e.into())
    }
}

/// How f_σ and g_w encode the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoder {
    /// σ·a and a linear g_w: the latent is a linear code of the grid.
    Linear,
    /// The paper's: an MLP of σ, ReLU after every g_w level.
    Mlp,
}

/// How f_ω and f_x encode angles and positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputEncoding {
    /// sin/cos of `2^k·π·v` for `k < frequencies`, plus `v` itself.
    Fourier,
    /// A learned two-layer MLP of the raw input (the paper's f_x and f_ω).
    Learned,
}

/// How the volume's latent is read out for a query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Readout {
    /// The paper's: g_τ and f_τ are MLPs of `[w_n, z_ω]` and `[z_τ, z_x]`.
    #[default]
    Mlp,
    /// The latent is a code on an `L³` lattice over the unit cube (`latent = L³`, L = 2 or 4) and
    /// the optical depth is its dot product with the query ray's exact chord lengths through that
    /// lattice ([`crate::lattice::chords`]): `od = ℓ(x, ω) · w_n`. The direction and entry point
    /// (g_τ's and f_x's inputs) enter through `ℓ`, exactly: ray geometry is computed, not learned.
    /// f_σ = σ·1 and g_w is [`crate::lattice::optimal_coarsening`] laid out as a kernel-2 map, so
    /// the code is exact for grids of up to `L³` cells and the least-squares `L³` code of finer
    /// ones. f_τ, the occlusion gate, is a learned MLP of `ln` optical depth, `ln` chord length
    /// through cells with a positive code and `ln` total chord length; it is all that training
    /// updates ([`Model::trainable_vars`]).
    Chord,
}

/// The hyper-parameters of a model (the `[model]` table of a config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// D: features per voxel and of the volume's latent w_n.
    pub latent: usize,
    /// Width of the hidden layers of g_τ and f_τ.
    pub hidden: usize,
    /// f_σ and g_w.
    pub encoder: Encoder,
    /// f_ω.
    pub angle_encoding: InputEncoding,
    /// f_x.
    pub position_encoding: InputEncoding,
    /// Octaves of the Fourier features.
    pub frequencies: usize,
    #[serde(default)]
    /// g_τ and f_τ.
    pub readout: Readout,
}

impl ModelConfig {
    /// Checks every field's range and the combinations the readouts need.
    pub fn validate(&self) -> Result<(), ModelError> {
        let check = |ok: bool, field: &'static str, value: String, requirement: &'static str| {
            if ok {
                Ok(())
            } else {
                Err(ModelError::InvalidConfig {
                    field,
                    value,
                    requirement,
                })
            }
        };
        check(
            (1..=1024).contains(&self.latent),
            "latent",
            self.latent.to_string(),
            "it must lie in 1..=1024",
        )?;
        check(
            (1..=4096).contains(&self.hidden),
            "hidden",
            self.hidden.to_string(),
            "it must lie in 1..=4096",
        )?;
        check(
            self.frequencies <= 16,
            "frequencies",
            self.frequencies.to_string(),
            "it must be at most 16",
        )?;
        if self.readout == Readout::Chord {
            check(
                self.encoder == Encoder::Linear,
                "encoder",
                format!("{:?}", self.encoder).to_lowercase(),
                "the chord readout needs the linear encoder",
            )?;
            check(
                self.lattice().is_some(),
                "latent",
                self.latent.to_string(),
                "the chord readout needs latent = L³ with L = 2 or 4 (8 or 64)",
            )?;
        }
        Ok(())
    }

    /// L, the chord readout's lattice resolution, when `latent` is 8 or 64.
    pub fn lattice(&self) -> Option<usize> {
        match self.latent {
            8 => Some(2),
            64 => Some(4),
            _ => None,
        }
    }

    /// Width of z_ω or z_x for an input of `dims` values.
    fn encoded_width(&self, encoding: InputEncoding, dims: usize) -> usize {
        match encoding {
            InputEncoding::Fourier => dims * (1 + 2 * self.frequencies),
            InputEncoding::Learned => self.hidden,
        }
    }
}

/// `ln(1 + eˣ)`, computed as `max(x, 0) + ln(1 + e^−|x|)` so it neither overflows nor loses
/// small values.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?
}

/// A two-layer perceptron with ReLU.
struct Mlp {
    a: Linear,
    b: Linear,
}

impl Mlp {
    fn new(
        input: usize,
        hidden: usize,
        output: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            a: linear(input, hidden, vb.pp("0"))?,
            b: linear(hidden, output, vb.pp("1"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.b.forward(&self.a.forward(x)?.relu()?)
    }
}

/// g_w's `[8·L³, L³]` weight that applies [`crate::lattice::optimal_coarsening`] to the eight
/// children's `L³` codes laid out as one `(2L)³` lattice (rows `(dz, dy, dx, child cell)`).
fn chord_coarsening_weight(l: usize, seed: u64) -> Vec<f32> {
    let cells = l * l * l;
    let m = 2 * l;
    let samples = 400 * m * m * m;
    let p = crate::lattice::optimal_coarsening(l, &crate::lattice::ray_moment(m, samples, seed));
    let mut weight = vec![0.0f32; 8 * cells * cells];
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                for cz in 0..l {
                    for cy in 0..l {
                        for cx in 0..l {
                            let child = cx + l * (cy + l * cz);
                            let row = ((dz * 2 + dy) * 2 + dx) * cells + child;
                            let fine = (dx * l + cx) + m * ((dy * l + cy) + m * (dz * l + cz));
                            for c in 0..cells {
                                weight[row * cells + c] = p[c * 8 * cells + fine] as f32;
                            }
                        }
                    }
                }
            }
        }
    }
    weight
}

/// The largest weight magnitude a model file may hold: trained weights are of order one, and
/// beyond this the network's sums overflow f32 long before any answer means anything.
pub const MAX_WEIGHT: f32 = 1e6;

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
        occlusion: Mlp,
    },
}

/// One batch of predictions.
pub struct Prediction {
    /// Optical depth ≥ 0, `[Q]`.
    pub optical_depth: Tensor,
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
            Head::Mlp { .. } => None,
        };
        for (name, var) in model.sorted_vars() {
            let dims = var.dims().to_vec();
            let count: usize = dims.iter().product();
            let values: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; count]
            } else if chord.is_some() && name == "f_sigma.weight" {
                vec![1.0; count]
            } else if let (Some(l), "g_w.weight") = (chord, name.as_str()) {
                chord_coarsening_weight(l, seed)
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
        // The chord code stays linear in σ: no bias.
        let conv_bias = match config.readout {
            Readout::Mlp => Some(vb.get_with_hints(d, "g_w.bias", candle_nn::Init::Const(0.0))?),
            Readout::Chord => None,
        };
        let angle_width = config.encoded_width(config.angle_encoding, 3);
        let position_width = config.encoded_width(config.position_encoding, 3);
        // The chord readout reads the direction through the chords: it has no f_ω.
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
                occlusion: Mlp::new(3, config.hidden, 1, vb.pp("f_tau"))?,
            },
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

    /// The variables training updates, sorted by name: all of them for the MLP readout; only the
    /// occlusion gate f_τ for the chord readout, whose optical-depth path is already the
    /// least-squares optimum (exact up to `L³` cells) — an L1 loss has no vanishing gradient
    /// there, and Adam turns its rounding-noise signs into a random walk away from it (measured:
    /// size-4 wMAPE 0.000 → 0.116 in 3000 steps).
    pub fn trainable_vars(&self) -> Vec<candle_core::Var> {
        let chord = matches!(self.head, Head::Chord { .. });
        self.sorted_vars()
            .into_iter()
            .filter(|(name, _)| !chord || name.starts_with("f_tau."))
            .map(|(_, v)| v)
            .collect()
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
            Head::Chord { lattice, occlusion } => {
                // g_τ: the direction enters through the ray's chords ℓ(x, ω), exactly. The
                // optical-depth path has no trainable variables, so it is computed outside the
                // graph, sparsely (at most 3L − 2 cells per ray).
                let (od, features) =
                    self.chord_reading(*lattice, latents, volume, angles, entry)?;
                let q = od.len();
                let optical_depth = Tensor::from_vec(od, q, &self.device)?;
                let features = Tensor::from_vec(features, (q, 3), &self.device)?;
                let occlusion_logit = occlusion.forward(&features)?.squeeze(1)?;
                Ok(Prediction {
                    optical_depth,
                    occlusion_logit,
                })
            }
        }
    }

    /// f_τ(z_τ, f_x(entry)) of the MLP readout.
    fn mlp_readout(
        &self,
        position_mlp: Option<&Mlp>,
        f_tau: &Mlp,
        z_tau: &Tensor,
        entry: &Tensor,
    ) -> Result<Prediction, ModelError> {
        let z_x = match position_mlp {
            Some(mlp) => mlp.forward(entry)?.relu()?,
            None => self.fourier(entry)?,
        };
        let out = f_tau.forward(&Tensor::cat(&[z_tau, &z_x], 1)?)?;
        Ok(Prediction {
            optical_depth: softplus(&out.narrow(1, 0, 1)?.squeeze(1)?)?,
            occlusion_logit: out.narrow(1, 1, 1)?.squeeze(1)?,
        })
    }

    /// For one illumination direction (a directional render): z_τ = g_τ(w_n, z_ω) of every
    /// volume of `latents` `[B, D]`, computed once — `None` for the chord readout, whose reading
    /// has no per-direction latent.
    pub fn directional_latents(
        &self,
        latents: &Tensor,
        phi: f32,
        theta: f32,
    ) -> Result<Option<Tensor>, ModelError> {
        let Head::Mlp { g_tau, .. } = &self.head else {
            return Ok(None);
        };
        let b = latents.dim(0)?;
        let angles = Tensor::from_vec([phi, theta].repeat(b), (b, 2), &self.device)?;
        let z_omega = match &self.angle_mlp {
            Some(mlp) => mlp.forward(&angles)?.relu()?,
            None => self.fourier(&self.light_direction(&angles)?)?,
        };
        Ok(Some(
            g_tau
                .forward(&Tensor::cat(&[latents, &z_omega], 1)?)?
                .relu()?,
        ))
    }

    /// Predictions from [`Model::directional_latents`]: `z_tau` `[B, H]`, `volume` `[Q]`,
    /// `entry` `[Q, 3]` — the same numbers as [`Model::predict`] with that direction.
    pub fn predict_directional(
        &self,
        z_tau: &Tensor,
        volume: &Tensor,
        entry: &Tensor,
    ) -> Result<Prediction, ModelError> {
        let Head::Mlp {
            position_mlp,
            f_tau,
            ..
        } = &self.head
        else {
            return Err(ModelError::NotInThisReadout {
                readout: "chord",
                what: "directional latents",
            });
        };
        let z = z_tau.index_select(volume, 0)?;
        self.mlp_readout(position_mlp.as_ref(), f_tau, &z, entry)
    }

    /// True for the chord readout.
    pub fn is_chord(&self) -> bool {
        matches!(self.head, Head::Chord { .. })
    }

    /// The MLP readout's angle-conditioned latent z_τ = g_τ(w_n, z_ω) of every volume of
    /// `latents` `[B, D]` under every angle `(φ, θ)` (radians): row `v·A + a`, row-major. The chord
    /// readout has no such vector (see [`crate::analysis`]).
    pub fn angle_conditioned(
        &self,
        latents: &Tensor,
        angles: &[(f64, f64)],
    ) -> Result<Vec<f64>, ModelError> {
        let Head::Mlp { g_tau, .. } = &self.head else {
            return Err(ModelError::NotInThisReadout {
                readout: "chord",
                what: "angle-conditioned latent z_τ = g_τ(z_ω, w_n)",
            });
        };
        let (b, a) = (latents.dim(0)?, angles.len());
        let volume: Vec<u32> = (0..b * a).map(|i| (i / a) as u32).collect();
        let flat: Vec<f32> = (0..b * a)
            .flat_map(|i| [angles[i % a].0 as f32, angles[i % a].1 as f32])
            .collect();
        let angles = Tensor::from_vec(flat, (b * a, 2), &self.device)?;
        let w = latents.index_select(&Tensor::from_vec(volume, b * a, &self.device)?, 0)?;
        let z_omega = match &self.angle_mlp {
            Some(mlp) => mlp.forward(&angles)?.relu()?,
            None => self.fourier(&self.light_direction(&angles)?)?,
        };
        let z_tau = g_tau.forward(&Tensor::cat(&[&w, &z_omega], 1)?)?.relu()?;
        Ok(z_tau
            .flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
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

    /// For each query: the optical depth `max(0, ℓ · w)` and the occlusion gate's features
    /// `ln(10⁻⁶ + x)` of the optical depth, of the chord length through cells with a positive
    /// code and of the total chord length.
    fn chord_reading(
        &self,
        lattice: usize,
        latents: &Tensor,
        volume: &Tensor,
        angles: &Tensor,
        entry: &Tensor,
    ) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
        use rayon::prelude::*;
        let cells = lattice.pow(3);
        let codes = latents
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let volume = volume.to_vec1::<u32>()?;
        let angles = angles
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let entry = entry
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let q = volume.len();
        let b = codes.len() / cells;
        if let Some(&bad) = volume.iter().find(|&&v| v as usize >= b) {
            return Err(ModelError::VolumeOutOfRange {
                volume: bad,
                latents: b,
            });
        }
        // A cell counts as occupied above 1e-4 of its volume's largest code value: g_w's f32
        // sums leave rounding residue of about 1e-7 relative in cells that are empty.
        let positive: Vec<f32> = codes
            .chunks(cells)
            .map(|c| 1e-4 * c.iter().fold(0.0f32, |m, w| m.max(w.abs())))
            .collect();
        let mut od = vec![0.0f32; q];
        let mut features = vec![0.0f32; 3 * q];
        const CHUNK: usize = 512;
        od.par_chunks_mut(CHUNK)
            .zip(features.par_chunks_mut(3 * CHUNK))
            .enumerate()
            .for_each(|(chunk, (od, features))| {
                let mut ell = Vec::new();
                for (r, (od, f)) in od.iter_mut().zip(features.chunks_mut(3)).enumerate() {
                    let i = chunk * CHUNK + r;
                    let dir = ground_truth::light_travel_direction(
                        angles[2 * i] as f64,
                        angles[2 * i + 1] as f64,
                    );
                    let x = ground_truth::DVec3::new(
                        entry[3 * i] as f64,
                        entry[3 * i + 1] as f64,
                        entry[3 * i + 2] as f64,
                    );
                    crate::lattice::chords(x, dir, lattice, &mut ell);
                    let v = volume[i] as usize;
                    let code = &codes[v * cells..][..cells];
                    let (mut depth, mut crossed, mut total) = (0.0f64, 0.0f64, 0.0f64);
                    for &(c, len) in &ell {
                        let w = code[c as usize];
                        depth += w as f64 * len;
                        crossed += if w > positive[v] { len } else { 0.0 };
                        total += len;
                    }
                    let depth = depth.max(0.0);
                    *od = depth as f32;
                    let log = |v: f64| (1e-6 + v).ln() as f32;
                    f.copy_from_slice(&[log(depth), log(crossed), log(total)]);
                }
            });
        Ok((od, features))
    }

    /// Saves the variables and the configuration (as metadata) to a safetensors file, atomically.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        self.save_with(path, &[])
    }

    /// [`Model::save`] with extra metadata entries (for example a checkpoint's step).
    pub fn save_with(&self, path: &Path, extra: &[(&str, String)]) -> Result<(), ModelError> {
        let vars = self.sorted_vars();
        let tensors: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let config = toml::to_string(&self.config)?;
        let mut metadata = HashMap::from([
            ("voxtau_model".to_owned(), config),
            ("format".to_owned(), "voxtau-model-1".to_owned()),
        ]);
        for (k, v) in extra {
            metadata.insert((*k).to_owned(), v.clone());
        }
        let bytes =
            safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata))
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        voxel_grid::files::write_atomically(path, |w| std::io::Write::write_all(w, &bytes))?;
        Ok(())
    }

    /// Loads a model saved by [`Model::save`], checking the format, the config and every tensor.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        Ok(Self::load_with_metadata(path)?.0)
    }

    /// [`Model::load`], also returning the file's metadata.
    pub fn load_with_metadata(path: &Path) -> Result<(Self, HashMap<String, String>), ModelError> {
        let bytes = std::fs::read(path).map_err(|source| voxel_grid::io::IoError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// A model from the bytes of a file saved by [`Model::save`]; `path` names it in errors
    /// (for example a model built into a binary).
    pub fn from_bytes(
        bytes: &[u8],
        path: &Path,
    ) -> Result<(Self, HashMap<String, String>), ModelError> {
        let bad = |reason: String| ModelError::BadModelFile {
            path: path.to_owned(),
            reason,
        };
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
        let info = meta.metadata().clone().unwrap_or_default();
        if info.get("format").map(String::as_str) != Some("voxtau-model-1") {
            return Err(bad(
                "no voxtau-model-1 format tag in its metadata".to_owned()
            ));
        }
        let config_text = info
            .get("voxtau_model")
            .ok_or_else(|| bad("no model configuration in its metadata".to_owned()))?;
        let config: ModelConfig = toml::from_str(config_text)
            .map_err(|e| bad(format!("its configuration is malformed: {e}")))?;
        let model = Self::build(config).map_err(|e| bad(e.to_string()))?;
        let stored = candle_core::safetensors::load_buffer(bytes, &model.device)
            .map_err(|e| bad(e.to_string()))?;
        for (name, var) in model.sorted_vars() {
            let tensor = stored
                .get(&name)
                .ok_or_else(|| bad(format!("tensor '{name}' is missing")))?;
            if tensor.dims() != var.dims() {
                return Err(bad(format!(
                    "tensor '{name}' has shape {:?}, the config needs {:?}",
                    tensor.dims(),
                    var.dims()
                )));
            }
            let tensor = tensor.to_dtype(DType::F32)?;
            let values = tensor.flatten_all()?.to_vec1::<f32>()?;
            if let Some((i, v)) = values
                .iter()
                .enumerate()
                .find(|(_, v)| !v.is_finite() || v.abs() > MAX_WEIGHT)
            {
                return Err(bad(format!(
                    "tensor '{name}' holds {v} at element {i}; every weight must be finite, within ±{MAX_WEIGHT:e}"
                )));
            }
            var.set(&tensor)?;
        }
        if stored.len() != model.sorted_vars().len() {
            return Err(bad(format!(
                "{} tensors stored, the config has {}",
                stored.len(),
                model.sorted_vars().len()
            )));
        }
        Ok((model, info))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn config(encoder: Encoder, encoding: InputEncoding) -> ModelConfig {
        ModelConfig {
            latent: 8,
            hidden: 16,
            encoder,
            angle_encoding: encoding,
            position_encoding: encoding,
            frequencies: 3,
            readout: Readout::Mlp,
        }
    }

    fn queries(q: usize, b: usize, dev: &Device) -> (Tensor, Tensor, Tensor) {
        let volume = Tensor::from_vec(
            (0..q as u32).map(|i| i % b as u32).collect::<Vec<_>>(),
            q,
            dev,
        )
        .unwrap();
        let angles = Tensor::rand(0f32, 3.0, (q, 2), dev).unwrap();
        let entry = Tensor::rand(0f32, 1.0, (q, 3), dev).unwrap();
        (volume, angles, entry)
    }

    #[test]
    fn latents_and_predictions_have_the_right_shapes_for_every_size() -> Result<(), ModelError> {
        let chord = chord_config(8);
        for config in [
            config(Encoder::Linear, InputEncoding::Fourier),
            config(Encoder::Mlp, InputEncoding::Learned),
            chord,
        ] {
            let m = Model::new(config, 1)?;
            for n in [1usize, 2, 4, 8, 16] {
                let sigma = vec![1.0f32; 3 * n * n * n];
                let w = m.encode(&sigma, n)?;
                assert_eq!(w.dims(), &[3, 8]);
                let (v, a, e) = queries(7, 3, m.device());
                let p = m.predict(&w, &v, &a, &e)?;
                assert_eq!(p.optical_depth.dims(), &[7]);
                let tau = p.tau()?.to_vec1::<f32>()?;
                assert!(tau.iter().all(|t| *t > 0.0 && *t <= 1.0));
            }
            assert!(matches!(
                m.encode(&[1.0; 27], 3),
                Err(ModelError::InvalidSize { size: 3 })
            ));
        }
        Ok(())
    }

    fn chord_config(latent: usize) -> ModelConfig {
        ModelConfig {
            latent,
            hidden: 8,
            encoder: Encoder::Linear,
            angle_encoding: InputEncoding::Fourier,
            position_encoding: InputEncoding::Fourier,
            frequencies: 2,
            readout: Readout::Chord,
        }
    }

    #[test]
    fn an_untrained_chord_model_is_exact_up_to_its_lattice_and_bounded_beyond()
    -> Result<(), ModelError> {
        use ground_truth::{DdaTracer, Skipping};
        use voxel_grid::{Bounds, VoxelGrid};
        let m = Model::new(chord_config(8), 3)?;
        let mut rng = voxel_grid::random::SplitMix64::new(12);
        for n in [1usize, 2, 4, 8] {
            let cells = n * n * n;
            let sigma: Vec<f32> = (0..cells)
                .map(|_| {
                    if rng.next_f64() < 0.5 {
                        0.0
                    } else {
                        8.0 * rng.next_f64() as f32
                    }
                })
                .collect();
            let grid = VoxelGrid::new([n; 3], Bounds::unit(), sigma.clone()).unwrap();
            let tracer = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
            let queries: Vec<crate::dataset::Query> = (0..500)
                .map(|_| crate::dataset::random_query(&mut rng))
                .collect();
            let dev = m.device();
            let volume = Tensor::zeros(queries.len(), DType::U32, dev)?;
            let angles: Vec<f32> = queries
                .iter()
                .flat_map(|q| [q.phi as f32, q.theta as f32])
                .collect();
            let entry: Vec<f32> = queries
                .iter()
                .flat_map(|q| [q.entry.x as f32, q.entry.y as f32, q.entry.z as f32])
                .collect();
            let p = m.predict(
                &m.encode(&sigma, n)?,
                &volume,
                &Tensor::from_vec(angles, (queries.len(), 2), dev)?,
                &Tensor::from_vec(entry, (queries.len(), 3), dev)?,
            )?;
            let od = p.optical_depth.to_vec1::<f32>()?;
            let (mut err, mut total) = (0.0f64, 0.0f64);
            for (q, got) in queries.iter().zip(od) {
                let exact = tracer.trace_ray(&q.ray()).optical_depth;
                if n <= 2 {
                    // Exact up to f32 rounding (the code is f32; entries are rounded to f32).
                    assert!(
                        (got as f64 - exact).abs() <= 1e-4 * (1.0 + exact),
                        "n {n}: {got} vs {exact}"
                    );
                }
                err += (got as f64 - exact).abs();
                total += exact;
            }
            // Beyond the lattice the code is a least-squares summary: close on average.
            assert!(
                err / total < if n <= 2 { 1e-5 } else { 0.5 },
                "n {n}: {}",
                err / total
            );
        }
        Ok(())
    }

    #[test]
    fn chord_models_need_a_linear_encoder_and_a_cube_latent() {
        let mut c = chord_config(27);
        assert!(matches!(
            Model::new(c.clone(), 1),
            Err(ModelError::InvalidConfig {
                field: "latent",
                ..
            })
        ));
        c.latent = 8;
        c.encoder = Encoder::Mlp;
        assert!(matches!(
            Model::new(c, 1),
            Err(ModelError::InvalidConfig {
                field: "encoder",
                ..
            })
        ));
    }

    #[test]
    fn the_same_seed_gives_the_same_model_and_another_seed_another() -> Result<(), ModelError> {
        let weights = |seed| -> Result<Vec<Vec<f32>>, ModelError> {
            let m = Model::new(config(Encoder::Mlp, InputEncoding::Learned), seed)?;
            m.sorted_vars()
                .iter()
                .map(|(_, v)| Ok(v.as_tensor().flatten_all()?.to_vec1::<f32>()?))
                .collect()
        };
        assert_eq!(weights(3)?, weights(3)?);
        assert_ne!(weights(3)?, weights(4)?);
        Ok(())
    }

    #[test]
    fn linear_encoder_latent_is_linear_in_sigma() -> Result<(), ModelError> {
        let m = Model::new(config(Encoder::Linear, InputEncoding::Fourier), 1)?;
        // Zero bias: w(2σ) = 2·w(σ) and w(σ₁ + σ₂) = w(σ₁) + w(σ₂).
        m.sorted_vars()
            .iter()
            .find(|(k, _)| k == "g_w.bias")
            .unwrap()
            .1
            .set(&Tensor::zeros(8, DType::F32, m.device())?)?;
        let a: Vec<f32> = (0..64).map(|i| (i % 7) as f32).collect();
        let b: Vec<f32> = (0..64).map(|i| (i % 3) as f32 * 0.5).collect();
        let sum: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
        let wa = m.encode(&a, 4)?.to_vec2::<f32>()?;
        let wb = m.encode(&b, 4)?.to_vec2::<f32>()?;
        let ws = m.encode(&sum, 4)?.to_vec2::<f32>()?;
        for k in 0..8 {
            assert!((ws[0][k] - wa[0][k] - wb[0][k]).abs() < 1e-3, "{k}");
        }
        Ok(())
    }

    #[test]
    fn save_then_load_gives_identical_predictions_and_bad_files_are_named() -> Result<(), ModelError>
    {
        let dir = std::env::temp_dir().join(format!("voxtau-model-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.safetensors");
        let m = Model::new(config(Encoder::Mlp, InputEncoding::Fourier), 1)?;
        m.save(&path)?;
        let back = Model::load(&path)?;
        assert_eq!(back.config, m.config);
        let sigma: Vec<f32> = (0..2 * 64).map(|i| (i % 5) as f32).collect();
        let (v, a, e) = queries(9, 2, m.device());
        let p1 = m
            .predict(&m.encode(&sigma, 4)?, &v, &a, &e)?
            .tau()?
            .to_vec1::<f32>()?;
        let p2 = back
            .predict(&back.encode(&sigma, 4)?, &v, &a, &e)?
            .tau()?
            .to_vec1::<f32>()?;
        assert_eq!(p1, p2);
        // Corrupt and mismatched files.
        let junk = dir.join("junk.safetensors");
        std::fs::write(&junk, b"not a model").unwrap();
        assert!(matches!(
            Model::load(&junk),
            Err(ModelError::BadModelFile { .. })
        ));
        let truncated = dir.join("short.safetensors");
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
        assert!(matches!(
            Model::load(&truncated),
            Err(ModelError::BadModelFile { .. })
        ));
        let other = dir.join("plain.safetensors");
        candle_core::safetensors::save(
            &HashMap::from([("x", Tensor::zeros(2, DType::F32, m.device())?)]),
            &other,
        )?;
        match Model::load(&other) {
            Err(e) => assert!(e.to_string().contains("plain.safetensors"), "{e}"),
            Ok(_) => panic!("a plain safetensors file loaded as a model"),
        }
        Ok(())
    }

    #[test]
    fn the_loss_falls_when_overfitting_a_tiny_set() -> Result<(), ModelError> {
        use candle_nn::Optimizer;
        let m = Model::new(config(Encoder::Linear, InputEncoding::Fourier), 1)?;
        let dev = m.device().clone();
        let sigma: Vec<f32> = (0..4 * 8).map(|i| ((i * 7) % 5) as f32).collect();
        let (v, a, e) = queries(32, 4, &dev);
        let target = Tensor::rand(0.1f32, 0.9, 32, &dev)?;
        let vars: Vec<Var> = m.sorted_vars().into_iter().map(|(_, v)| v).collect();
        let mut opt = candle_nn::AdamW::new(
            vars,
            candle_nn::ParamsAdamW {
                lr: 1e-2,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        let loss_of = |m: &Model| -> Result<Tensor, ModelError> {
            let p = m.predict(&m.encode(&sigma, 2)?, &v, &a, &e)?;
            Ok((p.tau()? - &target)?.abs()?.mean_all()?)
        };
        let first = loss_of(&m)?.to_scalar::<f32>()?;
        for _ in 0..200 {
            let loss = loss_of(&m)?;
            opt.backward_step(&loss)?;
        }
        let last = loss_of(&m)?.to_scalar::<f32>()?;
        assert!(last < 0.5 * first, "{first} → {last}");
        Ok(())
    }
}
