//! Seeded procedural grids that need no files: sphere, torus, Menger sponge, a smooth-noise cloud
//! and random occupancy.
//!
//! All shapes fill the unit cube `[0, 1]³` at N³ voxels and are decided at voxel centres, so the same
//! shape at another resolution is the same continuous object sampled more finely. Randomness comes
//! from [`crate::random::SplitMix64`] seeded by the caller: the same seed gives the same grid on every machine.

use crate::random::{SplitMix64, mix64};
use crate::sparse::{BRICK, BRICK_VOXELS, SparseBuilder, SparseError, SparseGrid};
use crate::{Bounds, GridError, VoxelGrid, checked_voxel_count};
use glam::Vec3;

/// The procedural shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// A ball of radius 0.4 at the centre, constant σ_t.
    Sphere,
    /// A torus around the z axis (major radius 0.3, minor 0.12), constant σ_t.
    Torus,
    /// The Menger sponge (as many levels as the resolution resolves), constant σ_t.
    Menger,
    /// A smooth fractal-noise density inside a soft ball, σ_t from 0 to the given maximum.
    Cloud,
    /// A multi-octave cloud: noise with an octave at every scale from half the cube down to two
    /// voxels (wisps at every scale), cut by a hard threshold (σ_t jumps from 0 to 35% of the
    /// maximum at its edge) inside a soft ball.
    OctaveCloud,
    /// Exactly `round(0.3·N³)` occupied voxels at random, σ_t uniform in `(0, sigma_t]`.
    Random,
}

impl Shape {
    /// Every shape, for listings and tests.
    pub const ALL: [Shape; 6] = [
        Shape::Sphere,
        Shape::Torus,
        Shape::Menger,
        Shape::Cloud,
        Shape::OctaveCloud,
        Shape::Random,
    ];

    /// The shape's lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Sphere => "sphere",
            Shape::Torus => "torus",
            Shape::Menger => "menger",
            Shape::Cloud => "cloud",
            Shape::OctaveCloud => "octave-cloud",
            Shape::Random => "random",
        }
    }
}

/// The random shape's occupancy unless one is asked for.
const RANDOM_FILL: f64 = 0.3;

/// Checks an occupancy asked of `shape`: only the clouds and the random shape have one to set,
/// and it is a fraction in `(0, 1]`.
fn validate_occupancy(shape: Shape, occupancy: Option<f64>) -> Result<(), GridError> {
    match occupancy {
        None => Ok(()),
        Some(value)
            if matches!(shape, Shape::Cloud | Shape::OctaveCloud | Shape::Random)
                && value > 0.0
                && value <= 1.0 =>
        {
            Ok(())
        }
        Some(value) => Err(GridError::InvalidOccupancy {
            shape: shape.name(),
            value,
        }),
    }
}

fn validate_sigma(sigma_t: f32) -> Result<(), GridError> {
    if sigma_t.is_finite() && sigma_t >= 0.0 {
        Ok(())
    } else {
        Err(GridError::InvalidSigmaValue { value: sigma_t })
    }
}

/// A grid of `shape` at `res`³ voxels over the unit cube. `sigma_t` (1/world units) is the constant
/// σ_t of solid shapes and the largest σ_t of `Cloud` and `Random`; `seed` drives the random ones.
pub fn generate(shape: Shape, res: usize, sigma_t: f32, seed: u64) -> Result<VoxelGrid, GridError> {
    match voxel_function(shape, res, sigma_t, seed, None)? {
        Some(f) => VoxelGrid::from_fn([res; 3], Bounds::unit(), f),
        None => random_occupancy(res, RANDOM_FILL, sigma_t, seed),
    }
}

