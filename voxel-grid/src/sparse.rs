//! Sparse grids: only the occupied 8³ bricks hold voxels, behind a table of bricks; empty bricks
//! cost four bytes, and every constant brick (an OpenVDB tile, a solid interior) shares one brick
//! of storage per value.
//!
//! Why this shape: production volumes are sparse (a cloud's box is mostly empty), and a dense
//! array prices the box, not the medium. The brick is OpenVDB's leaf (8³), so a `.vdb` file's
//! leaves become bricks as they are, with a lattice `phase` that lines the bricks up with the
//! file's leaves when the grid's box does not start on a multiple of 8. The table is flat — one
//! `u32` slot per brick of the lattice — so a walk finds any voxel with two loads (the table,
//! then the brick), which the tracer's SIMD lanes do as two gathers; the table costs 1/128 of a
//! byte per voxel of the box (64 MiB for 2048³).
//!
//! Slot 0 is the empty brick (zeros). A grid is built brick by brick through [`SparseBuilder`],
//! which classifies each brick as it comes (empty, constant, or voxels) and checks the memory it
//! will hold against [`crate::budget`] as it grows; the result is validated like every grid (σ_t
//! finite, ≥ 0, `-0.0` stored as `0.0`). Voxels of a brick that lie beyond the grid (the far
//! bricks of an axis whose resolution is not a multiple of 8, or the near ones when the phase is
//! not 0) are never read.

use crate::budget::MemoryError;
use crate::{Bounds, GridError, GridSummary, VoxelGrid, checked_voxel_count};
use std::collections::HashMap;

/// Voxels per brick edge.
pub const BRICK: usize = 8;
/// Voxels per brick.
pub const BRICK_VOXELS: usize = BRICK * BRICK * BRICK;

/// The largest number of bricks a sparse grid's lattice may have: 2³¹ (a 10,321³ box).
pub const MAX_BRICKS: u64 = 1 << 31;

/// Errors from building a sparse grid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SparseError {
    /// The grid itself is invalid (a resolution, bounds or σ_t).
    #[error(transparent)]
    Grid(#[from] GridError),
    /// The grid would not fit the memory budget.
    #[error(transparent)]
    Memory(#[from] MemoryError),
    #[error(
        "a sparse grid of {resolution:?} voxels has {bricks} bricks of 8³, more than the limit of {MAX_BRICKS}"
    )]
    /// More bricks than [`MAX_BRICKS`].
    TooManyBricks {
        /// The resolution asked for.
        resolution: [usize; 3],
        /// Bricks it would have.
        bricks: u64,
    },
    #[error("brick {brick:?} lies outside the brick lattice {per_axis:?}")]
    /// A brick index outside the lattice.
    BrickOutside {
        /// The brick given.
        brick: [usize; 3],
        /// Bricks per axis.
        per_axis: [usize; 3],
    },
    #[error("the dense copy of a {resolution:?} sparse grid: {source}")]
    /// The grid cannot be made dense: too many voxels, or over the memory budget.
    Densify {
        /// The resolution.
        resolution: [usize; 3],
        /// Why.
        #[source]
        source: Box<SparseError>,
    },
}

impl SparseError {
    /// Every sparse-grid error is the input's: a resolution, a σ_t or a size it asked for.
    pub fn is_bad_input(&self) -> bool {
        true
    }
}

/// What one brick holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BrickContent<'a> {
    /// Every voxel is empty.
    Empty,
    /// Every voxel has this σ_t (> 0).
    Constant(f32),
    /// The brick's voxels, x fastest (`(z·8 + y)·8 + x`).
    Voxels(&'a [f32; BRICK_VOXELS]),
}

/// A grid of σ_t (1/world units) held as occupied bricks (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseGrid {
    resolution: [usize; 3],
    bounds: Bounds,
    phase: [usize; 3],
    per_axis: [usize; 3],
    /// Per brick of the lattice (x fastest), its slot.
    table: Vec<u32>,
    /// Per slot, its 512 voxels; slot 0 is zeros.
    pool: Vec<f32>,
    /// Per slot, whether it is a shared constant brick.
    constant: Vec<bool>,
}

impl SparseGrid {
    /// Voxels along x, y, z.
    pub fn resolution(&self) -> [usize; 3] {
        self.resolution
    }

    /// The world box.
    pub fn bounds(&self) -> Bounds {
        self.bounds
    }

