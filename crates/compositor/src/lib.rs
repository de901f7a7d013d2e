//! Neural throughput of big grids: split into bricks, encode each distinct brick once, walk every
//! ray through the bricks it crosses and composite `τ = Π τ_b`, `M = any M_b`.
//!
//! The model answers for one small volume in its unit cube; a scene is many of them. The shape of
//! this crate follows from skipping what a scene does not need:
//! - **Empty bricks** are never encoded and cost a ray nothing (τ_b = 1); a ray that misses the
//!   scene box costs one slab test.
//! - **Identical bricks** (same content hash and the same σ_t — a solid interior is full of them)
//!   share one latent: the angle-independent `w_n` is computed once per distinct brick per scene.
//! - **Rays** walk the brick lattice with a DDA whose plane crossings are computed afresh from the
//!   origin (no drift), and every (ray, brick) pair becomes one query; all queries of a batch go
//!   to the model together.
//! - **Units.** A brick of world edge `L` is read with `σ_local = σ_world × L` and entry points
//!   relative to the brick's box, which leaves optical depths unchanged. Bricks at the far edges
//!   of a grid whose resolution is not a multiple of the brick size are padded with empty voxels.
//! - **Out of the model's domain** (σ_local above [`neural_model::dataset::SIGMA_MAX`]) a brick is
//!   traced exactly instead, segment by segment, and counted in [`Stats::exact_bricks`] — the
//!   model would only extrapolate there, and the exact walk through one brick is cheap.

use ground_truth::{
    DVec3, DdaTracer, Ray, Skipping, Throughput, ThroughputEstimator, TraceError, clip_to_box,
};
use neural_model::estimator::LocalQuery;
use neural_model::model::{Model, ModelError};
use rayon::prelude::*;
use std::collections::HashMap;
use voxel_grid::VoxelGrid;

/// Errors from building a compositor.
#[derive(Debug, thiserror::Error)]
pub enum CompositorError {
    #[error("brick size {brick_size} must be a power of two from 1 to 256")]
    InvalidBrickSize { brick_size: usize },
    #[error(
        "the compositor needs cubic voxels (bricks are read in the model's unit cube); this grid's voxels are {size:?} world units"
    )]
    NonCubicVoxels { size: [f64; 3] },
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// What a compositor holds and how it was built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Stats {
    /// Bricks of the lattice (including padding at the far edges).
    pub bricks: usize,
    /// Bricks with some σ_t > 0.
    pub occupied_bricks: usize,
    /// Distinct occupied bricks: latents actually computed and stored.
    pub unique_latents: usize,
    /// Occupied bricks whose σ_local leaves the model's domain, traced exactly.
    pub exact_bricks: usize,
    /// Bytes of the representation: the unique latents (f32) plus the brick index (u32 per brick).
    pub representation_bytes: usize,
    /// Bytes of the dense grid (f32 per voxel).
    pub dense_bytes: usize,
}

/// Where a brick's answer comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BrickSlot {
    Empty,
    /// Index into the latents.
    Latent(u32),
    /// Traced exactly.
    Exact,
}

/// One step of a ray's brick walk: the brick (x-fastest index) and the ray's parameter interval
/// inside it, world units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrickSegment {
    pub brick: usize,
    pub t0: f64,
    pub t1: f64,
}

/// A grid as bricks, each distinct non-empty brick encoded once.
pub struct Compositor<'a> {
    model: &'a Model,
    grid: &'a VoxelGrid,
    exact: DdaTracer<'a>,
    brick_size: usize,
    per_axis: [usize; 3],
    lo: DVec3,
    /// World edge of a brick.
    edge: f64,
    slots: Vec<BrickSlot>,
    latents: Option<candle_core::Tensor>,
    stats: Stats,
}