/// Writes `generate(shape, res, sigma_t, seed)` to `path` (`.vol`, `.npy` or `.vdb`), returning
/// its summary. Every shape but `Random` is a function of the voxel alone: a `.vol` or `.npy` is
/// written a z-slice at a time, so a 1024³ grid needs a few MiB, and a `.vdb` from
/// [`generate_sparse`], so its size is bounded by its occupied bricks, not its box; `Random`
/// draws a permutation of all voxels and is built in memory, within the budget.
pub fn write_generated(
    path: &std::path::Path,
    shape: Shape,
    res: usize,
    sigma_t: f32,
    seed: u64,
    occupancy: Option<f64>,
) -> Result<crate::GridSummary, crate::io::IoError> {
    let grid_error = |source| crate::io::IoError::Grid {
        path: path.to_owned(),
        source,
    };
    if crate::io::GridFormat::from_path(path)? == crate::io::GridFormat::Vdb {
        let grid = generate_sparse(shape, res, sigma_t, seed, occupancy).map_err(|source| {
            crate::io::IoError::Sparse {
                path: path.to_owned(),
                source,
            }
        })?;
        crate::io::vdb::write_vdb_sparse(path, &grid, crate::io::vdb::DEFAULT_GRID)?;
        return Ok(grid.summary());
    }
    match voxel_function(shape, res, sigma_t, seed, occupancy).map_err(grid_error)? {
        Some(f) => crate::io::write_grid_slices(path, [res; 3], Bounds::unit(), |z, out| {
            for (i, v) in out.iter_mut().enumerate() {
                *v = f([i % res, i / res, z]);
            }
        }),
        None => {
            crate::budget::check_items::<[f32; 2]>("the random grid", (res as u128).pow(3))
                .map_err(|source| crate::io::IoError::Memory {
                    path: path.to_owned(),
                    source,
                })?;
            let fill = occupancy.unwrap_or(RANDOM_FILL);
            let grid = random_occupancy(res, fill, sigma_t, seed).map_err(grid_error)?;
            crate::io::write_grid(path, &grid)?;
            Ok(crate::GridSummary::of(&grid))
        }
    }
}

/// σ_t as a function of the voxel for the shapes that are one (all but `Random`), after checking
/// the resolution and σ_t.
#[allow(clippy::type_complexity)]
fn voxel_function(
    shape: Shape,
    res: usize,
    sigma_t: f32,
    seed: u64,
    occupancy: Option<f64>,
) -> Result<Option<Box<dyn Fn([usize; 3]) -> f32 + Sync>>, GridError> {
    checked_voxel_count([res; 3])?;
    validate_sigma(sigma_t)?;
    validate_occupancy(shape, occupancy)?;
    Ok(shape_function(shape, res, sigma_t, seed, occupancy))
}

/// σ_t as a function of the voxel for every shape but `Random`, unchecked.
#[allow(clippy::type_complexity)]
fn shape_function(
    shape: Shape,
    res: usize,
    sigma_t: f32,
    seed: u64,
    occupancy: Option<f64>,
) -> Option<Box<dyn Fn([usize; 3]) -> f32 + Sync>> {
    match shape {
        Shape::Sphere => Some(solid(res, sigma_t, |p| (p - 0.5).length_squared() <= 0.16)),
        Shape::Torus => Some(solid(res, sigma_t, |p| {
            let q = p - 0.5;
            let ring = (q.x * q.x + q.y * q.y).sqrt() - 0.3;
            ring * ring + q.z * q.z <= 0.12 * 0.12
        })),
        Shape::Menger => Some(solid(res, sigma_t, menger_inside(res))),
        Shape::Cloud | Shape::OctaveCloud => {
            let octave = shape == Shape::OctaveCloud;
            let cloud = NoiseCloud::new(octave, res, sigma_t, seed, occupancy);
            Some(Box::new(move |v| cloud.at_voxel(v)))
        }
        Shape::Random => None,
    }
}

/// σ_t = `sigma_t` where `inside(voxel centre)` over the unit cube at `res`³.
fn solid(
    res: usize,
    sigma_t: f32,
    inside: impl Fn(Vec3) -> bool + Sync + 'static,
) -> Box<dyn Fn([usize; 3]) -> f32 + Sync> {
    let inv = 1.0 / res as f32;
    Box::new(move |[x, y, z]| {
        let p = (Vec3::new(x as f32, y as f32, z as f32) + 0.5) * inv;
        if inside(p) { sigma_t } else { 0.0 }
    })
}

/// A ball of radius 0.4 centred in the unit cube.
pub fn sphere(res: usize, sigma_t: f32) -> Result<VoxelGrid, GridError> {
    generate(Shape::Sphere, res, sigma_t, 0)
}

