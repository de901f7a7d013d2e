//! The exact tracer: a ray's entry into the grid, the choice of empty-space skipping, and the
//! dispatch between the one-ray walk and the SIMD lanes.
//!
//! The pieces live in submodules, one job each: [`walk`] (the voxel and brick walks and their
//! numerics), [`exact`] (error-free arithmetic for cells and far entries), [`store`] (where σ_t
//! is read: one trait over dense, sparse and cached voxels), [`skip`] (brick occupancy, the BVH's
//! spans), [`wide_bvh`] (the BVH itself) and `lanes` (the same voxel walk, several rays per
//! vector).
//!
//! **Every ray is walked from its entry point.** Where a ray enters the box is found in
//! double-double arithmetic from its origin and its direction as given, when the origin is more
//! than a few box diagonals away (in plain f64 otherwise, where that is already as exact); the
//! walk then runs in the grid's own coordinates from there. So the answer of a ray does not
//! depend on how far away it starts: a ray from 10¹⁵ box diagonals away gives the optical depth
//! of the same line started at the box, to a few units in the last place.
//!
//! **The voxel a point lies in is decided exactly**, against the planes
//! `lo + k·(hi − lo)/n` in exact arithmetic (`exact::exact_cell`), so a ray running along an
//! axis within half an ulp of a voxel plane reads the voxel it is really in.

use crate::{Ray, Throughput, ThroughputEstimator, TraceError};
use exact::{Dd, exact_cell};
use glam::DVec3;
use rayon::prelude::*;
use skip::{BrickBvh, BrickLevels, BrickOccupancy, Spans};
use std::borrow::Cow;
use voxel_grid::VoxelGrid;
use walk::{Accumulator, RayFrame, SLIVER, walk_cells, walk_voxels};

mod exact;
#[cfg(target_arch = "x86_64")]
mod lanes;
mod skip;
mod store;
mod walk;
mod wide_bvh;

pub use store::{BrickCursor, BrickTable, Dense, DenseCursor, VoxelStore};

/// How a tracer skips empty space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Skipping {
    /// Chosen from the fraction of 8³ bricks that hold medium, as the benchmarks found best
    /// (see `BENCHMARKS.md`): over a half, [`Skipping::None`] (nothing to skip; finding the span
    /// only costs); otherwise [`Skipping::BrickBvh`], which beat the brick walk on every scene.
    Auto,
    /// Walk every voxel between entry and exit.
    None,
    /// Walk coarse cells of (4·`brick_size`)³ voxels, then bricks of `brick_size`³, and descend
    /// only where some σ_t > 0, walking each run of consecutive occupied bricks in one voxel walk.
    BrickDda {
        /// Brick edge, voxels (at least 1).
        brick_size: usize,
    },
    /// Find where a ray crosses boxes of non-empty bricks (`brick_size`³ voxels) with an
    /// eight-wide BVH (built by obvhs), and walk the voxels of those stretches (up to eight per
    /// ray, gaps shorter than a brick walked through; in SIMD lanes for batches).
    BrickBvh {
        /// Brick edge, voxels (at least 1).
        brick_size: usize,
    },
}

/// The default: [`Skipping::Auto`].
impl Default for Skipping {
    fn default() -> Self {
        Skipping::Auto
    }
}

enum SkipStructure {
    None,
    Dda(BrickLevels),
    Bvh(BrickBvh),
}

/// A ray whose origin is further than this many grid diagonals from where it enters the grid
/// has its entry computed in double-double arithmetic (see the module docs).
const FAR_DIAGONALS: f64 = 4.0;

/// The exact tracer over the voxels of a [`VoxelStore`]. Cheap to build (one pass over the
/// occupancy for the skipping structure).
///
/// **Accuracy.** For a ray whose origin lies within four box diagonals of where it enters, the
/// optical depth is the exact integral along the ray to a few units in the last place (the
/// entry point and each crossing rounded once, in grid coordinates). A ray from further away,
/// at distance `D` from its entry, has its entry computed in double-double, which holds it to
/// about `2⁻¹⁰⁴·D`: the optical depth's relative error is then at most a few units in the last
/// place plus `2⁻⁹⁶·D / h`, with `h` the smallest voxel edge — f64-exact up to `D ≈ 10¹⁶` voxels,
/// 10⁻⁹ relative at `D ≈ 10²³` voxels (`tests/tests/tracer_exactness.rs` checks this bound
/// against exact rational arithmetic from 2 to 10²² box diagonals). Whether a ray passing within
/// `2⁻⁵⁰·D` of the box's edge hits it at all is decided in f64. The distance from the entry to the
/// first plane of each axis is taken from the entry in double-double wherever rounding the entry
/// would be magnified (a far ray, or a direction component below 10⁻⁴), so a ray nearly parallel
/// to the voxel planes keeps its crossings (the fuzz target `far origins` checks 10⁻⁹ within 10⁶
/// diagonals against exact rational arithmetic).
pub struct Tracer<S> {
    store: S,
    /// The world box.
    lo: DVec3,
    hi: DVec3,
    /// `hi − lo`, world units.
    extent: DVec3,
    /// Voxel size, world units, and its reciprocal.
    h: DVec3,
    inv_h: DVec3,
    res: [i64; 3],
    skip: SkipStructure,
    /// Stop once the optical depth exceeds this (infinite: never).
    stop_optical_depth: f64,
    /// Pieces of a walk at most this long count nothing ([`SLIVER`] of the diagonal).
    sliver: f64,
    /// The box's diagonal, world units.
    diagonal: f64,
}

