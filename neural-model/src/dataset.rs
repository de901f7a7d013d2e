//! The training and evaluation data: small volumes in the unit cube, queries against them, and
//! exact labels from the ground-truth tracer.
//!
//! **Volumes.** A volume is an N³ grid over the unit cube `[0, 1]³` (voxel edge `1/N`), σ_t in the
//! model's domain `[0, SIGMA_MAX]` = `[0, 16]` per unit length (outside it the model extrapolates).
//! Volumes come in groups of [`GROUP`]; every volume of a group has the same [`Family`]:
//! - [`Family::Equivalent`] — optically equivalent structures, as in the paper. The group shares
//!   an axis `a` and, for every column of voxels along `a`, a target optical depth `D` (uniform in
//!   `[0, SIGMA_MAX/N]`). Each member picks for each column its own number `k ∈ 1..=N` of occupied
//!   voxels at random positions, each with `σ_t = D·N/k` — more occupied voxels, lower σ_t — so a
//!   ray along `a` through any column sees optical depth `D` in every member: equal throughput for
//!   that illumination direction, different structure (and different throughput) for others.
//! - [`Family::EquivalentMorph`] — an equivalent structure after one random morphological operation
//!   (dilate, erode, open or close, 6- or 26-neighbourhood; new voxels get the mean σ_t of their
//!   occupied neighbours), for more complex structure.
//! - [`Family::Heterogeneous`] — random occupancy (fill fraction uniform in `[0.1, 1]`), σ_t
//!   log-uniform in `[0.01, 16]`: what compositing a real volume asks of the model.
//! - [`Family::Blob`] — smooth fractal noise: σ_t = 16·clamp(noise − threshold), a soft blob.
//!
//! **Queries.** For each volume, `Q` illumination directions uniform on the sphere; the light
//! travels along `d`, and `(phi, theta)` are the angles of `−d` (towards the light, as in
//! `ground_truth`). The entry point `x` is uniform over the cube's cross-section seen by the light:
//! a face the light enters, chosen with probability proportional to its projected area `|n·d|`,
//! then a uniform point on it. The label is the exact `τ` and occlusion `M` of the ray from `x`
//! along `d`.
//!
//! **Determinism and shards.** Every volume draws from its own generator seeded by
//! `(seed, N, index)`, so a shard `i/n` (the volumes whose index ≡ i mod n) holds exactly the
//! volumes the full run would, whatever `n` and the thread count.
//!
//! **Files.** A shard is a folder `shard-III-of-NNN` with, for each size N, little-endian f32
//! `.npy` matrices (row `v` is the shard's `v`-th volume of that size, in index order):
//! - `size{N}_volumes.npy`: `[V, N³]`, σ_t with x fastest (voxel `(x, y, z)` at `(z·N + y)·N + x`);
//! - `size{N}_meta.npy`: `[V, 3]`: global volume index, family code (0–3 as listed), group index;
//! - `size{N}_queries.npy`: `[V·Q, 5]`: `phi, theta` (radians), entry point `x, y, z`;
//! - `size{N}_labels.npy`: `[V·Q, 2]`: `tau`, `occluded` (0/1);
//!
//! and `manifest.json`, written last and atomically: a folder without it is unfinished.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping, direction_towards_light};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use voxel_grid::files::write_atomically;
use voxel_grid::generate::fractal_noise;
use voxel_grid::io::{IoError, read_npy_matrix, write_npy_matrix_f32};
use voxel_grid::morphology::{MorphOp, Neighbourhood};
use voxel_grid::random::{SplitMix64, mix64};
use voxel_grid::{Bounds, VoxelGrid};

/// The largest σ_t of the model's domain, 1/unit length in the unit cube.
pub const SIGMA_MAX: f32 = 16.0;

/// Volumes per group (members of one optically equivalent family share a group).
pub const GROUP: usize = 4;

/// Bumped whenever the same arguments would produce different data.
pub const GENERATOR_VERSION: u32 = 1;

