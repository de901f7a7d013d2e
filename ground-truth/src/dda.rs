//! The Amanatides–Woo voxel walk, in f64 with plane times computed afresh, at two levels.

use crate::{Ray, Throughput, ThroughputEstimator, TraceError, clip_with_reciprocal, grid_box};
use glam::{DVec3, Vec3A};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use voxel_grid::VoxelGrid;
use wide_bvh::{WideBvh, WideRay};

#[cfg(target_arch = "x86_64")]
mod lanes;
mod wide_bvh;

/// How a tracer skips empty space.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skipping {
    /// Chosen from the fraction of 8³ bricks that hold medium, as the benchmarks found best
    /// (see `BENCHMARKS.md`): over a half, [`Skipping::None`] (nothing to skip; finding the span
    /// only costs); otherwise [`Skipping::BrickBvh`], which beat the brick walk on every scene.
    Auto,
    /// Walk every voxel between entry and exit.
    None,
    /// Walk coarse cells of (4·`brick_size`)³ voxels, then bricks of `brick_size`³, and descend
    /// only where some σ_t > 0, walking each run of consecutive occupied bricks in one voxel walk.
    BrickDda { brick_size: usize },
    /// Find where a ray enters the first and leaves the last non-empty brick it meets, with an
    /// eight-wide BVH (built by obvhs) over boxes of them, and walk the voxels of that span (one
    /// walk per ray, so batches run in SIMD lanes; empty bricks inside the span cost their voxel
    /// steps).
    BrickBvh { brick_size: usize },
}

/// The default: [`Skipping::Auto`].
impl Default for Skipping {
    fn default() -> Self {
        Skipping::Auto
    }
}

/// Which bricks hold medium.
struct BrickOccupancy {
    size: i64,
    per_axis: [i64; 3],
    occupied: Vec<bool>,
}

impl BrickOccupancy {
    /// The inclusive brick index range.
    fn range(&self) -> [(i64, i64); 3] {
        self.per_axis.map(|n| (0, n - 1))
    }

    fn is_occupied(&self, b: [i64; 3]) -> bool {
        self.occupied[((b[2] * self.per_axis[1] + b[1]) * self.per_axis[0] + b[0]) as usize]
    }

    fn new(grid: &VoxelGrid, size: usize) -> Self {
        let res = grid.resolution();
        let per_axis = res.map(|n| n.div_ceil(size));
        let mut occupied = vec![false; per_axis.iter().product()];
        let sigma = grid.sigma_t();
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
        Self {
            size: size as i64,
            per_axis: per_axis.map(|n| n as i64),
            occupied,
        }
    }
}

/// An eight-wide BVH (built by obvhs, see [`wide_bvh`]) over boxes of non-empty bricks.
struct BrickBvh {
    bvh: WideBvh,
    /// Gaps between boxes shorter than this (one brick's longest edge, world units) are walked
    /// rather than skipped.
    merge_gap: f64,
    /// World box (exact, f64) of each BVH primitive: a block of whole occupied bricks.
    boxes: Vec<(DVec3, DVec3)>,
    /// BVH coordinates are `(world − grid min) · to_local`: one over the grid's diagonal.
    to_local: f64,
}

/// How much the BVH's boxes are grown on each side, in its units (the grid's diagonal).
const BVH_BOX_GROWTH: f64 = 1e-5;

/// Bricks and the coarse cells (4×4×4 bricks) above them.
struct BrickLevels {
    fine: BrickOccupancy,
    coarse: BrickOccupancy,
}

enum SkipStructure {
    None,
    Dda(BrickLevels),
    Bvh(BrickBvh),
}

/// The exact tracer over one grid. Cheap to build (one pass over the grid for the brick flags);
/// borrow the grid for as long as you trace.
pub struct DdaTracer<'g> {
    grid: &'g VoxelGrid,
    lo: DVec3,
    hi: DVec3,
    /// Voxel size, world units.
    h: DVec3,
    res: [i64; 3],
    /// σ_t (1/world units) in tiles of 4³ voxels, so a ray's next voxel is usually in a cache line
    /// it has just touched: voxel (x, y, z) is at `tile_offset[0][x] + tile_offset[1][y] +
    /// tile_offset[2][z]`.
    tiled_sigma: Vec<f32>,
    tile_offset: [Vec<u32>; 3],
    skip: SkipStructure,
    /// Stop once the optical depth exceeds this (infinite: never).
    stop_optical_depth: f64,
}

/// Per-ray constants of the walk. Voxel plane `k` of axis `a` is met at `c0[a] + k·c1[a]`.
struct RayFrame {
    /// `(min_a − o_a) / u_a`.
    c0: [f64; 3],
    /// `h_a / u_a`.
    c1: [f64; 3],
    /// `+1`, `−1` or `0` per axis.
    step: [i64; 3],
    origin: [f64; 3],
    dir: [f64; 3],
}

/// The most spans a ray is walked in; beyond, the last span reaches to the last occupied box.
const MAX_SPANS: usize = 8;

/// The parts of a ray worth walking, in ray order and disjoint: outside them it meets no medium.
#[derive(Clone, Copy)]
struct Spans {
    list: [(f64, f64); MAX_SPANS],
    len: usize,
}

impl Spans {
    fn new() -> Self {
        Self {
            list: [(0.0, 0.0); MAX_SPANS],
            len: 0,
        }
    }