/// The exact tracer over a dense grid, borrowed or owned.
pub type DdaTracer<'g> = Tracer<Dense<'g>>;

impl<'g> Tracer<Dense<'g>> {
    /// An exact tracer with the default skipping ([`Skipping::default`]) and no early exit.
    ///
    /// # Panics
    /// Only if the automatic brick BVH would not fit the memory budget, which 8³ bricks of a grid
    /// within [`voxel_grid::MAX_VOXELS`] never exceed at the default budget; use
    /// [`DdaTracer::with_options`] to get the error instead.
    pub fn new(grid: &'g VoxelGrid) -> Self {
        Self::with_options(grid, Skipping::default(), None)
            .expect("default options are valid and 8³ bricks fit the budget")
    }

    /// An exact tracer with the given skipping structure and optional early exit once τ < ε.
    ///
    /// Early exit stops a ray as soon as its optical depth exceeds `−ln ε`, reporting the partial
    /// sums: the reported τ is then below ε, and the true τ lies in `[0, reported τ]`, so the
    /// absolute error of τ is less than ε (the optical depth is a lower bound; `occluded` is exact,
    /// since an exit needs medium first).
    ///
    /// Errors: a brick size of 0, an ε outside (0, 1), or a brick BVH that could need more memory
    /// than [`voxel_grid::budget`] allows (one-voxel bricks of a huge, fragmented grid). Brick
    /// sizes beyond the grid's largest resolution are that resolution (one brick holds it all).
    pub fn with_options(
        grid: &'g VoxelGrid,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<Self, TraceError> {
        Tracer::build(Dense(Cow::Borrowed(grid)), skipping, early_exit_below)
    }

    /// [`DdaTracer::with_options`] on a grid it owns: for representations that decode into a
    /// grid and trace it (the learned brick compositor).
    pub fn owning(
        grid: VoxelGrid,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<DdaTracer<'static>, TraceError> {
        Tracer::build(Dense(Cow::Owned(grid)), skipping, early_exit_below)
    }

    /// The grid being traced.
    pub fn grid(&self) -> &VoxelGrid {
        &self.store.0
    }
}