/// Errors from building, writing or reading datasets.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cube size {size} is invalid: sizes are powers of two from 1 to 64")]
    /// A cube size that is not a power of two from 1 to 64.
    InvalidSize {
        /// The size given.
        size: usize,
    },
    #[error("shard {index}/{count} is invalid: it needs count >= 1 and index < count")]
    /// A shard `i/n` with `n = 0` or `i ≥ n`.
    InvalidShard {
        /// The shard index given.
        index: usize,
        /// The shard count given.
        count: usize,
    },
    #[error("{what} must be at least 1, got {value}")]
    /// A count of zero.
    Empty {
        /// What it counts.
        what: &'static str,
        /// The value given.
        value: usize,
    },
    #[error(
        "{volumes} volumes × {queries} queries is over the limits ({limit} queries and 2^24 volumes per size)"
    )]
    /// More volumes or queries than the limits.
    TooLarge {
        /// Volumes per size.
        volumes: usize,
        /// Queries per volume.
        queries: usize,
        /// The query limit.
        limit: usize,
    },
    #[error(transparent)]
    /// Reading or writing a file failed.
    Io(#[from] IoError),
    #[error("'{path}' is not a finished dataset shard: {reason}")]
    /// A folder that is not a finished shard.
    BadShard {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    #[error("'{path}' row {row}: {what} is {value}, {requirement}")]
    /// A value in a shard file that the generator never writes.
    BadValue {
        /// The file.
        path: PathBuf,
        /// The row, from 0.
        row: usize,
        /// What the value is.
        what: &'static str,
        /// The value.
        value: f64,
        /// What it must be.
        requirement: &'static str,
    },
    #[error(transparent)]
    /// The shard would exceed the memory budget.
    Memory(#[from] voxel_grid::budget::MemoryError),
}

impl DatasetError {
    /// Whether the input (the arguments, the files) is at fault rather than the machine.
    pub fn is_bad_input(&self) -> bool {
        match self {
            DatasetError::Io(e) => e.is_bad_input(),
            _ => true,
        }
    }
}

impl From<voxel_grid::files::WriteError> for DatasetError {
    fn from(e: voxel_grid::files::WriteError) -> Self {
        DatasetError::Io(e.into())
    }
}

/// The structure families; the discriminant is the code stored in `meta`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Family {
    /// Optically equivalent structures.
    Equivalent = 0,
    /// Optically equivalent structures after a morphological operation.
    EquivalentMorph = 1,
    /// Random occupancy and σ_t.
    Heterogeneous = 2,
    /// Smooth noise blobs.
    Blob = 3,
}

impl Family {
    /// The families, in code order.
    pub const ALL: [Family; 4] = [
        Family::Equivalent,
        Family::EquivalentMorph,
        Family::Heterogeneous,
        Family::Blob,
    ];

    /// The family of group `g`: the four families in turn.
    pub fn of_group(group: usize) -> Family {
        Family::ALL[group % 4]
    }

    /// The family's name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Family::Equivalent => "equivalent",
            Family::EquivalentMorph => "equivalent+morphology",
            Family::Heterogeneous => "heterogeneous",
            Family::Blob => "blob",
        }
    }
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// Cube sizes N (powers of two).
    pub sizes: Vec<usize>,
    /// Volumes per size (over all shards).
    pub volumes: usize,
    /// Queries per volume.
    pub queries_per_volume: usize,
    /// The seed every volume's generator derives from.
    pub seed: u64,
}

/// The most queries one size of one shard may hold (2²⁸, 7 GiB of f32 queries and labels).
pub const MAX_QUERIES: usize = 1 << 28;

/// The most volumes per size: indices are stored as f32, which is exact up to 2²⁴.
pub const MAX_VOLUMES: usize = 1 << 24;

