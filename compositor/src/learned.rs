//! The learned brick compositor: every distinct occupied 8³ brick encoded once by the brick model
//! ([`neural_model::brick`]), decoded once into σ on its own voxels, and the decoded bricks traced
//! exactly — so composited τ is the product of the bricks' τ along each ray, M is "crosses a
//! decoded voxel with σ > 0", and a query costs what the exact DDA costs.
//!
//! The model reads blocks across brick faces (a brick's decoder sees its neighbours' numbers), so
//! every occupied brick keeps its code; identical codes (a solid interior) are stored once.
//! Within a byte budget ([`Options::max_bytes`]) the octants (4³ sub-bricks) the model decodes
//! worst — by Σ|τ − τ̂| over fixed lines through them, the error that is measured, not that of σ —
//! are also stored voxel by voxel: 64 numbers and an f32 scale at 8 bits each (every positive voxel
//! at least one step, so occupancy stays exact), empty octants free and identical ones shared,
//! plus a 32-byte table per brick that has any, for as long as the representation stays within
//! the budget.

use crate::baseline::stored_8bit_value;
use crate::encode::{Distinct, sub_brick};
use crate::{CompositorError, Options, Stats};
use ground_truth::{DdaTracer, Ray, Skipping, Throughput, ThroughputEstimator, TraceError};
use neural_model::brick::{BRICK, BrickModel, Scene, VOXELS, code_bytes};
use voxel_grid::VoxelGrid;

/// A grid as learned brick codes, decoded and traced exactly.
pub struct BrickCompositor {
    tracer: DdaTracer<'static>,
    stats: Stats,
}

/// Bytes of one 4³ sub-brick stored voxel by voxel at `bits`.
fn sub_brick_bytes(bits: u8) -> usize {
    64 * bits as usize / 8 + if bits == 8 { 4 } else { 0 }
}

/// Fixed random lines through a brick (isotropic directions, uniform over its shadow): their
/// chords through the 8³ voxels, brick edges — the probes that rank bricks for refinement.
fn probe_lines() -> Vec<Vec<(u32, f64)>> {
    let mut r = voxel_grid::random::SplitMix64::new(0x9e0b);
    (0..48)
        .map(|_| neural_model::lattice::random_line(&mut r, BRICK))
        .collect()
}

/// A brick of σ_local stored voxel by voxel at `bits`, as read back: 8 bits are `k/255` of its
/// largest value, with every positive voxel at least one step.
fn stored_raw(sigma: &[f32], bits: u8) -> Vec<f32> {
    if bits != 8 {
        return sigma.to_vec();
    }
    let peak = sigma.iter().fold(0.0f32, |m, &v| m.max(v));
    sigma.iter().map(|&v| stored_8bit_value(v, peak)).collect()
}