impl<S: VoxelStore> Tracer<S> {
    /// The exact tracer over `store` (see [`DdaTracer::with_options`] for the options and errors).
    pub fn build(
        store: S,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<Self, TraceError> {
        let stop_optical_depth = stop_depth(early_exit_below)?;
        let resolution = store.resolution();
        let bounds = store.bounds();
        let (lo, hi) = (bounds.min(), bounds.max());
        let res = resolution.map(|n| n as i64);
        let extent = hi - lo;
        let h = extent / DVec3::new(res[0] as f64, res[1] as f64, res[2] as f64);
        let diagonal = extent.length();
        let skip = skip_structure(&store, skipping, h)?;
        Ok(Self {
            store,
            lo,
            hi,
            extent,
            h,
            inv_h: h.recip(),
            res,
            skip,
            stop_optical_depth,
            sliver: SLIVER * diagonal,
            diagonal,
        })
    }

    /// Traces with `skipping` and early exit below τ `early_exit_below` from now on; on an
    /// error (see [`DdaTracer::with_options`]) nothing changes.
    pub fn set_options(
        &mut self,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<(), TraceError> {
        let stop = stop_depth(early_exit_below)?;
        self.skip = skip_structure(&self.store, skipping, self.h)?;
        self.stop_optical_depth = stop;
        Ok(())
    }

    /// The voxels being traced.
    pub fn store(&self) -> &S {
        &self.store
    }

    /// The voxels being traced, to change between traces (a cache loading bricks). The skipping
    /// structure was built from [`VoxelStore::occupied_bricks`] and is kept: a change must not
    /// put medium in a brick that said it had none.
    pub fn store_mut(&mut self) -> &mut S {
        &mut self.store
    }

    /// Where `ray` enters the grid, or `None` when it misses.
    ///
    /// The plain f64 slab test finds whether and where; an origin within [`FAR_DIAGONALS`] of
    /// its entry point takes the entry from it (`(o − lo) + u·t₀`, the entry face's coordinate
    /// set exactly), a further one recomputes it in double-double from the direction as given
    /// (see the module docs). Either way the walk starts at the entry point, `t = 0`, in grid
    /// coordinates.
    #[inline(always)]
    fn enter(&self, ray: &Ray) -> Option<Entry> {
        let u = ray.direction();
        let inv = u.recip();
        // The slab test (as `crate::clip_with_reciprocal`), noting the axis of the entry face.
        let (mut t0, mut t1) = (0.0f64, ray.t_max());
        let mut entry_axis = None;
        for a in 0..3 {
            let (near, far) = crate::slab_times(ray, inv, self.lo, self.hi, a);
            if near > t0 {
                (t0, entry_axis) = (near, Some(a));
            }
            t1 = t1.min(far);
        }
        if t0 > t1 {
            return None;
        }
        let o = ray.origin();
        let (origin, far, t_exit) = if t0 <= FAR_DIAGONALS * self.diagonal {
            // (o − lo) + u·t₀: the difference is exact for a box near the origin's coordinates,
            // so the position keeps the precision of the box, not of its place in the world.
            let origin: [f64; 3] = std::array::from_fn(|a| match entry_axis {
                Some(e) if e == a && u[a] > 0.0 => 0.0,
                Some(e) if e == a => self.extent[a],
                _ => ((o[a] - self.lo[a]) + u[a] * t0).clamp(0.0, self.extent[a]),
            });
            (origin, None, t1 - t0)
        } else {
            let (local, t_exit, axis) = self.far_entry(ray)?;
            entry_axis = Some(axis);
            let origin = std::array::from_fn(|a| local[a].value().clamp(0.0, self.extent[a]));
            (origin, Some(local), t_exit)
        };
        Some(Entry {
            origin,
            dir: u.to_array(),
            inv: inv.to_array(),
            t_exit,
            entry_axis,
            ray_origin: o,
            t0,
            far,
        })
    }

    /// The frame of the walks of a ray entering at `e`: the voxel it enters, decided exactly,
    /// and its plane times.
    #[inline(always)]
    fn frame(&self, e: &Entry) -> RayFrame {
        let mut cell = [0i64; 3];
        let mut ahead = [None; 3];
        for a in 0..3 {
            let n = self.res[a];
            cell[a] = match e.entry_axis {
                Some(axis) if axis == a => {
                    if e.dir[a] > 0.0 {
                        0
                    } else {
                        n - 1
                    }
                }
                _ => {
                    // The entry's grid coordinate in double-double, and the exact distance from
                    // it to the plane ahead of cell `k`.
                    let exact_x = || match e.far {
                        Some(local) => local[a],
                        None => Dd::diff(e.ray_origin[a], self.lo[a]).add(Dd::prod(e.dir[a], e.t0)),
                    };
                    let plane_ahead = |k: i64, x: Dd| {
                        let next = if e.dir[a] > 0.0 { k + 1 } else { k };
                        let plane = Dd::diff(self.hi[a], self.lo[a])
                            .mul(next as f64)
                            .div(n as f64);
                        plane.sub(x).value().abs()
                    };
                    match self.cell_of(a, e.origin[a]) {
                        // Rounding the entry point moves the crossings of axis `a` by its error
                        // over |d_a|: where that could matter (a far entry, a direction nearly
                        // along the planes) the plane ahead's distance is taken from the entry
                        // in double-double.
                        Some(k)
                            if e.dir[a] != 0.0 && (e.far.is_some() || e.dir[a].abs() < 1e-4) =>
                        {
                            ahead[a] = Some(plane_ahead(k, exact_x()));
                            k
                        }
                        Some(k) => k,
                        // The exact cell, where the rounded coordinate is too near a plane; the
                        // plane ahead is as near as rounding: its distance, exactly.
                        None => {
                            let x = exact_x();
                            let k = exact_cell(x, self.lo[a], self.hi[a], n, e.dir[a] < 0.0);
                            if e.dir[a] != 0.0 {
                                ahead[a] = Some(plane_ahead(k, x));
                            }
                            k
                        }
                    }
                }
            };
        }
        RayFrame::new(self, e.origin, cell, e.dir, e.inv, ahead)
    }

    /// The entry face of axis `a` for a ray moving along `u` on it, in grid coordinates: 0 or the
    /// extent `hi − lo` (exactly, as a double-double).
    #[inline(always)]
    fn face(&self, a: usize, u: f64) -> Dd {
        if u > 0.0 {
            Dd::ZERO
        } else {
            Dd::diff(self.hi[a], self.lo[a])
        }
    }

    /// The cell along axis `a` of the grid coordinate `local` (relative to the box's lower
    /// corner, rounded) where it is far enough from every plane for rounding not to matter;
    /// `None` where it is not, and the cell must be decided exactly.
    #[inline(always)]
    fn cell_of(&self, a: usize, local: f64) -> Option<i64> {
        let n = self.res[a];
        let cells = local * self.inv_h[a];
        // `cells` is in [0, n] (`local` is clamped to the box): the cast truncates, which is
        // the floor, without a library call.
        let k = cells as i64;
        let fraction = cells - k as f64;
        // Rounding error of `cells`, in cells: of x, of the extent behind `h` and of the
        // product, with room to spare.
        let error = 8.0 * f64::EPSILON * (cells + 1.0);
        (fraction > error && fraction < 1.0 - error && k < n).then_some(k)
    }

    /// The entry point (grid coordinates), the length inside the grid and the axis of the entry
    /// face of a ray from far away, in double-double from its origin and its direction as given
    /// (see the module docs); `None` when, computed so, it misses.
    #[cold]
    fn far_entry(&self, ray: &Ray) -> Option<([Dd; 3], f64, usize)> {
        let (given, _) = ray.given_direction();
        let o = ray.origin();
        // Scaled by a power of two (exact) so the largest component is about 1: parameters are
        // then distances, far from overflow.
        let largest = given.abs().max_element();
        // In two factors, each a finite power of two, for directions down to the subnormals
        // (2¹⁰⁷⁴ alone overflows).
        let exponent = -(largest.log2().floor() as i32);
        let d = given * 2f64.powi(exponent / 2) * 2f64.powi(exponent - exponent / 2);
        let length = d.length();
        let mut near = Dd::ZERO;
        let mut entry_axis = None;
        let mut far = if ray.t_max().is_finite() {
            Dd::from(ray.t_max()).div(length)
        } else {
            Dd::from(f64::INFINITY)
        };
        for a in 0..3 {
            if d[a] == 0.0 {
                continue;
            }
            let (first, second) = if d[a] > 0.0 {
                (self.lo[a], self.hi[a])
            } else {
                (self.hi[a], self.lo[a])
            };
            let s_near = Dd::diff(first, o[a]).div(d[a]);
            let s_far = Dd::diff(second, o[a]).div(d[a]);
            if near.lt(s_near) {
                (near, entry_axis) = (s_near, Some(a));
            }
            if s_far.lt(far) {
                far = s_far;
            }
        }
        let entry_axis = entry_axis?;
        if far.lt(near) || !near.hi.is_finite() {
            return None;
        }
        let point = std::array::from_fn(|a| {
            if a == entry_axis {
                return self.face(a, d[a]);
            }
            Dd::diff(o[a], self.lo[a]).add(near.mul(d[a]))
        });
        let t_exit = far.sub(near).value() * length;
        Some((point, t_exit.clamp(0.0, self.diagonal), entry_axis))
    }

    /// Traces one ray.
    pub fn trace_ray(&self, ray: &Ray) -> Throughput {
        let Some(entry) = self.enter(ray) else {
            return Throughput::CLEAR;
        };
        let mut acc = Accumulator::default();
        let t1 = entry.t_exit;
        match &self.skip {
            SkipStructure::None | SkipStructure::Bvh(_) => {
                // The spans the lanes walk, in the same order.
                let mut spans = Spans::new();
                self.spans_within(&entry, &mut spans);
                let f = self.frame(&entry);
                for &(s0, s1) in spans.as_slice() {
                    if !walk_voxels(self, &f, s0, s1, &mut acc) {
                        break;
                    }
                }
            }
            SkipStructure::Dda(levels) => {
                self.walk_brick_runs(levels, &self.frame(&entry), t1, &mut acc)
            }
        }
        Throughput {
            tau: (-acc.optical_depth).exp(),
            optical_depth: acc.optical_depth,
            // σ_t ≥ 0 and lengths ≥ 0, so the ray met medium over a positive length exactly
            // when some term was positive, i.e. when the optical depth is.
            occluded: acc.optical_depth > 0.0,
            voxels_visited: acc.visited,
        }
    }

    /// The brick walk: coarse cells, then the bricks of occupied coarse cells, and one voxel
    /// walk over each run of occupied bricks. A run's walk starts and ends inside the empty
    /// cells around it (halfway through, where they are longer than a sliver), so its pieces in
    /// occupied voxels are the ones every other walk of the ray computes.
    fn walk_brick_runs(&self, levels: &BrickLevels, f: &RayFrame, t1: f64, acc: &mut Accumulator) {
        let (fine, coarse) = (&levels.fine, &levels.coarse);
        let ratio = coarse.size / fine.size;
        let mut runs = Runs {
            run: None,
            empty_at: 0.0,
            going: true,
        };
        walk_cells(
            self,
            f,
            coarse.size,
            coarse.range(),
            0.0,
            t1,
            |cb, c_in, c_out| {
                if !coarse.is_occupied(cb) {
                    return runs.empty(self, f, c_in, c_out, acc);
                }
                let range = std::array::from_fn(|a| {
                    (
                        cb[a] * ratio,
                        ((cb[a] + 1) * ratio).min(fine.per_axis[a]) - 1,
                    )
                });
                walk_cells(self, f, fine.size, range, c_in, c_out, |b, b_in, b_out| {
                    if fine.is_occupied(b) {
                        runs.occupied(b_out - b_in > self.sliver);
                        true
                    } else {
                        runs.empty(self, f, b_in, b_out, acc)
                    }
                })
            },
        );
        if runs.going
            && let Some(start) = runs.run
        {
            walk_voxels(self, f, start, t1, acc);
        }
    }

    /// The spans to walk of the ray inside the box: all of it, or (BVH) where it crosses
    /// occupied bricks. The brick walk finds its runs as it goes and has none.
    #[inline(always)]
    fn spans_within(&self, e: &Entry, spans: &mut Spans) {
        spans.len = 0;
        match &self.skip {
            SkipStructure::Bvh(bricks) => bricks.spans(e.origin, e.dir, e.t_exit, spans),
            _ => spans.push(0.0, e.t_exit, 0.0),
        }
    }

    /// The ray's frame and spans (see [`Tracer::spans_within`]); `None` when there is nothing to
    /// walk.
    #[inline(always)]
    fn spans(&self, ray: &Ray, spans: &mut Spans) -> Option<RayFrame> {
        spans.len = 0;
        let entry = self.enter(ray)?;
        self.spans_within(&entry, spans);
        (spans.len > 0).then(|| self.frame(&entry))
    }

    /// Calls `visit` with every cell of `cell`³ voxels (aligned at voxel 0) that `ray` crosses
    /// inside the grid, in ray order, from the same plane times the voxel walk uses (so no cell
    /// whose voxels the walk reads over a positive length is left out): what a cache of bricks
    /// loads before a ray is traced.
    pub fn cells_crossed(&self, ray: &Ray, cell: usize, mut visit: impl FnMut([usize; 3])) {
        let Some(entry) = self.enter(ray) else {
            return;
        };
        let f = self.frame(&entry);
        let cell = cell.max(1) as i64;
        let range = self.res.map(|n| (0, (n - 1) / cell));
        walk_cells(self, &f, cell, range, 0.0, entry.t_exit, |c, _, _| {
            visit(c.map(|v| v as usize));
            true
        });
    }

    /// Whether batches walk in SIMD lanes: not with the brick walk, which finds its runs as it
    /// goes and stays scalar.
    fn uses_lanes(&self) -> bool {
        !matches!(self.skip, SkipStructure::Dda(_))
    }

    /// Throughput of each ray, in parallel, in input order (infallible).
    pub fn trace_rays(&self, rays: &[Ray]) -> Vec<Throughput> {
        if self.uses_lanes() {
            let mut out = vec![Throughput::CLEAR; rays.len()];
            const CHUNK: usize = 2048;
            let all_lanes = rays
                .par_chunks(CHUNK)
                .zip(out.par_chunks_mut(CHUNK))
                .all(|(rays, out)| S::trace_lanes(self, rays, out));
            if all_lanes {
                return out;
            }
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

/// The optical depth past which a ray stops, for early exit below τ `epsilon` (∞: never).
fn stop_depth(epsilon: Option<f64>) -> Result<f64, TraceError> {
    match epsilon {
        None => Ok(f64::INFINITY),
        Some(e) if e > 0.0 && e < 1.0 => Ok(-e.ln()),
        Some(epsilon) => Err(TraceError::InvalidEpsilon { epsilon }),
    }
}

/// The skipping structure `skipping` asks for over `store` (voxels of size `h`).
fn skip_structure<S: VoxelStore>(
    store: &S,
    skipping: Skipping,
    h: DVec3,
) -> Result<SkipStructure, TraceError> {
    let resolution = store.resolution();
    let largest = resolution.into_iter().max().unwrap_or(1);
    let occupancy = |size: usize| BrickOccupancy::new(store, size);
    Ok(match skipping {
        Skipping::None => SkipStructure::None,
        Skipping::Auto => {
            let occ = occupancy(8.min(largest));
            if occ.occupied_fraction() > 0.5 {
                SkipStructure::None
            } else {
                SkipStructure::Bvh(BrickBvh::build(occ, resolution, h)?)
            }
        }
        Skipping::BrickDda { brick_size } | Skipping::BrickBvh { brick_size }
            if brick_size == 0 =>
        {
            return Err(TraceError::InvalidBrickSize { brick_size });
        }
        Skipping::BrickDda { brick_size } => {
            let size = brick_size.min(largest);
            SkipStructure::Dda(BrickLevels {
                fine: occupancy(size),
                // Four bricks per coarse cell, fewer where the grid is smaller than that.
                coarse: occupancy(size * 4.min(largest.div_ceil(size))),
            })
        }
        Skipping::BrickBvh { brick_size } => SkipStructure::Bvh(BrickBvh::build(
            occupancy(brick_size.min(largest)),
            resolution,
            h,
        )?),
    })
}

/// Where a ray enters the grid ([`Tracer::enter`]): the entry point in grid coordinates, the
/// unit direction and its reciprocal, the length inside the grid, the axis of the entry face
/// (none for an origin inside), and what the exact entry point is computed from.
struct Entry {
    origin: [f64; 3],
    dir: [f64; 3],
    inv: [f64; 3],
    t_exit: f64,
    entry_axis: Option<usize>,
    /// The ray's origin and its distance to the entry point (near entries), or the entry point
    /// in double-double (far ones).
    ray_origin: DVec3,
    t0: f64,
    far: Option<[Dd; 3]>,
}

/// The brick walk's runs of occupied bricks: where the current run's voxel walk starts, and the
/// middle of the last empty cell longer than a sliver (where the next run's walk would start).
struct Runs {
    run: Option<f64>,
    empty_at: f64,
    going: bool,
}

impl Runs {
    /// An empty cell crossed over `[t_in, t_out]`: a run in progress is walked to its middle.
    /// Returns whether to go on (false once early exit stopped the ray).
    fn empty<S: VoxelStore>(
        &mut self,
        tracer: &Tracer<S>,
        f: &RayFrame,
        t_in: f64,
        t_out: f64,
        acc: &mut Accumulator,
    ) -> bool {
        if t_out - t_in <= tracer.sliver {
            return true;
        }
        let middle = 0.5 * (t_in + t_out);
        self.empty_at = middle;
        if let Some(start) = self.run.take() {
            self.going = walk_voxels(tracer, f, start, middle, acc);
        }
        self.going
    }

    /// An occupied brick: starts a run unless one is in progress, or the ray only touches the
    /// brick (crossing it over a sliver, which counts nothing).
    fn occupied(&mut self, crossed: bool) {
        if crossed && self.run.is_none() {
            self.run = Some(self.empty_at);
        }
    }
}

impl<S: VoxelStore> ThroughputEstimator for Tracer<S> {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        Ok(self.trace_rays(rays))
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use voxel_grid::{Bounds, Vec3};

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray::new(DVec3::from_array(o), DVec3::from_array(d)).unwrap()
    }

    /// What a ray's answer is, without the count of steps it took.
    fn answer(t: &Throughput) -> (u64, u64, bool) {
        (t.tau.to_bits(), t.optical_depth.to_bits(), t.occluded)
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

    /// Two 8³ bricks side by side along x: the first of σ_t 1.5 per unit, the second *poison*
    /// (every voxel NaN), as a cache of decoded bricks holds one it has not loaded.
    struct Poisoned {
        table: Vec<u32>,
        pool: Vec<f32>,
    }

    impl BrickTable for Poisoned {
        fn resolution(&self) -> [usize; 3] {
            [16, 8, 8]
        }
        fn bounds(&self) -> Bounds {
            Bounds::new([0.0; 3], [2.0, 1.0, 1.0]).unwrap()
        }
        fn phase(&self) -> [usize; 3] {
            [0; 3]
        }
        fn bricks_per_axis(&self) -> [usize; 3] {
            [2, 1, 1]
        }
        fn table(&self) -> &[u32] {
            &self.table
        }
        fn pool(&self) -> &[f32] {
            &self.pool
        }
        // As a cache says of a brick it has not loaded: it may hold medium.
        fn occupied_bricks(&self, size: usize) -> Vec<bool> {
            vec![true; [16usize, 8, 8].map(|n| n.div_ceil(size)).iter().product()]
        }
    }

    #[test]
    fn a_nan_voxel_reaches_the_optical_depth_on_the_scalar_and_the_simd_walks() {
        let mut pool = vec![0.0f32; 512];
        pool.extend([1.5f32; 512]);
        pool.extend([f32::NAN; 512]);
        let store = Poisoned {
            table: vec![1, 2],
            pool,
        };
        // Rays along +x cross both bricks; rays along +z in x < 1 only the first.
        let mut through = Vec::new();
        let mut clean = Vec::new();
        for k in 0..64 {
            let (u, v) = ((k % 8) as f64 / 8.0 + 0.06, (k / 8) as f64 / 8.0 + 0.03);
            through.push(ray([-1.0, u, v], [1.0, 0.01 * u, -0.02 * v]));
            clean.push(ray([0.9 * u + 0.02, v, -1.0], [0.0, 0.0, 1.0]));
        }
        for skipping in [
            Skipping::None,
            Skipping::BrickBvh { brick_size: 8 },
            Skipping::BrickDda { brick_size: 8 },
        ] {
            let tracer = Tracer::build(&store, skipping, None).unwrap();
            let batch = tracer.trace_rays(&through);
            for (r, b) in through.iter().zip(&batch) {
                assert!(
                    tracer.trace_ray(r).optical_depth.is_nan(),
                    "{skipping:?} scalar"
                );
                assert!(b.optical_depth.is_nan(), "{skipping:?} batch {b:?}");
            }
            for (r, b) in clean.iter().zip(tracer.trace_rays(&clean)) {
                let want = tracer.trace_ray(r).optical_depth;
                assert!((want - 1.5).abs() < 1e-9, "{skipping:?} {want}");
                assert_eq!(b.optical_depth.to_bits(), want.to_bits(), "{skipping:?}");
            }
        }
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
        assert!(matches!(
            DdaTracer::with_options(&g, Skipping::None, Some(1.5)),
            Err(TraceError::InvalidEpsilon { .. })
        ));
        assert!(matches!(
            DdaTracer::with_options(&g, Skipping::BrickDda { brick_size: 0 }, None),
            Err(TraceError::InvalidBrickSize { brick_size: 0 })
        ));
    }

    /// The batch path (four lanes at a time where the CPU has AVX2) against the one-ray walk, bit
    /// for bit, with and without the BVH span, on rays that start inside, on faces and outside, stop early (t_max), miss, or run
    /// along axes, through a grid with empty and dense voxels.
    #[test]
    fn batch_lanes_equal_the_single_ray_walk() {
        let b = Bounds::new(Vec3::new(-1.0, 0.5, 2.0), Vec3::new(3.0, 1.5, 4.5)).unwrap();
        let mut rng = voxel_grid::random::SplitMix64::new(7);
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
            let p = |rng: &mut voxel_grid::random::SplitMix64| {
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
                Skipping::BrickDda { brick_size: 2 },
                Skipping::BrickDda { brick_size: 1 },
            ] {
                for early_exit in [None, Some(0.05)] {
                    let t = DdaTracer::with_options(grid, skipping, early_exit).unwrap();
                    let batch = t.trace_rays(&rays);
                    // The four-lane kernel too, where the CPU would pick eight.
                    #[cfg(target_arch = "x86_64")]
                    if t.uses_lanes() {
                        let mut four = vec![Throughput::CLEAR; rays.len()];
                        if lanes::trace_four(&t, &rays, &mut four) {
                            for (i, (a, b)) in four.iter().zip(&batch).enumerate() {
                                assert_eq!(a, b, "{skipping:?}: four lanes, ray {i}");
                            }
                        }
                    }
                    for ((r, got), want) in rays.iter().zip(&batch).zip(&reference) {
                        assert_eq!(*got, t.trace_ray(r), "{skipping:?} {r:?}");
                        // Skipping empty space changes nothing at all, not even rounding.
                        if early_exit.is_none() {
                            assert_eq!(answer(got), answer(want), "{skipping:?} {r:?}");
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
            let (glo, ghi) = crate::grid_box(&g);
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

    /// Hostile reproducers: a subnormal direction component crashed the SIMD walk
    /// (NaN plane times let the index run out of the grid), panicked the brick walk, and gave
    /// whole-voxel errors; a component of 1e-300 did the same with voxels 2.5e8 wide.
    #[test]
    fn subnormal_and_tiny_direction_components_are_exact() {
        fn all(grid: &VoxelGrid) -> Vec<DdaTracer<'_>> {
            [
                Skipping::None,
                Skipping::Auto,
                Skipping::BrickBvh { brick_size: 8 },
                Skipping::BrickBvh { brick_size: 1 },
                Skipping::BrickDda { brick_size: 8 },
                Skipping::BrickDda { brick_size: 1 },
            ]
            .into_iter()
            .map(|s| DdaTracer::with_options(grid, s, None).unwrap())
            .collect()
        }
        let ones = VoxelGrid::filled([4, 4, 4], Bounds::unit(), 1.0).unwrap();
        for dz in [5e-324, -5e-324, 1e-310, -1e-310, 1e-300] {
            let r = ray([0.3, -0.5, 0.3], [0.0, 1.0, dz]);
            for t in all(&ones) {
                for got in [t.trace_ray(&r), t.trace_rays(&[r])[0]] {
                    assert!((got.optical_depth - 1.0).abs() < 1e-15, "dz {dz}: {got:?}");
                }
            }
        }
        // σ = 1 only in voxel (x, 1, 1): a ray along x at y = z = 0.3 crosses it over 0.25.
        for x in [0, 2] {
            let g = VoxelGrid::from_fn([4, 4, 4], Bounds::unit(), |v| {
                if v == [x, 1, 1] { 1.0 } else { 0.0 }
            })
            .unwrap();
            for dy in [5e-324, -5e-324, 0.0, 1e-300] {
                let r = ray([-0.5, 0.3, 0.3], [1.0, dy, 0.0]);
                for t in all(&g) {
                    for got in [t.trace_ray(&r), t.trace_rays(&[r])[0]] {
                        assert!((got.optical_depth - 0.25).abs() < 1e-15, "dy {dy}: {got:?}");
                        assert!(got.occluded);
                    }
                }
            }
        }
        // Voxels 2.5e8 wide: h/|u| overflows, the spacing is capped, nothing is NaN.
        let b = Bounds::new(Vec3::ZERO, Vec3::splat(1e9)).unwrap();
        let wide = VoxelGrid::filled([4, 4, 4], b, 1.0).unwrap();
        let r = ray([3e8, -5e8, 3e8], [0.0, 1.0, 1e-300]);
        for t in all(&wide) {
            for got in [t.trace_ray(&r), t.trace_rays(&[r])[0]] {
                assert!((got.optical_depth / 1e9 - 1.0).abs() < 1e-15, "{got:?}");
            }
        }
    }

    /// Rays through voxel edges and in voxel planes of a grid with σ_t = 3e38 where occupied:
    /// a sliver of 1e-17 in the wrong voxel would block all light, so every mode and every brick
    /// size must find the same voxels — here, those a ray along the edge direction really crosses
    /// (checked against the unskipped walk and against a hand count).
    #[test]
    fn edge_rays_agree_across_modes_and_brick_sizes() {
        for offset in [0.0f32, 1e7] {
            let b = Bounds::new(
                Vec3::new(offset, 0.0, 0.0),
                Vec3::new(offset + 1.0, 1.0, 1.0),
            )
            .unwrap();
            let mut rng = voxel_grid::random::SplitMix64::new(3);
            let g = VoxelGrid::from_fn(
                [16; 3],
                b,
                |_| {
                    if rng.next_f64() < 0.3 { 3e38 } else { 0.0 }
                },
            )
            .unwrap();
            let modes: Vec<Skipping> = [1, 2, 3, 5, 8]
                .into_iter()
                .flat_map(|s| {
                    [
                        Skipping::BrickBvh { brick_size: s },
                        Skipping::BrickDda { brick_size: s },
                    ]
                })
                .chain([Skipping::Auto])
                .collect();
            let plain = DdaTracer::with_options(&g, Skipping::None, None).unwrap();
            let mut rng = voxel_grid::random::SplitMix64::new(9);
            let mut rays = Vec::new();
            for _ in 0..4000 {
                // On voxel planes and half planes; along an axis plus ±1, ±0.5 or 0 on another.
                let c = |rng: &mut voxel_grid::random::SplitMix64| rng.below(33) as f64 / 32.0;
                let mut o = [c(&mut rng), c(&mut rng), c(&mut rng)];
                let a = rng.below(3) as usize;
                o[a] = -0.5;
                let mut d = [0.0; 3];
                d[a] = 1.0;
                d[(a + 1 + rng.below(2) as usize) % 3] =
                    [1.0, -1.0, 0.5, 0.0][rng.below(4) as usize];
                o[0] += offset as f64;
                rays.push(ray(o, d));
            }
            let want = plain.trace_rays(&rays);
            for mode in modes {
                let t = DdaTracer::with_options(&g, mode, None).unwrap();
                for (got, (want, r)) in t.trace_rays(&rays).iter().zip(want.iter().zip(&rays)) {
                    assert_eq!(answer(got), answer(want), "{mode:?} {r:?}");
                }
            }
        }
        // By hand: the hostile ray, in the plane x = 7/16 and through y–z edges, in a grid
        // occupied only where it passes diagonally next to its path.
        let g = VoxelGrid::from_fn([16; 3], Bounds::unit(), |[x, y, z]| {
            // The ray visits voxels (7, k, 13 + k); occupy their diagonal neighbours (7, k, 12 + k)
            // and (7, k + 1, 13 + k), which it only touches along edges.
            let on_path = x == 7 && z >= 13 && z == y + 13;
            let touched = x == 7 && (z + 1 == y + 13 || z == y + 12);
            if touched && !on_path { 3e38 } else { 0.0 }
        })
        .unwrap();
        let r = ray([0.4375, -0.5, 0.3125], [0.0, 1.0, 1.0]);
        for mode in [
            Skipping::None,
            Skipping::BrickBvh { brick_size: 1 },
            Skipping::BrickDda { brick_size: 1 },
            Skipping::Auto,
        ] {
            let t = DdaTracer::with_options(&g, mode, None).unwrap();
            for got in [t.trace_ray(&r), t.trace_rays(&[r])[0]] {
                assert_eq!((got.tau, got.occluded), (1.0, false), "{mode:?}: {got:?}");
            }
        }
    }

    /// A far origin is walked from its entry point: along an axis the answer stays exact however
    /// far away the ray starts (before, lengths were differences of times near 1e300).
    #[test]
    fn far_origins_keep_their_answer() {
        let b = Bounds::new(Vec3::new(-1.0, 2.0, 0.5), Vec3::new(3.0, 2.5, 0.75)).unwrap();
        let g =
            VoxelGrid::from_fn([4, 5, 3], b, |[x, y, z]| (x + 2 * y + 3 * z) as f32 * 0.5).unwrap();
        let near = ray([-2.0, 2.3, 0.6], [1.0, 0.0, 0.0]);
        for mode in [Skipping::None, Skipping::BrickBvh { brick_size: 1 }] {
            let t = DdaTracer::with_options(&g, mode, None).unwrap();
            let want = t.trace_ray(&near);
            assert!(want.optical_depth > 1.0);
            for distance in [1e3, 1e10, 1e20, 1e299] {
                let far = ray([-distance, 2.3, 0.6], [1.0, 0.0, 0.0]);
                let back = ray([distance, 2.3, 0.6], [-1.0, 0.0, 0.0]);
                for r in [far, back] {
                    for got in [t.trace_ray(&r), t.trace_rays(&[r])[0]] {
                        assert!(
                            (got.optical_depth - want.optical_depth).abs()
                                <= 1e-14 * want.optical_depth,
                            "{distance}: {got:?} vs {want:?}"
                        );
                    }
                }
            }
        }
        assert!(matches!(
            Ray::new(DVec3::new(-1e301, 0.0, 0.0), DVec3::X),
            Err(TraceError::OriginOutOfRange { .. })
        ));
    }

    /// A thin grid of 2²² voxels along z (the old 4³-tiled copy padded it to 2²⁸ and indexed it
    /// with u32 offsets that truncate from 2³² on; the walk now indexes σ_t with 64-bit strides
    /// and keeps no padded copy): a ray down its length sums every voxel.
    #[test]
    fn thin_tall_grids_are_walked_end_to_end() {
        let n = 1 << 22;
        let b = Bounds::new(Vec3::ZERO, Vec3::new(1.0, 1.0, n as f32)).unwrap();
        let g = VoxelGrid::from_fn([1, 1, n], b, |[_, _, z]| (z % 4) as f32 * 0.25).unwrap();
        // Σ over z of (z mod 4)/4 = n/4 · (0 + 0.25 + 0.5 + 0.75) = 0.375·n, voxels of length 1.
        let want = 0.375 * n as f64;
        for skipping in [
            Skipping::None,
            Skipping::Auto,
            Skipping::BrickDda { brick_size: 8 },
        ] {
            let t = DdaTracer::with_options(&g, skipping, None).unwrap();
            let r = ray([0.5, 0.5, -1.0], [0.0, 0.0, 1.0]);
            for got in [t.trace_ray(&r), t.trace_rays(&[r])[0]] {
                assert!(
                    (got.optical_depth - want).abs() < 1e-9 * want,
                    "{skipping:?}: {got:?}"
                );
            }
        }
    }
}