impl DatasetSpec {
    /// Checks sizes, counts and the shard.
    pub fn validate(&self, shard: (usize, usize)) -> Result<(), DatasetError> {
        for &size in &self.sizes {
            if !size.is_power_of_two() || size > 64 {
                return Err(DatasetError::InvalidSize { size });
            }
        }
        if self.sizes.is_empty() {
            return Err(DatasetError::Empty {
                what: "the list of sizes",
                value: 0,
            });
        }
        if self.volumes == 0 {
            return Err(DatasetError::Empty {
                what: "volumes",
                value: 0,
            });
        }
        // Volume and group indices are stored as f32, exact up to 2²⁴.
        if self.volumes > MAX_VOLUMES {
            return Err(DatasetError::TooLarge {
                volumes: self.volumes,
                queries: self.queries_per_volume,
                limit: MAX_QUERIES,
            });
        }
        if self.queries_per_volume == 0 {
            return Err(DatasetError::Empty {
                what: "queries per volume",
                value: 0,
            });
        }
        if self.volumes.saturating_mul(self.queries_per_volume) > MAX_QUERIES {
            return Err(DatasetError::TooLarge {
                volumes: self.volumes,
                queries: self.queries_per_volume,
                limit: MAX_QUERIES,
            });
        }
        let (index, count) = shard;
        if count == 0 || index >= count {
            return Err(DatasetError::InvalidShard { index, count });
        }
        // In memory per volume of a shard: σ_t (f32), and per query a Query (40 bytes) and a label
        // (8 bytes) — twice over while the shard is written.
        let in_shard = self.volumes.saturating_sub(index).div_ceil(count) as u128;
        let per_volume: u128 = self
            .sizes
            .iter()
            .map(|&n| 4 * (n as u128).pow(3) + 48 * self.queries_per_volume as u128)
            .sum();
        voxel_grid::budget::check("the dataset shard", 2 * in_shard * per_volume)?;
        Ok(())
    }
}

/// The generator for `(seed, size, index, stream)`.
fn rng(seed: u64, size: usize, index: usize, stream: u64) -> SplitMix64 {
    SplitMix64::new(mix64(
        seed ^ mix64(size as u64 ^ mix64(index as u64 ^ mix64(stream))),
    ))
}

/// Builds volume `index` of size `n` (see the module docs).
pub fn volume(seed: u64, n: usize, index: usize) -> (VoxelGrid, Family, usize) {
    let group = index / GROUP;
    let family = Family::of_group(group);
    let mut r = rng(seed, n, index, 1);
    let grid = match family {
        Family::Equivalent => equivalent(seed, n, group, &mut r),
        Family::EquivalentMorph => {
            let g = equivalent(seed, n, group, &mut r);
            let op = [
                MorphOp::Dilate,
                MorphOp::Erode,
                MorphOp::Open,
                MorphOp::Close,
            ][r.below(4) as usize];
            let hood = if r.below(2) == 0 {
                Neighbourhood::Face6
            } else {
                Neighbourhood::Full26
            };
            g.morph(op, hood)
        }
        Family::Heterogeneous => {
            let fill = 0.1 + 0.9 * r.next_f64();
            VoxelGrid::from_fn([n; 3], Bounds::unit(), |_| {
                if r.next_f64() < fill {
                    (0.01f64 * (1600.0f64).powf(r.next_f64())) as f32
                } else {
                    0.0
                }
            })
            .expect("a small grid")
        }
        Family::Blob => {
            let noise_seed = r.next_u64();
            let threshold = 0.3 + 0.3 * r.next_f64();
            let scale = 0.5 + r.next_f64();
            let offset = [r.next_f64(), r.next_f64(), r.next_f64()].map(|o| o * 10.0);
            VoxelGrid::from_fn([n; 3], Bounds::unit(), |v| {
                let p: [f64; 3] =
                    std::array::from_fn(|a| (v[a] as f64 + 0.5) / n as f64 * scale + offset[a]);
                let density = ((fractal_noise(p, noise_seed) - threshold) / (1.0 - threshold))
                    .clamp(0.0, 1.0);
                (density * SIGMA_MAX as f64 * 2.0).min(SIGMA_MAX as f64) as f32
            })
            .expect("a small grid")
        }
    };
    (grid, family, group)
}