    /// Where voxel 0 sits in its brick, per axis (0 ..= 7): brick `b` covers voxels
    /// `8·b − phase .. 8·b − phase + 8`.
    pub fn phase(&self) -> [usize; 3] {
        self.phase
    }

    /// Bricks along x, y, z.
    pub fn bricks_per_axis(&self) -> [usize; 3] {
        self.per_axis
    }

    /// The flat brick table (x fastest): each brick's slot in [`SparseGrid::pool`].
    pub fn table(&self) -> &[u32] {
        &self.table
    }

    /// The bricks' voxels, 512 per slot (x fastest within a brick); slot 0 is zeros.
    pub fn pool(&self) -> &[f32] {
        &self.pool
    }

    /// The brick holding voxel `v` and the voxel's index inside it.
    #[inline(always)]
    pub fn locate(&self, v: [usize; 3]) -> (usize, usize) {
        let p: [usize; 3] = std::array::from_fn(|a| v[a] + self.phase[a]);
        let brick =
            ((p[2] / BRICK) * self.per_axis[1] + p[1] / BRICK) * self.per_axis[0] + p[0] / BRICK;
        let local = ((p[2] % BRICK) * BRICK + p[1] % BRICK) * BRICK + p[0] % BRICK;
        (brick, local)
    }

    /// σ_t of voxel `[ix, iy, iz]`, 1/world units. Panics if the voxel is outside the grid.
    #[inline]
    pub fn sigma_at(&self, v: [usize; 3]) -> f32 {
        assert!(
            v.iter().zip(self.resolution).all(|(&i, n)| i < n),
            "voxel {v:?} outside resolution {:?}",
            self.resolution
        );
        let (brick, local) = self.locate(v);
        self.pool[self.table[brick] as usize * BRICK_VOXELS + local]
    }

