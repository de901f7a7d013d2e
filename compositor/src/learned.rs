//! The learned brick compositor: every distinct occupied 8³ brick encoded once by the brick model
//! ([`neural_model::brick`]), decoded once into σ on its own voxels, and the decoded bricks traced
//! exactly — so composited τ is the product of the bricks' τ along each ray, M is "crosses a
//! decoded voxel with σ > 0", and a query costs what the exact DDA costs.
//!
//! The model reads blocks across brick faces (a brick's decoder sees its neighbours' numbers), so
//! every occupied brick keeps its code; identical codes (a solid interior) are stored once.
//! Where the model's code stores block means, each octant reads either the decoder's field or
//! the block means interpolated (the decoder's starting point, mass kept per block), whichever
//! its probe lines prefer — a byte of flags per occupied brick, counted: on smooth media the
//! decoder is not better than the interpolation, and this keeps it from being worse.
//! Within a byte budget ([`Options::max_bytes`]) the octants the model decodes worst are refined
//! up a ladder of occupancy masks and 4- and 8-bit voxels ([`crate::refine`]), ranked by the τ
//! error they remove per byte.
//!
//! [`BrickCompositor::block_mean`] is the control: the same bytes, the same refinement and the
//! same tracing with the block means interpolated trilinearly (the decoder's starting point, mass
//! kept per block) in place of the model's decoding, so the gap between the two is what the
//! learning adds.

use crate::encode::Distinct;
use crate::refine::Refinement;
use crate::{CompositorError, Options, Stats};
use ground_truth::{DdaTracer, Ray, Skipping, Throughput, ThroughputEstimator, TraceError};
use neural_model::brick::{
    BRICK, BrickCode, BrickModel, DecodedFields, Encoder, Scene, VOXELS, block_voxels, code_bytes,
    conserve_block_mass, interpolated_fields, stored_mean,
};
use rayon::prelude::*;
use voxel_grid::VoxelGrid;

/// The largest σ_t × brick edge (the optical depth across a brick) a code holds; a brick with a
/// voxel beyond it is stored as its voxels (its τ is 0 to f64 across any voxel of it long
/// before, and the decoder's f32 arithmetic would overflow on it).
const LARGEST_CODED_OPTICAL_DEPTH: f64 = 1e12;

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
    /// latent number (8 bits of the brick's scale), interpolated trilinearly (the decoder's
    /// starting point) and scaled to the block's stored mass.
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
        let mut local: Vec<f32> = grid
            .sigma_t()
            .par_iter()
            .map(|&v| (v as f64 * edge) as f32)
            .collect();
        // Bricks beyond the coded range are kept exactly, outside the model's sight.
        let nb = res.map(|n| n.div_ceil(BRICK));
        let brick_of = |i: usize| {
            let (x, y, z) = (i % res[0], (i / res[0]) % res[1], i / (res[0] * res[1]));
            x / BRICK + nb[0] * (y / BRICK + nb[1] * (z / BRICK))
        };
        let mut kept_exactly = vec![false; nb.iter().product()];
        for (i, &v) in local.iter().enumerate() {
            if v.is_nan() || v as f64 > LARGEST_CODED_OPTICAL_DEPTH {
                kept_exactly[brick_of(i)] = true;
            }
        }
        let exact_bricks = kept_exactly.iter().filter(|&&e| e).count();
        if exact_bricks > 0 {
            local
                .par_iter_mut()
                .enumerate()
                .filter(|(i, _)| kept_exactly[brick_of(*i)])
                .for_each(|(_, v)| *v = 0.0);
        }
        let scene = Scene::of(res, &local);
        let n = scene.occupied.len();
        let truth = brick_values(&scene, res, &local);
        let (codes, fields, flag_bytes, interpolated_octants) = match coder {
            Coder::Learned(model) => {
                let codes = model.encode(&scene, res, &local, options.latent_bits)?;
                let decoded = model.decode_fields(&scene, &codes)?;
                if model.encoder() == Encoder::BlockMean {
                    // Each octant keeps the decoder's field or the interpolation it starts
                    // from, whichever its probes prefer: a byte of flags per occupied brick.
                    let (fields, chosen) =
                        choose_fields(&truth, decoded, interpolated(&scene, &codes));
                    (codes, fields, n, chosen)
                } else {
                    (codes, decoded, 0, 0)
                }
            }
            Coder::BlockMean => {
                let codes = block_means(&scene, &truth, options.latent_bits);
                let fields = interpolated(&scene, &codes);
                (codes, fields, 0, 0)
            }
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
        let mut bytes = bricks * 4
            + unique * code_bytes(options.latent_bits)
            + flag_bytes
            + exact_bricks * VOXELS * 4;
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
        if exact_bricks > 0 {
            sigma
                .par_iter_mut()
                .zip(grid.sigma_t().par_iter())
                .enumerate()
                .filter(|(i, _)| kept_exactly[brick_of(*i)])
                .for_each(|(_, (d, &v))| *d = v);
        }
        let decoded_grid = VoxelGrid::new(res, grid.bounds(), sigma)
            .map_err(|e| CompositorError::Decoded(e.to_string()))?;
        let stats = Stats {
            bricks,
            occupied_bricks: n,
            unique_latents: unique,
            out_of_domain_bricks: exact_bricks,
            exact_bricks,
            split_bricks: 0,
            raw_bricks: raw,
            masked_octants: bought.masks,
            residual_octants: bought.residuals,
            coarse_octants: bought.coarse,
            stored_octants: bought.stored,
            interpolated_octants,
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

/// The control's codes: per brick, each 2×2×2 block's mean σ_local over the brick's scale,
/// stored at `bits` as the block-mean encoder stores it.
fn block_means(scene: &Scene, truth: &[f32], bits: u8) -> Vec<BrickCode> {
    truth
        .par_chunks(VOXELS)
        .zip(&scene.scales)
        .map(|(brick, &scale)| BrickCode {
            scale,
            latent: std::array::from_fn(|k| {
                let sum: f32 = block_voxels(k).iter().map(|&v| brick[v]).sum();
                stored_mean(sum / 8.0 / scale, bits)
            }),
        })
        .collect()
}

/// Block means read without learning: interpolated trilinearly between the numbers (across
/// brick faces, the decoder's starting point), then scaled so each block holds its stored mass
/// (a mip-map level, filtered and mass-exact).
fn interpolated(scene: &Scene, codes: &[BrickCode]) -> DecodedFields {
    let mut fields = interpolated_fields(scene, codes);
    conserve_block_mass(&mut fields, codes);
    fields
}

/// Per octant, the interpolated fields where their probe τ error against `truth` is smaller and
/// they flip M on no more probe lines, the decoder's elsewhere (both `n × 512`); and how many
/// octants took the interpolation.
fn choose_fields(
    truth: &[f32],
    decoded: DecodedFields,
    interpolated: DecodedFields,
) -> (DecodedFields, usize) {
    let prefer = crate::refine::prefer_second(truth, &decoded, &interpolated);
    let mut fields = decoded;
    let mut chosen = 0;
    for (i, octants) in prefer.iter().enumerate() {
        for k in (0..8).filter(|&k| octants[k]) {
            chosen += 1;
            for j in 0..VOXELS / 8 {
                let at = i * VOXELS + crate::refine::voxel_of(k, j);
                fields.density[at] = interpolated.density[at];
                fields.occupied[at] = interpolated.occupied[at];
            }
        }
    }
    (fields, chosen)
}

impl ThroughputEstimator for BrickCompositor {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        self.tracer.trace(rays)
    }
}
