//! A grid however it is held — dense, sparse, or a compact file read through a cache — and the
//! one way every front end opens a grid file and traces it exactly.
//!
//! Commands that only trace (`trace`, `render`, `compare`'s reference) never need the dense
//! array: [`Volume::exact`] walks whichever store the volume has, with the same answers bit for
//! bit. Commands that need every voxel at once (the neural methods, writing a `.vol`) ask for
//! [`Volume::dense`], which is checked against the memory budget.

use crate::vtx::{CompactFile, CompactGrid, VtxError};
use ground_truth::{DdaTracer, Skipping, ThroughputEstimator, TraceError, Tracer};
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use voxel_grid::io::{self, GridFormat, IoError};
use voxel_grid::sparse::{SparseError, SparseGrid};
use voxel_grid::{Bounds, GridSummary, VoxelGrid};

/// Errors from opening or using a volume. Each names the file where there is one.
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    /// A plain grid file (`.vol`, `.npy`, `.vdb`) could not be read.
    #[error(transparent)]
    Io(#[from] IoError),
    /// A compact file could not be read.
    #[error("'{path}': {source}")]
    Vtx {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: VtxError,
    },
    /// A sparse grid could not be built or made dense.
    #[error(transparent)]
    Sparse(#[from] SparseError),
    /// The tracer could not be built.
    #[error(transparent)]
    Trace(#[from] TraceError),
}

impl VolumeError {
    /// Whether the input is at fault.
    pub fn is_bad_input(&self) -> bool {
        match self {
            VolumeError::Io(e) => e.is_bad_input(),
            VolumeError::Vtx { source, .. } => source.is_bad_input(),
            VolumeError::Sparse(e) => e.is_bad_input(),
            VolumeError::Trace(e) => e.is_bad_input(),
        }
    }
}

/// A grid, however it is held.
pub enum Volume {
    /// Every voxel in memory.
    Dense(VoxelGrid),
    /// The occupied bricks in memory.
    Sparse(SparseGrid),
    /// A compact file, decoded brick by brick into a bounded cache.
    Compact(Box<CompactGrid>),
}

/// The cache a compact file gets unless told otherwise: half the memory budget, and never more
/// than its decoded bricks.
pub fn default_cache_bytes() -> u64 {
    voxel_grid::budget::limit() / 2
}

/// The fraction of occupied voxels (σ_t > 0) from which the dense walk is the faster: below it
/// the sparse grid's smaller footprint wins in cache what its extra load (the brick's slot,
/// then the voxel) costs; above it, that load does not pay. Chosen on the validation clouds of
/// `voxtau bench sparse` (BENCHMARKS.md): sparse 1.05–1.17× dense from 2 % to 40 % occupied,
/// 0.90–0.97× at 60 % and 80 %.
pub const SPARSE_CROSSOVER: f64 = 0.5;

/// Whether a grid of `resolution` with a fraction `occupied` of its voxels occupied is held
/// dense: when its dense array fits within a quarter of the memory budget (and
/// [`voxel_grid::MAX_VOXELS`]) and it is at least [`SPARSE_CROSSOVER`] occupied. Otherwise it
/// is held as its occupied 8³ bricks, which also holds grids whose box is far bigger than
/// memory.
pub fn dense_is_chosen(resolution: [usize; 3], occupied: f64) -> bool {
    dense_fits(resolution) && occupied >= SPARSE_CROSSOVER
}

/// Whether the dense array of `resolution` is within [`voxel_grid::MAX_VOXELS`] and a quarter
/// of the memory budget.
pub fn dense_fits(resolution: [usize; 3]) -> bool {
    let voxels: u128 = resolution.iter().map(|&n| n as u128).product();
    voxels <= voxel_grid::MAX_VOXELS as u128
        && voxels * 4 <= voxel_grid::budget::limit() as u128 / 4
}

impl Volume {
    /// Opens the grid file at `path`: `.vol`, `.npy` (over `npy_bounds`, the unit cube when
    /// `None`), `.vdb` (grid `vdb_grid`, or the default one) or `.vtx` (traced through a cache of
    /// `cache_bytes`, [`default_cache_bytes`] when `None`).
    pub fn open(
        path: &Path,
        npy_bounds: Option<Bounds>,
        vdb_grid: Option<&str>,
        cache_bytes: Option<u64>,
    ) -> Result<Volume, VolumeError> {
        let in_file = |source| VolumeError::Vtx {
            path: path.to_owned(),
            source,
        };
        // Before opening: opening a FIFO with no writer blocks forever.
        io::check_regular_file(path)?;
        match GridFormat::from_path(path)? {
            GridFormat::Vtx => {
                let file = CompactFile::open(path).map_err(in_file)?;
                let cache = cache_bytes.unwrap_or_else(|| {
                    default_cache_bytes()
                        .min(file.decoded_bytes())
                        .max(CompactGrid::minimum_cache_bytes(&file))
                });
                Ok(Volume::Compact(Box::new(
                    CompactGrid::new(file, cache).map_err(in_file)?,
                )))
            }
            _ => Ok(
                match io::read_grid_choosing(path, npy_bounds, vdb_grid, dense_is_chosen)? {
                    io::HeldGrid::Dense(g) => Volume::Dense(g),
                    io::HeldGrid::Sparse(g) => Volume::Sparse(g),
                },
            ),
        }
    }

    /// Voxels along x, y, z.
    pub fn resolution(&self) -> [usize; 3] {
        match self {
            Volume::Dense(g) => g.resolution(),
            Volume::Sparse(g) => g.resolution(),
            Volume::Compact(g) => g.file().resolution(),
        }
    }

    /// The world box.
    pub fn bounds(&self) -> Bounds {
        match self {
            Volume::Dense(g) => g.bounds(),
            Volume::Sparse(g) => g.bounds(),
            Volume::Compact(g) => g.file().bounds(),
        }
    }

    /// The largest edge of a voxel, world units.
    pub fn voxel_size(&self) -> f64 {
        let res = self.resolution();
        let e = self.bounds().extent();
        (0..3).map(|a| e[a] / res[a] as f64).fold(0.0, f64::max)
    }

    /// How the voxels are held, in words.
    pub fn storage(&self) -> &'static str {
        match self {
            Volume::Dense(_) => "dense",
            Volume::Sparse(_) => "sparse (occupied 8³ bricks)",
            Volume::Compact(_) => "compact file (bricks decoded on demand)",
        }
    }

    /// The exact tracer of the volume's voxels, with `skipping` and early exit below τ
    /// `early_exit`.
    pub fn exact(
        &self,
        skipping: Skipping,
        early_exit: Option<f64>,
    ) -> Result<Box<dyn ThroughputEstimator + '_>, VolumeError> {
        Ok(match self {
            Volume::Dense(g) => Box::new(DdaTracer::with_options(g, skipping, early_exit)?),
            Volume::Sparse(g) => Box::new(Tracer::build(g, skipping, early_exit)?),
            Volume::Compact(g) => {
                g.set_tracing(skipping, early_exit)
                    .map_err(|source| VolumeError::Vtx {
                        path: g.file().path().to_owned(),
                        source,
                    })?;
                Box::new(&**g)
            }
        })
    }

    /// Every voxel in memory (a copy unless the volume is dense), checked against the budget.
    pub fn dense(&self) -> Result<Cow<'_, VoxelGrid>, VolumeError> {
        Ok(match self {
            Volume::Dense(g) => Cow::Borrowed(g),
            Volume::Sparse(g) => Cow::Owned(g.to_dense()?),
            Volume::Compact(g) => Cow::Owned(self.compact_sparse(g)?.to_dense()?),
        })
    }

    /// The occupied bricks in memory (a copy unless the volume is sparse).
    pub fn sparse(&self) -> Result<Cow<'_, SparseGrid>, VolumeError> {
        Ok(match self {
            Volume::Dense(g) => Cow::Owned(SparseGrid::from_dense(g)?),
            Volume::Sparse(g) => Cow::Borrowed(g),
            Volume::Compact(g) => Cow::Owned(self.compact_sparse(g)?),
        })
    }

    fn compact_sparse(&self, g: &CompactGrid) -> Result<SparseGrid, VolumeError> {
        g.file().to_sparse().map_err(|source| VolumeError::Vtx {
            path: g.file().path().to_owned(),
            source,
        })
    }

    /// Writes the voxels to `path` (`.vol`, `.npy` or `.vdb` by extension), atomically: a dense
    /// grid as it is, any other from its bricks, never densified (a `.vtx` decoded for it).
    pub fn write(&self, path: &Path) -> Result<(), VolumeError> {
        match self {
            Volume::Dense(grid) => io::write_grid(path, grid)?,
            _ => io::write_sparse_grid(path, &*self.sparse()?)?,
        }
        Ok(())
    }

    /// What the voxels hold: resolution, box, occupancy, σ_t range.
    pub fn summary(&self) -> Result<GridSummary, VolumeError> {
        Ok(match self {
            Volume::Dense(g) => GridSummary::of(g),
            Volume::Sparse(g) => g.summary(),
            Volume::Compact(g) => g.file().summary().map_err(|source| VolumeError::Vtx {
                path: g.file().path().to_owned(),
                source,
            })?,
        })
    }
}
