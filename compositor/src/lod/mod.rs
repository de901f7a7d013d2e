//! Transmittance at a level of detail: a beam's mean τ from a coarse walk instead of many rays.
//!
//! A beam ([`ground_truth::Beam`]) `w` world units wide answers the mean τ over its square. Every
//! method here picks the level `l = floor(log2(w / voxel))`, clamped to the pyramid (level 0, a
//! beam under two voxels wide, is the exact trace of its centre ray), and walks level-`l` cells
//! of `2^l` voxels instead of voxels:
//! - **`mip`**: the mean σ_t of each cell, traced exactly along the centre ray — the mip-map of
//!   σ. It is biased, because `exp(−mean σ ℓ) ≠ mean exp(−σ ℓ)`: edges bloat and light leaks.
//! - **`table`**: per cell the equivalent σ_t along each axis (the σ that gives the cell's
//!   columns their mean transmittance), blended by the direction, along the centre ray.
//! - **`gamma`**: per cell a non-exponential transmittance, a Gamma distribution of the optical
//!   depth over the beam with the cell's mean and the variance of its columns.
//! - **`learned`** ([`learned`]): per cell a learned latent, decoded for the beam's direction into
//!   the cell's transmittance across its shadow, read at the beam's lines.
//!
//! The pyramid ([`Pyramid`]) holds the levels' cells and statistics, built from the fine grid
//! once; [`ground_truth::beam::SubBeams`] over any of these gives "k × k beams through a finer
//! level", and [`ground_truth::beam::Supersampled`] over the exact tracer the reference.

pub mod classic;
pub mod learned;
pub mod levels;
pub mod shadow;

use classic::{Classic, ClassicLod};
use glam::DVec3;
use ground_truth::ThroughputEstimator;
use ground_truth::beam::BeamEstimator;
use ground_truth::lattice::Lattice;
use learned::{LearnedLevels, LearnedMaps};
use levels::{Level, build_level};
use neural_model::lod::LodModel;
use neural_model::model::ModelError;
use shadow::ShadowLod;
use std::path::Path;
use voxel_grid::sparse::SparseGrid;