    /// What brick `b` (a lattice index) holds.
    pub fn brick(&self, b: [usize; 3]) -> BrickContent<'_> {
        let slot = self.table[(b[2] * self.per_axis[1] + b[1]) * self.per_axis[0] + b[0]] as usize;
        let voxels = &self.pool[slot * BRICK_VOXELS..][..BRICK_VOXELS];
        if slot == 0 {
            BrickContent::Empty
        } else if self.constant[slot] {
            BrickContent::Constant(voxels[0])
        } else {
            BrickContent::Voxels(voxels.try_into().expect("a whole brick"))
        }
    }

    /// The range of grid voxels brick `b` covers along each axis (clipped to the grid).
    pub fn brick_voxels(&self, b: [usize; 3]) -> [std::ops::Range<usize>; 3] {
        std::array::from_fn(|a| {
            let start = (b[a] * BRICK).saturating_sub(self.phase[a]);
            let end = ((b[a] + 1) * BRICK - self.phase[a]).min(self.resolution[a]);
            start..end
        })
    }

    /// Bricks that hold voxels of their own (neither empty nor constant).
    pub fn voxel_bricks(&self) -> usize {
        self.constant.iter().filter(|&&c| !c).count() - 1
    }

    /// Bricks of the lattice that are not empty.
    pub fn occupied_bricks(&self) -> usize {
        self.table.iter().filter(|&&s| s != 0).count()
    }

    /// Bytes the grid holds: the table, the bricks and the slot flags.
    pub fn memory_bytes(&self) -> usize {
        self.table.len() * 4 + self.pool.len() * 4 + self.constant.len()
    }

    /// The summary of the grid's voxels (resolution, box, occupancy, σ_t range).
    pub fn summary(&self) -> GridSummary {
        let mut s = GridSummary::start(self.resolution, self.bounds);
        let [nx, ny, nz] = self.per_axis;
        let mut empty_voxels = 0usize;
        for bz in 0..nz {
            for by in 0..ny {
                for bx in 0..nx {
                    let b = [bx, by, bz];
                    let r = self.brick_voxels(b);
                    let count = r.iter().map(|r| r.len()).product::<usize>();
                    match self.brick(b) {
                        BrickContent::Empty => empty_voxels += count,
                        BrickContent::Constant(v) => s.add_repeated(v, count),
                        BrickContent::Voxels(values) => {
                            for z in r[2].clone() {
                                for y in r[1].clone() {
                                    let (_, first) = self.locate([r[0].start, y, z]);
                                    s.add(&values[first..first + r[0].len()]);
                                }
                            }
                        }
                    }
                }
            }
        }
        s.add_repeated(0.0, empty_voxels);
        s
    }

    /// The same voxels as a dense grid, if its voxels are within [`crate::MAX_VOXELS`] and the
    /// memory budget.
    pub fn to_dense(&self) -> Result<VoxelGrid, SparseError> {
        let densify = |source: SparseError| SparseError::Densify {
            resolution: self.resolution,
            source: Box::new(source),
        };
        let count = checked_voxel_count(self.resolution).map_err(|e| densify(e.into()))?;
        crate::budget::check_items::<f32>(
            format!(
                "a dense {}×{}×{} grid",
                self.resolution[0], self.resolution[1], self.resolution[2]
            ),
            count as u128,
        )
        .map_err(|e| densify(e.into()))?;
        let [nx, ny, _] = self.resolution;
        let mut sigma = vec![0.0f32; count];
        for (z, slice) in sigma.chunks_exact_mut(nx * ny).enumerate() {
            self.fill_slice(z, slice);
        }
        Ok(VoxelGrid::new(self.resolution, self.bounds, sigma)?)
    }

    /// Fills `out` (`nx·ny` values, x fastest) with z-slice `z` of the grid, so a sparse grid is
    /// written as a dense file a slice at a time. Panics if `z` or `out`'s length is off the grid.
    pub fn fill_slice(&self, z: usize, out: &mut [f32]) {
        let [nx, ny, nz] = self.resolution;
        assert!(
            z < nz && out.len() == nx * ny,
            "slice {z} of {:?}",
            self.resolution
        );
        let bz = (z + self.phase[2]) / BRICK;
        for by in 0..self.per_axis[1] {
            for bx in 0..self.per_axis[0] {
                let b = [bx, by, bz];
                let r = self.brick_voxels(b);
                for y in r[1].clone() {
                    let row = &mut out[y * nx + r[0].start..y * nx + r[0].end];
                    match self.brick(b) {
                        BrickContent::Empty => row.fill(0.0),
                        BrickContent::Constant(v) => row.fill(v),
                        BrickContent::Voxels(values) => {
                            let (_, first) = self.locate([r[0].start, y, z]);
                            row.copy_from_slice(&values[first..first + r[0].len()]);
                        }
                    }
                }
            }
        }
    }

    /// The sparse form of a dense grid (phase 0).
    pub fn from_dense(grid: &VoxelGrid) -> Result<SparseGrid, SparseError> {
        let [nx, ny, nz] = grid.resolution();
        let mut builder = SparseBuilder::new(grid.resolution(), grid.bounds(), [0; 3])?;
        for (bz, layer) in grid.sigma_t().chunks(BRICK * nx * ny).enumerate() {
            debug_assert!(bz * BRICK < nz);
            builder.insert_layer(bz, layer)?;
        }
        Ok(builder.finish())
    }
}

/// Builds a [`SparseGrid`] brick by brick (see the module docs).
pub struct SparseBuilder {
    /// The grid so far (slots may still be unreferenced: [`SparseBuilder::finish`] drops them).
    grid: SparseGrid,
    /// The shared slot of each constant value (by bits).
    constants: HashMap<u32, u32>,
}

impl SparseBuilder {
    /// An empty grid of `resolution` voxels over `bounds`, its voxel 0 at `phase` (each 0 ..= 7)
    /// in its brick; the table is checked against the memory budget.
    pub fn new(
        resolution: [usize; 3],
        bounds: Bounds,
        phase: [usize; 3],
    ) -> Result<Self, SparseError> {
        if resolution.contains(&0) {
            return Err(GridError::ZeroResolution { resolution }.into());
        }
        let phase = phase.map(|p| p % BRICK);
        let per_axis: [usize; 3] =
            std::array::from_fn(|a| (resolution[a] as u64 + phase[a] as u64).div_ceil(8) as usize);
        let bricks = per_axis.iter().map(|&n| n as u64).product::<u64>();
        if per_axis.iter().map(|&n| n as u128).product::<u128>() > MAX_BRICKS as u128 {
            return Err(SparseError::TooManyBricks { resolution, bricks });
        }
        crate::budget::check_items::<u32>("the brick table of a sparse grid", bricks as u128)?;
        Ok(Self {
            grid: SparseGrid {
                resolution,
                bounds,
                phase,
                per_axis,
                table: vec![0; bricks as usize],
                pool: vec![0.0; BRICK_VOXELS],
                constant: vec![false],
            },
            constants: HashMap::new(),
        })
    }

