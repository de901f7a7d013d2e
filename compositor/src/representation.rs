//! What the CLI's `--method neural` and `--method linear` (and the Python module) read grids
//! with: the learned brick model (the built-in default), a cube model of the paper's network
//! (`voxtau train`), or the non-learned linear code — and the compositor each makes of a grid.
//! One place, so every front end answers the same.

use crate::{BrickCompositor, Compositor, CompositorError, Options, Stats};
use ground_truth::{Ray, Throughput, ThroughputEstimator, TraceError};
use neural_model::brick::BrickModel;
use neural_model::model::Model;
use std::path::Path;
use voxel_grid::VoxelGrid;

/// A trained or closed-form representation of volumes.
pub enum Representation {
    /// The paper's network (or the linear code): one latent per N³ cube, or per brick.
    Cube(Model),
    /// The learned brick autoencoder: bricks of 8, decoded once and traced exactly.
    Bricks(BrickModel),
}

/// The committed brick model, built into the library so the demo works anywhere.
const BUILTIN_BRICKS: &[u8] = include_bytes!("../../models/default.safetensors");

type Result<T> = std::result::Result<T, CompositorError>;

/// The brick edge the compositor uses unless told otherwise (see BENCHMARKS.md).
pub const DEFAULT_BRICK: usize = 8;

/// How many times smaller than the dense grid the demo's representation is (see BENCHMARKS.md).
pub const DEFAULT_COMPRESSION: usize = 25;

/// The default byte budget for `grid`: [`DEFAULT_COMPRESSION`]× smaller than its dense `f32`
/// voxels.
pub fn default_max_bytes(grid: &VoxelGrid) -> usize {
    grid.sigma_t().len() * 4 / DEFAULT_COMPRESSION
}

/// The demo's operating point: bricks of [`DEFAULT_BRICK`], 8-bit latents, the most detailed
/// bricks refined while the representation stays within [`default_max_bytes`].
pub fn demo_options(grid: &VoxelGrid) -> Options {
    Options {
        brick_size: DEFAULT_BRICK,
        latent_bits: 8,
        max_bytes: Some(default_max_bytes(grid)),
        out_of_domain: crate::OutOfDomain::TraceExactly,
    }
}

impl Representation {
    /// A model file of either kind (told apart by its format tag).
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| CompositorError::ReadModel {
            path: path.to_owned(),
            source,
        })?;
        Ok(if BrickModel::is_brick_model(&bytes) {
            Representation::Bricks(BrickModel::from_bytes(&bytes, path)?)
        } else {
            Representation::Cube(Model::from_bytes(&bytes, path)?.0)
        })
    }

    /// The built-in learned brick model (`models/default.safetensors`).
    pub fn builtin() -> Result<Self> {
        Ok(Representation::Bricks(BrickModel::from_bytes(
            BUILTIN_BRICKS,
            Path::new("<built-in models/default.safetensors>"),
        )?))
    }

    /// The file at `path`, or the built-in brick model.
    pub fn load_or_builtin(path: Option<&Path>) -> Result<Self> {
        match path {
            Some(p) => Self::load(p),
            None => Self::builtin(),
        }
    }

    /// The non-learned linear code.
    pub fn linear() -> Result<Self> {
        Ok(Representation::Cube(Model::linear_code()?))
    }

    /// Bytes of stored decoder weights (0 for the linear code).
    pub fn weight_bytes(&self) -> usize {
        match self {
            Representation::Cube(m) => m.stored_weight_bytes(),
            Representation::Bricks(m) => m.weight_bytes(),
        }
    }

    /// The grid as bricks at `options`.
    pub fn compositor<'a>(
        &'a self,
        grid: &'a VoxelGrid,
        options: Options,
    ) -> Result<Composited<'a>> {
        Ok(match self {
            Representation::Cube(m) => {
                Composited::Cube(Compositor::with_options(m, grid, options)?)
            }
            Representation::Bricks(m) => {
                Composited::Bricks(BrickCompositor::new(m, grid, options)?)
            }
        })
    }
}

/// A grid read as bricks by either kind of representation.
pub enum Composited<'a> {
    /// One latent per brick, answered per (ray, brick) query.
    Cube(Compositor<'a>),
    /// Learned brick codes decoded and traced.
    Bricks(BrickCompositor),
}

impl Composited<'_> {
    /// What the compositor holds.
    pub fn stats(&self) -> Stats {
        match self {
            Composited::Cube(c) => c.stats(),
            Composited::Bricks(c) => c.stats(),
        }
    }
}

impl ThroughputEstimator for Composited<'_> {
    fn trace(&self, rays: &[Ray]) -> std::result::Result<Vec<Throughput>, TraceError> {
        match self {
            Composited::Cube(c) => c.trace(rays),
            Composited::Bricks(c) => c.trace(rays),
        }
    }
}
