//! The building blocks: the two-layer perceptron, the lattice readout's g_τ and f_τ, and the
//! chord code's closed-form coarsening.

use super::*;

/// `ln(1 + eˣ)`, computed as `max(x, 0) + ln(1 + e^−|x|)` so it neither overflows nor loses
/// small values.
pub(super) fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?
}

/// A two-layer perceptron with ReLU.
pub(super) struct Mlp {
    a: Linear,
    b: Linear,
}

impl Mlp {
    pub(super) fn new(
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

    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.b.forward(&self.a.forward(x)?.relu()?)
    }

    /// The weights as plain numbers, for evaluating many small inputs without tensors.
    pub(super) fn to_plain(&self) -> candle_core::Result<PlainMlp> {
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let zeros = |n: usize| vec![0.0; n];
        let (hidden, input) = self.a.weight().dims2()?;
        let (output, _) = self.b.weight().dims2()?;
        Ok(PlainMlp {
            input,
            hidden,
            output,
            a: flat(self.a.weight())?,
            a_bias: self
                .a
                .bias()
                .map(flat)
                .transpose()?
                .unwrap_or_else(|| zeros(hidden)),
            b: flat(self.b.weight())?,
            b_bias: self
                .b
                .bias()
                .map(flat)
                .transpose()?
                .unwrap_or_else(|| zeros(output)),
        })
    }
}

/// [`Mlp`]'s weights in row-major `Vec`s.
pub(super) struct PlainMlp {
    input: usize,
    hidden: usize,
    output: usize,
    a: Vec<f32>,
    a_bias: Vec<f32>,
    b: Vec<f32>,
    b_bias: Vec<f32>,
}

impl PlainMlp {
    /// The first output for input `x` (`input` values), as [`Mlp::forward`] computes it.
    pub(super) fn first_output(&self, x: &[f32]) -> f32 {
        debug_assert!(x.len() == self.input && self.output >= 1);
        let mut out = self.b_bias[0];
        for h in 0..self.hidden {
            let row = &self.a[h * self.input..(h + 1) * self.input];
            let pre: f32 = self.a_bias[h] + row.iter().zip(x).map(|(w, v)| w * v).sum::<f32>();
            out += self.b[h] * pre.max(0.0);
        }
        out
    }
}

/// g_w's `[8·L³, L³]` weight that applies [`crate::lattice::optimal_coarsening`] to the eight
/// children's `L³` codes laid out as one `(2L)³` lattice (rows `(dz, dy, dx, child cell)`).
pub(super) fn chord_coarsening_weight(l: usize, seed: u64) -> Vec<f32> {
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

/// The occlusion logit of a rule that is sure: sigmoid(±30) is 1 or 0 to f32 precision.
pub(super) const CERTAIN_LOGIT: f32 = 30.0;

/// The seed of the ray sample [`Model::linear_code`]'s coarsening is fitted to.
pub(super) const LINEAR_CODE_SEED: u64 = 1;

/// The lattice readout's g_τ: `z_τ = B·w + (U·z_ω) ⊙ (V·w)`, `[Q, L³]`, for latents `w` `[Q, D]`
/// and angle features `z_ω` `[Q, F]` (or `[1, F]`, broadcast).
pub(super) fn lattice_latent(
    w: &Tensor,
    z_omega: &Tensor,
    decode: &Tensor,
    angle: &Tensor,
    mix: &Tensor,
) -> candle_core::Result<Tensor> {
    let base = w.matmul(&decode.t()?)?;
    let gain = z_omega.matmul(&angle.t()?)?;
    let mixed = w.matmul(&mix.t()?)?;
    base + gain.broadcast_mul(&mixed)?
}

/// The lattice readout's f_τ: the optical depth `max(0, ℓ · z_τ)` and the occlusion gate, from
/// `z_τ` and the chords `ℓ` (both `[Q, L³]`).
pub(super) fn lattice_readout(
    z_tau: &Tensor,
    ell: &Tensor,
    occlusion: &Mlp,
) -> Result<Prediction, ModelError> {
    let raw = (ell * z_tau)?.sum(1)?;
    let optical_depth = raw.relu()?;
    let positive = (ell * z_tau.relu()?)?.sum(1)?;
    let total = ell.sum(1)?;
    let log = |t: &Tensor| t.affine(1.0, 1e-6)?.log();
    let features = Tensor::stack(&[log(&optical_depth)?, log(&positive)?, log(&total)?], 1)?;
    let occlusion_logit = occlusion.forward(&features)?.squeeze(1)?;
    Ok(Prediction {
        optical_depth,
        raw_optical_depth: Some(raw),
        occlusion_logit,
    })
}