/// A torus around the z axis through the centre: major radius 0.3, minor radius 0.12.
pub fn torus(res: usize, sigma_t: f32) -> Result<VoxelGrid, GridError> {
    generate(Shape::Torus, res, sigma_t, 0)
}

/// The Menger sponge: a point is removed when, at some level, two or more of its base-3 digits are 1.
pub fn menger(res: usize, sigma_t: f32) -> Result<VoxelGrid, GridError> {
    generate(Shape::Menger, res, sigma_t, 0)
}

/// Whether a point of the unit cube is in the Menger sponge resolved at `res` voxels.
fn menger_inside(res: usize) -> impl Fn(Vec3) -> bool + Sync + 'static {
    // Enough levels that the finest hole is about one voxel.
    let mut levels = 1;
    while 3usize.pow(levels) < res && levels < 12 {
        levels += 1;
    }
    move |p| {
        let mut q = p.to_array().map(|c| c as f64);
        for _ in 0..levels {
            let mut ones = 0;
            for c in &mut q {
                *c *= 3.0;
                let d = c.floor().clamp(0.0, 2.0);
                if d == 1.0 {
                    ones += 1;
                }
                *c -= d;
            }
            if ones >= 2 {
                return false;
            }
        }
        true
    }
}

/// Value noise in [0, 1] at lattice point `(x, y, z)` for `seed`.
fn lattice_value(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let h = mix64(seed ^ mix64(x as u64 ^ mix64(y as u64 ^ mix64(z as u64 ^ 0x5151_7e57))));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Smooth (C¹) trilinear value noise in [0, 1] at `p` with `frequency` lattice cells per unit.
pub fn value_noise(p: [f64; 3], frequency: f64, seed: u64) -> f64 {
    let q = p.map(|c| c * frequency);
    let i = q.map(|c| c.floor() as i64);
    let f = std::array::from_fn::<f64, 3, _>(|a| {
        let t = q[a] - i[a] as f64;
        t * t * (3.0 - 2.0 * t)
    });
    let mut acc = 0.0;
    for corner in 0..8 {
        let d = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
        let w: f64 = (0..3)
            .map(|a| if d[a] == 1 { f[a] } else { 1.0 - f[a] })
            .product();
        acc += w * lattice_value(
            i[0] + d[0] as i64,
            i[1] + d[1] as i64,
            i[2] + d[2] as i64,
            seed,
        );
    }
    acc
}

/// Octaves of value noise, each `(amplitude, frequency, seed)`, summed and normalised by the
/// amplitudes.
struct Octaves(Vec<(f64, f64, u64)>);

impl Octaves {
    /// The smooth cloud's four octaves.
    fn fractal(seed: u64) -> Self {
        Octaves(
            (0..4)
                .map(|o| {
                    (
                        0.5f64.powi(o),
                        3.0 * 2f64.powi(o),
                        seed.wrapping_add(o as u64),
                    )
                })
                .collect(),
        )
    }

    /// The multi-octave cloud's octaves at `res` (see [`octave_count`]).
    fn octave_cloud(res: usize, seed: u64) -> Self {
        Octaves(
            (0..octave_count(res))
                .map(|o| {
                    (
                        0.7f64.powi(o),
                        2.0 * 2f64.powi(o),
                        seed.wrapping_add(0x0c7a + o as u64),
                    )
                })
                .collect(),
        )
    }

    /// The noise at `p`, hashing every lattice value.
    fn hashed(&self, p: [f64; 3]) -> f64 {
        let (mut sum, mut norm) = (0.0, 0.0);
        for &(amplitude, frequency, seed) in &self.0 {
            sum += amplitude * value_noise(p, frequency, seed);
            norm += amplitude;
        }
        sum / norm
    }

    /// The largest the noise can be where every octave interpolates within `blocks`: each
    /// octave is a convex combination of its lattice values there.
    fn upper_bound(&self, blocks: &[LatticeBlock]) -> f64 {
        let norm: f64 = self.0.iter().map(|o| o.0).sum();
        self.0
            .iter()
            .zip(blocks)
            .map(|(o, b)| o.0 * b.max)
            .sum::<f64>()
            / norm
    }
}

/// One octave's lattice values over a brick: every lattice point the brick's voxel centres
/// interpolate between, hashed once instead of eight times per voxel.
struct LatticeBlock {
    lo: [i64; 3],
    n: [usize; 3],
    values: Vec<f64>,
    max: f64,
}

impl LatticeBlock {
    /// The block for voxel centres from `centres[a][0]` to `centres[a][1]` (unit-cube
    /// coordinates) at `frequency`.
    fn new(centres: [[f64; 2]; 3], frequency: f64, seed: u64) -> Self {
        // The same floor the noise takes, and multiplication by a positive frequency keeps the
        // order, so every centre's cell lies between these.
        let lo = centres.map(|c| (c[0] * frequency).floor() as i64);
        let hi = centres.map(|c| (c[1] * frequency).floor() as i64 + 1);
        let n: [usize; 3] = std::array::from_fn(|a| (hi[a] - lo[a] + 1) as usize);
        let mut values = Vec::with_capacity(n[0] * n[1] * n[2]);
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    values.push(lattice_value(x, y, z, seed));
                }
            }
        }
        let max = values.iter().copied().fold(0.0, f64::max);
        LatticeBlock { lo, n, values, max }
    }
}

