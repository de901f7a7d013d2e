//! The level-of-detail pyramid: per level `l`, the occupied cells of `2^l` voxels per edge and
//! what the non-learned methods know of each.
//!
//! Cells are aligned with voxel 0 and padded with empty voxels where the resolution is not a
//! multiple of the cell edge, so a level's lattice covers the grid's box and a little more (the
//! padding holds nothing, and every statistic counts it as empty). Each occupied cell keeps:
//! - its mean σ_t (the mip-map);
//! - along each axis `a`, the equivalent σ_t of its columns: `−ln(mean over the cell's columns
//!   along a of exp(−optical depth of the column)) / edge`, the one σ that gives a cell crossed
//!   along `a` its mean transmittance;
//! - along each axis, the variance of the columns' optical depth per unit length², and the
//!   fraction of columns that cross no medium (what a non-exponential cell and an occluded
//!   fraction need).
//!
//! A level is built from the sparse grid cell by cell, reading only occupied bricks, so it costs
//! a pass over the medium per level, whatever the box.

use rayon::prelude::*;
use voxel_grid::VoxelGrid;
use voxel_grid::sparse::{BRICK, BrickContent, SparseGrid};

/// What a level keeps of one occupied cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellStats {
    /// Mean σ_t over the cell's voxels (padding counts as 0), 1/world units.
    pub mean: f32,
    /// Per axis, the equivalent σ_t of the cell's columns along it, 1/world units.
    pub sigma_eq: [f32; 3],
    /// Per axis, the variance of the columns' optical depth, divided by the cell's edge²
    /// (1/world units²).
    pub variance: [f32; 3],
    /// Per axis, the fraction of the cell's columns that cross no voxel with σ_t > 0.
    pub empty: [f32; 3],
}

/// One level of the pyramid: its lattice and its occupied cells.
#[derive(Debug, Clone)]
pub struct Level {
    /// Cells are `2^level` voxels per edge.
    pub level: u32,
    /// Cells along x, y, z.
    pub cells: [usize; 3],
    /// Per cell of the lattice (x fastest), its slot + 1, or 0 where the cell is empty.
    index: Vec<u32>,
    /// Per slot, the cell's coordinates.
    pub corners: Vec<[u32; 3]>,
    /// Per slot, the cell's statistics (none for levels read from a file's stored codes).
    pub stats: Vec<CellStats>,
}

impl Level {
    /// Voxels per cell edge.
    pub fn edge_voxels(&self) -> usize {
        1 << self.level
    }

    /// The slot of cell `c` (a flat lattice index, x fastest), if it holds medium.
    #[inline(always)]
    pub fn slot(&self, c: usize) -> Option<usize> {
        match self.index[c] {
            0 => None,
            s => Some(s as usize - 1),
        }
    }

    /// The slot of the cell at lattice coordinates `c`, if it is inside and holds medium.
    #[inline(always)]
    pub fn slot_at(&self, c: [i64; 3]) -> Option<usize> {
        if (0..3).any(|a| c[a] < 0 || c[a] >= self.cells[a] as i64) {
            return None;
        }
        let [nx, ny, _] = self.cells;
        self.slot(c[0] as usize + nx * (c[1] as usize + ny * c[2] as usize))
    }

    /// Occupied cells.
    pub fn occupied(&self) -> usize {
        self.corners.len()
    }

    /// A level of the cells `corners` (lattice coordinates, in their slot order) of a grid of
    /// `resolution` voxels, with no statistics.
    pub fn from_cells(level: u32, resolution: [usize; 3], corners: Vec<[u32; 3]>) -> Self {
        let edge = 1usize << level;
        let cells: [usize; 3] = resolution.map(|n| n.div_ceil(edge).max(1));
        let mut index = vec![0u32; cells.iter().product()];
        for (slot, c) in corners.iter().enumerate() {
            index[c[0] as usize + cells[0] * (c[1] as usize + cells[1] * c[2] as usize)] =
                slot as u32 + 1;
        }
        Self {
            level,
            cells,
            index,
            corners,
            stats: Vec::new(),
        }
    }

    /// Bytes the level holds in memory.
    pub fn memory_bytes(&self) -> usize {
        self.index.len() * 4
            + self.corners.len() * 12
            + self.stats.len() * std::mem::size_of::<CellStats>()
    }

    /// The mip-map of this level as a grid: one voxel per cell holding its mean σ_t, over the
    /// padded box `[lo, lo + cells · edge]` (world units; `voxel` is the fine voxel's edge).
    pub fn mip_grid(
        &self,
        lo: glam::DVec3,
        voxel: f64,
    ) -> Result<VoxelGrid, voxel_grid::GridError> {
        let edge = voxel * self.edge_voxels() as f64;
        let hi = lo
            + glam::DVec3::new(
                self.cells[0] as f64,
                self.cells[1] as f64,
                self.cells[2] as f64,
            ) * edge;
        let mut sigma = vec![0.0f32; self.index.len()];
        for (i, s) in self.index.iter().enumerate() {
            if *s != 0 {
                sigma[i] = self.stats[*s as usize - 1].mean;
            }
        }
        VoxelGrid::new(
            self.cells,
            voxel_grid::Bounds::new(lo.to_array(), hi.to_array())?,
            sigma,
        )
    }
}

