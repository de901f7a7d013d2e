//! Neural throughput of big grids: split into bricks, encode each distinct brick once, walk every
//! ray through the bricks it crosses and composite `τ = Π τ_b`, `M = any M_b`.
//!
//! Module [`lod`] answers wide beams (a far view's pixels) from coarse cells instead: the levels
//! of detail, learned and not.
//!
//! Two representations composite here. The learned brick model ([`BrickCompositor`], the
//! default) decodes every brick once into σ on its voxels and traces the decoded grid exactly, so
//! it answers at the DDA's speed (module `learned`). A cube model or the linear code
//! ([`Compositor`]) answers per (ray, brick) query, as below.
//!
//! The model answers for one small volume in its unit cube; a scene is many of them. The shape of
//! this crate follows from skipping what a scene does not need:
//! - **Empty bricks** are never encoded and cost a ray nothing (τ_b = 1); a ray that misses the
//!   scene box costs one slab test.
//! - **Identical bricks** (same content hash and the same σ_t — a solid interior is full of them)
//!   share one latent: the angle-independent `w_n` is computed once per distinct brick per scene,
//!   and when all rays of a batch share one direction (a directional render) a model with a
//!   per-direction latent computes `z_τ = g_τ(z_ω, w_n)` once per distinct brick for it
//!   ([`neural_model::model::Model::directional_latents`]); the linear code (chord readout) has
//!   none to compute.
//! - **Rays** walk the brick lattice with a DDA whose plane crossings are computed afresh from the
//!   origin (no drift), and every (ray, brick) pair becomes one query; all queries of a batch go
//!   to the model together.
//! - **Units.** A brick of world edge `L` is read with `σ_local = σ_world × L` and entry points
//!   relative to the brick's box, which leaves optical depths unchanged. Bricks at the far edges
//!   of a grid whose resolution is not a multiple of the brick size are padded with empty voxels.
//! - **Out of the model's domain** (σ_local above [`neural_model::dataset::SIGMA_MAX`]) a brick is
//!   by default traced exactly instead, segment by segment, and counted in
//!   [`Stats::exact_bricks`]; [`OutOfDomain`] can also split it (σ_local halves) or let the model
//!   extrapolate. Measured (BENCHMARKS.md): extrapolating is much worse in optically thick bricks,
//!   splitting and exact tracing both keep the error down.
//! - **Refinement within a byte budget** ([`Options::max_bytes`]): a brick of S³ voxels is read
//!   through a D-number code, which cannot hold every detail (the linear code's 4³ lattice is
//!   exact only when the content is uniform over 2×2×2 blocks at S = 8). Bricks with the most detail (Σ|σ − its 2×2×2 block
//!   mean|) are split into eight sub-bricks of (S/2)³, each with its own latent, for as long as the
//!   representation stays within the budget.
//! - **Latent storage** ([`Options::latent_bits`]): f32, or 8 bits per number with one f32 scale
//!   per latent; the queries use exactly the stored (dequantised) values, so the measured error is
//!   the error of what is stored.

#![deny(missing_docs)]
#![forbid(unsafe_code)]

use ground_truth::lattice::Segment;
use ground_truth::{DVec3, DdaTracer, Ray, Throughput, ThroughputEstimator, TraceError};
use neural_model::model::{Model, ModelError};
use voxel_grid::VoxelGrid;

