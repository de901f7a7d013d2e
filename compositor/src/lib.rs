//! Neural throughput of big grids: split into bricks, encode each distinct brick once, walk every
//! ray through the bricks it crosses and composite `τ = Π τ_b`, `M = any M_b`.
//!
//! The model answers for one small volume in its unit cube; a scene is many of them. The shape of
//! this crate follows from skipping what a scene does not need:
//! - **Empty bricks** are never encoded and cost a ray nothing (τ_b = 1); a ray that misses the
//!   scene box costs one slab test.
//! - **Identical bricks** (same content hash and the same σ_t — a solid interior is full of them)
//!   share one latent: the angle-independent `w_n` is computed once per distinct brick per scene,
//!   and when all rays of a batch share one direction (a directional render) a model with a
//!   per-direction latent computes `z_τ = g_τ(z_ω, w_n)` once per distinct brick for it
//!   ([`neural_model::model::Model::directional_latents`]); the chord readout has none to compute.
//! - **Rays** walk the brick lattice with a DDA whose plane crossings are computed afresh from the
//!   origin (no drift), and every (ray, brick) pair becomes one query; all queries of a batch go
//!   to the model together.
//! - **Units.** A brick of world edge `L` is read with `σ_local = σ_world × L` and entry points
//!   relative to the brick's box, which leaves optical depths unchanged. Bricks at the far edges
//!   of a grid whose resolution is not a multiple of the brick size are padded with empty voxels.
//! - **Out of the model's domain** (σ_local above [`neural_model::dataset::SIGMA_MAX`]) a brick is
//!   by default traced exactly instead, segment by segment, and counted in
//!   [`Stats::exact_bricks`]; [`OutOfDomain`] can also split it (σ_local halves) or let the model
//!   extrapolate. Measured (BENCHMARKS.md): extrapolating is much worse in optically thick bricks,
//!   splitting and exact tracing both keep the error down.
//! - **Refinement within a byte budget** ([`Options::max_bytes`]): a brick of S³ voxels is read
//!   through a 64-number code, which is exact only when its content is uniform over 2×2×2 blocks
//!   (for the shipped 4³ lattice at S = 8). Bricks with the most detail (Σ|σ − its 2×2×2 block
//!   mean|) are split into eight sub-bricks of (S/2)³, each with its own latent, for as long as the
//!   representation stays within the budget.
//! - **Latent storage** ([`Options::latent_bits`]): f32, or 8 bits per number with one f32 scale
//!   per latent; the queries use exactly the stored (dequantised) values, so the measured error is
//!   the error of what is stored.

use ground_truth::lattice::{Lattice, Segment};
use ground_truth::{DVec3, DdaTracer, Ray, Skipping, Throughput, ThroughputEstimator, TraceError};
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
    #[error("latent bits {bits} must be 32 or 8")]
    InvalidLatentBits { bits: u8 },
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Trace(#[from] TraceError),
}

impl CompositorError {
    /// Whether the input (options, the grid, the model file) is at fault rather than the
    /// computation.
    pub fn is_bad_input(&self) -> bool {
        match self {
            CompositorError::Model(e) => e.is_bad_input(),
            CompositorError::Trace(e) => e.is_bad_input(),
            _ => true,
        }
    }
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
    /// Occupied bricks whose σ_local leaves the model's domain, whatever was done with them.
    pub out_of_domain_bricks: usize,
    /// Occupied bricks traced exactly (out of the domain).
    pub exact_bricks: usize,
    /// Distinct bricks split into eight sub-bricks (within the byte budget).
    pub split_bricks: usize,
    /// Bytes of the representation: the unique latents (f32) plus the brick index (u32 per brick).
    pub representation_bytes: usize,
    /// Bytes of the dense grid (f32 per voxel).
    pub dense_bytes: usize,
}

/// How a compositor is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Options {
    /// Brick edge, voxels: a power of two from 1 to 256.
    pub brick_size: usize,
    /// Bits per stored latent number: 32 (f32) or 8 (with an f32 scale per latent).
    pub latent_bits: u8,
    /// Split the most detailed bricks into eight sub-bricks while the representation stays
    /// within this many bytes (`None`: no splitting).
    pub max_bytes: Option<usize>,
    /// What to do with bricks whose σ_local leaves the model's domain.
    pub out_of_domain: OutOfDomain,
}

/// What happens to a brick whose σ_local exceeds the model's domain (see BENCHMARKS.md for the
/// measured trade-off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutOfDomain {
    /// Trace it exactly (stored densely): no error, the DDA's cost.
    TraceExactly,
    /// Encode it anyway and let the model extrapolate (counted in [`Stats::out_of_domain_bricks`]).
    Extrapolate,
    /// Split it into eight sub-bricks of half the edge (σ_local halves) when that brings it into
    /// the domain, whatever the byte budget; trace it exactly otherwise.
    Split,
}