/// A member of the optically equivalent family of `group` (shared axis and column depths; own
/// occupancy from `r`).
fn equivalent(seed: u64, n: usize, group: usize, r: &mut SplitMix64) -> VoxelGrid {
    let mut shared = rng(seed, n, group, 2);
    let axis = shared.below(3) as usize;
    let depths: Vec<f64> = (0..n * n)
        .map(|_| shared.next_f64() * SIGMA_MAX as f64 / n as f64)
        .collect();
    let mut sigma = vec![0.0f32; n * n * n];
    let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
    for (col, depth) in depths.iter().enumerate() {
        let (j, k) = (col % n, col / n);
        let occupied = 1 + r.below(n as u64) as usize;
        // A random subset of `occupied` positions along the column (partial Fisher–Yates).
        let mut positions: Vec<usize> = (0..n).collect();
        for i in 0..occupied {
            let pick = i + r.below((n - i) as u64) as usize;
            positions.swap(i, pick);
        }
        let value = (depth * n as f64 / occupied as f64) as f32;
        for &i in &positions[..occupied] {
            let mut v = [0usize; 3];
            v[axis] = i;
            v[b] = j;
            v[c] = k;
            sigma[(v[2] * n + v[1]) * n + v[0]] = value;
        }
    }
    VoxelGrid::new([n; 3], Bounds::unit(), sigma).expect("σ within the domain")
}

/// One query: `(phi, theta)` of the light (radians) and the entry point on the cube's surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Query {
    /// Light azimuth, radians.
    pub phi: f64,
    /// Light polar angle, radians.
    pub theta: f64,
    /// Where the ray enters the unit cube.
    pub entry: DVec3,
}

impl Query {
    /// The ray the query stands for: from the entry point along the light.
    pub fn ray(&self) -> Ray {
        Ray::new(self.entry, -direction_towards_light(self.phi, self.theta))
            .expect("unit direction")
    }
}

/// A uniformly random query (see the module docs).
pub fn random_query(r: &mut SplitMix64) -> Query {
    // Uniform on the sphere: cos θ uniform in [−1, 1], φ uniform in [0, 2π).
    let theta = (2.0 * r.next_f64() - 1.0).clamp(-1.0, 1.0).acos();
    let phi = std::f64::consts::TAU * r.next_f64();
    // The travel direction exactly as `Query::ray` computes it, so the face chosen below is one
    // the ray really enters.
    let d = -direction_towards_light(phi, theta);
    let entry = entry_point(d, r);
    Query { phi, theta, entry }
}

/// A uniform point on the unit cube's cross-section seen by light travelling along `d`: a face
/// it enters (on axis a, the face at 0 when d_a > 0 and at 1 when d_a < 0) chosen with weight
/// |d_a|, then a uniform point on it.
pub fn entry_point(d: DVec3, r: &mut SplitMix64) -> DVec3 {
    let weights = d.abs();
    let mut pick = r.next_f64() * (weights.x + weights.y + weights.z);
    let mut axis = 2;
    for a in 0..3 {
        if pick < weights[a] {
            axis = a;
            break;
        }
        pick -= weights[a];
    }
    let mut entry = DVec3::new(r.next_f64(), r.next_f64(), r.next_f64());
    entry[axis] = if d[axis] > 0.0 { 0.0 } else { 1.0 };
    entry
}

/// The data of one size in one shard.
#[derive(Debug, Clone, PartialEq)]
pub struct SizeBlock {
    /// The cube size N.
    pub size: usize,
    /// Global index, family and group of each volume.
    pub meta: Vec<(usize, Family, usize)>,
    /// σ_t of each volume, `size³` values each, x fastest.
    pub volumes: Vec<f32>,
    /// `queries_per_volume` queries per volume, in volume order.
    pub queries: Vec<Query>,
    /// `(tau, occluded)` per query.
    pub labels: Vec<(f32, bool)>,
}

