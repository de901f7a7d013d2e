//! The optical depth of a ray through a grid in exact rational arithmetic: the reference the
//! tracer's exactness claims are checked against (the voxel a coordinate lies in, rays from far
//! away).
//!
//! Every input is a double (origin, direction, bounds) or a float (σ_t), so every input is an
//! exact rational. The ray `o + s·d` (`s ≥ 0`, the direction as given, not normalised) crosses
//! the voxel planes `lo + k·(hi − lo)/n` at rational parameters; between consecutive crossings
//! it is inside one voxel, found exactly from the midpoint. The sum `Σ σ·Δs` is exact; only the
//! final conversion to f64 and the factor `|d|` (irrational in general) round, once each.
//!
//! A point exactly on a plane of an axis the ray does not move along belongs to the voxel above
//! the plane (the last voxel at the box's upper face), the tracer's convention.

use num_bigint::BigInt;
use num_rational::BigRational;
use num_traits::{ToPrimitive, Zero};
use voxel_grid::random::SplitMix64;
use voxel_grid::{Bounds, Vec3, VoxelGrid};

fn r(v: f64) -> BigRational {
    BigRational::from_float(v).expect("finite inputs")
}

/// The optical depth (world units × 1/world units) of the ray from `origin` along `direction`
/// (any length, not zero) through `grid`, exactly up to the final rounding, and whether it
/// crossed medium over a positive length.
pub fn rational_optical_depth(
    grid: &VoxelGrid,
    origin: [f64; 3],
    direction: [f64; 3],
) -> (f64, bool) {
    let res = grid.resolution();
    let lo: [BigRational; 3] = std::array::from_fn(|a| r(grid.bounds().min()[a]));
    let hi: [BigRational; 3] = std::array::from_fn(|a| r(grid.bounds().max()[a]));
    let o: [BigRational; 3] = std::array::from_fn(|a| r(origin[a]));
    let d: [BigRational; 3] = std::array::from_fn(|a| r(direction[a]));
    let plane = |a: usize, k: usize| -> BigRational {
        &lo[a] + (&hi[a] - &lo[a]) * BigRational::new(BigInt::from(k), BigInt::from(res[a]))
    };
    // The cell of coordinate x along axis a (x inside [lo, hi]); on a plane, the cell above.
    let cell = |a: usize, x: &BigRational| -> usize {
        let n = res[a];
        let scaled = (x - &lo[a]) * BigRational::from_integer(BigInt::from(n)) / (&hi[a] - &lo[a]);
        let k = scaled.floor().to_integer().to_i64().expect("a cell index");
        k.clamp(0, n as i64 - 1) as usize
    };
    // The part of the line inside the box, s ∈ [s0, s1], s ≥ 0.
    let mut s0 = BigRational::zero();
    let mut s1: Option<BigRational> = None;
    for a in 0..3 {
        if d[a].is_zero() {
            if o[a] < lo[a] || o[a] > hi[a] {
                return (0.0, false);
            }
            continue;
        }
        let (t_lo, t_hi) = ((&lo[a] - &o[a]) / &d[a], (&hi[a] - &o[a]) / &d[a]);
        let (near, far) = if t_lo < t_hi {
            (t_lo, t_hi)
        } else {
            (t_hi, t_lo)
        };
        if near > s0 {
            s0 = near;
        }
        s1 = Some(match s1 {
            Some(s) if s < far => s,
            _ => far,
        });
    }
    let s1 = s1.expect("a direction that is not zero");
    if s1 <= s0 {
        return (0.0, false);
    }
    let mut times = vec![s0.clone(), s1.clone()];
    for a in 0..3 {
        if d[a].is_zero() {
            continue;
        }
        for k in 0..=res[a] {
            let s = (plane(a, k) - &o[a]) / &d[a];
            if s > s0 && s < s1 {
                times.push(s);
            }
        }
    }
    times.sort();
    times.dedup();
    let mut sum = BigRational::zero();
    let two = BigRational::from_integer(BigInt::from(2));
    for pair in times.windows(2) {
        let middle = (&pair[0] + &pair[1]) / &two;
        let voxel: [usize; 3] = std::array::from_fn(|a| cell(a, &(&o[a] + &d[a] * &middle)));
        let sigma = grid.sigma_at(voxel);
        if sigma > 0.0 {
            sum += r(sigma as f64) * (&pair[1] - &pair[0]);
        }
    }
    let length = {
        let scale = direction.iter().fold(0.0f64, |m, c| m.max(c.abs()));
        let scaled = direction.map(|c| c / scale);
        scale * (scaled[0] * scaled[0] + scaled[1] * scaled[1] + scaled[2] * scaled[2]).sqrt()
    };
    let od = sum.to_f64().expect("a finite sum") * length;
    (od, !sum.is_zero())
}

/// A grid of `res` voxels over f32 bounds that are not dyadic, σ_t random with empty voxels.
pub fn grid_with(res: [usize; 3], lo: [f32; 3], extent: [f32; 3], seed: u64) -> VoxelGrid {
    let hi: [f32; 3] = std::array::from_fn(|a| lo[a] + extent[a]);
    let bounds = Bounds::new(Vec3::from_array(lo), Vec3::from_array(hi)).unwrap();
    let mut rng = SplitMix64::new(seed);
    VoxelGrid::from_fn(res, bounds, |_| {
        if rng.next_f64() < 0.3 {
            0.0
        } else {
            (0.1 + 5.0 * rng.next_f64()) as f32
        }
    })
    .unwrap()
}

/// The f64 nearest to voxel plane `k` of axis `a`, moved by `ulps` units in the last place.
pub fn plane_coordinate(grid: &VoxelGrid, a: usize, k: usize, ulps: i32) -> f64 {
    let b = grid.bounds();
    let n = grid.resolution()[a] as f64;
    let mut x = b.min()[a] + (b.max()[a] - b.min()[a]) * (k as f64 / n);
    for _ in 0..ulps.abs() {
        x = if ulps > 0 { x.next_up() } else { x.next_down() };
    }
    x
}
