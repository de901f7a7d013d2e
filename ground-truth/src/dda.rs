//! The exact tracer: a ray's entry into the grid, the choice of empty-space skipping, and the
//! dispatch between the one-ray walk and the SIMD lanes.
//!
//! The pieces live in submodules, one job each: [`walk`] (the voxel and brick walks and their
//! numerics), [`skip`] (brick occupancy, the BVH's spans), [`wide_bvh`] (the BVH itself) and
//! `lanes` (the same voxel walk, several rays per vector).

use crate::{Ray, Throughput, ThroughputEstimator, TraceError, clip_with_reciprocal, grid_box};
use glam::DVec3;
use rayon::prelude::*;
use skip::{BrickBvh, BrickLevels, BrickOccupancy, Spans};
use std::borrow::Cow;
use voxel_grid::VoxelGrid;
use walk::{Accumulator, RayFrame, walk_cells, walk_voxels};

#[cfg(target_arch = "x86_64")]
mod lanes;
mod skip;
mod walk;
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

/// A ray whose origin is further than this many grid diagonals from where it enters the grid is
/// walked from its entry point instead (see [`DdaTracer::enter`]).
const REBASE_DIAGONALS: f64 = 4.0;

/// The exact tracer over one grid. Cheap to build (one pass over the grid for the brick flags);
/// borrow the grid for as long as you trace.
pub struct DdaTracer<'g> {
    /// Borrowed, or owned ([`DdaTracer::owning`]) by a representation that decodes into a grid.
    grid: Cow<'g, VoxelGrid>,
    lo: DVec3,
    hi: DVec3,
    /// Voxel size, world units, and its reciprocal.
    h: DVec3,
    inv_h: DVec3,
    res: [i64; 3],
    skip: SkipStructure,
    /// Stop once the optical depth exceeds this (infinite: never).
    stop_optical_depth: f64,
    /// Origins further than this from the entry point (world units) are moved to it.
    rebase_distance: f64,
}

/// A ray as it is walked: possibly moved to its entry point, with the reciprocal of its direction
/// and the part `[t0, t1]` inside the grid's box.
struct Entry {
    ray: Ray,
    inv: DVec3,
    t0: f64,
    t1: f64,
}

