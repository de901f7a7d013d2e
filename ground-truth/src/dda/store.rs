//! Where the walk reads σ_t: one trait over every way voxels are held.
//!
//! The walk's arithmetic (where each plane is crossed, what each piece of the ray adds) never
//! depends on how the voxels are stored, only on their values; a store answers "σ_t of the voxel
//! the walk is in", moving one voxel along an axis at a time. So a dense grid, a sparse grid of
//! bricks and a compact file read through a cache of decoded bricks give bit-identical answers
//! when they hold the same voxels, by construction.

use super::Tracer;
use crate::{Ray, Throughput};
use std::borrow::Cow;
use voxel_grid::{Bounds, VoxelGrid};

/// Voxels the exact tracer can walk: their lattice and box, σ_t at a cursor, and which bricks
/// hold medium (for empty-space skipping).
pub trait VoxelStore: Sync {
    /// A walk's place in the store, moved one voxel along one axis at a time.
    type Cursor: Copy;

    /// Voxels along x, y, z.
    fn resolution(&self) -> [usize; 3];

    /// The world box.
    fn bounds(&self) -> Bounds;

    /// The cursor at `voxel` (inside the lattice) for a walk moving by `step` (−1, 0 or 1) along
    /// each axis.
    fn cursor(&self, voxel: [i64; 3], step: [i64; 3]) -> Self::Cursor;

    /// Moves the cursor one voxel along `axis`, in its walk's direction. The walk never moves it
    /// out of the lattice.
    fn advance(&self, cursor: &mut Self::Cursor, axis: usize);

    /// σ_t (1/world units) of the cursor's voxel.
    fn sigma(&self, cursor: &Self::Cursor) -> f32;

    /// Per brick of `size`³ voxels (x fastest, the last bricks of each axis cut by the
    /// lattice), whether some voxel in it has σ_t > 0.
    fn occupied_bricks(&self, size: usize) -> Vec<bool>;

    /// Traces `rays` into `out` with a SIMD walk, if the store has one and the CPU can run it;
    /// false (and `out` untouched) otherwise. It must compute exactly what the one-ray walk does.
    fn trace_lanes(_tracer: &Tracer<Self>, _rays: &[Ray], _out: &mut [Throughput]) -> bool
    where
        Self: Sized,
    {
        false
    }
}

/// A dense grid, borrowed or owned, as a [`VoxelStore`]: the cursor is the flat index.
pub struct Dense<'g>(pub Cow<'g, VoxelGrid>);

/// The flat index of a dense walk and its signed step per axis.
#[derive(Clone, Copy)]
pub struct DenseCursor {
    pub(super) index: usize,
    pub(super) stride: [usize; 3],
}

impl VoxelStore for Dense<'_> {
    type Cursor = DenseCursor;

    fn resolution(&self) -> [usize; 3] {
        self.0.resolution()
    }

    fn bounds(&self) -> Bounds {
        self.0.bounds()
    }

    #[inline(always)]
    fn cursor(&self, voxel: [i64; 3], step: [i64; 3]) -> DenseCursor {
        let [nx, ny, _] = self.0.resolution().map(|n| n as i64);
        let strides = [1, nx, nx * ny];
        DenseCursor {
            index: (voxel[0] + voxel[1] * strides[1] + voxel[2] * strides[2]) as usize,
            // Two's complement: adding a "negative" usize with wrapping moves the index down.
            stride: std::array::from_fn(|a| (step[a] * strides[a]) as usize),
        }
    }

    #[inline(always)]
    fn advance(&self, cursor: &mut DenseCursor, axis: usize) {
        cursor.index = cursor.index.wrapping_add(cursor.stride[axis]);
    }

    #[inline(always)]
    fn sigma(&self, cursor: &DenseCursor) -> f32 {
        self.0.sigma_t()[cursor.index]
    }

    fn occupied_bricks(&self, size: usize) -> Vec<bool> {
        let res = self.0.resolution();
        let per_axis = res.map(|n| n.div_ceil(size));
        let mut occupied = vec![false; per_axis.iter().product()];
        let sigma = self.0.sigma_t();
        for z in 0..res[2] {
            for y in 0..res[1] {
                let row = &sigma[(z * res[1] + y) * res[0]..][..res[0]];
                let base = ((z / size) * per_axis[1] + y / size) * per_axis[0];
                for (bx, piece) in row.chunks(size).enumerate() {
                    if piece.iter().any(|&s| s > 0.0) {
                        occupied[base + bx] = true;
                    }
                }
            }
        }
        occupied
    }

    #[cfg(target_arch = "x86_64")]
    fn trace_lanes(tracer: &Tracer<Self>, rays: &[Ray], out: &mut [Throughput]) -> bool {
        super::lanes::trace(tracer, rays, out)
    }
}

/// Voxels held as bricks of 8³ behind a flat table (a sparse grid, or a cache of decoded bricks):
/// a walk reads a voxel with two loads, the brick's slot in the table and the voxel in the slot,
/// which the SIMD lanes do as two gathers. Every such store is a [`VoxelStore`].
pub trait BrickTable: Sync {
    /// Voxels along x, y, z.
    fn resolution(&self) -> [usize; 3];
    /// The world box.
    fn bounds(&self) -> Bounds;
    /// Where voxel 0 sits in its brick, per axis (0 ..= 7).
    fn phase(&self) -> [usize; 3];
    /// Bricks along x, y, z.
    fn bricks_per_axis(&self) -> [usize; 3];
    /// Per brick (x fastest), its slot; every slot a walk can reach must be in the pool.
    fn table(&self) -> &[u32];
    /// 512 voxels per slot (x fastest within the brick).
    fn pool(&self) -> &[f32];

