//! Empty-space skipping: which bricks hold medium, and the parts of a ray worth walking.
//!
//! Two structures answer that (`BENCHMARKS.md` has the measurements behind both and behind
//! [`super::Skipping::Auto`]): a two-level brick walk (coarse cells of 4×4×4 bricks, then bricks),
//! which finds runs of occupied bricks as it goes, and an eight-wide BVH over boxes of occupied
//! bricks ([`super::wide_bvh`]), which hands each ray a few spans to walk in the SIMD lanes.

use super::VoxelStore;
use super::wide_bvh::{WideBvh, WideRay};
use crate::TraceError;
use arrayvec::ArrayVec;
use glam::{DVec3, Vec3A};

/// Which bricks hold medium.
pub(super) struct BrickOccupancy {
    /// Brick edge, voxels.
    pub(super) size: i64,
    pub(super) per_axis: [i64; 3],
    pub(super) occupied: Vec<bool>,
}

impl BrickOccupancy {
    /// The inclusive brick index range.
    pub(super) fn range(&self) -> [(i64, i64); 3] {
        self.per_axis.map(|n| (0, n - 1))
    }

    pub(super) fn is_occupied(&self, b: [i64; 3]) -> bool {
        self.occupied[((b[2] * self.per_axis[1] + b[1]) * self.per_axis[0] + b[0]) as usize]
    }

    /// The occupancy of bricks of `size` voxels (1 ..= the grid's largest resolution).
    pub(super) fn new(store: &impl VoxelStore, size: usize) -> Self {
        let per_axis = store.resolution().map(|n| n.div_ceil(size));
        Self {
            size: size as i64,
            per_axis: per_axis.map(|n| n as i64),
            occupied: store.occupied_bricks(size),
        }
    }

    /// The fraction of bricks that hold medium.
    pub(super) fn occupied_fraction(&self) -> f64 {
        self.occupied.iter().filter(|&&o| o).count() as f64 / self.occupied.len() as f64
    }
}

/// Bricks and the coarse cells (4×4×4 bricks) above them.
pub(super) struct BrickLevels {
    pub(super) fine: BrickOccupancy,
    pub(super) coarse: BrickOccupancy,
}

/// An eight-wide BVH (built by obvhs, see [`super::wide_bvh`]) over boxes of non-empty bricks.
pub(super) struct BrickBvh {
    bvh: WideBvh,
    /// Gaps between boxes shorter than this (one brick's longest edge, world units) are walked
    /// rather than skipped.
    merge_gap: f64,
    /// How much earlier a span starts, and later it ends, than the ray's crossing of its box
    /// (world units: half the shortest voxel edge), so it starts and ends inside empty voxels,
    /// where every walk of the ray agrees (see `walk`: that keeps the answers bit-identical).
    margin: f64,
    /// How much each box is grown before the exact clip (grid coordinates): 64 ulps of the
    /// diagonal.
    slack: f64,
    /// Box (f64, grid coordinates) of each BVH primitive: a block of whole occupied bricks.
    boxes: Vec<(DVec3, DVec3)>,
    /// BVH coordinates are grid coordinates times `to_local`: one over the grid's diagonal.
    to_local: f64,
}

/// How much the BVH's boxes are grown on each side, in its units (the grid's diagonal).
const BVH_BOX_GROWTH: f64 = 1e-5;

/// Bytes the BVH build takes per box at its peak (boxes, obvhs's build, the wide nodes), measured
/// on a checkerboard (376 MB for 1M boxes), rounded up.
const BVH_BYTES_PER_BOX: u128 = 512;

/// The most spans a ray is walked in; beyond, the last span reaches to the last occupied box.
pub(super) const MAX_SPANS: usize = 8;

/// The parts of a ray worth walking, in ray order and disjoint: outside them it meets no medium.
#[derive(Clone, Copy)]
pub(super) struct Spans {
    pub(super) list: [(f64, f64); MAX_SPANS],
    pub(super) len: usize,
}

impl Spans {
    pub(super) fn new() -> Self {
        Self {
            list: [(0.0, 0.0); MAX_SPANS],
            len: 0,
        }
    }