/// Fractal (4-octave) value noise in [0, 1].
pub fn fractal_noise(p: [f64; 3], seed: u64) -> f64 {
    Octaves::fractal(seed).hashed(p)
}

/// A smooth cloud: fractal noise shaped by a soft ball, σ_t in `[0, max_sigma_t]`, zero near the
/// faces of the cube.
pub fn cloud(res: usize, max_sigma_t: f32, seed: u64) -> Result<VoxelGrid, GridError> {
    generate(Shape::Cloud, res, max_sigma_t, seed)
}

/// A multi-octave cloud ([`Shape::OctaveCloud`]), σ_t in `{0} ∪ [0.35, 1] × max_sigma_t`.
pub fn octave_cloud(res: usize, max_sigma_t: f32, seed: u64) -> Result<VoxelGrid, GridError> {
    generate(Shape::OctaveCloud, res, max_sigma_t, seed)
}

/// Octaves of the multi-octave cloud at `res`: base frequency 2 per unit, doubling until the
/// finest period is two voxels.
pub fn octave_count(res: usize) -> i32 {
    let mut octaves = 1;
    while 2usize << octaves <= res / 2 && octaves < 12 {
        octaves += 1;
    }
    octaves
}

/// The distance of `p` from the unit cube's centre.
fn radius(p: [f64; 3]) -> f64 {
    ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2) + (p[2] - 0.5).powi(2)).sqrt()
}

/// The two noise clouds: octaves of value noise shaped by a soft ball, then turned into σ_t.
struct NoiseCloud {
    /// The multi-octave cloud (else the smooth one).
    octave: bool,
    /// Added to the level: 0 for the shape as defined, else chosen for an occupancy.
    bias: f64,
    octaves: Octaves,
    max_sigma_t: f32,
    res: usize,
}

impl NoiseCloud {
    /// The cloud at `res`³; with an `occupancy` (a fraction of the voxels in `(0, 1]`), its
    /// level is shifted so that that fraction of a sample of voxels (at most 64³, spread evenly)
    /// is occupied, so the whole grid's occupancy is close to it.
    fn new(octave: bool, res: usize, max_sigma_t: f32, seed: u64, occupancy: Option<f64>) -> Self {
        let octaves = if octave {
            Octaves::octave_cloud(res, seed)
        } else {
            Octaves::fractal(seed)
        };
        let mut cloud = NoiseCloud {
            octave,
            bias: 0.0,
            octaves,
            max_sigma_t,
            res,
        };
        if let Some(target) = occupancy {
            let stride = res.div_ceil(64);
            let picks: Vec<usize> = (0..res.div_ceil(stride))
                .map(|i| i * stride + stride / 2)
                .filter(|&i| i < res)
                .collect();
            let mut levels = Vec::with_capacity(picks.len().pow(3));
            for &z in &picks {
                for &y in &picks {
                    for &x in &picks {
                        let p = [x, y, z].map(|i| cloud.centre(i));
                        levels.push(cloud.level(cloud.ball(radius(p)), cloud.octaves.hashed(p)));
                    }
                }
            }
            levels.sort_unstable_by(|a, b| b.total_cmp(a));
            let n = levels.len();
            let k = ((target * n as f64).round() as usize).clamp(1, n);
            // The midpoint below the k-th highest level: exactly k samples end up above zero.
            cloud.bias = if k == n {
                1.0 - levels[n - 1]
            } else {
                -0.5 * (levels[k - 1] + levels[k])
            };
        }
        cloud
    }