    /// Bricks along x, y, z.
    pub fn bricks_per_axis(&self) -> [usize; 3] {
        self.grid.per_axis
    }

    /// The flat index of brick `b`, or the error when it lies outside the lattice.
    fn index(&self, b: [usize; 3]) -> Result<usize, SparseError> {
        if b.iter().zip(self.grid.per_axis).any(|(&i, n)| i >= n) {
            return Err(SparseError::BrickOutside {
                brick: b,
                per_axis: self.grid.per_axis,
            });
        }
        Ok((b[2] * self.grid.per_axis[1] + b[1]) * self.grid.per_axis[0] + b[0])
    }

    /// Whether voxel `v` of brick `b` (x fastest) lies inside the grid.
    fn inside(&self, b: [usize; 3], v: usize) -> bool {
        let local = [v % BRICK, (v / BRICK) % BRICK, v / (BRICK * BRICK)];
        (0..3).all(|a| {
            let g = b[a] * BRICK + local[a];
            g >= self.grid.phase[a] && g - self.grid.phase[a] < self.grid.resolution[a]
        })
    }

    /// Sets brick `b` to `values` (512, x fastest; values beyond the grid are ignored): empty,
    /// constant and voxel bricks are told apart here. Errors: a value that is not a valid σ_t,
    /// a brick outside the lattice, or a pool that would pass the memory budget.
    pub fn insert(
        &mut self,
        b: [usize; 3],
        values: &[f32; BRICK_VOXELS],
    ) -> Result<(), SparseError> {
        let at = self.index(b)?;
        let mut first = None;
        let mut uniform = true;
        for (v, &s) in values.iter().enumerate() {
            if !self.inside(b, v) {
                continue;
            }
            if !(0.0..f32::INFINITY).contains(&s) {
                let local = [v % BRICK, (v / BRICK) % BRICK, v / (BRICK * BRICK)];
                return Err(GridError::InvalidSigma {
                    voxel: std::array::from_fn(|a| b[a] * BRICK + local[a] - self.grid.phase[a]),
                    value: s,
                }
                .into());
            }
            let s = s + 0.0;
            match first {
                None => first = Some(s),
                Some(f) if f != s => uniform = false,
                _ => {}
            }
        }
        let Some(first) = first else {
            return Ok(());
        };
        self.grid.table[at] = if uniform {
            if first == 0.0 {
                0
            } else {
                self.constant_slot(first)?
            }
        } else {
            // A brick written again keeps its own slot.
            let own = self.grid.table[at];
            let slot = if own != 0 && !self.grid.constant[own as usize] {
                own
            } else {
                self.new_slot(false)?
            };
            let dst = &mut self.grid.pool[slot as usize * BRICK_VOXELS..][..BRICK_VOXELS];
            for (d, &s) in dst.iter_mut().zip(values) {
                // Canonical zero, and zeros (never read) beyond the grid.
                *d = if s > 0.0 && s < f32::INFINITY { s } else { 0.0 };
            }
            slot
        };
        Ok(())
    }

    /// The grid's z-slices that brick layer `bz` covers: the slices [`SparseBuilder::insert_layer`]
    /// takes for it.
    pub fn layer_slices(&self, bz: usize) -> std::ops::Range<usize> {
        self.grid.brick_voxels([0, 0, bz])[2].clone()
    }

    /// Sets every brick of layer `bz` (the bricks with z index `bz`) from `slices`: the grid's
    /// z-slices that layer covers, in order, each `nx·ny` values x fastest — how a grid read or
    /// made a slice at a time becomes sparse holding one layer. Panics if `slices` is not that
    /// many values (the caller's slicing, not input).
    pub fn insert_layer(&mut self, bz: usize, slices: &[f32]) -> Result<(), SparseError> {
        let [nx, ny, _] = self.grid.resolution;
        let z = self.layer_slices(bz);
        assert_eq!(
            slices.len(),
            z.len() * nx * ny,
            "slices of brick layer {bz}"
        );
        let mut brick = [0.0f32; BRICK_VOXELS];
        for by in 0..self.grid.per_axis[1] {
            for bx in 0..self.grid.per_axis[0] {
                let b = [bx, by, bz];
                let r = self.grid.brick_voxels(b);
                brick.fill(0.0);
                let x0 = r[0].start + self.grid.phase[0] - bx * BRICK;
                for gz in r[2].clone() {
                    for gy in r[1].clone() {
                        let src = ((gz - z.start) * ny + gy) * nx;
                        let local = ((gz + self.grid.phase[2] - bz * BRICK) * BRICK
                            + gy
                            + self.grid.phase[1]
                            - by * BRICK)
                            * BRICK;
                        brick[local + x0..][..r[0].len()]
                            .copy_from_slice(&slices[src + r[0].start..src + r[0].end]);
                    }
                }
                self.insert(b, &brick)?;
            }
        }
        Ok(())
    }