impl<'a> Compositor<'a> {
    /// Splits `grid` into bricks of `brick_size` voxels per axis and encodes the distinct
    /// occupied ones (in batches, so memory stays bounded).
    pub fn new(
        model: &'a Model,
        grid: &'a VoxelGrid,
        brick_size: usize,
    ) -> Result<Self, CompositorError> {
        if !brick_size.is_power_of_two() || brick_size > 256 {
            return Err(CompositorError::InvalidBrickSize { brick_size });
        }
        let (lo, hi) = ground_truth::grid_box(grid);
        let res = grid.resolution();
        let voxel = std::array::from_fn::<f64, 3, _>(|a| (hi[a] - lo[a]) / res[a] as f64);
        if (voxel[1] - voxel[0]).abs() > 1e-5 * voxel[0]
            || (voxel[2] - voxel[0]).abs() > 1e-5 * voxel[0]
        {
            return Err(CompositorError::NonCubicVoxels { size: voxel });
        }
        let edge = voxel[0] * brick_size as f64;
        let split = grid
            .split_into_bricks(brick_size)
            .expect("brick size checked above");
        let s3 = brick_size.pow(3);
        let mut slots = Vec::with_capacity(split.bricks.len());
        // Distinct bricks by content: hash → indices of the distinct bricks with that hash.
        let mut by_hash: HashMap<u64, Vec<usize>> = HashMap::new();
        let mut distinct: Vec<usize> = Vec::new();
        let (mut occupied, mut exact) = (0, 0);
        for (i, brick) in split.bricks.iter().enumerate() {
            if brick.is_empty {
                slots.push(BrickSlot::Empty);
                continue;
            }
            occupied += 1;
            if brick.max_sigma_t as f64 * edge > neural_model::dataset::SIGMA_MAX as f64 {
                exact += 1;
                slots.push(BrickSlot::Exact);
                continue;
            }
            let same = by_hash.entry(brick.content_hash).or_default();
            let found = same
                .iter()
                .map(|&d| distinct[d])
                .position(|j| split.bricks[j].same_content(brick));
            let id = match found {
                Some(k) => same[k],
                None => {
                    distinct.push(i);
                    same.push(distinct.len() - 1);
                    distinct.len() - 1
                }
            };
            slots.push(BrickSlot::Latent(id as u32));
        }
        // Encode the distinct bricks, padded to S³ and rescaled into the unit cube.
        let mut parts = Vec::new();
        for chunk in distinct.chunks(256) {
            let mut sigma = vec![0.0f32; chunk.len() * s3];
            for (k, &i) in chunk.iter().enumerate() {
                let b = &split.bricks[i];
                let [rx, ry, _] = b.resolution;
                for (j, &s) in b.sigma_t.iter().enumerate() {
                    let (x, y, z) = (j % rx, (j / rx) % ry, j / (rx * ry));
                    sigma[k * s3 + x + brick_size * (y + brick_size * z)] =
                        (s as f64 * edge) as f32;
                }
            }
            parts.push(model.encode(&sigma, brick_size)?);
        }
        let latents = if parts.is_empty() {
            None
        } else {
            Some(candle_core::Tensor::cat(&parts, 0).map_err(ModelError::from)?)
        };
        let stats = Stats {
            bricks: split.bricks.len(),
            occupied_bricks: occupied,
            unique_latents: distinct.len(),
            exact_bricks: exact,
            representation_bytes: distinct.len() * model.config.latent * 4
                + split.bricks.len() * 4
                + exact * s3 * 4,
            dense_bytes: res.iter().product::<usize>() * 4,
        };
        Ok(Self {
            model,
            grid,
            exact: DdaTracer::with_options(grid, Skipping::None, None)
                .expect("default options are valid"),
            brick_size,
            per_axis: split.bricks_per_axis,
            lo,
            edge,
            slots,
            latents,
            stats,
        })
    }

    pub fn stats(&self) -> Stats {
        self.stats
    }

    pub fn brick_size(&self) -> usize {
        self.brick_size
    }