    /// The unit-cube centre of voxel index `i`.
    fn centre(&self, i: usize) -> f64 {
        (i as f64 + 0.5) * (1.0 / self.res as f64)
    }

    /// The soft ball at distance `r` from the cube's centre.
    fn ball(&self, r: f64) -> f64 {
        (1.0 - r / if self.octave { 0.48 } else { 0.45 }).max(0.0)
    }

    /// How far inside the medium a point with `ball` and `noise` is: > 0 inside. Increasing in
    /// both, which is what lets a brick's bound decide it is empty.
    fn level(&self, ball: f64, noise: f64) -> f64 {
        let level = if self.octave {
            0.8 * ball + 1.6 * (noise - 0.5) - 0.2
        } else {
            1.6 * ball + noise - 1.0
        };
        level + self.bias
    }

    fn sigma(&self, level: f64) -> f32 {
        let max = self.max_sigma_t as f64;
        if self.octave {
            if level <= 0.0 {
                0.0
            } else {
                ((0.35 + 0.65 * (level / 0.25).min(1.0)) * max) as f32
            }
        } else {
            (level.clamp(0.0, 0.5) * 2.0 * max) as f32
        }
    }

    /// σ_t at voxel `v`, hashing the lattice.
    fn at_voxel(&self, v: [usize; 3]) -> f32 {
        let p = v.map(|i| self.centre(i));
        self.sigma(self.level(self.ball(radius(p)), self.octaves.hashed(p)))
    }

    /// Brick `b`'s voxels (the same bits as [`NoiseCloud::at_voxel`]), or `false` when a bound
    /// over the brick shows every voxel is empty. Each octave's lattice is hashed once per
    /// brick.
    fn fill_brick(&self, b: [usize; 3], out: &mut [f32; BRICK_VOXELS]) -> bool {
        let ranges: [std::ops::Range<usize>; 3] =
            std::array::from_fn(|a| b[a] * BRICK..((b[a] + 1) * BRICK).min(self.res));
        let centres = ranges
            .clone()
            .map(|r| [self.centre(r.start), self.centre(r.end - 1)]);
        let blocks: Vec<LatticeBlock> = self
            .octaves
            .0
            .iter()
            .map(|&(_, frequency, seed)| LatticeBlock::new(centres, frequency, seed))
            .collect();
        let nearest = centres.map(|[lo, hi]| {
            let d = 0.5f64.clamp(lo, hi) - 0.5;
            d * d
        });
        let r_min = (nearest[0] + nearest[1] + nearest[2]).sqrt();
        // Values are O(1) and rounded at ~1e-16: the margin keeps the bound conservative.
        let bound = self.level(self.ball(r_min), self.octaves.upper_bound(&blocks));
        if bound < -1e-9 {
            return false;
        }
        // Per octave and axis, each voxel's lattice cell (from the block's corner) and its
        // smoothstep weight, as `value_noise` computes them; the axes are independent.
        let axes: Vec<[Vec<(usize, f64)>; 3]> = self
            .octaves
            .0
            .iter()
            .zip(&blocks)
            .map(|(&(_, frequency, _), block)| {
                std::array::from_fn(|a| {
                    ranges[a]
                        .clone()
                        .map(|i| {
                            let q = self.centre(i) * frequency;
                            let cell = q.floor() as i64;
                            let t = q - cell as f64;
                            ((cell - block.lo[a]) as usize, t * t * (3.0 - 2.0 * t))
                        })
                        .collect()
                })
            })
            .collect();
        let squares = ranges.clone().map(|r| {
            r.map(|i| (self.centre(i) - 0.5).powi(2))
                .collect::<Vec<f64>>()
        });
        out.fill(0.0);
        for (lz, z) in ranges[2].clone().enumerate() {
            for (ly, y) in ranges[1].clone().enumerate() {
                for (lx, x) in ranges[0].clone().enumerate() {
                    let r = (squares[0][lx] + squares[1][ly] + squares[2][lz]).sqrt();
                    let (mut sum, mut norm) = (0.0, 0.0);
                    for ((&(amplitude, _, _), block), axis) in
                        self.octaves.0.iter().zip(&blocks).zip(&axes)
                    {
                        let (cx, fx) = axis[0][lx];
                        let (cy, fy) = axis[1][ly];
                        let (cz, fz) = axis[2][lz];
                        let [gx, gy, gz] = [[1.0 - fx, fx], [1.0 - fy, fy], [1.0 - fz, fz]];
                        let (row, plane) = (block.n[0], block.n[0] * block.n[1]);
                        let base = cz * plane + cy * row + cx;
                        let mut acc = 0.0;
                        for corner in 0..8 {
                            let (dx, dy, dz) = (corner & 1, (corner >> 1) & 1, corner >> 2);
                            let w = gx[dx] * gy[dy] * gz[dz];
                            acc += w * block.values[base + dz * plane + dy * row + dx];
                        }
                        sum += amplitude * acc;
                        norm += amplitude;
                    }
                    out[((z % BRICK) * BRICK + y % BRICK) * BRICK + x % BRICK] =
                        self.sigma(self.level(self.ball(r), sum / norm));
                }
            }
        }
        true
    }
}