impl Options {
    /// Bricks of `brick_size`, f32 latents, no splitting.
    pub fn new(brick_size: usize) -> Self {
        Options {
            brick_size,
            latent_bits: 32,
            max_bytes: None,
            out_of_domain: OutOfDomain::TraceExactly,
        }
    }
}

/// Where a brick's answer comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BrickSlot {
    Empty,
    /// Index into the latents.
    Latent(u32),
    /// Traced exactly.
    Exact,
    /// Eight sub-bricks (index into the split table), x fastest.
    Split(u32),
}

/// One step of a ray's brick walk: the brick (x-fastest index, [`Segment::cell`]) and the ray's
/// parameter interval inside it, world units.
pub type BrickSegment = Segment;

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
    splits: Vec<[BrickSlot; 8]>,
    latents: Option<candle_core::Tensor>,
    stats: Stats,
}

/// Each latent stored as 8-bit signed integers with one f32 scale (its largest |value| / 127),
/// returned dequantised: the values queries will see.
fn quantise(latents: &candle_core::Tensor) -> Result<candle_core::Tensor, ModelError> {
    let (b, d) = latents.dims2()?;
    let values = latents.flatten_all()?.to_vec1::<f32>()?;
    let mut out = Vec::with_capacity(values.len());
    for row in values.chunks(d) {
        let scale = row.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0;
        out.extend(row.iter().map(|&v| {
            if scale > 0.0 {
                (v / scale).round().clamp(-127.0, 127.0) * scale
            } else {
                0.0
            }
        }));
    }
    Ok(candle_core::Tensor::from_vec(
        out,
        (b, d),
        latents.device(),
    )?)
}

/// Sub-brick `k` (x fastest) of a brick of `s³` voxels (x fastest), `(s/2)³` voxels.
fn sub_brick(sigma: &[f32], s: usize, k: usize) -> Vec<f32> {
    let h = s / 2;
    let (ox, oy, oz) = ((k & 1) * h, ((k >> 1) & 1) * h, (k >> 2) * h);
    let mut out = Vec::with_capacity(h * h * h);
    for z in 0..h {
        for y in 0..h {
            let row = ox + s * (oy + y + s * (oz + z));
            out.extend_from_slice(&sigma[row..row + h]);
        }
    }
    out
}

/// Σ|σ − its 2×2×2 block mean| over a brick of `s³` voxels: zero exactly when the brick is
/// uniform over 2×2×2 blocks.
fn detail(sigma: &[f32], s: usize) -> f64 {
    if s < 2 {
        return 0.0;
    }
    let mut total = 0.0f64;
    for z in (0..s).step_by(2) {
        for y in (0..s).step_by(2) {
            for x in (0..s).step_by(2) {
                let at = |dx: usize, dy: usize, dz: usize| {
                    sigma[x + dx + s * (y + dy + s * (z + dz))] as f64
                };
                let cells: Vec<f64> = (0..8).map(|k| at(k & 1, (k >> 1) & 1, k >> 2)).collect();
                let mean = cells.iter().sum::<f64>() / 8.0;
                total += cells.iter().map(|c| (c - mean).abs()).sum::<f64>();
            }
        }
    }
    total
}

/// Distinct contents: hash → ids, with a content check on every hash match.
#[derive(Default)]
struct Distinct {
    by_hash: HashMap<u64, Vec<u32>>,
    contents: Vec<Vec<f32>>,
}

impl Distinct {
    fn hash(content: &[f32]) -> u64 {
        voxel_grid::bricks::content_hash([content.len(), 1, 1], content)
    }

    /// The id of `content` if it is already known.
    fn find(&self, content: &[f32]) -> Option<u32> {
        self.by_hash
            .get(&Self::hash(content))?
            .iter()
            .copied()
            .find(|&id| self.contents[id as usize] == content)
    }

    /// The id of `content`, adding it when new; `true` when it was new.
    fn id(&mut self, content: &[f32]) -> (u32, bool) {
        if let Some(id) = self.find(content) {
            return (id, false);
        }
        let id = self.contents.len() as u32;
        self.by_hash
            .entry(Self::hash(content))
            .or_default()
            .push(id);
        self.contents.push(content.to_vec());
        (id, true)
    }
}