/// Generates the volumes of `shard = (i, n)` for every size, calling `progress(1)` per volume.
pub fn generate_shard(
    spec: &DatasetSpec,
    shard: (usize, usize),
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<SizeBlock>, DatasetError> {
    spec.validate(shard)?;
    let (i, n) = shard;
    spec.sizes
        .iter()
        .map(|&size| {
            let indices: Vec<usize> = (i..spec.volumes).step_by(n).collect();
            let per_volume: Vec<_> = indices
                .par_iter()
                .map(|&index| {
                    let (grid, family, group) = volume(spec.seed, size, index);
                    let tracer = DdaTracer::with_options(&grid, Skipping::None, None)
                        .expect("valid options");
                    let mut r = rng(spec.seed, size, index, 3);
                    let queries: Vec<Query> = (0..spec.queries_per_volume)
                        .map(|_| random_query(&mut r))
                        .collect();
                    let labels: Vec<(f32, bool)> = queries
                        .iter()
                        .map(|q| {
                            let t = tracer.trace_ray(&q.ray());
                            (t.tau as f32, t.occluded)
                        })
                        .collect();
                    progress(1);
                    ((index, family, group), grid.into_sigma_t(), queries, labels)
                })
                .collect();
            let mut block = SizeBlock {
                size,
                meta: Vec::new(),
                volumes: Vec::new(),
                queries: Vec::new(),
                labels: Vec::new(),
            };
            for (meta, sigma, queries, labels) in per_volume {
                block.meta.push(meta);
                block.volumes.extend(sigma);
                block.queries.extend(queries);
                block.labels.extend(labels);
            }
            Ok(block)
        })
        .collect()
}

/// The manifest of a finished shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `"voxtau-dataset"`.
    pub format: String,
    /// [`GENERATOR_VERSION`] of the generator that wrote it.
    pub generator_version: u32,
    /// What was generated.
    pub spec: DatasetSpec,
    /// This shard's index.
    pub shard_index: usize,
    /// The number of shards.
    pub shard_count: usize,
    /// Volumes of each size in this shard.
    pub volumes_in_shard: usize,
    /// [`SIGMA_MAX`] when written.
    pub sigma_max: f32,
    /// [`GROUP`] when written.
    pub group: usize,
    /// The families' names, in code order.
    pub families: Vec<String>,
}

/// The folder name of shard `(i, n)`.
pub fn shard_dir_name(shard: (usize, usize)) -> String {
    format!("shard-{:03}-of-{:03}", shard.0, shard.1)
}

/// Writes a shard under `root`: the `.npy` files, then the manifest (atomically, last).
pub fn write_shard(
    root: &Path,
    spec: &DatasetSpec,
    shard: (usize, usize),
    blocks: &[SizeBlock],
) -> Result<PathBuf, DatasetError> {
    let dir = root.join(shard_dir_name(shard));
    std::fs::create_dir_all(&dir).map_err(|source| IoError::Write {
        path: dir.clone(),
        source,
    })?;
    // A rerun over an older finished shard: withdraw its manifest first.
    let manifest_path = dir.join("manifest.json");
    if manifest_path.exists() {
        std::fs::remove_file(&manifest_path).map_err(|source| IoError::Write {
            path: manifest_path.clone(),
            source,
        })?;
    }
    for b in blocks {
        let v = b.meta.len();
        let n3 = b.size.pow(3);
        let meta: Vec<f32> = b
            .meta
            .iter()
            .flat_map(|&(index, family, group)| [index as f32, family as u8 as f32, group as f32])
            .collect();
        let queries: Vec<f32> = b
            .queries
            .iter()
            .flat_map(|q| {
                [
                    q.phi as f32,
                    q.theta as f32,
                    q.entry.x as f32,
                    q.entry.y as f32,
                    q.entry.z as f32,
                ]
            })
            .collect();
        let labels: Vec<f32> = b
            .labels
            .iter()
            .flat_map(|&(t, m)| [t, m as u8 as f32])
            .collect();
        let s = b.size;
        write_npy_matrix_f32(&dir.join(format!("size{s}_volumes.npy")), v, n3, &b.volumes)?;
        write_npy_matrix_f32(&dir.join(format!("size{s}_meta.npy")), v, 3, &meta)?;
        write_npy_matrix_f32(
            &dir.join(format!("size{s}_queries.npy")),
            b.queries.len(),
            5,
            &queries,
        )?;
        write_npy_matrix_f32(
            &dir.join(format!("size{s}_labels.npy")),
            b.labels.len(),
            2,
            &labels,
        )?;
    }
    let manifest = Manifest {
        format: "voxtau-dataset".to_owned(),
        generator_version: GENERATOR_VERSION,
        spec: spec.clone(),
        shard_index: shard.0,
        shard_count: shard.1,
        volumes_in_shard: blocks.first().map_or(0, |b| b.meta.len()),
        sigma_max: SIGMA_MAX,
        group: GROUP,
        families: Family::ALL.iter().map(|f| f.name().to_owned()).collect(),
    };
    let text = serde_json::to_string_pretty(&manifest).expect("a manifest serialises");
    write_atomically(&manifest_path, |w| {
        std::io::Write::write_all(w, text.as_bytes())
    })?;
    Ok(dir)
}

