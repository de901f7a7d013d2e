//! The `[model]` table: encoders, readouts and their ranges.

use super::*;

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
    /// ones. M̂ is a rule, not a network: the ray crosses a lattice cell whose code is positive.
    /// Nothing in it is learned: it is the non-learned baseline ([`Model::linear_code`]), and
    /// training refuses it.
    Chord,
    /// Learned, over an `L³` lattice (`lattice` in the config): g_τ decodes the latent into one
    /// value per lattice cell and conditions it on the angle,
    /// `z_τ = B·w_n + (U·z_ω) ⊙ (V·w_n)` (B, V `[L³, D]`, U `[L³, F]`, z_ω Fourier features of the
    /// direction); f_τ reads it with the ray's exact chord lengths through the lattice
    /// `z_x = ℓ(x, ω)` (geometry, computed): optical depth `max(0, ℓ · z_τ)`, and an occlusion gate
    /// (an MLP of `ln` optical depth, `ln` chord length weighted by the positive part of z_τ, `ln`
    /// total chord length). With the linear encoder, every weight — f_σ, g_w, B, U, V and the gate
    /// — starts random and is learned.
    Lattice,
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
    /// L, the cells per axis of the lattice the `lattice` readout reads through (2, 4 or 8).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lattice: Option<usize>,
}

impl ModelConfig {
    /// The chord readout over a linear code of `latent` numbers (a cube of them, `n³`): the
    /// code read exactly along each ray's chords, no learned readout, so no hidden width and no
    /// Fourier octaves.
    pub fn chord(latent: usize) -> Self {
        ModelConfig {
            latent,
            hidden: 1,
            encoder: Encoder::Linear,
            angle_encoding: InputEncoding::Fourier,
            position_encoding: InputEncoding::Fourier,
            frequencies: 0,
            readout: Readout::Chord,
            lattice: None,
        }
    }

    /// Checks every field's range and the combinations the readouts need.
    pub fn validate(&self) -> Result<(), ModelError> {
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
        if self.readout == Readout::Lattice {
            check(
                self.encoder == Encoder::Linear,
                "encoder",
                format!("{:?}", self.encoder).to_lowercase(),
                "the lattice readout needs the linear encoder",
            )?;
            check(
                matches!(self.lattice, Some(2 | 4 | 8)),
                "lattice",
                format!("{:?}", self.lattice),
                "the lattice readout needs lattice = 2, 4 or 8",
            )?;
            check(
                self.angle_encoding == InputEncoding::Fourier,
                "angle_encoding",
                format!("{:?}", self.angle_encoding).to_lowercase(),
                "the lattice readout conditions on Fourier features of the direction",
            )?;
        }
        Ok(())
    }

    /// L, the lattice the readout reads through: the chord readout's (`latent` = 8 or 64), or the
    /// lattice readout's `lattice`.
    pub fn lattice(&self) -> Option<usize> {
        match self.readout {
            Readout::Chord => match self.latent {
                8 => Some(2),
                64 => Some(4),
                _ => None,
            },
            Readout::Lattice => self.lattice,
            Readout::Mlp => None,
        }
    }

    /// Width of z_ω or z_x for an input of `dims` values.
    pub(super) fn encoded_width(&self, encoding: InputEncoding, dims: usize) -> usize {
        match encoding {
            InputEncoding::Fourier => dims * (1 + 2 * self.frequencies),
            InputEncoding::Learned => self.hidden,
        }
    }
}

/// `Ok` when `ok`; otherwise the error that `field` holds `value`, which breaks `requirement`.
pub(crate) fn check(
    ok: bool,
    field: &'static str,
    value: String,
    requirement: &'static str,
) -> Result<(), ModelError> {
    if ok {
        Ok(())
    } else {
        Err(ModelError::InvalidConfig {
            field,
            value,
            requirement,
        })
    }
}