    /// Sets every brick whose voxels inside the grid all lie in `region` (voxel ranges, grid
    /// coordinates) to the constant `sigma_t`, and the voxels of `region` in the other bricks it
    /// touches (an OpenVDB tile cut by the grid's box, say) one by one.
    pub fn fill(
        &mut self,
        region: [std::ops::Range<usize>; 3],
        sigma_t: f32,
    ) -> Result<(), SparseError> {
        if !(0.0..f32::INFINITY).contains(&sigma_t) {
            return Err(GridError::InvalidSigmaValue { value: sigma_t }.into());
        }
        let region: [std::ops::Range<usize>; 3] =
            std::array::from_fn(|a| region[a].start..region[a].end.min(self.grid.resolution[a]));
        if region.iter().any(|r| r.is_empty()) {
            return Ok(());
        }
        let brick_range: [std::ops::Range<usize>; 3] = std::array::from_fn(|a| {
            (region[a].start + self.grid.phase[a]) / BRICK
                ..(region[a].end - 1 + self.grid.phase[a]) / BRICK + 1
        });
        for bz in brick_range[2].clone() {
            for by in brick_range[1].clone() {
                for bx in brick_range[0].clone() {
                    let b = [bx, by, bz];
                    let covers = self.grid.brick_voxels(b);
                    let whole = (0..3).all(|a| {
                        region[a].start <= covers[a].start && covers[a].end <= region[a].end
                    });
                    let at = self.index(b)?;
                    if whole {
                        self.grid.table[at] = if sigma_t == 0.0 {
                            0
                        } else {
                            self.constant_slot(sigma_t)?
                        };
                        continue;
                    }
                    // Part of the brick: its voxels, then the region's over them.
                    let mut values = [0.0f32; BRICK_VOXELS];
                    let slot = self.grid.table[at] as usize;
                    values.copy_from_slice(&self.grid.pool[slot * BRICK_VOXELS..][..BRICK_VOXELS]);
                    for z in covers[2].clone() {
                        for y in covers[1].clone() {
                            for x in covers[0].clone() {
                                if region[0].contains(&x)
                                    && region[1].contains(&y)
                                    && region[2].contains(&z)
                                {
                                    let g = [x, y, z];
                                    let local: [usize; 3] = std::array::from_fn(|a| {
                                        g[a] + self.grid.phase[a] - b[a] * BRICK
                                    });
                                    values[(local[2] * BRICK + local[1]) * BRICK + local[0]] =
                                        sigma_t;
                                }
                            }
                        }
                    }
                    // A shared slot is never written over: the brick gets one of its own.
                    if slot != 0 && !self.grid.constant[slot] {
                        self.grid.pool[slot * BRICK_VOXELS..][..BRICK_VOXELS]
                            .copy_from_slice(&values);
                    } else {
                        self.insert(b, &values)?;
                    }
                }
            }
        }
        Ok(())
    }

    fn constant_slot(&mut self, sigma_t: f32) -> Result<u32, SparseError> {
        if let Some(&slot) = self.constants.get(&sigma_t.to_bits()) {
            return Ok(slot);
        }
        let slot = self.new_slot(true)?;
        self.grid.pool[slot as usize * BRICK_VOXELS..][..BRICK_VOXELS].fill(sigma_t);
        self.constants.insert(sigma_t.to_bits(), slot);
        Ok(slot)
    }

    /// A new slot at the end of the pool, the pool checked against the budget as it grows.
    fn new_slot(&mut self, constant: bool) -> Result<u32, SparseError> {
        let slots = self.grid.constant.len();
        if slots as u64 >= u32::MAX as u64 {
            return Err(SparseError::TooManyBricks {
                resolution: self.grid.resolution,
                bricks: slots as u64 + 1,
            });
        }
        if self.grid.pool.len() == self.grid.pool.capacity() {
            // Growth by an eighth: large pools are remapped by the allocator, not copied, so the
            // peak stays near the pool itself.
            let more = (self.grid.pool.len() / 8).max(64 * BRICK_VOXELS);
            crate::budget::check_items::<f32>(
                "the bricks of a sparse grid",
                (self.grid.pool.len() + more) as u128 + self.grid.table.len() as u128,
            )?;
            self.grid.pool.reserve_exact(more);
        }
        self.grid.pool.extend_from_slice(&[0.0; BRICK_VOXELS]);
        self.grid.constant.push(constant);
        Ok(slots as u32)
    }