/// Fills brick `b`'s voxels (x fastest), or returns `false` when it is known empty.
type BrickFunction = dyn Fn([usize; 3], &mut [f32; BRICK_VOXELS]) -> bool + Sync;

/// The grid of [`generate`] as a sparse grid, built brick by brick (8³, in parallel) without a
/// dense array, so its size is bounded by [`crate::sparse::MAX_BRICKS`] and the memory its
/// occupied bricks take, not by [`crate::MAX_VOXELS`]. The noise clouds skip the bricks a bound
/// shows empty. `Random` draws from every voxel at once, so it is built dense first (within
/// [`crate::MAX_VOXELS`] and the budget).
pub fn generate_sparse(
    shape: Shape,
    res: usize,
    sigma_t: f32,
    seed: u64,
    occupancy: Option<f64>,
) -> Result<SparseGrid, SparseError> {
    use rayon::prelude::*;
    validate_sigma(sigma_t)?;
    validate_occupancy(shape, occupancy)?;
    if sigma_t == 0.0 {
        // Every shape is σ_t · (something in [0, 1]): all empty.
        return Ok(SparseBuilder::new([res; 3], Bounds::unit(), [0; 3])?.finish());
    }
    let brick: Box<BrickFunction> = match shape {
        Shape::Cloud | Shape::OctaveCloud => {
            let octave = shape == Shape::OctaveCloud;
            let cloud = NoiseCloud::new(octave, res, sigma_t, seed, occupancy);
            Box::new(move |b, out| cloud.fill_brick(b, out))
        }
        Shape::Random => {
            let fill = occupancy.unwrap_or(RANDOM_FILL);
            return SparseGrid::from_dense(&random_occupancy(res, fill, sigma_t, seed)?);
        }
        _ => {
            let f = shape_function(shape, res, sigma_t, seed, None)
                .expect("every shape but Random is a function of the voxel");
            Box::new(move |b, out| {
                out.fill(0.0);
                for (n, v) in out.iter_mut().enumerate() {
                    let local = [n % BRICK, (n / BRICK) % BRICK, n / (BRICK * BRICK)];
                    let voxel: [usize; 3] = std::array::from_fn(|a| b[a] * BRICK + local[a]);
                    if voxel.iter().all(|&i| i < res) {
                        *v = f(voxel);
                    }
                }
                true
            })
        }
    };
    let mut builder = SparseBuilder::new([res; 3], Bounds::unit(), [0; 3])?;
    let [nx, ny, nz] = builder.bricks_per_axis();
    for bz in 0..nz {
        let slab: Vec<(usize, Box<[f32; BRICK_VOXELS]>)> = (0..nx * ny)
            .into_par_iter()
            .filter_map(|i| {
                let mut values = Box::new([0.0f32; BRICK_VOXELS]);
                brick([i % nx, i / nx, bz], &mut values).then_some((i, values))
            })
            .collect();
        for (i, values) in slab {
            builder.insert([i % nx, i / nx, bz], &values)?;
        }
    }
    Ok(builder.finish())
}