/// Checks every number of a size's files against what the generator writes, so that nothing
/// downstream (the tracer, the model, the metrics) meets a NaN, a negative σ_t or a direction that
/// is not one: σ_t finite and ≥ 0; meta whole numbers (family 0–3); angles finite with θ in
/// [0, π]; entry points in the unit cube; τ in [0, 1]; occlusion 0 or 1.
fn check_values(
    dir: &Path,
    size: usize,
    volumes: &[f64],
    meta: &[f64],
    queries: &[f64],
    labels: &[f64],
) -> Result<(), DatasetError> {
    let file = |name: &str| dir.join(format!("size{size}_{name}.npy"));
    let first_bad = |values: &[f64], columns: usize, ok: &dyn Fn(usize, f64) -> bool| {
        values
            .iter()
            .enumerate()
            .find(|&(i, &v)| !ok(i % columns, v))
            .map(|(i, &v)| (i / columns, i % columns, v))
    };
    let n3 = size.pow(3);
    if let Some((row, _, value)) = first_bad(volumes, n3, &|_, v| v.is_finite() && v >= 0.0) {
        return Err(DatasetError::BadValue {
            path: file("volumes"),
            row,
            what: "a σ_t value",
            value,
            requirement: "it must be finite and >= 0",
        });
    }
    let whole = |v: f64| v.is_finite() && v >= 0.0 && v.fract() == 0.0;
    if let Some((row, column, value)) = first_bad(meta, 3, &|c, v| {
        whole(v) && (c != 1 || v < Family::ALL.len() as f64)
    }) {
        return Err(DatasetError::BadValue {
            path: file("meta"),
            row,
            what: ["the volume index", "the family code", "the group index"][column],
            value,
            requirement: "it must be a whole number (family 0 to 3)",
        });
    }
    if let Some((row, column, value)) = first_bad(queries, 5, &|c, v| match c {
        0 => v.is_finite(),
        1 => (0.0..=std::f64::consts::PI).contains(&v),
        _ => (0.0..=1.0).contains(&v),
    }) {
        return Err(DatasetError::BadValue {
            path: file("queries"),
            row,
            what: ["phi", "theta", "the entry x", "the entry y", "the entry z"][column],
            value,
            requirement: "phi must be finite, theta in [0, π], the entry point in [0, 1]³",
        });
    }
    if let Some((row, column, value)) = first_bad(labels, 2, &|c, v| match c {
        0 => (0.0..=1.0).contains(&v),
        _ => v == 0.0 || v == 1.0,
    }) {
        return Err(DatasetError::BadValue {
            path: file("labels"),
            row,
            what: ["tau", "occluded"][column],
            value,
            requirement: "tau must lie in [0, 1] and occluded be 0 or 1",
        });
    }
    Ok(())
}