    fn as_slice(&self) -> &[(f64, f64)] {
        &self.list[..self.len]
    }

    /// Appends `[s0, s1]` (which starts no earlier than the last span), joining it to the last
    /// span when it starts within `gap` of its end — walking a short gap costs less than starting
    /// a new walk — or when the list is full.
    fn push(&mut self, s0: f64, s1: f64, gap: f64) {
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

/// Running sums along a ray.
#[derive(Default)]
struct Accumulator {
    optical_depth: f64,
    occluded: bool,
    visited: u32,
}

impl<'g> DdaTracer<'g> {
    /// An exact tracer with the default skipping ([`Skipping::default`]) and no early exit.
    pub fn new(grid: &'g VoxelGrid) -> Self {
        Self::with_options(grid, Skipping::default(), None).expect("default options are valid")
    }

    /// An exact tracer with the given skipping structure and optional early exit once τ < ε.
    ///
    /// Early exit stops a ray as soon as its optical depth exceeds `−ln ε`, reporting the partial
    /// sums: the reported τ is then below ε, and the true τ lies in `[0, reported τ]`, so the
    /// absolute error of τ is less than ε (the optical depth is a lower bound; `occluded` is exact,
    /// since an exit needs medium first).
    pub fn with_options(
        grid: &'g VoxelGrid,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<Self, TraceError> {
        let stop_optical_depth = match early_exit_below {
            None => f64::INFINITY,
            Some(epsilon) if epsilon > 0.0 && epsilon < 1.0 => -epsilon.ln(),
            Some(epsilon) => return Err(TraceError::InvalidEpsilon { epsilon }),
        };
        let skip = match skipping {
            Skipping::None => SkipStructure::None,
            Skipping::Auto => {
                let fine = BrickOccupancy::new(grid, 8);
                let occupied = fine.occupied.iter().filter(|&&o| o).count();
                let fraction = occupied as f64 / fine.occupied.len() as f64;
                if fraction > 0.5 {
                    SkipStructure::None
                } else {
                    SkipStructure::Bvh(build_brick_bvh(grid, 8))
                }
            }
            Skipping::BrickDda { brick_size } | Skipping::BrickBvh { brick_size }
                if brick_size == 0 =>
            {
                return Err(TraceError::InvalidBrickSize { brick_size });
            }
            Skipping::BrickDda { brick_size } => SkipStructure::Dda(BrickLevels {
                fine: BrickOccupancy::new(grid, brick_size),
                coarse: BrickOccupancy::new(grid, brick_size.saturating_mul(4)),
            }),
            Skipping::BrickBvh { brick_size } => {
                SkipStructure::Bvh(build_brick_bvh(grid, brick_size))
            }
        };
        let (lo, hi) = grid_box(grid);
        let res = grid.resolution().map(|n| n as i64);
        let (tiled_sigma, tile_offset) = tile(grid);
        Ok(Self {
            grid,
            lo,
            hi,
            h: (hi - lo) / DVec3::new(res[0] as f64, res[1] as f64, res[2] as f64),
            res,
            tiled_sigma,
            tile_offset,
            skip,
            stop_optical_depth,
        })
    }

    /// The grid being traced.
    pub fn grid(&self) -> &VoxelGrid {
        self.grid
    }

    #[inline(always)]
    fn frame(&self, ray: &Ray) -> RayFrame {
        let o = ray.origin();
        let u = ray.direction();
        RayFrame {
            c0: std::array::from_fn(|a| (self.lo[a] - o[a]) / u[a]),
            c1: std::array::from_fn(|a| self.h[a] / u[a]),
            step: std::array::from_fn(|a| {
                if u[a] > 0.0 {
                    1
                } else if u[a] < 0.0 {
                    -1
                } else {
                    0
                }
            }),
            origin: o.to_array(),
            dir: u.to_array(),
        }
    }

    /// Traces one ray.
    pub fn trace_ray(&self, ray: &Ray) -> Throughput {
        let inv = ray.direction().recip();
        let Some((t0, t1)) = clip_with_reciprocal(ray, inv, self.lo, self.hi) else {
            return Throughput::CLEAR;
        };
        let f = self.frame(ray);
        let mut acc = Accumulator::default();
        let full = [
            (0, self.res[0] - 1),
            (0, self.res[1] - 1),
            (0, self.res[2] - 1),
        ];
        match &self.skip {
            SkipStructure::None | SkipStructure::Bvh(_) => {
                // The spans the lanes walk, in the same order.
                let mut spans = Spans::new();
                self.spans_within(ray, inv, t0, t1, &mut spans);
                // Past the early-exit depth no further span is started, even when the last
                // step of a span crossed it (as the lanes do).
                for &(s0, s1) in spans.as_slice() {
                    if !self.walk_voxels(&f, s0, s1, full, &mut acc)
                        || acc.optical_depth > self.stop_optical_depth
                    {
                        break;
                    }
                }
            }
            SkipStructure::Dda(levels) => {
                // Walk coarse cells, then the bricks of occupied coarse cells, and walk voxels
                // over each run of consecutive occupied bricks in one go (a dense grid is one run).
                let (fine, coarse) = (&levels.fine, &levels.coarse);
                let ratio = coarse.size / fine.size;
                let mut run: Option<f64> = None;
                let mut going = true;
                walk(
                    self,
                    &f,
                    coarse.size,
                    coarse.range(),
                    t0,
                    t1,
                    |cb, c_in, c_out| {
                        if !coarse.is_occupied(cb) {
                            if let Some(start) = run.take() {
                                going = self.walk_voxels(&f, start, c_in, full, &mut acc);
                            }
                            return going;
                        }
                        let range = std::array::from_fn(|a| {
                            (
                                cb[a] * ratio,
                                ((cb[a] + 1) * ratio).min(fine.per_axis[a]) - 1,
                            )
                        });
                        walk(self, &f, fine.size, range, c_in, c_out, |b, b_in, _| {
                            if fine.is_occupied(b) {
                                run.get_or_insert(b_in);
                            } else if let Some(start) = run.take() {
                                going = self.walk_voxels(&f, start, b_in, full, &mut acc);
                            }
                            going
                        })
                    },
                );
                if going && let Some(start) = run {
                    self.walk_voxels(&f, start, t1, full, &mut acc);
                }
            }
        }
        Throughput {
            tau: (-acc.optical_depth).exp(),
            optical_depth: acc.optical_depth,
            occluded: acc.occluded,
            voxels_visited: acc.visited,
        }
    }

    /// The parts of `[t0, t1]` where the ray crosses boxes of occupied bricks, as [`Spans`]
    /// (none when it meets none). The f32 BVH proposes boxes; each is confirmed and clipped with
    /// the exact f64 slab test.
    ///
    /// The BVH lives in box-local coordinates scaled to a unit diagonal, with the BVH ray starting
    /// at the entry point, so its f32 rounding (~6e-8) is relative to the grid — whatever its size
    /// or position — and far below the [`BVH_BOX_GROWTH`] its boxes are grown by: rounding can add
    /// candidates but never lose one. `inv` is the reciprocal of the ray's direction.
    #[inline(always)]
    fn bvh_spans(
        &self,
        ray: &Ray,
        inv: DVec3,
        t0: f64,
        t1: f64,
        bricks: &BrickBvh,
        spans: &mut Spans,
    ) {
        if bricks.boxes.is_empty() {
            return;
        }
        let entry = (ray.at(t0) - self.lo) * bricks.to_local;
        let bvh_ray = WideRay::new(
            entry.as_vec3().to_array(),
            inv.as_vec3().to_array(),
            ((t1 - t0) * bricks.to_local + 2.0 * BVH_BOX_GROWTH) as f32,
        );
        // The pieces, and their envelope for a ray that crosses more boxes than are kept. Left
        // uninitialised: most rays find none, and zeroing the array cost more than their query.
        let mut pieces = [const { MaybeUninit::<(f64, f64)>::uninit() }; 32];
        let mut count = 0;
        let (mut first, mut last) = (f64::INFINITY, f64::NEG_INFINITY);
        bricks.bvh.for_each_hit(&bvh_ray, |id| {
            let (blo, bhi) = bricks.boxes[id];
            if let Some((s0, s1)) = clip_with_reciprocal(ray, inv, blo, bhi) {
                let (s0, s1) = (s0.max(t0), s1.min(t1));
                if s0 <= s1 {
                    first = first.min(s0);
                    last = last.max(s1);
                    if count < pieces.len() {
                        pieces[count] = MaybeUninit::new((s0, s1));
                    }
                    count += 1;
                }
            }
        });
        if count > pieces.len() {
            spans.push(first, last, 0.0);
            return;
        }
        // SAFETY: the first `count` entries were written above.
        let pieces: &mut [(f64, f64)] = unsafe {
            &mut *(&mut pieces[..count] as *mut [MaybeUninit<(f64, f64)>] as *mut [(f64, f64)])
        };
        // Insertion sort by start: a handful of pieces, finite times.
        for i in 1..pieces.len() {
            let mut j = i;
            while j > 0 && pieces[j - 1].0 > pieces[j].0 {
                pieces.swap(j - 1, j);
                j -= 1;
            }
        }
        for &(s0, s1) in pieces.iter() {
            spans.push(s0, s1, bricks.merge_gap);
        }
    }

    /// The spans of `ray` to walk (see [`DdaTracer::spans_within`]); `false` when there is
    /// nothing to walk.
    #[inline(always)]
    fn spans(&self, ray: &Ray, spans: &mut Spans) -> bool {
        spans.len = 0;
        let inv = ray.direction().recip();
        let Some((t0, t1)) = clip_with_reciprocal(ray, inv, self.lo, self.hi) else {
            return false;
        };
        self.spans_within(ray, inv, t0, t1, spans);
        spans.len > 0
    }

    /// The spans to walk of the part `[t0, t1]` of `ray` inside the box: all of it, or (BVH)
    /// where it crosses occupied bricks. The brick walk finds its runs as it goes and has none.
    #[inline(always)]
    fn spans_within(&self, ray: &Ray, inv: DVec3, t0: f64, t1: f64, spans: &mut Spans) {
        match &self.skip {
            SkipStructure::Bvh(bricks) => self.bvh_spans(ray, inv, t0, t1, bricks, spans),
            _ => spans.push(t0, t1, 0.0),
        }
    }

    /// Walks the voxels of `range` between `t0` and `t1`, adding to `acc`. Returns false once the
    /// early-exit depth is reached.
    ///
    /// The hot loop of every trace, written out rather than through [`walk`]: the three axes' next
    /// plane times live in registers, the axis to step is chosen without branches, and the voxel's
    /// flat index is updated by one stride per step.
    fn walk_voxels(
        &self,
        f: &RayFrame,
        t0: f64,
        t1: f64,
        range: [(i64, i64); 3],
        acc: &mut Accumulator,
    ) -> bool {
        let stop = self.stop_optical_depth;
        let VoxelWalk {
            base,
            gap,
            voxel: idx,
            t_end,
        } = start_voxel_walk(self, f, t0, t1, range);
        let [bx, by, bz] = base;
        let [gx, gy, gz] = gap;
        let (mut nx, mut ny, mut nz) = (0.0f64, 0.0f64, 0.0f64);
        let [mut ix, mut iy, mut iz] = idx.map(|i| i as usize);
        let [sx, sy, sz] = f.step.map(|s| s as usize);
        let [ox, oy, oz] = [
            &self.tile_offset[0],
            &self.tile_offset[1],
            &self.tile_offset[2],
        ];
        let sigma = &self.tiled_sigma;
        let mut t = t0;
        let mut od = acc.optical_depth;
        let mut visited = acc.visited;
        let keep_going = loop {
            let tx = bx + nx * gx;
            let ty = by + ny * gy;
            let tz = bz + nz * gz;
            let (le_xy, le_xz, le_yz) = (tx <= ty, tx <= tz, ty <= tz);
            let mx = le_xy & le_xz;
            let my = !le_xy & le_yz;
            let mz = !(mx | my);
            // `a < b ? a : b` (one minsd each; no NaN reaches here) rather than a branchy select.
            let min = |a: f64, b: f64| if a < b { a } else { b };
            let tmin = min(min(tx, ty), tz);
            let end = min(tmin, t_end);
            let end = if end > t { end } else { t };
            let voxel = (ox[ix] + oy[iy] + oz[iz]) as usize;
            od += sigma[voxel] as f64 * (end - t);
            visited += 1;
            if tmin >= t_end {
                break true;
            }
            if od > stop {
                break false;
            }
            t = end;
            nx += (mx as u8) as f64;
            ny += (my as u8) as f64;
            nz += (mz as u8) as f64;
            ix = ix.wrapping_add(if mx { sx } else { 0 });
            iy = iy.wrapping_add(if my { sy } else { 0 });
            iz = iz.wrapping_add(if mz { sz } else { 0 });
        };
        // σ_t ≥ 0 and lengths ≥ 0, so the ray met medium over a positive length exactly when some
        // term was positive, i.e. when the optical depth is.
        let occluded = acc.occluded | (od > 0.0);
        acc.optical_depth = od;
        acc.occluded = occluded;
        acc.visited = visited;
        keep_going
    }
}

/// The cell holding coordinate `x` (in cells along one axis) for a ray moving with `step` along
/// it — `⌊x⌋`, or `⌈x⌉ − 1` moving backwards, so a point exactly on a plane belongs to the cell
/// the ray moves into — clamped to `lo..=hi` (NaN gives `lo`).
///
/// Rounded with a truncating cast rather than `floor`/`ceil`, which are library calls on baseline
/// x86-64 and showed up at ~10% of sparse traces; `x` is clamped to `[lo − 1, hi + 1]` first, so
/// the cast is exact and the result equals rounding then clamping.
#[inline(always)]
fn cell_index(x: f64, step: i64, lo: i64, hi: i64) -> i64 {
    let x = x.max(lo as f64 - 1.0).min(hi as f64 + 1.0);
    let truncated = x as i64;
    let i = if step < 0 {
        truncated + ((truncated as f64) < x) as i64 - 1
    } else {
        truncated - ((truncated as f64) > x) as i64
    };
    i.clamp(lo, hi)
}

/// Where a voxel walk starts: along axis `a` the ray meets its `n`-th plane (n = 0, 1, …) at
/// `base[a] + n·gap[a]` (first crossing, spacing > 0; +∞ and 0 for axes it does not cross),
/// it starts in voxel `voxel` and stops at `t_end`, the first plane leaving the range or `t1`.
#[derive(Debug, Clone, Copy)]
struct VoxelWalk {
    base: [f64; 3],
    gap: [f64; 3],
    voxel: [i64; 3],
    t_end: f64,
}

/// Sets up the walk over the voxels of `range` between `t0` and `t1`: the starting voxel and the
/// plane index of the next crossing on each axis.
///
/// Along each axis the ray meets planes k₀, k₀ ± 1, … at times b + n·g (n = 0, 1, …), with b the
/// first crossing and g > 0 the spacing: few live values, one add to step an axis. The walk ends
/// at the first plane that leaves `range` — evaluated by the same expression the walk uses — so
/// the voxel index can never step outside it, whatever the rounding.
#[inline(always)]
fn start_voxel_walk(
    tracer: &DdaTracer<'_>,
    f: &RayFrame,
    t0: f64,
    t1: f64,
    range: [(i64, i64); 3],
) -> VoxelWalk {
    let mut idx = [0i64; 3];
    let mut k = [0f64; 3];
    for a in 0..3 {
        let x = (f.origin[a] + f.dir[a] * t0 - tracer.lo[a]) / tracer.h[a];
        idx[a] = cell_index(x, f.step[a], range[a].0, range[a].1);
        if f.step[a] != 0 {
            k[a] = (idx[a] + (f.step[a] > 0) as i64) as f64;
        }
    }
    let base: [f64; 3] = std::array::from_fn(|a| {
        if f.step[a] == 0 {
            f64::INFINITY
        } else {
            f.c0[a] + k[a] * f.c1[a]
        }
    });
    let gap: [f64; 3] = std::array::from_fn(|a| {
        if f.step[a] == 0 {
            0.0
        } else {
            f.c1[a] * f.step[a] as f64
        }
    });
    let mut t_end = t1;
    for a in 0..3 {
        let exit_plane = match f.step[a] {
            1 => range[a].1 + 1,
            -1 => range[a].0,
            _ => continue,
        };
        let steps = (exit_plane as f64 - k[a]).abs();
        let t_exit = base[a] + steps * gap[a];
        t_end = if t_exit < t_end { t_exit } else { t_end };
    }
    VoxelWalk {
        base,
        gap,
        voxel: idx,
        t_end,
    }
}

/// Walks the cells of size `cell` voxels (bricks and coarse cells) that the ray crosses between `t0`
/// and `t1`, within the inclusive cell `range`, calling `visit(cell index, t_in, t_out)` in ray
/// order with `t0 ≤ t_in ≤ t_out ≤ t1`; the pieces tile `[t0, t1]`. Stops early when `visit`
/// returns false, and returns false then.
///
/// Plane `k` (in voxel units, capped at the grid's far face) of axis `a` is met at
/// `c0_a + k·c1_a`, computed afresh each time, so no error builds up.
#[inline(always)]
fn walk(
    tracer: &DdaTracer<'_>,
    f: &RayFrame,
    cell: i64,
    range: [(i64, i64); 3],
    t0: f64,
    t1: f64,
    mut visit: impl FnMut([i64; 3], f64, f64) -> bool,
) -> bool {
    let res = tracer.res;
    let h = tracer.h;
    let plane_t = |a: usize, k: i64| f.c0[a] + (k * cell).min(res[a]) as f64 * f.c1[a];
    // The starting cell: where the ray is at t0, rounded in the direction of travel so a point
    // exactly on a plane belongs to the cell the ray moves into.
    let mut idx = [0i64; 3];
    let mut t_next = [f64::INFINITY; 3];
    for a in 0..3 {
        let x = (f.origin[a] + f.dir[a] * t0 - tracer.lo[a]) / (h[a] * cell as f64);
        idx[a] = cell_index(x, f.step[a], range[a].0, range[a].1);
        t_next[a] = match f.step[a] {
            1 => plane_t(a, idx[a] + 1),
            -1 => plane_t(a, idx[a]),
            _ => f64::INFINITY,
        };
    }
    let mut t = t0;
    loop {
        let axis = if t_next[0] < t_next[1] {
            if t_next[0] < t_next[2] { 0 } else { 2 }
        } else if t_next[1] < t_next[2] {
            1
        } else {
            2
        };
        let tn = t_next[axis];
        let end = tn.min(t1).max(t);
        if !visit(idx, t, end) {
            return false;
        }
        if tn >= t1 {
            return true;
        }
        t = end;
        idx[axis] += f.step[axis];
        if idx[axis] < range[axis].0 || idx[axis] > range[axis].1 {
            return true;
        }
        t_next[axis] = if f.step[axis] > 0 {
            plane_t(axis, idx[axis] + 1)
        } else {
            plane_t(axis, idx[axis])
        };
    }
}

/// Edge of the cache tiles of [`DdaTracer`]'s σ_t copy, voxels.
const TILE: usize = 4;

/// σ_t rearranged in tiles of `TILE`³ voxels, and per-axis offset tables into it.
fn tile(grid: &VoxelGrid) -> (Vec<f32>, [Vec<u32>; 3]) {
    let res = grid.resolution();
    let tiles = res.map(|n| n.div_ceil(TILE));
    let tile_volume = TILE * TILE * TILE;
    // Offsets: tile part plus the position inside the tile, x fastest within a tile.
    let mut offsets: [Vec<u32>; 3] = Default::default();
    let tile_strides = [
        tile_volume,
        tile_volume * tiles[0],
        tile_volume * tiles[0] * tiles[1],
    ];
    let inner = [1, TILE, TILE * TILE];
    for a in 0..3 {
        offsets[a] = (0..res[a])
            .map(|i| ((i / TILE) * tile_strides[a] + (i % TILE) * inner[a]) as u32)
            .collect();
    }
    let total = tiles.iter().product::<usize>() * tile_volume;
    let mut tiled = vec![0.0f32; total];
    let sigma = grid.sigma_t();
    for z in 0..res[2] {
        for y in 0..res[1] {
            let row = &sigma[(z * res[1] + y) * res[0]..][..res[0]];
            let base = offsets[1][y] + offsets[2][z];
            for (x, &s) in row.iter().enumerate() {
                tiled[(offsets[0][x] + base) as usize] = s;
            }
        }
    }
    (tiled, offsets)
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

fn build_brick_bvh(grid: &VoxelGrid, size: usize) -> BrickBvh {
    let occ = BrickOccupancy::new(grid, size);
    let (lo, hi) = grid_box(grid);
    let h = (hi - lo) / grid.resolution_vec().as_dvec3();
    let to_local = 1.0 / (hi - lo).length();
    let res = grid.resolution().map(|n| n as i64);
    // Plane of brick boundary `k` on axis `a`, from the same formula as the walk's planes.
    let plane = |a: usize, k: i64| lo[a] + (k * occ.size).min(res[a]) as f64 * h[a];
    let boxes: Vec<(DVec3, DVec3)> = merge_bricks(&occ)
        .into_iter()
        .map(|(first, last)| {
            (
                DVec3::from_array(std::array::from_fn(|a| plane(a, first[a]))),
                DVec3::from_array(std::array::from_fn(|a| plane(a, last[a] + 1))),
            )
        })
        .collect();
    // Box-local and scaled, grown so f32 rounding never loses a box (see `bvh_span`); the exact
    // f64 clip decides what is walked.
    let bvh_boxes: Vec<obvhs::aabb::Aabb> = boxes
        .iter()
        .map(|&(bmin, bmax)| {
            obvhs::aabb::Aabb::new(
                Vec3A::from(((bmin - lo) * to_local - BVH_BOX_GROWTH).as_vec3()),
                Vec3A::from(((bmax - lo) * to_local + BVH_BOX_GROWTH).as_vec3()),
            )
        })
        .collect();
    let bvh = WideBvh::build(&bvh_boxes);
    BrickBvh {
        bvh,
        merge_gap: occ.size as f64 * h.max_element(),
        boxes,
        to_local,
    }
}

impl ThroughputEstimator for DdaTracer<'_> {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        Ok(self.trace_rays(rays))
    }
}

impl DdaTracer<'_> {
    /// Throughput of each ray, in parallel, in input order (infallible).
    pub fn trace_rays(&self, rays: &[Ray]) -> Vec<Throughput> {
        // The lanes walk each ray's spans (`DdaTracer::spans`) — exactly what `trace_ray` walks
        // for these two structures. The brick walk finds its runs as it goes and stays scalar.
        if let SkipStructure::Dda(_) = self.skip {
            return self.trace_each(rays);
        }
        #[cfg(target_arch = "x86_64")]
        if lanes::available() {
            let mut out = vec![Throughput::CLEAR; rays.len()];
            const CHUNK: usize = 2048;
            rays.par_chunks(CHUNK)
                .zip(out.par_chunks_mut(CHUNK))
                // SAFETY: `lanes::available` checked that the CPU has AVX2.
                .for_each(|(rays, out)| unsafe {
                    if self.stop_optical_depth.is_finite() {
                        lanes::trace_spans::<true>(self, rays, out)
                    } else {
                        lanes::trace_spans::<false>(self, rays, out)
                    }
                });
            return out;
        }
        self.trace_each(rays)
    }