/// Errors from building a compositor.
#[derive(Debug, thiserror::Error)]
pub enum CompositorError {
    #[error("brick size {brick_size} must be a power of two from 1 to 256")]
    /// A brick size that is not a power of two from 1 to 256.
    InvalidBrickSize {
        /// The brick size given.
        brick_size: usize,
    },
    #[error(
        "the compositor needs cubic voxels (bricks are read in the model's unit cube); this grid's voxels are {size:?} world units"
    )]
    /// Voxels that are not cubes.
    NonCubicVoxels {
        /// The voxel size along x, y, z, world units.
        size: [f64; 3],
    },
    #[error("latent bits {bits} must be 32 or 8")]
    /// Latent bits other than 32 or 8.
    InvalidLatentBits {
        /// The bits given.
        bits: u8,
    },
    #[error(
        "the learned brick model reads bricks of {}³ voxels; --brick {brick_size} needs a model of that size (or --method linear)",
        neural_model::brick::BRICK
    )]
    /// A brick size the brick model was not built for.
    BrickModelSize {
        /// The brick size given.
        brick_size: usize,
    },
    #[error("cannot read model '{path}': {source}")]
    /// A model file that cannot be read.
    ReadModel {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    #[error("the decoded grid is invalid: {0}")]
    /// The brick model decoded values a grid cannot hold (an internal failure).
    Decoded(String),
    #[error(transparent)]
    /// A model error.
    Model(#[from] ModelError),
    #[error(transparent)]
    /// A tracer error (out-of-domain bricks are traced exactly).
    Trace(#[from] TraceError),
}

impl CompositorError {
    /// Whether the input (options, the grid, the model file) is at fault rather than the
    /// computation.
    pub fn is_bad_input(&self) -> bool {
        match self {
            CompositorError::Model(e) => e.is_bad_input(),
            CompositorError::Trace(e) => e.is_bad_input(),
            CompositorError::Decoded(_) => false,
            _ => true,
        }
    }
}

/// What a compositor holds and how it was built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Stats {
    /// Bricks of the lattice (including padding at the far edges).
    pub bricks: usize,
    /// Bricks with some σ_t > 0.
    pub occupied_bricks: usize,
    /// Distinct occupied bricks: latents actually computed and stored.
    pub unique_latents: usize,
    /// Occupied bricks whose σ_local leaves the model's domain, whatever was done with them.
    pub out_of_domain_bricks: usize,
    /// Occupied bricks traced exactly (out of the domain).
    pub exact_bricks: usize,
    /// Distinct bricks split into eight sub-bricks (within the byte budget).
    pub split_bricks: usize,
    /// Bricks refined within the byte budget, each with a table (the learned brick model's
    /// refinement, [`BrickCompositor`]).
    pub raw_bricks: usize,
    /// Octant occupancy masks bought (8 bytes each).
    pub masked_octants: usize,
    /// Octant residuals over the decoder bought (mask, 4 bits per voxel, f32 range: 44 bytes).
    pub residual_octants: usize,
    /// Distinct octants stored voxel by voxel at 4 bits (36 bytes each).
    pub coarse_octants: usize,
    /// Distinct octants stored voxel by voxel at the latents' bits (68 bytes each at 8).
    pub stored_octants: usize,
    /// Octants read as the block means interpolated rather than as the decoder writes them,
    /// where the probes prefer it (the learned brick model; a byte of flags per occupied brick).
    pub interpolated_octants: usize,
    /// Bytes of the representation: the unique latents (f32) plus the brick index (u32 per brick).
    pub representation_bytes: usize,
    /// Bytes of the dense grid (f32 per voxel).
    pub dense_bytes: usize,
}

/// How a compositor is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Options {
    /// Brick edge, voxels: a power of two from 1 to 256.
    pub brick_size: usize,
    /// Bits per stored latent number: 32 (f32) or 8 (with an f32 scale per latent).
    pub latent_bits: u8,
    /// Split the most detailed bricks into eight sub-bricks while the representation stays
    /// within this many bytes (`None`: no splitting).
    pub max_bytes: Option<usize>,
    /// What to do with bricks whose σ_local leaves the model's domain.
    pub out_of_domain: OutOfDomain,
}

/// What happens to a brick whose σ_local exceeds the model's domain (see BENCHMARKS.md for the
/// measured trade-off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutOfDomain {
    /// Trace it exactly (stored densely): no error, the DDA's cost.
    TraceExactly,
    /// Encode it anyway and let the model extrapolate (counted in [`Stats::out_of_domain_bricks`]).
    Extrapolate,
    /// Split it into eight sub-bricks of half the edge (σ_local halves) when that brings it into
    /// the domain, whatever the byte budget; trace it exactly otherwise.
    Split,
}

impl Options {
    /// Bricks of `brick_size`, f32 latents, no splitting.
    pub fn new(brick_size: usize) -> Self {
        Options {
            brick_size,
            latent_bits: 32,
            max_bytes: None,
            out_of_domain: OutOfDomain::TraceExactly,
        }
    }
}

/// Where a brick's answer comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum BrickSlot {
    Empty,
    /// Index into the latents.
    Latent(u32),
    /// Traced exactly.
    Exact,
    /// Eight sub-bricks (index into the split table), x fastest.
    Split(u32),
}

/// One step of a ray's brick walk: the brick (x-fastest index, [`Segment::cell`]) and the ray's
/// parameter interval inside it, world units.
pub type BrickSegment = Segment;

/// A grid as bricks, each distinct non-empty brick encoded once.
pub struct Compositor<'a> {
    model: &'a Model,
    grid: &'a VoxelGrid,
    exact: DdaTracer<'a>,
    brick_size: usize,
    per_axis: [usize; 3],
    lo: DVec3,
    /// World edge of a brick.
    edge: f64,
    slots: Vec<BrickSlot>,
    splits: Vec<[BrickSlot; 8]>,
    latents: Option<candle_core::Tensor>,
    stats: Stats,
}

pub mod baseline;
mod encode;
mod learned;
pub mod lod;
mod query;
mod refine;
pub mod representation;
pub mod volume;
pub mod vtx;

pub use learned::BrickCompositor;

/// The edge of `grid`'s voxels (world units), which must be cubes: bricks are read in a unit cube.
pub(crate) fn cubic_voxel(grid: &VoxelGrid) -> Result<f64, CompositorError> {
    let (lo, hi) = ground_truth::grid_box(grid);
    let res = grid.resolution();
    let voxel = std::array::from_fn::<f64, 3, _>(|a| (hi[a] - lo[a]) / res[a] as f64);
    if (voxel[1] - voxel[0]).abs() > 1e-5 * voxel[0]
        || (voxel[2] - voxel[0]).abs() > 1e-5 * voxel[0]
    {
        return Err(CompositorError::NonCubicVoxels { size: voxel });
    }
    Ok(voxel[0])
}

impl ThroughputEstimator for Compositor<'_> {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        self.trace_counted(rays)
            .map(|r| r.0)
            .map_err(|e| TraceError::estimator(e.is_bad_input(), e))
    }
}