/// Reads a finished shard: its manifest and, per size, the volumes, meta, queries and labels,
/// every value checked: σ_t finite and ≥ 0, meta whole numbers, angles and entry points in range,
/// τ in [0, 1], occlusion 0 or 1.
pub fn read_shard(dir: &Path) -> Result<(Manifest, Vec<SizeBlock>), DatasetError> {
    let bad = |reason: String| DatasetError::BadShard {
        path: dir.to_owned(),
        reason,
    };
    let manifest_path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| {
        bad(format!(
            "cannot read manifest.json ({e}); an unfinished shard has none"
        ))
    })?;
    let manifest: Manifest =
        serde_json::from_str(&text).map_err(|e| bad(format!("manifest.json is malformed: {e}")))?;
    if manifest.format != "voxtau-dataset" || manifest.generator_version != GENERATOR_VERSION {
        return Err(bad(format!(
            "format {:?} version {} is not voxtau-dataset version {GENERATOR_VERSION}",
            manifest.format, manifest.generator_version
        )));
    }
    manifest
        .spec
        .validate((manifest.shard_index, manifest.shard_count))
        .map_err(|e| bad(format!("its manifest describes an invalid dataset: {e}")))?;
    let q = manifest.spec.queries_per_volume;
    let mut blocks = Vec::new();
    for &s in &manifest.spec.sizes {
        let n3 = s.pow(3);
        let (v, volumes) = read_npy_matrix(&dir.join(format!("size{s}_volumes.npy")), n3)?;
        let (vm, meta) = read_npy_matrix(&dir.join(format!("size{s}_meta.npy")), 3)?;
        let (nq, queries) = read_npy_matrix(&dir.join(format!("size{s}_queries.npy")), 5)?;
        let (nl, labels) = read_npy_matrix(&dir.join(format!("size{s}_labels.npy")), 2)?;
        if vm != v || nq != v * q || nl != v * q || v != manifest.volumes_in_shard {
            return Err(bad(format!(
                "size {s}: {v} volumes, {vm} meta rows, {nq} queries, {nl} labels disagree with the manifest"
            )));
        }
        check_values(dir, s, &volumes, &meta, &queries, &labels)?;
        let family = |code: f64| {
            Family::ALL
                .get(code as usize)
                .copied()
                .ok_or_else(|| bad(format!("family code {code}")))
        };
        blocks.push(SizeBlock {
            size: s,
            meta: meta
                .chunks_exact(3)
                .map(|m| Ok((m[0] as usize, family(m[1])?, m[2] as usize)))
                .collect::<Result<_, DatasetError>>()?,
            volumes: volumes.iter().map(|&x| x as f32).collect(),
            queries: queries
                .chunks_exact(5)
                .map(|c| Query {
                    phi: c[0],
                    theta: c[1],
                    entry: DVec3::new(c[2], c[3], c[4]),
                })
                .collect(),
            labels: labels
                .chunks_exact(2)
                .map(|c| (c[0] as f32, c[1] != 0.0))
                .collect(),
        });
    }
    Ok((manifest, blocks))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equivalent_members_have_equal_depth_along_their_axis_and_stay_in_the_domain() {
        for n in [1, 2, 4, 8] {
            for group in [0, 4, 8] {
                // Group 0, 4, 8 … are Equivalent (family = group % 4 == 0).
                let members: Vec<VoxelGrid> = (0..GROUP)
                    .map(|m| volume(7, n, group * GROUP + m).0)
                    .collect();
                let axis = rng(7, n, group, 2).below(3) as usize;
                for g in &members {
                    assert!(g.sigma_range().1 <= SIGMA_MAX * (1.0 + 1e-6));
                }
                // Rays along the axis through every column centre: equal optical depth.
                for col in 0..n * n {
                    let mut o = DVec3::splat(0.0);
                    o[(axis + 1) % 3] = ((col % n) as f64 + 0.5) / n as f64;
                    o[(axis + 2) % 3] = ((col / n) as f64 + 0.5) / n as f64;
                    o[axis] = -1.0;
                    let mut d = DVec3::ZERO;
                    d[axis] = 1.0;
                    let ray = Ray::new(o, d).unwrap();
                    let depths: Vec<f64> = members
                        .iter()
                        .map(|g| DdaTracer::new(g).trace_ray(&ray).optical_depth)
                        .collect();
                    for x in &depths {
                        assert!(
                            (x - depths[0]).abs() <= 1e-5 * depths[0].max(1e-9),
                            "{n} {group} {depths:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn queries_enter_through_lit_faces_and_match_their_angles() {
        let mut r = SplitMix64::new(5);
        for _ in 0..1000 {
            let q = random_query(&mut r);
            let ray = q.ray();
            let d = ray.direction();
            // On the surface, on a face the light enters.
            let on_face = (0..3)
                .any(|a| (q.entry[a] == 0.0 && d[a] > 0.0) || (q.entry[a] == 1.0 && d[a] < 0.0));
            assert!(on_face, "{q:?}");
            assert!(q.entry.cmpge(DVec3::ZERO).all() && q.entry.cmple(DVec3::ONE).all());
            assert!((0.0..=std::f64::consts::PI).contains(&q.theta));
            assert!((0.0..std::f64::consts::TAU).contains(&q.phi));
        }
    }

    #[test]
    fn shards_partition_the_full_run_and_are_deterministic() {
        let spec = DatasetSpec {
            sizes: vec![1, 2],
            volumes: 10,
            queries_per_volume: 3,
            seed: 11,
        };
        let full = generate_shard(&spec, (0, 1), &|_| {}).unwrap();
        let again = generate_shard(&spec, (0, 1), &|_| {}).unwrap();
        assert_eq!(full, again);
        let a = generate_shard(&spec, (0, 3), &|_| {}).unwrap();
        let b = generate_shard(&spec, (1, 3), &|_| {}).unwrap();
        let c = generate_shard(&spec, (2, 3), &|_| {}).unwrap();
        for (k, size_block) in full.iter().enumerate() {
            let mut indices: Vec<usize> = [&a, &b, &c]
                .iter()
                .flat_map(|s| s[k].meta.iter().map(|m| m.0))
                .collect();
            indices.sort();
            assert_eq!(indices, (0..10).collect::<Vec<_>>());
            // Volume 4 is the second of shard 1 (indices 1, 4, 7): the same labels as in the full run.
            let q = spec.queries_per_volume;
            assert_eq!(b[k].labels[q..2 * q], size_block.labels[4 * q..5 * q]);
        }
        assert!(matches!(
            generate_shard(&spec, (3, 3), &|_| {}),
            Err(DatasetError::InvalidShard { index: 3, count: 3 })
        ));
        let bad = DatasetSpec {
            sizes: vec![3],
            ..spec.clone()
        };
        assert!(matches!(
            generate_shard(&bad, (0, 1), &|_| {}),
            Err(DatasetError::InvalidSize { size: 3 })
        ));
    }

    #[test]
    fn shards_round_trip_through_files_and_unfinished_ones_are_refused() {
        let spec = DatasetSpec {
            sizes: vec![2, 4],
            volumes: 8,
            queries_per_volume: 5,
            seed: 3,
        };
        let blocks = generate_shard(&spec, (1, 2), &|_| {}).unwrap();
        let root = std::env::temp_dir().join(format!("voxtau-dataset-{}", std::process::id()));
        let dir = write_shard(&root, &spec, (1, 2), &blocks).unwrap();
        let (manifest, back) = read_shard(&dir).unwrap();
        assert_eq!(manifest.spec, spec);
        assert_eq!(manifest.volumes_in_shard, 4);
        for (x, y) in back.iter().zip(&blocks) {
            assert_eq!(x.meta, y.meta);
            assert_eq!(x.volumes, y.volumes);
            assert_eq!(x.labels, y.labels);
            for (p, q) in x.queries.iter().zip(&y.queries) {
                assert!(
                    (p.phi - q.phi).abs() < 1e-6 && (p.entry - q.entry).abs().max_element() < 1e-6
                );
            }
        }
        std::fs::remove_file(dir.join("manifest.json")).unwrap();
        assert!(matches!(
            read_shard(&dir),
            Err(DatasetError::BadShard { .. })
        ));
    }
}