/// Exactly `round(fill_fraction · res³)` occupied voxels at random positions, σ_t uniform in
/// `(0, max_sigma_t]` (1/world units).
pub fn random_occupancy(
    res: usize,
    fill_fraction: f64,
    max_sigma_t: f32,
    seed: u64,
) -> Result<VoxelGrid, GridError> {
    let n = checked_voxel_count([res; 3])?;
    validate_sigma(max_sigma_t)?;
    let fill = if fill_fraction.is_finite() {
        fill_fraction.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let occupied = (fill * n as f64).round() as usize;
    let mut rng = SplitMix64::new(seed);
    // Partial Fisher–Yates: the first `occupied` entries are a uniform random subset.
    let mut order: Vec<u32> = (0..n as u32).collect();
    for i in 0..occupied {
        let j = i + rng.below((n - i) as u64) as usize;
        order.swap(i, j);
    }
    let mut sigma_t = vec![0.0f32; n];
    for &v in &order[..occupied] {
        sigma_t[v as usize] = ((1.0 - rng.next_f64()) * max_sigma_t as f64) as f32;
    }
    VoxelGrid::new([res; 3], Bounds::unit(), sigma_t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_volume_approaches_the_analytic_one() {
        let g = sphere(64, 1.0).unwrap();
        let volume = g.occupied_count() as f64 / 64f64.powi(3);
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.4f64.powi(3);
        assert!((volume - exact).abs() / exact < 0.01, "{volume} vs {exact}");
    }

    #[test]
    fn torus_volume_approaches_the_analytic_one() {
        let g = torus(96, 1.0).unwrap();
        let volume = g.occupied_count() as f64 / 96f64.powi(3);
        let exact = 2.0 * std::f64::consts::PI.powi(2) * 0.3 * 0.12f64.powi(2);
        assert!((volume - exact).abs() / exact < 0.02, "{volume} vs {exact}");
    }

    #[test]
    fn menger_at_27_has_20_cubed_voxels() {
        // Level 3 at 27³: 20³ of the 27³ voxels remain.
        assert_eq!(menger(27, 1.0).unwrap().occupied_count(), 8000);
        assert_eq!(menger(3, 1.0).unwrap().occupied_count(), 20);
    }

    #[test]
    fn random_occupancy_is_exact_seeded_and_in_range() {
        let a = random_occupancy(10, 0.25, 5.0, 7).unwrap();
        assert_eq!(a.occupied_count(), 250);
        let (lo, hi) = a.occupied_sigma_range().unwrap();
        assert!(lo > 0.0 && hi <= 5.0);
        assert_eq!(a, random_occupancy(10, 0.25, 5.0, 7).unwrap());
        assert_ne!(a, random_occupancy(10, 0.25, 5.0, 8).unwrap());
    }

    #[test]
    fn cloud_is_smooth_seeded_and_bounded() {
        let a = cloud(32, 10.0, 3).unwrap();
        assert_eq!(a, cloud(32, 10.0, 3).unwrap());
        assert_ne!(a, cloud(32, 10.0, 4).unwrap());
        let (lo, hi) = a.sigma_range();
        assert!(lo == 0.0 && hi <= 10.0 && hi > 5.0, "{lo} {hi}");
        let fill = a.occupied_count() as f64 / 32f64.powi(3);
        assert!((0.05..0.6).contains(&fill), "fill {fill}");
        // Faces of the cube are empty.
        assert_eq!(a.sigma_at([0, 16, 16]), 0.0);
    }

    #[test]
    fn generators_reject_bad_arguments() {
        assert!(matches!(
            sphere(0, 1.0),
            Err(GridError::ZeroResolution { .. })
        ));
        assert!(matches!(
            sphere(100_000, 1.0),
            Err(GridError::TooManyVoxels { .. })
        ));
        assert!(matches!(
            cloud(4, f32::NAN, 0),
            Err(GridError::InvalidSigmaValue { .. })
        ));
        assert!(matches!(
            random_occupancy(4, 0.5, -1.0, 0),
            Err(GridError::InvalidSigmaValue { value: -1.0 })
        ));
    }

    #[test]
    fn sparse_generation_gives_the_voxels_of_the_voxel_function() {
        // The brick path hashes each octave's lattice once per brick and skips bricks by a
        // bound; the dense path hashes at every voxel. Resolutions off the brick size too.
        for (shape, res) in [
            (Shape::OctaveCloud, 64),
            (Shape::OctaveCloud, 45),
            (Shape::Cloud, 37),
            (Shape::Sphere, 20),
            (Shape::Torus, 9),
            (Shape::Menger, 27),
            (Shape::Random, 11),
        ] {
            let sparse = generate_sparse(shape, res, 4.0, 3, None).unwrap();
            let dense = generate(shape, res, 4.0, 3).unwrap();
            assert_eq!(sparse.to_dense().unwrap(), dense, "{shape:?} at {res}");
        }
        // The bound skipped bricks: the 64³ cloud has empty bricks inside its ball's box too.
        let cloud = generate_sparse(Shape::OctaveCloud, 64, 4.0, 3, None).unwrap();
        assert!(cloud.occupied_bricks() < 512, "{}", cloud.occupied_bricks());
        // With an occupancy, the shifted cloud is the same on both paths, near the target.
        for (shape, target) in [(Shape::OctaveCloud, 0.05), (Shape::Cloud, 0.6)] {
            let sparse = generate_sparse(shape, 48, 2.0, 9, Some(target)).unwrap();
            let f = voxel_function(shape, 48, 2.0, 9, Some(target))
                .unwrap()
                .unwrap();
            let dense = VoxelGrid::from_fn([48; 3], Bounds::unit(), f).unwrap();
            assert_eq!(sparse.to_dense().unwrap(), dense, "{shape:?}");
            let fill = dense.occupied_count() as f64 / 48f64.powi(3);
            assert!(
                (fill - target).abs() < 0.02,
                "{shape:?}: {fill} for {target}"
            );
        }
        assert!(matches!(
            generate_sparse(Shape::Sphere, 8, 1.0, 0, Some(0.5)),
            Err(SparseError::Grid(GridError::InvalidOccupancy { .. }))
        ));
        assert!(matches!(
            generate_sparse(Shape::Cloud, 8, 1.0, 0, Some(0.0)),
            Err(SparseError::Grid(GridError::InvalidOccupancy { .. }))
        ));
    }

    #[test]
    fn sparse_generation_is_bounded_by_bricks_not_voxels() {
        // 2048³ is over MAX_VOXELS as a dense array; its brick table alone is 64 MiB, and an
        // empty grid (σ_t 0) needs nothing more.
        let g = generate_sparse(Shape::Sphere, 2048, 0.0, 0, None).unwrap();
        assert_eq!(g.resolution(), [2048; 3]);
        assert_eq!(g.occupied_bricks(), 0);
    }

    #[test]
    fn written_shapes_are_the_generated_ones() {
        let d = std::env::temp_dir().join(format!("voxtau-generate-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        for shape in Shape::ALL {
            let p = d.join(format!("{}.vol", shape.name()));
            let summary = write_generated(&p, shape, 9, 3.0, 5, None).unwrap();
            let want = generate(shape, 9, 3.0, 5).unwrap();
            assert_eq!(crate::io::read_vol(&p).unwrap(), want, "{shape:?}");
            assert_eq!(summary, crate::GridSummary::of(&want));
            // A .vdb holds the active box: the same voxels where σ_t > 0.
            let p = d.join(format!("{}.vdb", shape.name()));
            let summary = write_generated(&p, shape, 20, 3.0, 5, None).unwrap();
            let want = generate(shape, 20, 3.0, 5).unwrap();
            assert_eq!(summary, crate::GridSummary::of(&want), "{shape:?}");
            let back = crate::io::vdb::read_vdb(&p, None).unwrap();
            let sum = |g: &VoxelGrid| g.sigma_t().iter().map(|&s| s as f64).sum::<f64>();
            assert_eq!(back.occupied_count(), want.occupied_count(), "{shape:?}");
            assert_eq!(sum(&back), sum(&want), "{shape:?}");
        }
        assert!(matches!(
            write_generated(&d.join("x.vol"), Shape::Cloud, 0, 1.0, 0, None),
            Err(crate::io::IoError::Grid {
                source: GridError::ZeroResolution { .. },
                ..
            })
        ));
    }
}