    /// One scalar walk per ray, in parallel, in input order.
    fn trace_each(&self, rays: &[Ray]) -> Vec<Throughput> {
        rays.par_iter()
            .with_min_len(256)
            .map(|r| self.trace_ray(r))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxel_grid::{Bounds, Vec3};

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray::new(DVec3::from_array(o), DVec3::from_array(d)).unwrap()
    }

    fn all_modes(grid: &VoxelGrid) -> Vec<DdaTracer<'_>> {
        [
            Skipping::None,
            Skipping::BrickDda { brick_size: 2 },
            Skipping::BrickDda { brick_size: 3 },
            Skipping::BrickBvh { brick_size: 2 },
        ]
        .into_iter()
        .map(|s| DdaTracer::with_options(grid, s, None).unwrap())
        .collect()
    }

    #[test]
    fn homogeneous_cube_gives_beer_lambert() {
        let g = VoxelGrid::filled([4, 4, 4], Bounds::unit(), 2.0).unwrap();
        for t in all_modes(&g) {
            let r = t.trace_ray(&ray([-1.0, 0.3, 0.6], [1.0, 0.0, 0.0]));
            assert!((r.optical_depth - 2.0).abs() < 1e-12, "{r:?}");
            assert!((r.tau - (-2.0f64).exp()).abs() < 1e-12);
            assert!(r.occluded);
            // Diagonal through the cube: length √3.
            let r = t.trace_ray(&ray([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]));
            assert!((r.optical_depth - 2.0 * 3f64.sqrt()).abs() < 1e-12, "{r:?}");
        }
    }

    #[test]
    fn heterogeneous_column_sums_voxels_in_order() {
        let b = Bounds::new(Vec3::new(1.0, 2.0, 3.0), Vec3::new(5.0, 3.0, 4.0)).unwrap();
        let g = VoxelGrid::from_fn([4, 1, 1], b, |[x, _, _]| [1.0, 0.0, 3.0, 0.5][x]).unwrap();
        for t in all_modes(&g) {
            let r = t.trace_ray(&ray([0.0, 2.5, 3.5], [1.0, 0.0, 0.0]));
            assert!((r.optical_depth - 4.5).abs() < 1e-12, "{r:?}");
            let back = t.trace_ray(&ray([9.0, 2.5, 3.5], [-2.0, 0.0, 0.0]));
            assert!((back.optical_depth - 4.5).abs() < 1e-12);
            // Starting inside voxel 2 at x = 3.5, going +x: half of voxel 2 plus voxel 3.
            let r = t.trace_ray(&ray([3.5, 2.5, 3.5], [1.0, 0.0, 0.0]));
            assert!((r.optical_depth - 2.0).abs() < 1e-12, "{r:?}");
            // Only through the empty voxel: not occluded.
            let r = t.trace_ray(&ray([2.25, 2.5, -1.0], [0.0, 0.0, 1.0]));
            assert_eq!((r.optical_depth, r.occluded), (0.0, false));
            // t_max cuts the ray inside voxel 0.
            let r =
                t.trace_ray(&Ray::with_t_max(DVec3::new(0.0, 2.5, 3.5), DVec3::X, 1.5).unwrap());
            assert!((r.optical_depth - 0.5).abs() < 1e-12, "{r:?}");
        }
    }

    #[test]
    fn misses_grazes_and_faces() {
        let g = VoxelGrid::filled([2, 2, 2], Bounds::unit(), 1.0).unwrap();
        for t in all_modes(&g) {
            let miss = t.trace_ray(&ray([2.0, 2.0, 2.0], [1.0, 0.0, 0.0]));
            assert_eq!(miss, Throughput::CLEAR);
            // Grazing an edge of the box: zero length.
            let graze = t.trace_ray(&ray([-1.0, 1.0, 0.5], [1.0, -1.0, 0.0]));
            assert!(graze.optical_depth < 1e-12 && !graze.occluded, "{graze:?}");
            // Along a face, inside the closed box.
            let face = t.trace_ray(&ray([-1.0, 1.0, 0.5], [1.0, 0.0, 0.0]));
            assert!((face.optical_depth - 1.0).abs() < 1e-12, "{face:?}");
            // Along an interior plane between voxels.
            let mid = t.trace_ray(&ray([0.5, 0.5, -3.0], [0.0, 0.0, 1.0]));
            assert!((mid.optical_depth - 1.0).abs() < 1e-12, "{mid:?}");
        }
    }

    #[test]
    fn extreme_sigma_stays_finite() {
        for s in [1e-30f32, 1e30, f32::MAX] {
            let g = VoxelGrid::filled([3, 1, 2], Bounds::unit(), s).unwrap();
            for t in all_modes(&g) {
                let r = t.trace_ray(&ray([-1.0, 0.5, 0.5], [1.0, 1e-30, 0.0]));
                assert!(r.optical_depth.is_finite() && r.tau.is_finite(), "{r:?}");
                assert!((r.optical_depth / s as f64 - 1.0).abs() < 1e-9, "{r:?}");
                assert!((0.0..=1.0).contains(&r.tau));
            }
        }
    }

    #[test]
    fn early_exit_bounds_the_error_by_epsilon() {
        let g = VoxelGrid::filled([64, 1, 1], Bounds::unit(), 50.0).unwrap();
        let exact = DdaTracer::with_options(&g, Skipping::None, None).unwrap();
        let fast = DdaTracer::with_options(&g, Skipping::None, Some(1e-3)).unwrap();
        let r = ray([-1.0, 0.5, 0.5], [1.0, 0.0, 0.0]);
        let (e, f) = (exact.trace_ray(&r), fast.trace_ray(&r));
        assert!(f.voxels_visited < e.voxels_visited);
        assert!(f.tau >= e.tau && f.tau - e.tau < 1e-3 && f.tau < 1e-3);
        assert!(DdaTracer::with_options(&g, Skipping::None, Some(1.5)).is_err());
        assert!(DdaTracer::with_options(&g, Skipping::BrickDda { brick_size: 0 }, None).is_err());
    }

    /// The batch path (four lanes at a time where the CPU has AVX2) against the one-ray walk, bit
    /// for bit, with and without the BVH span, on rays that start inside, on faces and outside, stop early (t_max), miss, or run
    /// along axes, through a grid with empty and dense voxels.
    #[test]
    fn batch_lanes_equal_the_single_ray_walk() {
        let b = Bounds::new(Vec3::new(-1.0, 0.5, 2.0), Vec3::new(3.0, 1.5, 4.5)).unwrap();
        let mut rng = voxel_grid::generate::SplitMix64::new(7);
        let g = VoxelGrid::from_fn([13, 5, 9], b, |_| {
            if rng.next_f64() < 0.3 {
                0.0
            } else {
                rng.next_f64() as f32 * 4.0
            }
        })
        .unwrap();
        let mut rays = Vec::new();
        for i in 0..5000 {
            let p = |rng: &mut voxel_grid::generate::SplitMix64| {
                DVec3::new(
                    -2.0 + 6.0 * rng.next_f64(),
                    -0.5 + 3.0 * rng.next_f64(),
                    1.0 + 4.5 * rng.next_f64(),
                )
            };
            let (o, target) = (p(&mut rng), p(&mut rng));
            let mut d = target - o;
            if i % 7 == 0 {
                d = DVec3::ZERO;
                d[i % 3] = if i % 2 == 0 { 1.0 } else { -1.0 };
            }
            let r = if i % 5 == 0 {
                Ray::with_t_max(o, d, rng.next_f64() * 3.0)
            } else {
                Ray::new(o, d)
            };
            rays.push(r.unwrap());
        }
        let empty = VoxelGrid::filled([13, 5, 9], b, 0.0).unwrap();
        // Thin slabs across x, five voxels apart: with one-voxel bricks a ray along x crosses
        // more boxes than a ray keeps spans (60 voxels) or than the BVH query keeps pieces (200).
        let stripes = |nx: usize| {
            VoxelGrid::from_fn(
                [nx, 5, 9],
                b,
                |[x, y, _]| {
                    if x % 6 == 0 { 1.0 + y as f32 } else { 0.0 }
                },
            )
            .unwrap()
        };
        let (stripes_60, stripes_200) = (stripes(60), stripes(200));
        for grid in [&g, &empty, &stripes_60, &stripes_200] {
            let plain = DdaTracer::with_options(grid, Skipping::None, None).unwrap();
            let reference = plain.trace_rays(&rays);
            for skipping in [
                Skipping::None,
                Skipping::BrickBvh { brick_size: 2 },
                Skipping::BrickBvh { brick_size: 1 },
            ] {
                for early_exit in [None, Some(0.05)] {
                    let t = DdaTracer::with_options(grid, skipping, early_exit).unwrap();
                    let batch = t.trace_rays(&rays);
                    // The four-lane kernel too, where the CPU would pick eight.
                    #[cfg(target_arch = "x86_64")]
                    if lanes::available() {
                        let mut four = vec![Throughput::CLEAR; rays.len()];
                        // SAFETY: AVX2 checked.
                        unsafe {
                            if early_exit.is_some() {
                                lanes::trace_spans_4::<true>(&t, &rays, &mut four)
                            } else {
                                lanes::trace_spans_4::<false>(&t, &rays, &mut four)
                            }
                        }
                        assert_eq!(four, batch, "{skipping:?}: four lanes");
                    }
                    for ((r, got), want) in rays.iter().zip(&batch).zip(&reference) {
                        assert_eq!(*got, t.trace_ray(r), "{skipping:?} {r:?}");
                        // Skipping empty space changes nothing but rounding.
                        if early_exit.is_none() {
                            let tolerance = 1e-12 * want.optical_depth.max(1.0);
                            assert!(
                                (got.optical_depth - want.optical_depth).abs() <= tolerance,
                                "{skipping:?} {r:?}: {} vs {}",
                                got.optical_depth,
                                want.optical_depth
                            );
                            assert_eq!(got.occluded, want.occluded);
                        }
                    }
                }
            }
        }
        // The BVH span through an empty grid is nothing at all.
        let t =
            DdaTracer::with_options(&empty, Skipping::BrickBvh { brick_size: 4 }, None).unwrap();
        assert!(t.trace_rays(&rays).iter().all(|r| *r == Throughput::CLEAR));
    }

    #[test]
    fn skipping_keeps_short_crossings_and_tiny_boxes() {
        // obvhs ignores hits closer than 1e-4 (its units) along a BVH ray: a ray that cuts the
        // corner of an occupied brick just after entering, or a whole box smaller than that, must
        // still see its medium. Each case has the exact answer σ·length from the geometry.
        for (lo, edge) in [(0.0f32, 1.0f32), (5.0, 1e-3), (-2.0, 1e-6), (1e3, 4e3)] {
            let b = Bounds::new(Vec3::splat(lo), Vec3::splat(lo + edge)).unwrap();
            let g = VoxelGrid::from_fn([4, 4, 4], b, |v| if v == [0, 0, 0] { 7.0 } else { 0.0 })
                .unwrap();
            let (glo, ghi) = grid_box(&g);
            let h = (ghi.x - glo.x) / 4.0;
            // Along +x at height and depth inside voxel (0, 0, 0): crosses it over length h.
            let along = ray(
                [glo.x - 1.0, glo.y + 0.5 * h, glo.z + 0.5 * h],
                [1.0, 0.0, 0.0],
            );
            // Cuts the grid's corner edge through voxel (0, 0, 0) diagonally in x–y: in at
            // (x₀, y₀ + d), out at (x₀ + d, y₀), a length of d·√2.
            let d = 1e-5 * h;
            let corner = ray(
                [glo.x - 1.0, glo.y + d + 1.0, glo.z + 0.5 * h],
                [1.0, -1.0, 0.0],
            );
            for skipping in [
                Skipping::BrickBvh { brick_size: 1 },
                Skipping::BrickBvh { brick_size: 2 },
                Skipping::BrickDda { brick_size: 1 },
            ] {
                let t = DdaTracer::with_options(&g, skipping, None).unwrap();
                for (r, length) in [(&along, h), (&corner, d * 2f64.sqrt())] {
                    // f64 rounding of the crossing times, relative to the coordinates' size.
                    let want = 7.0 * length;
                    let tolerance = 7.0 * 1e-14 * (lo.abs() + edge + 1.0) as f64;
                    for got in [t.trace_ray(r), t.trace_rays(std::slice::from_ref(r))[0]] {
                        assert!(
                            (got.optical_depth - want).abs() <= tolerance,
                            "{skipping:?} box {lo}+{edge}: {} vs {want}",
                            got.optical_depth
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn skipping_visits_fewer_voxels_in_sparse_grids() {
        let g = VoxelGrid::from_fn([32, 32, 32], Bounds::unit(), |v| {
            if v == [30, 16, 16] { 1.0 } else { 0.0 }
        })
        .unwrap();
        let plain = DdaTracer::with_options(&g, Skipping::None, None).unwrap();
        let r = ray([-1.0, 16.5 / 32.0, 16.5 / 32.0], [1.0, 0.0, 0.0]);
        let a = plain.trace_ray(&r);
        for t in all_modes(&g).into_iter().skip(1) {
            let b = t.trace_ray(&r);
            assert!((a.optical_depth - b.optical_depth).abs() < 1e-15);
            assert!(
                b.voxels_visited < a.voxels_visited,
                "{} vs {}",
                b.voxels_visited,
                a.voxels_visited
            );
        }
    }
}