    /// Per brick of `size`³ voxels (aligned at voxel 0, x fastest), whether some voxel in it
    /// may have σ_t > 0: by default read from the pool; a store that knows less (a cache of
    /// bricks not all decoded) may say "maybe" for more, which only skips less.
    fn occupied_bricks(&self, size: usize) -> Vec<bool> {
        pool_occupancy(self, size)
    }
}

/// [`BrickTable::occupied_bricks`] from the voxels in the pool.
fn pool_occupancy<T: BrickTable + ?Sized>(store: &T, size: usize) -> Vec<bool> {
    let res = store.resolution();
    let phase = store.phase();
    let per_axis = res.map(|n| n.div_ceil(size));
    let mut occupied = vec![false; per_axis.iter().product()];
    let [nx, ny, nz] = store.bricks_per_axis();
    let (table, pool) = (store.table(), store.pool());
    // Slots whose every voxel has medium (constant bricks, shared by many bricks): their bricks
    // mark the cells they overlap without reading a voxel.
    let full: Vec<bool> = pool
        .chunks_exact(512)
        .map(|v| v.iter().all(|&s| s > 0.0))
        .collect();
    for bz in 0..nz {
        for by in 0..ny {
            for bx in 0..nx {
                let slot = table[(bz * ny + by) * nx + bx] as usize;
                if slot == 0 {
                    continue;
                }
                let voxels = &pool[slot << 9..][..512];
                let b = [bx, by, bz];
                let range: [std::ops::Range<usize>; 3] = std::array::from_fn(|a| {
                    (b[a] * 8).saturating_sub(phase[a])..((b[a] + 1) * 8 - phase[a]).min(res[a])
                });
                if full[slot] {
                    let cells: [std::ops::Range<usize>; 3] = std::array::from_fn(|a| {
                        range[a].start / size..(range[a].end - 1) / size + 1
                    });
                    for z in cells[2].clone() {
                        for y in cells[1].clone() {
                            for x in cells[0].clone() {
                                occupied[(z * per_axis[1] + y) * per_axis[0] + x] = true;
                            }
                        }
                    }
                    continue;
                }
                for z in range[2].clone() {
                    for y in range[1].clone() {
                        for x in range[0].clone() {
                            let p = [x + phase[0], y + phase[1], z + phase[2]];
                            let local = ((p[2] & 7) << 6) | ((p[1] & 7) << 3) | (p[0] & 7);
                            if voxels[local] > 0.0 {
                                let s = [x / size, y / size, z / size];
                                occupied[(s[2] * per_axis[1] + s[1]) * per_axis[0] + s[0]] = true;
                            }
                        }
                    }
                }
            }
        }
    }
    occupied
}

impl BrickTable for voxel_grid::sparse::SparseGrid {
    fn resolution(&self) -> [usize; 3] {
        self.resolution()
    }
    fn bounds(&self) -> Bounds {
        self.bounds()
    }
    fn phase(&self) -> [usize; 3] {
        self.phase()
    }
    fn bricks_per_axis(&self) -> [usize; 3] {
        self.bricks_per_axis()
    }
    fn table(&self) -> &[u32] {
        self.table()
    }
    fn pool(&self) -> &[f32] {
        self.pool()
    }
}

impl<T: BrickTable + ?Sized> BrickTable for &T {
    fn resolution(&self) -> [usize; 3] {
        (**self).resolution()
    }
    fn bounds(&self) -> Bounds {
        (**self).bounds()
    }
    fn phase(&self) -> [usize; 3] {
        (**self).phase()
    }
    fn bricks_per_axis(&self) -> [usize; 3] {
        (**self).bricks_per_axis()
    }
    fn table(&self) -> &[u32] {
        (**self).table()
    }
    fn pool(&self) -> &[f32] {
        (**self).pool()
    }
    fn occupied_bricks(&self, size: usize) -> Vec<bool> {
        (**self).occupied_bricks(size)
    }
}

/// A walk's place in a [`BrickTable`]: the voxel's coordinates plus the phase, and the step.
#[derive(Clone, Copy)]
pub struct BrickCursor {
    pub(super) at: [i64; 3],
    pub(super) step: [i64; 3],
}

impl<T: BrickTable> VoxelStore for T {
    type Cursor = BrickCursor;

    fn resolution(&self) -> [usize; 3] {
        BrickTable::resolution(self)
    }

    fn bounds(&self) -> Bounds {
        BrickTable::bounds(self)
    }

    #[inline(always)]
    fn cursor(&self, voxel: [i64; 3], step: [i64; 3]) -> BrickCursor {
        let phase = self.phase();
        BrickCursor {
            at: std::array::from_fn(|a| voxel[a] + phase[a] as i64),
            step,
        }
    }

    #[inline(always)]
    fn advance(&self, cursor: &mut BrickCursor, axis: usize) {
        cursor.at[axis] += cursor.step[axis];
    }

    #[inline(always)]
    fn sigma(&self, cursor: &BrickCursor) -> f32 {
        let [nx, ny, _] = self.bricks_per_axis();
        let [x, y, z] = cursor.at.map(|c| c as usize);
        let brick = ((z >> 3) * ny + (y >> 3)) * nx + (x >> 3);
        let local = ((z & 7) << 6) | ((y & 7) << 3) | (x & 7);
        self.pool()[((self.table()[brick] as usize) << 9) | local]
    }

    fn occupied_bricks(&self, size: usize) -> Vec<bool> {
        BrickTable::occupied_bricks(self, size)
    }

    #[cfg(target_arch = "x86_64")]
    fn trace_lanes(tracer: &Tracer<Self>, rays: &[Ray], out: &mut [Throughput]) -> bool {
        super::lanes::trace_bricks(tracer, rays, out)
    }
}
