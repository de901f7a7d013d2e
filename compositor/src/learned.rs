//! The learned brick compositor: every distinct occupied 8³ brick encoded once by the brick model
//! ([`neural_model::brick`]), decoded once into σ on its own voxels, and the decoded bricks traced
//! exactly — so composited τ is the product of the bricks' τ along each ray, M is "crosses a
//! decoded voxel with σ > 0", and a query costs what the exact DDA costs.
//!
//! The model reads blocks across brick faces (a brick's decoder sees its neighbours' numbers), so
//! every occupied brick keeps its code; identical codes (a solid interior) are stored once.
//! Within a byte budget ([`Options::max_bytes`]) the octants the model decodes worst are refined
//! up a ladder of occupancy masks and 4- and 8-bit voxels ([`crate::refine`]), ranked by the τ
//! error they remove per byte.
//!
//! [`BrickCompositor::block_mean`] is the control: the same bytes, the same refinement and the
//! same tracing with each block's mean in place of the model's decoding, so the gap between the
//! two is what the learning adds.

use crate::encode::Distinct;
use crate::refine::Refinement;
use crate::{CompositorError, Options, Stats};
use ground_truth::{DdaTracer, Ray, Skipping, Throughput, ThroughputEstimator, TraceError};
use neural_model::brick::{
    BRICK, BrickCode, BrickModel, DecodedFields, Encoder, Scene, VOXELS, code_bytes, stored_mean,
};
use rayon::prelude::*;
use voxel_grid::VoxelGrid;

/// A grid as learned brick codes, decoded and traced exactly.
pub struct BrickCompositor {
    tracer: DdaTracer<'static>,
    stats: Stats,
}

/// What writes a brick's first decoded field from its code.
enum Coder<'m> {
    /// The learned brick model.
    Learned(&'m BrickModel),
    /// The non-learned control at the same bytes: each 2×2×2 block's mean σ, stored like a
    /// latent number (8 bits of the brick's scale), written on the block's eight voxels.
    BlockMean,
}

impl BrickCompositor {
    /// Encodes `grid` with `model` at `options` (the brick size must be the model's, 8).
    pub fn new(
        model: &BrickModel,
        grid: &VoxelGrid,
        options: Options,
    ) -> Result<Self, CompositorError> {
        Self::build(grid, options, Coder::Learned(model))
    }

    /// The control for the learned model: the same bytes per brick (64 numbers at
    /// `options.latent_bits` and an f32 scale) holding each 2×2×2 block's mean σ instead of a
    /// learned code, the same refinement within the budget, traced the same way — so a
    /// comparison with [`BrickCompositor::new`] measures what the learning adds.
    pub fn block_mean(grid: &VoxelGrid, options: Options) -> Result<Self, CompositorError> {
        Self::build(grid, options, Coder::BlockMean)
    }