/// The cells of `2^level` voxels that overlap an occupied brick of `grid` (a superset of the
/// occupied cells), as lattice coordinates, in lattice order.
pub fn candidate_cells(grid: &SparseGrid, level: u32) -> (Vec<[u32; 3]>, [usize; 3]) {
    let res = grid.resolution();
    let c = 1usize << level;
    let cells: [usize; 3] = res.map(|n| n.div_ceil(c).max(1));
    let mut mark = vec![false; cells.iter().product()];
    let [bx, by, bz] = grid.bricks_per_axis();
    for z in 0..bz {
        for y in 0..by {
            for x in 0..bx {
                if matches!(grid.brick([x, y, z]), BrickContent::Empty) {
                    continue;
                }
                let range = grid.brick_voxels([x, y, z]);
                if range.iter().any(|r| r.is_empty()) {
                    continue;
                }
                let lo: [usize; 3] = std::array::from_fn(|a| range[a].start / c);
                let hi: [usize; 3] = std::array::from_fn(|a| (range[a].end - 1) / c);
                for cz in lo[2]..=hi[2] {
                    for cy in lo[1]..=hi[1] {
                        for cx in lo[0]..=hi[0] {
                            mark[cx + cells[0] * (cy + cells[1] * cz)] = true;
                        }
                    }
                }
            }
        }
    }
    let list = mark
        .iter()
        .enumerate()
        .filter(|(_, m)| **m)
        .map(|(i, _)| {
            let u = voxel_grid::unflatten(i, cells);
            [u[0] as u32, u[1] as u32, u[2] as u32]
        })
        .collect();
    (list, cells)
}