/// Errors from building a pyramid or a level-of-detail method.
#[derive(Debug, thiserror::Error)]
pub enum LodError {
    #[error(
        "level-of-detail methods need cubic voxels (a beam's width is counted in voxels); this grid's voxels are {size:?} world units"
    )]
    /// Voxels that are not cubes.
    NonCubicVoxels {
        /// The voxel size along x, y, z, world units.
        size: [f64; 3],
    },
    /// A level, or its mip-map grid, would not fit the memory budget.
    #[error(transparent)]
    Memory(#[from] voxel_grid::budget::MemoryError),
    /// A level's mip-map grid is invalid (it never is for a valid grid).
    #[error(transparent)]
    Grid(#[from] voxel_grid::GridError),
    /// A tracer could not be built, or the model could not encode the grid.
    #[error(transparent)]
    Trace(#[from] ground_truth::TraceError),
    /// The level-of-detail model could not be read.
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(
        "the file's levels were written for the level-of-detail model {stored:016x}, not this one ({model:016x}); encode it again with --lod"
    )]
    /// A file's stored codes name another model than the one reading them.
    OtherModel {
        /// The hash the file names.
        stored: u64,
        /// The hash of the model reading it.
        model: u64,
    },
}

impl LodError {
    /// Whether the input is at fault: every error here is the grid's (its shape or its size).
    pub fn is_bad_input(&self) -> bool {
        match self {
            LodError::Trace(e) => e.is_bad_input(),
            LodError::Model(e) => e.is_bad_input(),
            _ => true,
        }
    }
}

/// The coarsest level a pyramid builds: cells of 64³ voxels. A beam wider than that walks
/// level 6.
pub const MAX_LEVEL: u32 = 6;

/// Bytes the budget charges per lattice cell of a level (its slot index) and per occupied cell.
const BYTES_PER_CELL: u128 = 4;
const BYTES_PER_OCCUPIED_CELL: u128 = 64;

/// The levels `first..=top` of a grid, each its occupied cells (and, built from the grid, their
/// statistics).
pub struct Pyramid {
    resolution: [usize; 3],
    lo: DVec3,
    voxel: f64,
    first: u32,
    levels: Vec<Level>,
}

impl Pyramid {
    /// Builds every level of `grid` from 1 to the top ([`top_level`]: cells of up to 64³ voxels
    /// that fit inside the grid; level 1 at least).
    pub fn build(grid: &SparseGrid) -> Result<Self, LodError> {
        let voxel = cubic_voxel(grid.resolution(), grid.bounds())?;
        let top = top_level(grid.resolution());
        let cells: u128 = (1..=top)
            .map(|l| {
                grid.resolution()
                    .iter()
                    .map(|&n| n.div_ceil(1 << l) as u128)
                    .product::<u128>()
            })
            .sum();
        voxel_grid::budget::check(
            "the level-of-detail pyramid",
            cells * BYTES_PER_CELL + grid.occupied_bricks() as u128 * 64 * BYTES_PER_OCCUPIED_CELL,
        )?;
        let levels: Vec<Level> = (1..=top.max(1))
            .map(|l| build_level(grid, l, voxel))
            .collect();
        Ok(Self {
            resolution: grid.resolution(),
            lo: grid.bounds().min(),
            voxel,
            first: 1,
            levels,
        })
    }

    /// The levels `first..=top` of a grid of `resolution` voxels of edge `voxel` from `lo`
    /// (world units), from the occupied cells of level `first` (lattice coordinates): each
    /// coarser level's cells are the parents of the finer's. The levels have no statistics.
    pub fn from_cells(
        resolution: [usize; 3],
        lo: DVec3,
        voxel: f64,
        first: u32,
        top: u32,
        cells: Vec<[u32; 3]>,
    ) -> Self {
        let mut levels = vec![Level::from_cells(first, resolution, cells)];
        for l in first + 1..=top {
            let mut parents: Vec<[u32; 3]> = levels
                .last()
                .expect("one level at least")
                .corners
                .iter()
                .map(|c| c.map(|v| v / 2))
                .collect();
            parents.sort_by_key(|c| (c[2], c[1], c[0]));
            parents.dedup();
            levels.push(Level::from_cells(l, resolution, parents));
        }
        Self {
            resolution,
            lo,
            voxel,
            first,
            levels,
        }
    }

    /// The fine grid's voxels along each axis.
    pub fn resolution(&self) -> [usize; 3] {
        self.resolution
    }

    /// The fine voxel's edge, world units.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    /// The grid's lower corner, world units.
    pub fn lo(&self) -> DVec3 {
        self.lo
    }

    /// The coarsest level built (0 for a grid of one voxel).
    pub fn top(&self) -> u32 {
        self.first + self.levels.len() as u32 - 1
    }

    /// The finest level built (1 unless the levels were read from a file that stores a coarser
    /// one).
    pub fn first(&self) -> u32 {
        self.first
    }

    /// Level `l` ([`Pyramid::first`] ..= [`Pyramid::top`]).
    pub fn level(&self, l: u32) -> &Level {
        &self.levels[(l - self.first) as usize]
    }

    /// The level a beam of `width` world units walks: `floor(log2(width / voxel))`, clamped to
    /// `first ..= top`; 0 (the exact trace of the centre ray) for a beam under two voxels.
    pub fn level_for(&self, width: f64) -> u32 {
        match level_for(width / self.voxel, self.top()) {
            0 => 0,
            l => l.max(self.first),
        }
    }

    /// Level `l`'s lattice of cells, over the padded box, world units.
    pub fn lattice(&self, l: u32) -> Lattice {
        Lattice::cubes(
            self.lo,
            self.voxel * (1u64 << l) as f64,
            self.level(l).cells,
        )
    }

    /// Bytes the pyramid holds in memory.
    pub fn memory_bytes(&self) -> usize {
        self.levels.iter().map(Level::memory_bytes).sum()
    }
}

/// Which level-of-detail method answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LodMethod {
    /// The learned latents and shadow-map decoder ([`learned`]).
    Learned,
    /// A non-learned method ([`classic`]).
    Classic(Classic),
}

/// The committed level-of-detail model, built into the library so `--method lod` works
/// anywhere.
const BUILTIN_MODEL: &[u8] = include_bytes!("../../../models/lod.safetensors");

/// The built-in level-of-detail model (`models/lod.safetensors`).
pub fn builtin_model() -> Result<LodModel, LodError> {
    Ok(LodModel::from_bytes(
        BUILTIN_MODEL,
        Path::new("<built-in models/lod.safetensors>"),
    )?)
}

/// A level-of-detail method over a grid: its pyramid and, for the learned method, the model and
/// the codes of every level. One place, so the CLI and the Python module answer the same.
pub struct Lod {
    pyramid: Pyramid,
    method: LodMethod,
    learned: Option<(LodModel, LearnedLevels)>,
}

impl Lod {
    /// `method` over `grid`, the learned one with the model at `model` (the built-in one when
    /// `None`).
    pub fn build(
        grid: &SparseGrid,
        method: LodMethod,
        model: Option<&Path>,
    ) -> Result<Self, LodError> {
        let pyramid = Pyramid::build(grid)?;
        let learned = match method {
            LodMethod::Learned => {
                let model = match model {
                    Some(p) => LodModel::load(p)?,
                    None => builtin_model()?,
                };
                let levels = LearnedLevels::encode(&model, grid, &pyramid)?;
                Some((model, levels))
            }
            LodMethod::Classic(_) => None,
        };
        Ok(Self {
            pyramid,
            method,
            learned,
        })
    }

