//! The learned level-of-detail method: each occupied cell of levels 1 to
//! [`neural_model::lod::TOP_LEVEL`] keeps the learned model's code, and beams walk the shadow
//! maps the decoder writes from it ([`super::shadow`]).
//!
//! Codes are built bottom up, as the model aggregates: level 1 from each 2×2×2 block of voxels,
//! every coarser level from its eight children's codes. A level read from a file builds the
//! coarser ones the same way, so the in-memory and the stored levels answer alike.

use super::Pyramid;
use super::levels::for_each_voxel_in_cell;
use super::shadow::MapSource;
use ground_truth::TraceError;
use ground_truth::shadow::Frame;
use neural_model::lod::{CellCode, LodModel, TOP_LEVEL};
use rayon::prelude::*;
use voxel_grid::sparse::SparseGrid;

/// The codes of levels `first ..= top` of a pyramid, slot by slot, each rounded as a file stores
/// it ([`CellCode::stored`]) before the next level reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnedLevels {
    first: u32,
    /// Per level from `first`, one code per occupied cell in the pyramid's slot order.
    codes: Vec<Vec<CellCode>>,
}

impl LearnedLevels {
    /// The codes of every level of `pyramid` up to the model's top, from `grid`'s voxels.
    pub fn encode(
        model: &LodModel,
        grid: &SparseGrid,
        pyramid: &Pyramid,
    ) -> Result<Self, TraceError> {
        let voxel = pyramid.voxel();
        let level = pyramid.level(1);
        let blocks: Vec<[f32; 8]> = level
            .corners
            .par_iter()
            .map(|&c| {
                let mut v = [0.0f32; 8];
                for_each_voxel_in_cell(grid, c, 2, |[x, y, z], s| {
                    v[x + 2 * (y + 2 * z)] = (s as f64 * voxel) as f32;
                });
                v
            })
            .collect();
        let first = blocks
            .par_chunks(4096)
            .map(|chunk| model.encode_voxels(chunk))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| TraceError::estimator(false, e))?
            .concat()
            .iter()
            .map(CellCode::stored)
            .collect();
        Self::up_from(model, pyramid, 1, first)
    }

    /// The levels from `first`'s codes (`codes`, in the pyramid's slot order of that level,
    /// as stored) up to the model's top, each coarser level aggregated from the one below.
    pub fn up_from(
        model: &LodModel,
        pyramid: &Pyramid,
        first: u32,
        codes: Vec<CellCode>,
    ) -> Result<Self, TraceError> {
        let top = pyramid.top().min(TOP_LEVEL).max(first);
        let mut levels = vec![codes];
        for l in first + 1..=top {
            let below = levels.last().expect("one level at least");
            levels.push(Self::aggregate(model, pyramid, l, below)?);
        }
        Ok(Self {
            first,
            codes: levels,
        })
    }

    /// Level `l`'s codes from level `l − 1`'s (`below`, in that level's slot order).
    fn aggregate(
        model: &LodModel,
        pyramid: &Pyramid,
        l: u32,
        below: &[CellCode],
    ) -> Result<Vec<CellCode>, TraceError> {
        let (level, fine) = (pyramid.level(l), pyramid.level(l - 1));
        level
            .corners
            .par_iter()
            .map(|&c| {
                let children: [Option<CellCode>; 8] = std::array::from_fn(|k| {
                    let child = [
                        2 * c[0] as i64 + (k & 1) as i64,
                        2 * c[1] as i64 + (k >> 1 & 1) as i64,
                        2 * c[2] as i64 + (k >> 2) as i64,
                    ];
                    fine.slot_at(child).map(|s| below[s])
                });
                model.aggregate(l, &children).map(|c| c.stored())
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| TraceError::estimator(false, e))
    }

    /// The finest level held.
    pub fn first(&self) -> u32 {
        self.first
    }

    /// The coarsest level held.
    pub fn top(&self) -> u32 {
        self.first + self.codes.len() as u32 - 1
    }

    /// Level `l`'s codes, slot by slot.
    pub fn level(&self, l: u32) -> &[CellCode] {
        &self.codes[(l - self.first) as usize]
    }
}

/// Maps decoded by the learned model from a pyramid's codes.
pub struct LearnedMaps<'a> {
    model: &'a LodModel,
    levels: &'a LearnedLevels,
}

impl<'a> LearnedMaps<'a> {
    /// `model` decoding `levels`.
    pub fn new(model: &'a LodModel, levels: &'a LearnedLevels) -> Self {
        Self { model, levels }
    }
}

impl MapSource for LearnedMaps<'_> {
    fn top_level(&self) -> u32 {
        self.levels.top()
    }

    fn maps(&self, level: u32, frame: &Frame, slots: &[usize]) -> Result<Vec<f32>, TraceError> {
        let codes = self.levels.level(level);
        let chunk: Vec<Vec<CellCode>> = slots
            .chunks(2048)
            .map(|c| c.iter().map(|&s| codes[s]).collect())
            .collect();
        Ok(chunk
            .par_iter()
            .map(|c| self.model.decode(level, frame, c))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| TraceError::estimator(false, e))?
            .concat())
    }
}