impl BrickCompositor {
    /// Encodes `grid` with `model` at `options` (the brick size must be the model's, 8).
    pub fn new(
        model: &BrickModel,
        grid: &VoxelGrid,
        options: Options,
    ) -> Result<Self, CompositorError> {
        if options.brick_size != BRICK {
            return Err(CompositorError::BrickModelSize {
                brick_size: options.brick_size,
            });
        }
        if options.latent_bits != 32 && options.latent_bits != 8 {
            return Err(CompositorError::InvalidLatentBits {
                bits: options.latent_bits,
            });
        }
        let edge = crate::cubic_voxel(grid)? * BRICK as f64;
        let res = grid.resolution();
        // σ_local and the decoded grid beside the input, and a code and a decoded brick per
        // occupied brick.
        voxel_grid::budget::check(
            format!(
                "the learned brick representation of a {}×{}×{} grid",
                res[0], res[1], res[2]
            ),
            res.iter().map(|&n| n as u128).product::<u128>() * 4 * 3,
        )
        .map_err(neural_model::model::ModelError::from)?;
        let local: Vec<f32> = grid
            .sigma_t()
            .iter()
            .map(|&v| (v as f64 * edge) as f32)
            .collect();
        let scene = Scene::of(res, &local);
        let codes = model.encode(&scene, res, &local, options.latent_bits)?;
        let mut decoded = model.decode(&scene, &codes)?;
        let n = scene.occupied.len();
        // The brick's σ_local, padded to 8³.
        let brick_sigma = |slot: usize| {
            let b = scene.occupied[slot];
            let nb = scene.bricks;
            let at = [b % nb[0], (b / nb[0]) % nb[1], b / (nb[0] * nb[1])].map(|c| c * BRICK);
            let mut out = vec![0.0f32; VOXELS];
            for (v, o) in out.iter_mut().enumerate() {
                let (x, y, z) = (at[0] + v % 8, at[1] + (v / 8) % 8, at[2] + v / 64);
                if x < res[0] && y < res[1] && z < res[2] {
                    *o = local[x + res[0] * (y + res[1] * z)];
                }
            }
            out
        };
        // Distinct codes are stored once.
        let mut distinct = Distinct::default();
        for c in &codes {
            let mut key: Vec<f32> = c.latent.to_vec();
            key.push(c.scale);
            distinct.id(&key);
        }
        let unique = distinct.contents.len();
        let bricks = scene.bricks.iter().product::<usize>();
        let mut bytes = bricks * 4 + unique * code_bytes(options.latent_bits);
        // The worst-decoded bricks stored voxel by voxel as well, while the budget allows.
        let mut raw = 0;
        if let Some(budget) = options.max_bytes {
            let sigma: Vec<Vec<f32>> = (0..n).map(brick_sigma).collect();
            // The error that matters: of τ along lines through each octant, not of σ.
            let lines = probe_lines();
            let octant_of = |c: u32| {
                let c = c as usize;
                (c % 8) / 4 + 2 * (((c / 8) % 8) / 4) + 4 * ((c / 64) / 4)
            };
            let mut order: Vec<(f64, usize, usize)> = (0..n)
                .flat_map(|i| {
                    let decoded = &decoded[i * VOXELS..][..VOXELS];
                    let mut error = [0.0f64; 8];
                    for line in &lines {
                        let (mut od, mut od_hat) = ([0.0f64; 8], [0.0f64; 8]);
                        for &(c, l) in line {
                            od[octant_of(c)] += l * sigma[i][c as usize] as f64;
                            od_hat[octant_of(c)] += l * decoded[c as usize] as f64;
                        }
                        for k in 0..8 {
                            error[k] += ((-od[k]).exp() - (-od_hat[k]).exp()).abs();
                        }
                    }
                    (0..8).map(move |k| (error[k], i, k))
                })
                .filter(|(e, _, _)| *e > 0.0)
                .collect();
            order.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
            let mut subs = Distinct::default();
            let mut tabled = vec![false; n];
            for (_, i, k) in order {
                let part = sub_brick(&sigma[i], BRICK, k);
                let occupied = part.iter().any(|&v| v != 0.0);
                let new = occupied && subs.find(&part).is_none();
                let cost = usize::from(new) * sub_brick_bytes(options.latent_bits)
                    + if tabled[i] { 0 } else { 8 * 4 };
                if bytes + cost > budget {
                    continue;
                }
                bytes += cost;
                if !tabled[i] {
                    tabled[i] = true;
                    raw += 1;
                }
                if occupied {
                    subs.id(&part);
                }
                // The octant as stored, written back into the brick.
                let stored = stored_raw(&part, options.latent_bits);
                let (ox, oy, oz) = ((k & 1) * 4, ((k >> 1) & 1) * 4, (k >> 2) * 4);
                for (j, &v) in stored.iter().enumerate() {
                    let (x, y, z) = (ox + j % 4, oy + (j / 4) % 4, oz + j / 16);
                    decoded[i * VOXELS + x + BRICK * (y + BRICK * z)] = v;
                }
            }
        }
        // The decoded grid, σ back in world units.
        let mut sigma = vec![0.0f32; res.iter().product()];
        let nb = scene.bricks;
        for (slot, &b) in scene.occupied.iter().enumerate() {
            let at = [b % nb[0], (b / nb[0]) % nb[1], b / (nb[0] * nb[1])].map(|c| c * BRICK);
            let field = &decoded[slot * VOXELS..][..VOXELS];
            for (v, &value) in field.iter().enumerate() {
                let (x, y, z) = (at[0] + v % 8, at[1] + (v / 8) % 8, at[2] + v / 64);
                if x < res[0] && y < res[1] && z < res[2] {
                    sigma[x + res[0] * (y + res[1] * z)] = (value as f64 / edge) as f32;
                }
            }
        }
        let decoded_grid = VoxelGrid::new(res, grid.bounds(), sigma)
            .map_err(|e| CompositorError::Decoded(e.to_string()))?;
        let stats = Stats {
            bricks,
            occupied_bricks: n,
            unique_latents: unique,
            out_of_domain_bricks: 0,
            exact_bricks: 0,
            split_bricks: 0,
            raw_bricks: raw,
            representation_bytes: bytes,
            dense_bytes: res.iter().product::<usize>() * 4,
        };
        Ok(Self {
            tracer: DdaTracer::owning(decoded_grid, Skipping::Auto, None)?,
            stats,
        })
    }

    /// What the compositor holds and how it was built.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// The decoded grid the rays walk (σ_t, 1/world units).
    pub fn decoded(&self) -> &VoxelGrid {
        self.tracer.grid()
    }
}

impl ThroughputEstimator for BrickCompositor {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        self.tracer.trace(rays)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_bricks_keep_occupancy_and_stay_within_half_a_step() {
        let sigma: Vec<f32> = (0..VOXELS)
            .map(|i| {
                if i % 3 == 0 {
                    0.0
                } else {
                    1e-4 + (i as f32) * 0.01
                }
            })
            .collect();
        let stored = stored_raw(&sigma, 8);
        let peak = sigma.iter().fold(0.0f32, |m, &v| m.max(v));
        for (a, b) in sigma.iter().zip(&stored) {
            assert_eq!(*a > 0.0, *b > 0.0);
            assert!((a - b).abs() <= peak / 255.0 + 1e-6, "{a} vs {b}");
        }
        assert_eq!(stored_raw(&sigma, 32), sigma);
        assert_eq!(sub_brick_bytes(8), 68);
    }
}