    /// The grid, without the slots no brick refers to any more (bricks made constant or empty
    /// after they were written).
    pub fn finish(mut self) -> SparseGrid {
        let mut referenced = vec![false; self.grid.constant.len()];
        referenced[0] = true;
        for &slot in &self.grid.table {
            referenced[slot as usize] = true;
        }
        if referenced.iter().any(|&r| !r) {
            let mut remap = vec![0u32; referenced.len()];
            let mut kept = 0usize;
            for (slot, &r) in referenced.iter().enumerate() {
                if r {
                    if kept != slot {
                        self.grid.pool.copy_within(
                            slot * BRICK_VOXELS..(slot + 1) * BRICK_VOXELS,
                            kept * BRICK_VOXELS,
                        );
                        self.grid.constant[kept] = self.grid.constant[slot];
                    }
                    remap[slot] = kept as u32;
                    kept += 1;
                }
            }
            self.grid.pool.truncate(kept * BRICK_VOXELS);
            self.grid.pool.shrink_to_fit();
            self.grid.constant.truncate(kept);
            for slot in self.grid.table.iter_mut() {
                *slot = remap[*slot as usize];
            }
        }
        self.grid
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_grid(res: [usize; 3], seed: u64) -> VoxelGrid {
        let mut rng = crate::random::SplitMix64::new(seed);
        VoxelGrid::from_fn(res, Bounds::unit(), |[x, _, _]| {
            if rng.next_f64() < 0.6 || x > 12 {
                0.0
            } else if rng.next_f64() < 0.3 {
                2.5
            } else {
                rng.next_f64() as f32
            }
        })
        .unwrap()
    }

    #[test]
    fn dense_to_sparse_and_back_keeps_every_voxel() {
        for res in [[1, 1, 1], [8, 8, 8], [17, 9, 3], [20, 16, 24]] {
            let g = random_grid(res, 3);
            let s = SparseGrid::from_dense(&g).unwrap();
            assert_eq!(s.to_dense().unwrap(), g, "{res:?}");
            for z in 0..res[2] {
                for y in 0..res[1] {
                    for x in 0..res[0] {
                        assert_eq!(s.sigma_at([x, y, z]), g.sigma_at([x, y, z]));
                    }
                }
            }
            assert_eq!(s.summary(), GridSummary::of(&g), "{res:?}");
        }
    }

    #[test]
    fn constant_and_empty_bricks_take_no_storage_of_their_own() {
        // 24³: bricks of x < 8 constant 3.0, x ≥ 16 empty, the middle ones mixed.
        let g = VoxelGrid::from_fn([24, 24, 24], Bounds::unit(), |[x, y, _]| match x {
            0..8 => 3.0,
            8..16 => (y % 3) as f32,
            _ => 0.0,
        })
        .unwrap();
        let s = SparseGrid::from_dense(&g).unwrap();
        assert_eq!(s.occupied_bricks(), 18);
        assert_eq!(s.voxel_bricks(), 9);
        // The zero slot, one shared constant slot, nine voxel bricks.
        assert_eq!(s.pool().len(), 11 * BRICK_VOXELS);
        assert_eq!(s.brick([0, 2, 1]), BrickContent::Constant(3.0));
        assert_eq!(s.brick([2, 0, 0]), BrickContent::Empty);
        assert!(matches!(s.brick([1, 0, 0]), BrickContent::Voxels(_)));
    }

    #[test]
    fn a_phase_lines_bricks_up_with_another_lattice() {
        // Voxel 0 at position 5 of its brick: brick 0 holds voxels 0..3, brick 1 voxels 3..11.
        let mut b = SparseBuilder::new([12, 1, 1], Bounds::unit(), [5, 0, 0]).unwrap();
        assert_eq!(b.bricks_per_axis(), [3, 1, 1]);
        let mut values = [0.0f32; BRICK_VOXELS];
        for (x, v) in values.iter_mut().enumerate().take(8) {
            *v = x as f32 + 1.0;
        }
        b.insert([1, 0, 0], &values).unwrap();
        let s = b.finish();
        assert_eq!(s.sigma_at([3, 0, 0]), 1.0);
        assert_eq!(s.sigma_at([10, 0, 0]), 8.0);
        assert_eq!(s.sigma_at([2, 0, 0]), 0.0);
        assert_eq!(s.brick_voxels([0, 0, 0])[0], 0..3);
        assert_eq!(s.brick_voxels([2, 0, 0])[0], 11..12);
        let dense = s.to_dense().unwrap();
        assert_eq!(
            &dense.sigma_t()[3..11],
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
        );
    }

    #[test]
    fn fill_makes_whole_bricks_constant_and_cut_ones_voxels() {
        let mut b = SparseBuilder::new([20, 8, 8], Bounds::unit(), [0; 3]).unwrap();
        b.fill([2..20, 0..8, 0..8], 1.5).unwrap();
        let s = b.finish();
        assert!(matches!(s.brick([0, 0, 0]), BrickContent::Voxels(_)));
        assert_eq!(s.brick([1, 0, 0]), BrickContent::Constant(1.5));
        // The last brick holds voxels 16..20 of the grid, all in the region: constant.
        assert_eq!(s.brick([2, 0, 0]), BrickContent::Constant(1.5));
        assert_eq!(s.sigma_at([1, 3, 3]), 0.0);
        assert_eq!(s.sigma_at([2, 3, 3]), 1.5);
        let want = VoxelGrid::from_fn(
            [20, 8, 8],
            Bounds::unit(),
            |[x, _, _]| {
                if x >= 2 { 1.5 } else { 0.0 }
            },
        )
        .unwrap();
        assert_eq!(s.to_dense().unwrap(), want);
    }

    #[test]
    fn bricks_written_over_hold_no_memory() {
        let mut b = SparseBuilder::new([24, 8, 8], Bounds::unit(), [0; 3]).unwrap();
        let mut ramp = [0.0f32; BRICK_VOXELS];
        for (i, v) in ramp.iter_mut().enumerate() {
            *v = 1.0 + i as f32;
        }
        for x in 0..3 {
            b.insert([x, 0, 0], &ramp).unwrap();
        }
        b.insert([2, 0, 0], &ramp).unwrap();
        // Brick 0 becomes constant, brick 1 empty; brick 2 keeps its voxels.
        b.fill([0..8, 0..8, 0..8], 2.0).unwrap();
        b.insert([1, 0, 0], &[0.0; BRICK_VOXELS]).unwrap();
        let s = b.finish();
        assert_eq!(s.occupied_bricks(), 2);
        assert_eq!(s.voxel_bricks(), 1);
        // The table, then slots: empty, the one voxel brick, the constant 2.
        assert_eq!(s.memory_bytes(), 3 * 4 + 3 * BRICK_VOXELS * 4 + 3);
        let want = VoxelGrid::from_fn([24, 8, 8], Bounds::unit(), |[x, y, z]| match x / 8 {
            0 => 2.0,
            1 => 0.0,
            _ => ramp[(z * 8 + y) * 8 + x % 8],
        })
        .unwrap();
        assert_eq!(s.to_dense().unwrap(), want);
    }

    #[test]
    fn invalid_values_and_budgets_are_errors() {
        let mut b = SparseBuilder::new([8, 8, 8], Bounds::unit(), [0; 3]).unwrap();
        let mut values = [0.0f32; BRICK_VOXELS];
        values[9] = f32::NAN;
        assert!(matches!(
            b.insert([0, 0, 0], &values),
            Err(SparseError::Grid(GridError::InvalidSigma {
                voxel: [1, 1, 0],
                ..
            }))
        ));
        assert!(matches!(
            b.insert([1, 0, 0], &[0.0; BRICK_VOXELS]),
            Err(SparseError::BrickOutside { .. })
        ));
        assert!(matches!(
            SparseBuilder::new([1 << 20, 1 << 20, 1 << 20], Bounds::unit(), [0; 3]),
            Err(SparseError::TooManyBricks { .. })
        ));
        // A box too big to densify, whose bricks are few.
        let s = SparseBuilder::new([2048, 2048, 2048], Bounds::unit(), [0; 3])
            .unwrap()
            .finish();
        assert!(matches!(s.to_dense(), Err(SparseError::Densify { .. })));
    }
}