impl<'a> Compositor<'a> {
    /// Splits `grid` into bricks of `brick_size` voxels per axis and encodes the distinct
    /// occupied ones (f32 latents, no splitting).
    pub fn new(
        model: &'a Model,
        grid: &'a VoxelGrid,
        brick_size: usize,
    ) -> Result<Self, CompositorError> {
        Self::with_options(model, grid, Options::new(brick_size))
    }

    /// [`Compositor::new`] with latent storage and a byte budget for splitting.
    pub fn with_options(
        model: &'a Model,
        grid: &'a VoxelGrid,
        options: Options,
    ) -> Result<Self, CompositorError> {
        let brick_size = options.brick_size;
        if !brick_size.is_power_of_two() || brick_size > 256 {
            return Err(CompositorError::InvalidBrickSize { brick_size });
        }
        if options.latent_bits != 32 && options.latent_bits != 8 {
            return Err(CompositorError::InvalidLatentBits {
                bits: options.latent_bits,
            });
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
        let domain = neural_model::dataset::SIGMA_MAX as f64;
        // Every occupied in-domain brick padded to S³ and rescaled into the unit cube.
        let local = |b: &voxel_grid::bricks::Brick| {
            let mut sigma = vec![0.0f32; s3];
            let [rx, ry, _] = b.resolution;
            for (j, &v) in b.sigma_t.iter().enumerate() {
                let (x, y, z) = (j % rx, (j / rx) % ry, j / (rx * ry));
                sigma[x + brick_size * (y + brick_size * z)] = (v as f64 * edge) as f32;
            }
            sigma
        };
        let mut slots = Vec::with_capacity(split.bricks.len());
        let mut bricks = Distinct::default();
        let (mut occupied, mut exact, mut outside) = (0, 0, 0);
        // Distinct bricks that must be split to come into the domain.
        let mut forced: Vec<u32> = Vec::new();
        for brick in &split.bricks {
            if brick.is_empty {
                slots.push(BrickSlot::Empty);
                continue;
            }
            occupied += 1;
            let local_max = brick.max_sigma_t as f64 * edge;
            if local_max > domain {
                outside += 1;
                let splittable = brick_size >= 2 && local_max / 2.0 <= domain;
                let exact_here = match options.out_of_domain {
                    OutOfDomain::TraceExactly => true,
                    OutOfDomain::Extrapolate => false,
                    OutOfDomain::Split => !splittable,
                };
                if exact_here {
                    exact += 1;
                    slots.push(BrickSlot::Exact);
                    continue;
                }
                if options.out_of_domain == OutOfDomain::Split {
                    let (id, new) = bricks.id(&local(brick));
                    if new {
                        forced.push(id);
                    }
                    slots.push(BrickSlot::Latent(id));
                    continue;
                }
            }
            slots.push(BrickSlot::Latent(bricks.id(&local(brick)).0));
        }
        let latent_bytes = model.config.latent * options.latent_bits as usize / 8
            + if options.latent_bits == 8 { 4 } else { 0 };
        let index_bytes = split.bricks.len() * 4 + exact * s3 * 4;
        // Splitting, most detailed distinct brick first, while the budget allows.
        let mut subs = Distinct::default();
        let mut splits: Vec<[BrickSlot; 8]> = Vec::new();
        let mut split_of: HashMap<u32, u32> = HashMap::new();
        let mut bytes = index_bytes + bricks.contents.len() * latent_bytes;
        let budget = options.max_bytes.filter(|_| brick_size >= 2);
        if budget.is_some() || !forced.is_empty() {
            let mut order: Vec<(f64, u32)> = bricks
                .contents
                .iter()
                .enumerate()
                .map(|(id, c)| (detail(c, brick_size), id as u32))
                .filter(|(d, id)| *d > 0.0 && budget.is_some() && !forced.contains(id))
                .collect();
            order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            // Bricks that must split come first, outside the budget.
            let order: Vec<(bool, u32)> = forced
                .iter()
                .map(|&id| (true, id))
                .chain(order.into_iter().map(|(_, id)| (false, id)))
                .collect();
            for (must, id) in order {
                let parts: Vec<Vec<f32>> = (0..8)
                    .map(|k| sub_brick(&bricks.contents[id as usize], brick_size, k))
                    .collect();
                let new = parts
                    .iter()
                    .filter(|p| p.iter().any(|&v| v != 0.0) && subs.find(p).is_none())
                    .count();
                let cost = new * latent_bytes + 8 * 4;
                if !must && bytes + cost > budget.unwrap_or(0) + latent_bytes {
                    continue;
                }
                bytes = bytes + cost - latent_bytes;
                let table: [BrickSlot; 8] = std::array::from_fn(|k| {
                    if parts[k].iter().all(|&v| v == 0.0) {
                        BrickSlot::Empty
                    } else {
                        BrickSlot::Latent(subs.id(&parts[k]).0)
                    }
                });
                split_of.insert(id, splits.len() as u32);
                splits.push(table);
            }
        }
        // Bricks that were split point at their table; the others keep their latent.
        for slot in &mut slots {
            if let BrickSlot::Latent(id) = *slot
                && let Some(&t) = split_of.get(&id)
            {
                *slot = BrickSlot::Split(t);
            }
        }
        // Encode: whole bricks first (only those still used), then the sub-bricks.
        let mut used = vec![u32::MAX; bricks.contents.len()];
        let mut whole: Vec<usize> = Vec::new();
        for slot in &mut slots {
            if let BrickSlot::Latent(id) = slot {
                if used[*id as usize] == u32::MAX {
                    used[*id as usize] = whole.len() as u32;
                    whole.push(*id as usize);
                }
                *id = used[*id as usize];
            }
        }
        let offset = whole.len() as u32;
        for table in &mut splits {
            for sub in table.iter_mut() {
                if let BrickSlot::Latent(id) = sub {
                    *id += offset;
                }
            }
        }
        let mut parts = Vec::new();
        for chunk in whole.chunks(256) {
            let sigma: Vec<f32> = chunk
                .iter()
                .flat_map(|&i| bricks.contents[i].iter().copied())
                .collect();
            parts.push(model.encode(&sigma, brick_size)?);
        }
        for chunk in subs.contents.chunks(256) {
            // Sub-bricks hold σ scaled by the parent's edge; their own edge is half of it.
            let sigma: Vec<f32> = chunk.iter().flatten().map(|v| 0.5 * v).collect();
            parts.push(model.encode(&sigma, brick_size / 2)?);
        }
        let mut latents = if parts.is_empty() {
            None
        } else {
            Some(candle_core::Tensor::cat(&parts, 0).map_err(ModelError::from)?)
        };
        if options.latent_bits == 8 {
            latents = latents.map(|l| quantise(&l)).transpose()?;
        }
        let unique = whole.len() + subs.contents.len();
        let stats = Stats {
            bricks: split.bricks.len(),
            occupied_bricks: occupied,
            unique_latents: unique,
            out_of_domain_bricks: outside,
            exact_bricks: exact,
            split_bricks: splits.len(),
            representation_bytes: unique * latent_bytes + index_bytes + splits.len() * 8 * 4,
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
            splits,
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
        Lattice::cubes(self.lo, self.edge, self.per_axis).segments(
            ray.origin(),
            ray.direction(),
            ray.t_max(),
            out,
        );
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
            .map_init(
                || (Vec::new(), Vec::new()),
                |(segments, inner), ray| {
                    self.walk(ray, segments);
                    let (mut queries, mut exact_od, mut occluded) = (Vec::new(), 0.0f64, false);
                    for s in segments.iter() {
                        match self.slots[s.cell] {
                            BrickSlot::Empty => {}
                            BrickSlot::Latent(id) => {
                                let entry = (ray.at(s.t0) - self.brick_lo(s.cell)) / self.edge;
                                queries.push(LocalQuery::from_travel(id, entry, ray.direction()));
                            }
                            BrickSlot::Split(t) => {
                                let (lo, half) = (self.brick_lo(s.cell), 0.5 * self.edge);
                                Lattice::cubes(lo, half, [2, 2, 2]).segments(
                                    ray.origin(),
                                    ray.direction(),
                                    ray.t_max(),
                                    inner,
                                );
                                for sub in inner.iter() {
                                    if let BrickSlot::Latent(id) = self.splits[t as usize][sub.cell]
                                    {
                                        let k = sub.cell;
                                        let sub_lo = lo
                                            + DVec3::new(
                                                (k & 1) as f64,
                                                ((k >> 1) & 1) as f64,
                                                (k >> 2) as f64,
                                            ) * half;
                                        let entry = (ray.at(sub.t0) - sub_lo) / half;
                                        queries.push(LocalQuery::from_travel(
                                            id,
                                            entry,
                                            ray.direction(),
                                        ));
                                    }
                                }
                            }
                            BrickSlot::Exact => {
                                let part =
                                    Ray::with_t_max(ray.at(s.t0), ray.direction(), s.t1 - s.t0)
                                        .expect("a valid ray's sub-segment is valid");
                                let t = self.exact.trace_ray(&part);
                                exact_od += t.optical_depth;
                                occluded |= t.occluded;
                            }
                        }
                    }
                    (queries, exact_od, occluded)
                },
            )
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
            .map_err(|e| TraceError::estimator(e.is_bad_input(), e))
    }
}