    pub(super) fn as_slice(&self) -> &[(f64, f64)] {
        &self.list[..self.len]
    }

    /// Appends `[s0, s1]` (which starts no earlier than the last span), joining it to the last
    /// span when it starts within `gap` of its end — walking a short gap costs less than starting
    /// a new walk — or when the list is full.
    pub(super) fn push(&mut self, s0: f64, s1: f64, gap: f64) {
        if self.len > 0 {
            let last = &mut self.list[self.len - 1];
            if s0 <= last.1 + gap || self.len == MAX_SPANS {
                last.1 = last.1.max(s1);
                return;
            }
        }
        self.list[self.len] = (s0, s1);
        self.len += 1;
    }
}

/// Covers the occupied bricks with few disjoint boxes of whole bricks (inclusive brick index
/// ranges): greedily, each box grows from its first brick along x, then y, then z while the
/// whole new row or slab is occupied and not yet covered. A ball of bricks becomes tens of boxes
/// instead of hundreds of bricks, so the BVH over them is shallower and a ray meets fewer leaves.
fn merge_bricks(occ: &BrickOccupancy) -> Vec<([i64; 3], [i64; 3])> {
    let [nx, ny, nz] = occ.per_axis;
    let index = |x: i64, y: i64, z: i64| ((z * ny + y) * nx + x) as usize;
    let mut free: Vec<bool> = occ.occupied.clone();
    let mut blocks = Vec::new();
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                if !free[index(x, y, z)] {
                    continue;
                }
                let mut x1 = x;
                while x1 + 1 < nx && free[index(x1 + 1, y, z)] {
                    x1 += 1;
                }
                let mut y1 = y;
                while y1 + 1 < ny && (x..=x1).all(|i| free[index(i, y1 + 1, z)]) {
                    y1 += 1;
                }
                let mut z1 = z;
                while z1 + 1 < nz && (y..=y1).all(|j| (x..=x1).all(|i| free[index(i, j, z1 + 1)])) {
                    z1 += 1;
                }
                for k in z..=z1 {
                    for j in y..=y1 {
                        for i in x..=x1 {
                            free[index(i, j, k)] = false;
                        }
                    }
                }
                blocks.push(([x, y, z], [x1, y1, z1]));
            }
        }
    }
    blocks
}

impl BrickBvh {
    /// The BVH over boxes of the occupied bricks `occ` of a grid of `resolution` voxels of size
    /// `h` (world units), or an error when, at the worst (no two bricks merge), it could need
    /// more memory than the budget allows.
    pub(super) fn build(
        occ: BrickOccupancy,
        resolution: [usize; 3],
        h: DVec3,
    ) -> Result<Self, TraceError> {
        let occupied = occ.occupied.iter().filter(|&&o| o).count() as u128;
        voxel_grid::budget::check("the brick BVH", occupied * BVH_BYTES_PER_BOX)?;
        let res = resolution.map(|n| n as i64);
        let extent = DVec3::from_array(std::array::from_fn(|a| res[a] as f64 * h[a]));
        let to_local = 1.0 / extent.length();
        // Plane of brick boundary `k` on axis `a`, from the same formula as the walk's planes.
        let plane = |a: usize, k: i64| (k * occ.size).min(res[a]) as f64 * h[a];
        let boxes: Vec<(DVec3, DVec3)> = merge_bricks(&occ)
            .into_iter()
            .map(|(first, last)| {
                (
                    DVec3::from_array(std::array::from_fn(|a| plane(a, first[a]))),
                    DVec3::from_array(std::array::from_fn(|a| plane(a, last[a] + 1))),
                )
            })
            .collect();
        // Scaled, and grown so f32 rounding never loses a box (see `spans`); the exact f64 clip
        // decides what is walked.
        let bvh_boxes: Vec<obvhs::aabb::Aabb> = boxes
            .iter()
            .map(|&(bmin, bmax)| {
                obvhs::aabb::Aabb::new(
                    Vec3A::from((bmin * to_local - BVH_BOX_GROWTH).as_vec3()),
                    Vec3A::from((bmax * to_local + BVH_BOX_GROWTH).as_vec3()),
                )
            })
            .collect();
        let bvh = WideBvh::build(&bvh_boxes);
        Ok(BrickBvh {
            bvh,
            merge_gap: occ.size as f64 * h.max_element(),
            margin: 0.5 * h.min_element(),
            slack: 64.0 * f64::EPSILON * extent.length(),
            boxes,
            to_local,
        })
    }