/// Calls `visit(local voxel, σ_t)` for every voxel with σ_t > 0 in the cell of `edge` voxels at
/// lattice coordinates `cell`, brick by brick (empty bricks cost nothing).
pub fn for_each_voxel_in_cell(
    grid: &SparseGrid,
    cell: [u32; 3],
    edge: usize,
    mut visit: impl FnMut([usize; 3], f32),
) {
    let res = grid.resolution();
    let phase = grid.phase();
    let lo: [usize; 3] = std::array::from_fn(|a| cell[a] as usize * edge);
    let hi: [usize; 3] = std::array::from_fn(|a| (lo[a] + edge).min(res[a]));
    if (0..3).any(|a| lo[a] >= hi[a]) {
        return;
    }
    let brick_lo: [usize; 3] = std::array::from_fn(|a| (lo[a] + phase[a]) / BRICK);
    let brick_hi: [usize; 3] = std::array::from_fn(|a| (hi[a] - 1 + phase[a]) / BRICK);
    for bz in brick_lo[2]..=brick_hi[2] {
        for by in brick_lo[1]..=brick_hi[1] {
            for bx in brick_lo[0]..=brick_hi[0] {
                let b = [bx, by, bz];
                let content = grid.brick(b);
                if matches!(content, BrickContent::Empty) {
                    continue;
                }
                let range = grid.brick_voxels(b);
                let from: [usize; 3] = std::array::from_fn(|a| range[a].start.max(lo[a]));
                let to: [usize; 3] = std::array::from_fn(|a| range[a].end.min(hi[a]));
                for z in from[2]..to[2] {
                    for y in from[1]..to[1] {
                        for x in from[0]..to[0] {
                            let v = match content {
                                BrickContent::Constant(v) => v,
                                BrickContent::Voxels(values) => {
                                    let p = [x + phase[0], y + phase[1], z + phase[2]];
                                    values[((p[2] % BRICK) * BRICK + p[1] % BRICK) * BRICK
                                        + p[0] % BRICK]
                                }
                                BrickContent::Empty => unreachable!("skipped above"),
                            };
                            if v > 0.0 {
                                visit([x - lo[0], y - lo[1], z - lo[2]], v);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The statistics of one cell of `edge` voxels of size `voxel` (world units), or `None` when it
/// holds no medium.
fn cell_stats(grid: &SparseGrid, cell: [u32; 3], edge: usize, voxel: f64) -> Option<CellStats> {
    // Column sums of σ along each axis, indexed by the other two coordinates.
    let columns = edge * edge;
    let mut sums = vec![0.0f64; 3 * columns];
    let mut total = 0.0f64;
    for_each_voxel_in_cell(grid, cell, edge, |[x, y, z], v| {
        let v = v as f64;
        total += v;
        sums[y + edge * z] += v;
        sums[columns + x + edge * z] += v;
        sums[2 * columns + x + edge * y] += v;
    });
    if total <= 0.0 {
        return None;
    }
    let length = edge as f64 * voxel;
    let mut stats = CellStats {
        mean: (total / (edge * edge * edge) as f64) as f32,
        sigma_eq: [0.0; 3],
        variance: [0.0; 3],
        empty: [0.0; 3],
    };
    for a in 0..3 {
        let depths = &sums[a * columns..][..columns];
        // −ln(mean exp(−depth)), computed from the smallest depth so it never underflows.
        let least = depths.iter().fold(f64::INFINITY, |m, &s| m.min(s * voxel));
        let mean_rest = depths
            .iter()
            .map(|&s| (-(s * voxel - least)).exp())
            .sum::<f64>()
            / columns as f64;
        stats.sigma_eq[a] = ((least - mean_rest.ln()) / length) as f32;
        let mean_depth = total * voxel / columns as f64;
        let var = depths
            .iter()
            .map(|&s| (s * voxel - mean_depth).powi(2))
            .sum::<f64>()
            / columns as f64;
        stats.variance[a] = (var / (length * length)) as f32;
        stats.empty[a] = depths.iter().filter(|&&s| s == 0.0).count() as f32 / columns as f32;
    }
    Some(stats)
}

/// Builds level `level` (cells of `2^level` voxels of edge `voxel`, world units) of `grid`.
pub fn build_level(grid: &SparseGrid, level: u32, voxel: f64) -> Level {
    let edge = 1usize << level;
    let (candidates, cells) = candidate_cells(grid, level);
    let found: Vec<([u32; 3], CellStats)> = candidates
        .par_iter()
        .with_min_len(16)
        .filter_map(|&c| cell_stats(grid, c, edge, voxel).map(|s| (c, s)))
        .collect();
    let mut index = vec![0u32; cells.iter().product()];
    let (corners, stats): (Vec<[u32; 3]>, Vec<CellStats>) = found.into_iter().unzip();
    for (slot, c) in corners.iter().enumerate() {
        index[c[0] as usize + cells[0] * (c[1] as usize + cells[1] * c[2] as usize)] =
            slot as u32 + 1;
    }
    Level {
        level,
        cells,
        index,
        corners,
        stats,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxel_grid::Bounds;

    #[test]
    fn stats_of_a_constant_cell_and_of_a_half_filled_one() {
        // 8³ grid of σ 2 over a box of edge 4 (voxel 0.5): one level-3 cell.
        let g =
            VoxelGrid::filled([8, 8, 8], Bounds::new([0.0; 3], [4.0; 3]).unwrap(), 2.0).unwrap();
        let sparse = SparseGrid::from_dense(&g).unwrap();
        let l = build_level(&sparse, 3, 0.5);
        assert_eq!(l.occupied(), 1);
        let s = l.stats[0];
        assert_eq!(s.mean, 2.0);
        for a in 0..3 {
            assert!((s.sigma_eq[a] - 2.0).abs() < 1e-6);
            assert_eq!(s.variance[a], 0.0);
            assert_eq!(s.empty[a], 0.0);
        }
        // Half the cell (x < 4) filled: along x every column crosses 4 voxels of σ 2 (depth 4);
        // along y and z half the columns cross 8 voxels (depth 8), half none.
        let g = VoxelGrid::from_fn([8, 8, 8], Bounds::new([0.0; 3], [4.0; 3]).unwrap(), |v| {
            if v[0] < 4 { 2.0 } else { 0.0 }
        })
        .unwrap();
        let l = build_level(&SparseGrid::from_dense(&g).unwrap(), 3, 0.5);
        let s = l.stats[0];
        assert_eq!(s.mean, 1.0);
        assert!((s.sigma_eq[0] - 1.0).abs() < 1e-6);
        let eq = -((1.0 + (-8.0f64).exp()) / 2.0).ln() / 4.0;
        assert!(
            (s.sigma_eq[1] as f64 - eq).abs() < 1e-6,
            "{}",
            s.sigma_eq[1]
        );
        assert_eq!(s.empty, [0.0, 0.5, 0.5]);
        // Depths 0 and 8 half each: variance 16, over an edge of 4 world units.
        assert!((s.variance[1] - 1.0).abs() < 1e-6 && s.variance[0] == 0.0);
    }

    #[test]
    fn padded_cells_count_the_padding_as_empty() {
        // 6³ voxels of σ 1 in level-2 cells (4³): the far cells hold 2 of 4 voxels per axis.
        let g = VoxelGrid::filled([6, 6, 6], Bounds::unit(), 1.0).unwrap();
        let l = build_level(&SparseGrid::from_dense(&g).unwrap(), 2, 1.0 / 6.0);
        assert_eq!(l.cells, [2, 2, 2]);
        assert_eq!(l.occupied(), 8);
        let far = l.slot_at([1, 1, 1]).unwrap();
        assert!((l.stats[far].mean - 1.0 / 8.0).abs() < 1e-7);
        // Along each axis 2 × 2 of the 4 × 4 columns cross medium.
        assert_eq!(l.stats[far].empty, [0.75, 0.75, 0.75]);
        let near = l.slot_at([0, 0, 0]).unwrap();
        assert_eq!(l.stats[near].mean, 1.0);
    }
}
