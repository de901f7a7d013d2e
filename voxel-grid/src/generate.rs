//! Seeded procedural grids that need no files: sphere, torus, Menger sponge, a smooth-noise cloud
//! and random occupancy.
//!
//! All shapes fill the unit cube `[0, 1]³` at N³ voxels and are decided at voxel centres, so the same
//! shape at another resolution is the same continuous object sampled more finely. Randomness comes
//! from [`crate::random::SplitMix64`] seeded by the caller: the same seed gives the same grid on every machine.

use crate::random::{SplitMix64, mix64};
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
    match voxel_function(shape, res, sigma_t, seed)? {
        Some(f) => VoxelGrid::from_fn([res; 3], Bounds::unit(), f),
        None => random_occupancy(res, 0.3, sigma_t, seed),
    }
}

/// Writes `generate(shape, res, sigma_t, seed)` to `path` (`.vol` or `.npy`), returning its
/// summary. Every shape but `Random` is a function of the voxel alone and is written a z-slice at
/// a time, so a 1024³ grid needs a few MiB; `Random` draws a permutation of all voxels and is
/// built in memory, within the budget.
pub fn write_generated(
    path: &std::path::Path,
    shape: Shape,
    res: usize,
    sigma_t: f32,
    seed: u64,
) -> Result<crate::GridSummary, crate::io::IoError> {
    let grid_error = |source| crate::io::IoError::Grid {
        path: path.to_owned(),
        source,
    };
    match voxel_function(shape, res, sigma_t, seed).map_err(grid_error)? {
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
            let grid = random_occupancy(res, 0.3, sigma_t, seed).map_err(grid_error)?;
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
) -> Result<Option<Box<dyn Fn([usize; 3]) -> f32 + Sync>>, GridError> {
    checked_voxel_count([res; 3])?;
    validate_sigma(sigma_t)?;
    Ok(match shape {
        Shape::Sphere => Some(solid(res, sigma_t, |p| (p - 0.5).length_squared() <= 0.16)),
        Shape::Torus => Some(solid(res, sigma_t, |p| {
            let q = p - 0.5;
            let ring = (q.x * q.x + q.y * q.y).sqrt() - 0.3;
            ring * ring + q.z * q.z <= 0.12 * 0.12
        })),
        Shape::Menger => Some(solid(res, sigma_t, menger_inside(res))),
        Shape::Cloud => Some(cloud_function(res, sigma_t, seed)),
        Shape::OctaveCloud => Some(octave_cloud_function(res, sigma_t, seed)),
        Shape::Random => None,
    })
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

/// Fractal (4-octave) value noise in [0, 1].
pub fn fractal_noise(p: [f64; 3], seed: u64) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    for octave in 0..4 {
        let amplitude = 0.5f64.powi(octave);
        sum +=
            amplitude * value_noise(p, 3.0 * 2f64.powi(octave), seed.wrapping_add(octave as u64));
        norm += amplitude;
    }
    sum / norm
}

/// A smooth cloud: fractal noise shaped by a soft ball, σ_t in `[0, max_sigma_t]`, zero near the
/// faces of the cube.
pub fn cloud(res: usize, max_sigma_t: f32, seed: u64) -> Result<VoxelGrid, GridError> {
    generate(Shape::Cloud, res, max_sigma_t, seed)
}

/// The cloud's σ_t as a function of the voxel.
fn cloud_function(
    res: usize,
    max_sigma_t: f32,
    seed: u64,
) -> Box<dyn Fn([usize; 3]) -> f32 + Sync> {
    let inv = 1.0 / res as f64;
    Box::new(move |[x, y, z]| {
        let p = [x, y, z].map(|i| (i as f64 + 0.5) * inv);
        let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2) + (p[2] - 0.5).powi(2)).sqrt();
        let ball = (1.0 - r / 0.45).max(0.0);
        let density = (1.6 * ball + fractal_noise(p, seed) - 1.0).clamp(0.0, 0.5) * 2.0;
        (density * max_sigma_t as f64) as f32
    })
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

/// The multi-octave cloud's σ_t as a function of the voxel.
fn octave_cloud_function(
    res: usize,
    max_sigma_t: f32,
    seed: u64,
) -> Box<dyn Fn([usize; 3]) -> f32 + Sync> {
    let inv = 1.0 / res as f64;
    let octaves = octave_count(res);
    Box::new(move |[x, y, z]| {
        let p = [x, y, z].map(|i| (i as f64 + 0.5) * inv);
        let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2) + (p[2] - 0.5).powi(2)).sqrt();
        let ball = (1.0 - r / 0.48).max(0.0);
        let (mut sum, mut norm) = (0.0, 0.0);
        for octave in 0..octaves {
            let amplitude = 0.7f64.powi(octave);
            let frequency = 2.0 * 2f64.powi(octave);
            sum += amplitude * value_noise(p, frequency, seed.wrapping_add(0x0c7a + octave as u64));
            norm += amplitude;
        }
        let v = 0.8 * ball + 1.6 * (sum / norm - 0.5) - 0.2;
        if v <= 0.0 {
            0.0
        } else {
            ((0.35 + 0.65 * (v / 0.25).min(1.0)) * max_sigma_t as f64) as f32
        }
    })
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
    fn written_shapes_are_the_generated_ones() {
        let d = std::env::temp_dir().join(format!("voxtau-generate-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        for shape in Shape::ALL {
            let p = d.join(format!("{}.vol", shape.name()));
            let summary = write_generated(&p, shape, 9, 3.0, 5).unwrap();
            let want = generate(shape, 9, 3.0, 5).unwrap();
            assert_eq!(crate::io::read_vol(&p).unwrap(), want, "{shape:?}");
            assert_eq!(summary, crate::GridSummary::of(&want));
        }
        assert!(matches!(
            write_generated(&d.join("x.vol"), Shape::Cloud, 0, 1.0, 0),
            Err(crate::io::IoError::Grid {
                source: GridError::ZeroResolution { .. },
                ..
            })
        ));
    }
}