    /// The learned method from the levels a compact file stores, with `model` (the built-in
    /// one when `None`): the stored level's codes, and every coarser level aggregated from them.
    /// The fine bricks are never read.
    pub fn from_stored(
        file: &crate::vtx::CompactFile,
        stored: crate::vtx::levels::StoredLevel,
        model: Option<&Path>,
    ) -> Result<Self, LodError> {
        let model = match model {
            Some(p) => LodModel::load(p)?,
            None => builtin_model()?,
        };
        let hash = model.hash()?;
        if stored.model_hash != hash {
            return Err(LodError::OtherModel {
                stored: stored.model_hash,
                model: hash,
            });
        }
        let voxel = cubic_voxel(file.resolution(), file.bounds())?;
        let top = top_level(file.resolution()).max(stored.level);
        let pyramid = Pyramid::from_cells(
            file.resolution(),
            file.bounds().min(),
            voxel,
            stored.level,
            top,
            stored.cells,
        );
        let levels = LearnedLevels::up_from(&model, &pyramid, stored.level, stored.codes)?;
        Ok(Self {
            pyramid,
            method: LodMethod::Learned,
            learned: Some((model, levels)),
        })
    }

    /// The learned levels' codes for a compact file to store: level `level`'s (none when the
    /// method is not the learned one, or the level is not built).
    pub fn stored_level(
        &self,
        level: u32,
    ) -> Result<Option<crate::vtx::levels::StoredLevel>, LodError> {
        let Some((model, levels)) = &self.learned else {
            return Ok(None);
        };
        if level < levels.first() || level > levels.top() {
            return Ok(None);
        }
        Ok(Some(crate::vtx::levels::StoredLevel {
            level,
            model_hash: model.hash()?,
            cells: self.pyramid.level(level).corners.clone(),
            codes: levels.level(level).to_vec(),
        }))
    }

    /// The pyramid.
    pub fn pyramid(&self) -> &Pyramid {
        &self.pyramid
    }

    /// The method answering beams, with `exact` for beams under two voxels wide.
    pub fn estimator<'a>(
        &'a self,
        exact: &'a dyn ThroughputEstimator,
    ) -> Box<dyn BeamEstimator + 'a> {
        match (&self.method, &self.learned) {
            (LodMethod::Learned, Some((model, levels))) => Box::new(ShadowLod::new(
                &self.pyramid,
                exact,
                LearnedMaps::new(model, levels),
            )),
            (LodMethod::Classic(c), _) => Box::new(ClassicLod::new(&self.pyramid, exact, *c)),
            (LodMethod::Learned, None) => unreachable!("a learned method is built with its model"),
        }
    }
}

/// `floor(log2(voxels))` clamped to `0 ..= top`, for a beam `voxels` fine voxels wide.
pub fn level_for(voxels: f64, top: u32) -> u32 {
    // A part in 10⁹ of slack: a pixel of exactly 2^l voxels, its width the length of a rotated
    // vector, is often a rounding error short of 2^l.
    let voxels = voxels * (1.0 + 1e-9);
    if voxels.is_nan() || voxels < 2.0 {
        return 0;
    }
    (voxels.log2().floor() as u32).min(top)
}

/// The coarsest level for a grid of `resolution`: the largest whose cells fit inside the grid
/// along every axis (so no coarse cell is mostly padding), at most [`MAX_LEVEL`].
pub fn top_level(resolution: [usize; 3]) -> u32 {
    let smallest = resolution.into_iter().min().unwrap_or(1).max(1);
    (usize::BITS - 1 - smallest.leading_zeros()).min(MAX_LEVEL)
}

/// The voxel edge of a grid whose voxels are cubes (to a part in 10⁶), world units.
pub fn cubic_voxel(resolution: [usize; 3], bounds: voxel_grid::Bounds) -> Result<f64, LodError> {
    let e = bounds.extent();
    let size = [0, 1, 2].map(|a| e[a] / resolution[a] as f64);
    let largest = size.iter().cloned().fold(0.0f64, f64::max);
    if size.iter().any(|&s| (s - largest).abs() > 1e-6 * largest) {
        return Err(LodError::NonCubicVoxels { size });
    }
    Ok(largest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_follow_the_footprint_and_clamp_to_the_pyramid() {
        assert_eq!(level_for(0.3, 6), 0);
        assert_eq!(level_for(1.99, 6), 0);
        assert_eq!(level_for(2.0, 6), 1);
        assert_eq!(level_for(4.0 * (1.0 - 1e-15), 6), 2);
        assert_eq!(level_for(7.9, 6), 2);
        assert_eq!(level_for(8.0, 6), 3);
        assert_eq!(level_for(1e9, 6), 6);
        assert_eq!(level_for(f64::NAN, 6), 0);
        assert_eq!(top_level([256, 254, 199]), 6);
        assert_eq!(top_level([256, 200, 3]), 1);
        assert_eq!(top_level([8, 8, 8]), 3);
        assert_eq!(top_level([16, 9, 31]), 3);
        assert_eq!(top_level([9, 1, 1]), 0);
    }
}