    fn build(grid: &VoxelGrid, options: Options, coder: Coder) -> Result<Self, CompositorError> {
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
        // σ_local, the bricks' σ padded to 8³, the decoder's two fields, the refined bricks and
        // the decoded grid.
        voxel_grid::budget::check(
            format!(
                "the learned brick representation of a {}×{}×{} grid",
                res[0], res[1], res[2]
            ),
            res.iter().map(|&n| n as u128).product::<u128>() * 4 * 6,
        )
        .map_err(neural_model::model::ModelError::from)?;
        let local: Vec<f32> = grid
            .sigma_t()
            .par_iter()
            .map(|&v| (v as f64 * edge) as f32)
            .collect();
        let scene = Scene::of(res, &local);
        let n = scene.occupied.len();
        let truth = brick_values(&scene, res, &local);
        let (codes, fields) = match coder {
            Coder::Learned(model) => {
                let codes = model.encode(&scene, res, &local, options.latent_bits)?;
                let fields = model.decode_fields(&scene, &codes)?;
                (codes, fields)
            }
            Coder::BlockMean => block_means(&scene, &truth, options.latent_bits),
        };
        // Codes of block means store each block's σ mass: a masked octant spreads exactly that.
        let stores_means = match coder {
            Coder::Learned(model) => model.encoder() == Encoder::BlockMean,
            Coder::BlockMean => true,
        };
        let mass: Option<Vec<f32>> = stores_means.then(|| {
            codes
                .iter()
                .flat_map(|c| c.latent.map(|m| 8.0 * m * c.scale))
                .collect()
        });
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
        let (raw, bought, decoded) = match options.max_bytes {
            Some(budget) => {
                let mut refinement =
                    Refinement::new(&truth, &fields, mass.as_deref(), options.latent_bits);
                refinement.spend(budget, &mut bytes);
                (
                    refinement.refined_bricks(),
                    refinement.bought(),
                    refinement.into_decoded(),
                )
            }
            None => (0, Default::default(), fields.gated()),
        };
        // The decoded grid, σ back in world units.
        let mut sigma = vec![0.0f32; res.iter().product()];
        let nb = scene.bricks;
        // One z slice at a time, in parallel: each voxel from its brick's decoded field.
        sigma
            .par_chunks_mut(res[0] * res[1])
            .enumerate()
            .for_each(|(z, slice)| {
                for y in 0..res[1] {
                    for x in 0..res[0] {
                        let b = x / BRICK + nb[0] * (y / BRICK + nb[1] * (z / BRICK));
                        if let Some(&slot) = scene.slot.get(b).filter(|&&s| s != u32::MAX) {
                            let v = x % BRICK + BRICK * (y % BRICK + BRICK * (z % BRICK));
                            let value = decoded[slot as usize * VOXELS + v];
                            slice[x + res[0] * y] = (value as f64 / edge) as f32;
                        }
                    }
                }
            });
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
            masked_octants: bought.masks,
            residual_octants: bought.residuals,
            coarse_octants: bought.coarse,
            stored_octants: bought.stored,
            representation_bytes: bytes,
            dense_bytes: res.iter().product::<usize>() * 4,
        };
        let tracer = DdaTracer::owning(decoded_grid, Skipping::Auto, None)?;
        Ok(Self { tracer, stats })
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

/// The occupied bricks' σ_local (slot order), each padded to 8³ (`n × 512`, x fastest).
fn brick_values(scene: &Scene, res: [usize; 3], local: &[f32]) -> Vec<f32> {
    let nb = scene.bricks;
    let mut truth = vec![0.0f32; scene.occupied.len() * VOXELS];
    truth
        .par_chunks_mut(VOXELS)
        .zip(&scene.occupied)
        .for_each(|(brick, &b)| {
            let at = [b % nb[0], (b / nb[0]) % nb[1], b / (nb[0] * nb[1])].map(|c| c * BRICK);
            for (v, value) in brick.iter_mut().enumerate() {
                let (x, y, z) = (at[0] + v % 8, at[1] + (v / 8) % 8, at[2] + v / 64);
                if x < res[0] && y < res[1] && z < res[2] {
                    *value = local[x + res[0] * (y + res[1] * z)];
                }
            }
        });
    truth
}

/// The block-mean control's codes and fields: per brick, each 2×2×2 block's mean σ_local over
/// the brick's scale, stored at `bits` as the block-mean encoder stores it, written on the
/// block's voxels (a mip-map level at voxel resolution).
fn block_means(scene: &Scene, truth: &[f32], bits: u8) -> (Vec<BrickCode>, DecodedFields) {
    let codes: Vec<BrickCode> = truth
        .par_chunks(VOXELS)
        .zip(&scene.scales)
        .map(|(brick, &scale)| BrickCode {
            scale,
            latent: std::array::from_fn(|k| {
                let [bx, by, bz] = [k % 4, (k / 4) % 4, k / 16].map(|c| 2 * c);
                let sum: f32 = (0..8)
                    .map(|s| {
                        let (x, y, z) = (bx + (s & 1), by + ((s >> 1) & 1), bz + (s >> 2));
                        brick[x + BRICK * (y + BRICK * z)]
                    })
                    .sum();
                stored_mean(sum / 8.0 / scale, bits)
            }),
        })
        .collect();
    let density: Vec<f32> = codes
        .iter()
        .flat_map(|c| {
            (0..VOXELS).map(|v| {
                let (x, y, z) = (v % 8, (v / 8) % 8, v / 64);
                c.scale * c.latent[x / 2 + 4 * (y / 2 + 4 * (z / 2))]
            })
        })
        .collect();
    let occupied = density.iter().map(|&d| d > 0.0).collect();
    (codes, DecodedFields { density, occupied })
}

impl ThroughputEstimator for BrickCompositor {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        self.tracer.trace(rays)
    }
}