    /// The parts of the ray entering at `origin` (grid coordinates) along `dir`, inside the grid
    /// for `[0, t_exit]`, where it crosses boxes of
    /// occupied bricks, as [`Spans`] (none when it meets none). The f32 BVH proposes boxes; each
    /// is confirmed and clipped with the exact f64 slab test.
    ///
    /// The BVH lives in grid coordinates scaled to a unit diagonal, with the BVH ray starting at
    /// the entry point, so its f32 rounding (~6e-8) is relative to the grid — whatever its size
    /// or position — and far below the [`BVH_BOX_GROWTH`] its boxes are grown by: rounding can add
    /// candidates but never lose one.
    #[inline(always)]
    pub(super) fn spans(&self, origin: [f64; 3], dir: [f64; 3], t_exit: f64, spans: &mut Spans) {
        if self.boxes.is_empty() {
            return;
        }
        let (t0, t1) = (0.0, t_exit);
        let origin = DVec3::from_array(origin);
        let dir = DVec3::from_array(dir);
        let inv = dir.recip();
        let bvh_ray = WideRay::new(
            (origin * self.to_local).as_vec3().to_array(),
            inv.as_vec3().to_array(),
            ((t1 - t0) * self.to_local + 2.0 * BVH_BOX_GROWTH) as f32,
        );
        // The pieces, and their envelope for a ray that crosses more boxes than are kept. An
        // `ArrayVec` is not zeroed: most rays find none, and zeroing an array cost more than
        // their query.
        let mut pieces = ArrayVec::<(f64, f64), 32>::new();
        let mut overflow = false;
        let (mut first, mut last) = (f64::INFINITY, f64::NEG_INFINITY);
        self.bvh.for_each_hit(&bvh_ray, |id| {
            let (blo, bhi) = self.boxes[id];
            // Grown by far more than rounding, so a ray on a box's face (or within an ulp of
            // it, where only exact arithmetic knows the side) is never left out.
            let (blo, bhi) = (blo - self.slack, bhi + self.slack);
            if let Some((s0, s1)) = clip_line(origin, dir, inv, blo, bhi) {
                let (s0, s1) = ((s0 - self.margin).max(t0), (s1 + self.margin).min(t1));
                if s0 <= s1 {
                    first = first.min(s0);
                    last = last.max(s1);
                    overflow |= pieces.try_push((s0, s1)).is_err();
                }
            }
        });
        if overflow {
            spans.push(first, last, 0.0);
            return;
        }
        // Insertion sort by start: a handful of pieces, finite times.
        for i in 1..pieces.len() {
            let mut j = i;
            while j > 0 && pieces[j - 1].0 > pieces[j].0 {
                pieces.swap(j - 1, j);
                j -= 1;
            }
        }
        for &(s0, s1) in pieces.iter() {
            spans.push(s0, s1, self.merge_gap);
        }
    }
}

/// Where the line `origin + t·dir` (any `t`) lies in the closed box `[lo, hi]`, or `None` when
/// it misses; `inv` is `1/dir` (±∞ for zero components, which constrain nothing when the origin
/// lies in their slab; subnormal components are divided out instead, as `crate::slab_times`
/// does).
#[inline(always)]
fn clip_line(origin: DVec3, dir: DVec3, inv: DVec3, lo: DVec3, hi: DVec3) -> Option<(f64, f64)> {
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = f64::INFINITY;
    for a in 0..3 {
        let (first, second) = if inv[a] < 0.0 {
            (hi[a], lo[a])
        } else {
            (lo[a], hi[a])
        };
        let (near, far) = if inv[a].is_finite() {
            ((first - origin[a]) * inv[a], (second - origin[a]) * inv[a])
        } else {
            ((first - origin[a]) / dir[a], (second - origin[a]) / dir[a])
        };
        t0 = t0.max(near);
        t1 = t1.min(far);
    }
    (t0 <= t1).then_some((t0, t1))
}