impl<'g> DdaTracer<'g> {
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
        Self::build(Cow::Borrowed(grid), skipping, early_exit_below)
    }

    /// [`DdaTracer::with_options`] on a grid it owns: for representations that decode into a
    /// grid and trace it (the learned brick compositor).
    pub fn owning(
        grid: VoxelGrid,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<DdaTracer<'static>, TraceError> {
        DdaTracer::build(Cow::Owned(grid), skipping, early_exit_below)
    }

    /// The tracer of a borrowed or owned grid.
    fn build(
        grid: Cow<'g, VoxelGrid>,
        skipping: Skipping,
        early_exit_below: Option<f64>,
    ) -> Result<Self, TraceError> {
        let stop_optical_depth = match early_exit_below {
            None => f64::INFINITY,
            Some(epsilon) if epsilon > 0.0 && epsilon < 1.0 => -epsilon.ln(),
            Some(epsilon) => return Err(TraceError::InvalidEpsilon { epsilon }),
        };
        let largest = grid.resolution().into_iter().max().unwrap_or(1);
        let skip = match skipping {
            Skipping::None => SkipStructure::None,
            Skipping::Auto => {
                let size = 8.min(largest);
                if BrickOccupancy::new(&grid, size).occupied_fraction() > 0.5 {
                    SkipStructure::None
                } else {
                    SkipStructure::Bvh(BrickBvh::build(&grid, size)?)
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
                    fine: BrickOccupancy::new(&grid, size),
                    // Four bricks per coarse cell, fewer where the grid is smaller than that.
                    coarse: BrickOccupancy::new(&grid, size * 4.min(largest.div_ceil(size))),
                })
            }
            Skipping::BrickBvh { brick_size } => {
                SkipStructure::Bvh(BrickBvh::build(&grid, brick_size.min(largest))?)
            }
        };
        let (lo, hi) = grid_box(&grid);
        let res = grid.resolution().map(|n| n as i64);
        let h = (hi - lo) / DVec3::new(res[0] as f64, res[1] as f64, res[2] as f64);
        Ok(Self {
            grid,
            lo,
            hi,
            h,
            inv_h: h.recip(),
            res,
            skip,
            stop_optical_depth,
            rebase_distance: REBASE_DIAGONALS * (hi - lo).length(),
        })
    }

    /// The grid being traced.
    pub fn grid(&self) -> &VoxelGrid {
        &self.grid
    }

    /// Flat-index strides of the three axes (x fastest).
    #[inline(always)]
    fn strides(&self) -> [i64; 3] {
        [1, self.res[0], self.res[0] * self.res[1]]
    }

    /// The whole voxel range.
    #[inline(always)]
    fn full_range(&self) -> [(i64, i64); 3] {
        self.res.map(|n| (0, n - 1))
    }

    /// Where `ray` crosses the grid's box, or `None` when it misses.
    ///
    /// A far origin makes every time along the ray large, and lengths are then differences of
    /// large numbers (an origin 1e16 box sizes away would leave nothing of a voxel). Such rays are
    /// moved to where they enter the box: the coordinate of the face they enter through is set
    /// exactly, the others are the f64 entry point clamped to the box, so a ray along an axis
    /// keeps its exact answer however far its origin, and a slanted one is displaced only by the
    /// rounding its direction already carries. Only the optical depth and occlusion are reported,
    /// which do not depend on where the ray starts before the box.
    #[inline(always)]
    fn enter(&self, ray: &Ray) -> Option<Entry> {
        let inv = ray.direction().recip();
        let (t0, t1) = clip_with_reciprocal(ray, inv, self.lo, self.hi)?;
        if t0 <= self.rebase_distance {
            return Some(Entry {
                ray: *ray,
                inv,
                t0,
                t1,
            });
        }
        let mut entry_axis = 0;
        let mut latest = f64::NEG_INFINITY;
        for a in 0..3 {
            let (near, _) = crate::slab_times(ray, inv, self.lo, self.hi, a);
            if near > latest {
                (entry_axis, latest) = (a, near);
            }
        }
        let u = ray.direction();
        let mut origin = ray.at(t0).clamp(self.lo, self.hi);
        origin[entry_axis] = if u[entry_axis] > 0.0 {
            self.lo[entry_axis]
        } else {
            self.hi[entry_axis]
        };
        let moved = Ray::from_parts(origin, u, ray.t_max() - t0);
        let (t0, t1) = clip_with_reciprocal(&moved, inv, self.lo, self.hi)?;
        Some(Entry {
            ray: moved,
            inv,
            t0,
            t1,
        })
    }

    /// Traces one ray.
    pub fn trace_ray(&self, ray: &Ray) -> Throughput {
        let Some(Entry { ray, inv, t0, t1 }) = self.enter(ray) else {
            return Throughput::CLEAR;
        };
        let f = RayFrame::new(self, &ray, inv);
        let mut acc = Accumulator::default();
        let full = self.full_range();
        match &self.skip {
            SkipStructure::None | SkipStructure::Bvh(_) => {
                // The spans the lanes walk, in the same order.
                let mut spans = Spans::new();
                self.spans_within(&ray, inv, t0, t1, &mut spans);
                for &(s0, s1) in spans.as_slice() {
                    if !walk_voxels(self, &f, s0, s1, full, &mut acc) {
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
                walk_cells(
                    self,
                    &f,
                    coarse.size,
                    coarse.range(),
                    t0,
                    t1,
                    |cb, c_in, c_out| {
                        if !coarse.is_occupied(cb) {
                            if let Some(start) = run.take() {
                                going = walk_voxels(self, &f, start, c_in, full, &mut acc);
                            }
                            return going;
                        }
                        let range = std::array::from_fn(|a| {
                            (
                                cb[a] * ratio,
                                ((cb[a] + 1) * ratio).min(fine.per_axis[a]) - 1,
                            )
                        });
                        walk_cells(self, &f, fine.size, range, c_in, c_out, |b, b_in, _| {
                            if fine.is_occupied(b) {
                                run.get_or_insert(b_in);
                            } else if let Some(start) = run.take() {
                                going = walk_voxels(self, &f, start, b_in, full, &mut acc);
                            }
                            going
                        })
                    },
                );
                if going && let Some(start) = run {
                    walk_voxels(self, &f, start, t1, full, &mut acc);
                }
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

    /// The ray as walked, its direction's reciprocal and its spans (see
    /// [`DdaTracer::spans_within`]); `None` when there is
    /// nothing to walk.
    #[inline(always)]
    fn spans(&self, ray: &Ray, spans: &mut Spans) -> Option<(Ray, DVec3)> {
        spans.len = 0;
        let Entry { ray, inv, t0, t1 } = self.enter(ray)?;
        self.spans_within(&ray, inv, t0, t1, spans);
        (spans.len > 0).then_some((ray, inv))
    }

    /// The spans to walk of the part `[t0, t1]` of `ray` inside the box: all of it, or (BVH)
    /// where it crosses occupied bricks. The brick walk finds its runs as it goes and has none.
    #[inline(always)]
    fn spans_within(&self, ray: &Ray, inv: DVec3, t0: f64, t1: f64, spans: &mut Spans) {
        match &self.skip {
            SkipStructure::Bvh(bricks) => bricks.spans(ray, inv, t0, t1, spans),
            _ => spans.push(t0, t1, 0.0),
        }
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
                .for_each(|(rays, out)| {
                    lanes::trace(self, rays, out);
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
            ] {
                for early_exit in [None, Some(0.05)] {
                    let t = DdaTracer::with_options(grid, skipping, early_exit).unwrap();
                    let batch = t.trace_rays(&rays);
                    // The four-lane kernel too, where the CPU would pick eight.
                    #[cfg(target_arch = "x86_64")]
                    {
                        let mut four = vec![Throughput::CLEAR; rays.len()];
                        if lanes::trace_four(&t, &rays, &mut four) {
                            assert_eq!(four, batch, "{skipping:?}: four lanes");
                        }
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

    /// The reproducers of issue 11: a subnormal direction component crashed the SIMD walk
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
                    assert_eq!(got.occluded, want.occluded, "{mode:?} {r:?}");
                    let tolerance = 1e-12 * want.optical_depth;
                    assert!(
                        (got.optical_depth - want.optical_depth).abs() <= tolerance,
                        "{mode:?} {r:?}: {} vs {}",
                        got.optical_depth,
                        want.optical_depth
                    );
                }
            }
        }
        // By hand: the ray of issue 11, in the plane x = 7/16 and through y–z edges, in a grid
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