    /// The bricks `ray` crosses over a positive length, in ray order (the padded lattice).
    pub fn walk(&self, ray: &Ray, out: &mut Vec<BrickSegment>) {
        out.clear();
        let n = self.per_axis;
        let hi = self.lo + DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64) * self.edge;
        let Some((t0, t1)) = clip_to_box(ray, self.lo, hi) else {
            return;
        };
        if t1 <= t0 {
            return;
        }
        let (o, d) = (ray.origin(), ray.direction());
        // Plane k of axis a lies at lo + k·edge; its crossing time is computed afresh.
        let crossing = |a: usize, k: i64| (self.lo[a] + k as f64 * self.edge - o[a]) / d[a];
        let mut next = [0i64; 3];
        for a in 0..3 {
            if d[a] == 0.0 {
                continue;
            }
            let p = ((o[a] + t0 * d[a] - self.lo[a]) / self.edge).floor() as i64;
            let mut k = if d[a] > 0.0 { p + 1 } else { p };
            // Settle on the first plane strictly after t0 in the ray's direction.
            let step = if d[a] > 0.0 { 1 } else { -1 };
            while crossing(a, k - step) > t0 {
                k -= step;
            }
            while crossing(a, k) <= t0 {
                k += step;
            }
            next[a] = k;
        }
        let mut t = t0;
        while t < t1 {
            let mut t_next = t1;
            for a in 0..3 {
                if d[a] != 0.0 {
                    t_next = t_next.min(crossing(a, next[a]));
                }
            }
            if t_next > t {
                let mid = o + (0.5 * (t + t_next)) * d;
                let cell = |a: usize| {
                    (((mid[a] - self.lo[a]) / self.edge).floor().max(0.0) as usize).min(n[a] - 1)
                };
                let brick = cell(0) + n[0] * (cell(1) + n[1] * cell(2));
                // A plane time that rounds to just past the entry can split one brick's segment
                // in two; a ray crosses a convex brick once, so such pieces are one segment (the
                // model answers from the entry point to the brick's exit).
                match out.last_mut() {
                    Some(last) if last.brick == brick => last.t1 = t_next,
                    _ => out.push(BrickSegment {
                        brick,
                        t0: t,
                        t1: t_next,
                    }),
                }
            }
            for a in 0..3 {
                if d[a] != 0.0 && crossing(a, next[a]) <= t_next {
                    next[a] += if d[a] > 0.0 { 1 } else { -1 };
                }
            }
            t = t_next;
        }
    }

    /// The world box of brick `index` (padded to a full cube).
    fn brick_lo(&self, index: usize) -> DVec3 {
        let n = self.per_axis;
        let b = [index % n[0], (index / n[0]) % n[1], index / (n[0] * n[1])];
        self.lo + DVec3::new(b[0] as f64, b[1] as f64, b[2] as f64) * self.edge
    }

    /// Throughput of each ray, in order, and the number of model queries made.
    pub fn trace_counted(&self, rays: &[Ray]) -> Result<(Vec<Throughput>, usize), ModelError> {
        // Per ray: the queries it makes (brick latents) and the optical depth traced exactly.
        let per_ray: Vec<(Vec<LocalQuery>, f64, bool)> = rays
            .par_iter()
            .with_min_len(64)
            .map_init(Vec::new, |segments, ray| {
                self.walk(ray, segments);
                let (mut queries, mut exact_od, mut occluded) = (Vec::new(), 0.0f64, false);
                for s in segments.iter() {
                    match self.slots[s.brick] {
                        BrickSlot::Empty => {}
                        BrickSlot::Latent(id) => {
                            let entry = (ray.at(s.t0) - self.brick_lo(s.brick)) / self.edge;
                            queries.push(LocalQuery::from_travel(id, entry, ray.direction()));
                        }
                        BrickSlot::Exact => {
                            let part = Ray::with_t_max(ray.at(s.t0), ray.direction(), s.t1 - s.t0)
                                .expect("a valid ray's sub-segment is valid");
                            let t = self.exact.trace_ray(&part);
                            exact_od += t.optical_depth;
                            occluded |= t.occluded;
                        }
                    }
                }
                (queries, exact_od, occluded)
            })
            .collect();
        let all: Vec<LocalQuery> = per_ray.iter().flat_map(|r| r.0.iter().copied()).collect();
        let answers = match &self.latents {
            Some(latents) if !all.is_empty() => self.model.query(latents, &all)?,
            _ => Vec::new(),
        };
        let mut next = 0;
        let results = per_ray
            .iter()
            .map(|(queries, exact_od, exact_occluded)| {
                let mine = &answers[next..next + queries.len()];
                next += queries.len();
                let od = exact_od + mine.iter().map(|a| a.0).sum::<f64>();
                Throughput {
                    tau: (-od).exp(),
                    optical_depth: od,
                    occluded: *exact_occluded || mine.iter().any(|a| a.1),
                    voxels_visited: 0,
                }
            })
            .collect();
        Ok((results, all.len()))
    }

    /// The grid this compositor reads.
    pub fn grid(&self) -> &VoxelGrid {
        self.grid
    }
}

impl ThroughputEstimator for Compositor<'_> {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        self.trace_counted(rays)
            .map(|r| r.0)
            .map_err(|e| TraceError::Estimator(e.to_string()))
    }
}
