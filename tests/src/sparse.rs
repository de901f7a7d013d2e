//! Random sparse grids and rays through them, for the tests that compare what holds a grid
//! (dense, sparse, a `.vtx` file) bit for bit.

use ground_truth::{DVec3, Ray, Throughput};
use proptest::prelude::*;
use voxel_grid::random::SplitMix64;
use voxel_grid::sparse::{BRICK_VOXELS, SparseBuilder, SparseGrid};
use voxel_grid::{Bounds, Vec3};

/// A sparse grid of `res` voxels over a box that is not dyadic: random bricks (a fraction
/// `fill` of them, each with empty voxels, the others drawn by `value`), constant tiles (boxes
/// of voxels, some cut by the grid's edge or not on brick boundaries), at lattice phase `phase`.
pub fn sparse_grid(
    res: [usize; 3],
    phase: [usize; 3],
    fill: f64,
    tiles: usize,
    seed: u64,
    mut value: impl FnMut(&mut SplitMix64) -> f32,
) -> SparseGrid {
    let mut rng = SplitMix64::new(seed);
    let lo = Vec3::new(-0.3, 0.7, 1.1);
    let hi = lo + Vec3::new(res[0] as f32, res[1] as f32, res[2] as f32) * 0.137;
    let mut b = SparseBuilder::new(res, Bounds::new(lo, hi).unwrap(), phase).unwrap();
    let [nx, ny, nz] = b.bricks_per_axis();
    for bz in 0..nz {
        for by in 0..ny {
            for bx in 0..nx {
                if rng.next_f64() >= fill {
                    continue;
                }
                let mut values = [0.0f32; BRICK_VOXELS];
                for v in values.iter_mut() {
                    if rng.next_f64() < 0.6 {
                        *v = value(&mut rng);
                    }
                }
                b.insert([bx, by, bz], &values).unwrap();
            }
        }
    }
    for _ in 0..tiles {
        let region = std::array::from_fn(|a| {
            let start = rng.below(res[a] as u64) as usize;
            start..start + 1 + rng.below(res[a] as u64 + 8) as usize
        });
        b.fill(region, [1.5f32, 0.75, 4.0][rng.below(3) as usize])
            .unwrap();
    }
    b.finish()
}

/// What [`sparse_grid`] draws a grid from, as property tests vary it: the resolution (1–39
/// voxels per axis), the lattice phase, the fraction of random bricks, the constant tiles and the
/// seed.
#[derive(Debug, Clone)]
pub struct GridDraw {
    pub res: [usize; 3],
    pub phase: [usize; 3],
    pub fill: f64,
    pub tiles: usize,
    pub seed: u64,
}

/// The strategy of [`GridDraw`]s.
pub fn grid_draws() -> impl Strategy<Value = GridDraw> {
    (
        prop::array::uniform3(1usize..40),
        prop::array::uniform3(0usize..8),
        0.0f64..0.9,
        0usize..4,
        any::<u64>(),
    )
        .prop_map(|(res, phase, fill, tiles, seed)| GridDraw {
            res,
            phase,
            fill,
            tiles,
            seed,
        })
}

impl GridDraw {
    /// The grid drawn, its voxels' values from `value`.
    pub fn grid(&self, value: impl FnMut(&mut SplitMix64) -> f32) -> SparseGrid {
        sparse_grid(
            self.res, self.phase, self.fill, self.tiles, self.seed, value,
        )
    }
}

/// `count` rays between random points of a box a fifth larger than the grid's on each side,
/// every fifth one along an axis.
pub fn rays(grid: &SparseGrid, count: usize, seed: u64) -> Vec<Ray> {
    let mut rng = SplitMix64::new(seed);
    let (lo, ext) = (grid.bounds().min(), grid.bounds().extent());
    (0..count)
        .filter_map(|i| {
            let p = |rng: &mut SplitMix64| {
                lo + ext
                    * DVec3::new(
                        rng.next_f64() * 1.4 - 0.2,
                        rng.next_f64() * 1.4 - 0.2,
                        rng.next_f64() * 1.4 - 0.2,
                    )
            };
            let (o, target) = (p(&mut rng), p(&mut rng));
            let mut d = target - o;
            if i % 5 == 0 {
                d = DVec3::ZERO;
                d[i % 3] = if i % 2 == 0 { 1.0 } else { -1.0 };
            }
            Ray::new(o, d).ok()
        })
        .collect()
}

/// What a ray carries, as bits: τ, optical depth and the occlusion flag (the count of voxels
/// visited depends on how the walk skips).
pub fn answer(t: &Throughput) -> (u64, u64, bool) {
    (t.tau.to_bits(), t.optical_depth.to_bits(), t.occluded)
}
