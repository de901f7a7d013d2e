//! Ray geometry on a fixed reference lattice over the unit cube, and the linear algebra built on it.
//!
//! A ray's optical depth through a grid is `ℓ · σ`, where `ℓ` holds the ray's chord length in every
//! cell. The chord model ([`crate::model::Readout::Chord`]) stores each volume as a code on an
//! `L³` lattice and reads it with the exact `ℓ` of the query ray, so ray geometry is computed, not
//! learned. This module provides:
//!
//! - [`chords`]: the exact chord lengths of a ray through an `L³` lattice (the walk of
//!   [`ground_truth::lattice`], which the compositor's brick walk shares);
//! - [`ray_moment`]: the second moment `E[ℓ ℓᵀ]` of the chord vectors under the dataset's query
//!   distribution;
//! - [`optimal_coarsening`]: the linear map from a `(2L)³` grid to an `L³` code that minimises the
//!   mean squared optical-depth error of the `L³` reading for any grid statistics (derivation on
//!   the function) — exact on grids that are already `L³`, and the least-squares "aggregation
//!   beyond the mean" for finer grids;
//! - [`symmetric_eigen`]: a cyclic Jacobi eigensolver, for the information floor of a D-number code.

use ground_truth::DVec3;
use ground_truth::lattice::{Lattice, Segment};

/// At most this many cells per axis for [`chords`].
pub const MAX_LATTICE: usize = 64;

/// The chord length (world units of the unit cube) of the ray from `entry` along the unit vector
/// `dir` in every cell of the `l³` lattice over `[0, 1]³` that it crosses over a positive length,
/// in ray order, cells indexed `x + l·(y + l·z)`. `out` is cleared first. A ray that misses the
/// cube leaves it empty.
pub fn chords(entry: DVec3, dir: DVec3, l: usize, out: &mut Vec<(u32, f64)>) {
    assert!((1..=MAX_LATTICE).contains(&l), "lattice {l} out of range");
    thread_local! {
        static SEGMENTS: std::cell::RefCell<Vec<Segment>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    SEGMENTS.with_borrow_mut(|segments| {
        Lattice::unit(l).segments(entry, dir, f64::INFINITY, segments);
        out.clear();
        out.extend(segments.iter().map(|s| (s.cell as u32, s.t1 - s.t0)));
    });
}

/// The chords through the `l³` lattice over `[0, 1]³` of a uniformly random line through the
/// cube — isotropic direction, uniform over the cube's shadow perpendicular to it (the measure of
/// lines that cross a convex body) — drawn again until it crosses a cell over a positive length.
pub fn random_line(r: &mut voxel_grid::random::SplitMix64, l: usize) -> Vec<(u32, f64)> {
    let mut out = Vec::new();
    loop {
        let z = 2.0 * r.next_f64() - 1.0;
        let a = std::f64::consts::TAU * r.next_f64();
        let s = (1.0 - z * z).max(0.0).sqrt();
        let d = DVec3::new(s * a.cos(), s * a.sin(), z);
        let u = d
            .cross(if d.x.abs() < 0.9 { DVec3::X } else { DVec3::Y })
            .normalize();
        let v = d.cross(u);
        let half = 0.5 * 3f64.sqrt();
        let p = DVec3::splat(0.5)
            + u * (half * (2.0 * r.next_f64() - 1.0))
            + v * (half * (2.0 * r.next_f64() - 1.0));
        chords(p - 2.0 * d, d, l, &mut out);
        if !out.is_empty() {
            return out;
        }
    }
}

/// `E[ℓ ℓᵀ]` (row-major, `l³ × l³`) over `samples` rays of the dataset's query distribution
/// ([`crate::dataset::random_query`]) drawn from `seed`.
pub fn ray_moment(l: usize, samples: usize, seed: u64) -> Vec<f64> {
    let cells = l * l * l;
    let mut moment = vec![0.0f64; cells * cells];
    let mut rng = voxel_grid::random::SplitMix64::new(seed);
    let mut ell = Vec::new();
    for _ in 0..samples {
        let q = crate::dataset::random_query(&mut rng);
        let ray = q.ray();
        chords(ray.origin(), ray.direction(), l, &mut ell);
        for &(i, li) in &ell {
            for &(j, lj) in &ell {
                moment[i as usize * cells + j as usize] += li * lj;
            }
        }
    }
    let scale = 1.0 / samples.max(1) as f64;
    moment.iter_mut().for_each(|m| *m *= scale);
    moment
}

/// The index in the `(2l)³` lattice of fine cell `(fx, fy, fz)`, and of its parent in the `l³`
/// lattice.
fn fine_and_coarse(l: usize, f: [usize; 3]) -> (usize, usize) {
    let m = 2 * l;
    (
        f[0] + m * (f[1] + m * f[2]),
        f[0] / 2 + l * (f[1] / 2 + l * (f[2] / 2)),
    )
}

/// The `l³ × (2l)³` matrix `P` (row-major) that turns a `(2l)³` grid `σ` into the `l³` code whose
/// chord reading `ℓ_coarse · Pσ` best predicts the fine optical depth `ℓ_fine · σ` in mean square,
/// given the fine ray moment `C = E[ℓ ℓᵀ]` (from [`ray_moment`] with `2l`).
///
/// With `B` the fine-to-coarse membership matrix, `ℓ_coarse = Bᵀ ℓ_fine` exactly (a coarse cell's
/// chord is the sum of its children's), so the error is `ℓᵀ(I − BP)σ` and its mean square is
/// `tr((I − BP)ᵀ C (I − BP) E[σσᵀ])`. Setting the gradient in `P` to zero gives
/// `P = (BᵀCB)⁻¹ BᵀC` whatever the grid statistics `E[σσᵀ]` (when full rank). On a grid that is
/// already coarse, `σ = Bσ_c`, it returns `σ_c` exactly; `P` is the block mean when `C` is a
/// multiple of the identity, and otherwise corrects the mean for how rays correlate cells.
pub fn optimal_coarsening(l: usize, fine_moment: &[f64]) -> Vec<f64> {
    let (coarse, fine) = (l * l * l, 8 * l * l * l);
    assert_eq!(fine_moment.len(), fine * fine, "moment of a (2l)³ lattice");
    let m = 2 * l;
    let mut parent = vec![0usize; fine];
    for z in 0..m {
        for y in 0..m {
            for x in 0..m {
                let (f, c) = fine_and_coarse(l, [x, y, z]);
                parent[f] = c;
            }
        }
    }
    // R = BᵀC (coarse × fine) and M = BᵀCB (coarse × coarse).
    let mut r = vec![0.0f64; coarse * fine];
    for f1 in 0..fine {
        let c = parent[f1];
        for f2 in 0..fine {
            r[c * fine + f2] += fine_moment[f1 * fine + f2];
        }
    }
    let mut mm = vec![0.0f64; coarse * coarse];
    for c in 0..coarse {
        for f in 0..fine {
            mm[c * coarse + parent[f]] += r[c * fine + f];
        }
    }
    // Solve M·P = R column by column with a Cholesky factorisation (M is symmetric positive
    // definite: every coarse cell is crossed by some ray).
    let chol = cholesky(&mm, coarse).expect("the coarse ray moment is positive definite");
    let mut p = vec![0.0f64; coarse * fine];
    let mut col = vec![0.0f64; coarse];
    for f in 0..fine {
        for c in 0..coarse {
            col[c] = r[c * fine + f];
        }
        cholesky_solve(&chol, coarse, &mut col);
        for c in 0..coarse {
            p[c * fine + f] = col[c];
        }
    }
    p
}

/// The lower Cholesky factor of the `n × n` symmetric matrix `a`, or `None` if it is not
/// positive definite.
fn cholesky(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if s <= 0.0 {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    Some(l)
}

fn cholesky_solve(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Eigenvalues (descending) and eigenvectors (row `k` of the second result is the `k`-th unit
/// eigenvector) of the `n × n` symmetric matrix `a`, by cyclic Jacobi rotations until the
/// off-diagonal mass falls below 1e-14 of the total.
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(a.len(), n * n);
    let mut m = a.to_vec();
    let mut v = vec![0.0f64; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let total: f64 = m.iter().map(|x| x * x).sum::<f64>().max(f64::MIN_POSITIVE);
    for _sweep in 0..64 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i * n + j] * m[i * n + j])
            .sum();
        if off <= 1e-28 * total {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[p * n + q];
                // Rotations that cannot change anything at f64 precision are skipped: most of
                // them once the matrix is nearly diagonal.
                if apq.abs() <= 1e-300
                    || apq.abs() <= 1e-17 * (m[p * n + p].abs() * m[q * n + q].abs()).sqrt()
                {
                    continue;
                }
                let theta = (m[q * n + q] - m[p * n + p]) / (2.0 * apq);
                let sign = if theta >= 0.0 { 1.0 } else { -1.0 };
                let t = sign / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // Rows and columns p, q of m; columns of v hold the eigenvectors.
                for k in 0..n {
                    let (mkp, mkq) = (m[k * n + p], m[k * n + q]);
                    m[k * n + p] = c * mkp - s * mkq;
                    m[k * n + q] = s * mkp + c * mkq;
                }
                for k in 0..n {
                    let (mpk, mqk) = (m[p * n + k], m[q * n + k]);
                    m[p * n + k] = c * mpk - s * mqk;
                    m[q * n + k] = s * mpk + c * mqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| m[j * n + j].total_cmp(&m[i * n + i]));
    let values = order.iter().map(|&i| m[i * n + i]).collect();
    let mut vectors = vec![0.0f64; n * n];
    for (row, &i) in order.iter().enumerate() {
        for k in 0..n {
            vectors[row * n + k] = v[k * n + i];
        }
    }
    (values, vectors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ground_truth::{DdaTracer, Ray, Skipping};
    use voxel_grid::random::SplitMix64;
    use voxel_grid::{Bounds, VoxelGrid};

    #[test]
    fn chord_optical_depth_equals_the_exact_tracer_on_random_grids_and_rays() {
        let mut rng = SplitMix64::new(5);
        let mut ell = Vec::new();
        for l in [1usize, 2, 3, 4, 8] {
            let sigma: Vec<f32> = (0..l * l * l)
                .map(|_| 4.0 * rng.next_f64() as f32)
                .collect();
            let grid = VoxelGrid::new([l; 3], Bounds::unit(), sigma.clone()).unwrap();
            let tracer = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
            for i in 0..2000 {
                let mut q = crate::dataset::random_query(&mut rng);
                if i % 4 == 0 && l.is_power_of_two() {
                    // Axis-aligned and lattice-aligned rays too, where the lattice planes are
                    // exact in f64 (elsewhere `k / l` rounds to one side of the plane, which the
                    // exact tracer decides exactly and the chords by rounding).
                    q.theta = 0.0;
                    q.entry.x = (rng.below(l as u64 + 1) as f64) / l as f64;
                }
                let ray = q.ray();
                chords(ray.origin(), ray.direction(), l, &mut ell);
                let od: f64 = ell
                    .iter()
                    .map(|&(c, len)| sigma[c as usize] as f64 * len)
                    .sum();
                let exact = tracer.trace_ray(&ray).optical_depth;
                assert!(
                    (od - exact).abs() <= 1e-9 * (1.0 + exact),
                    "l {l}: {od} vs {exact} ray {ray:?}"
                );
                let total: f64 = ell.iter().map(|c| c.1).sum();
                let (t0, t1) =
                    ground_truth::clip_to_box(&ray, DVec3::ZERO, DVec3::ONE).unwrap_or((0.0, 0.0));
                assert!((total - (t1 - t0)).abs() < 1e-12, "{total} vs {}", t1 - t0);
            }
        }
        // Misses and grazing rays.
        let miss = Ray::new(DVec3::new(2.0, 0.5, 0.5), DVec3::X).unwrap();
        chords(miss.origin(), miss.direction(), 4, &mut ell);
        assert!(ell.is_empty());
    }

    #[test]
    fn the_optimal_coarsening_is_exact_on_coarse_grids_and_beats_the_mean_on_fine_ones() {
        let l = 2;
        let moment = ray_moment(2 * l, 20_000, 3);
        let p = optimal_coarsening(l, &moment);
        let (coarse, fine) = (l * l * l, 8 * l * l * l);
        let mut rng = SplitMix64::new(8);
        // A coarse grid upsampled: P returns it.
        let sigma_c: Vec<f64> = (0..coarse).map(|_| rng.next_f64()).collect();
        let mut up = vec![0.0; fine];
        for z in 0..2 * l {
            for y in 0..2 * l {
                for x in 0..2 * l {
                    let (f, c) = fine_and_coarse(l, [x, y, z]);
                    up[f] = sigma_c[c];
                }
            }
        }
        for c in 0..coarse {
            let got: f64 = (0..fine).map(|f| p[c * fine + f] * up[f]).sum();
            assert!((got - sigma_c[c]).abs() < 1e-9, "{got} vs {}", sigma_c[c]);
        }
        // On random fine grids and fresh rays, its mean squared optical-depth error is below the
        // block mean's.
        let (mut err_p, mut err_mean) = (0.0, 0.0);
        let mut ell_f = Vec::new();
        let mut ell_c = Vec::new();
        for _ in 0..200 {
            let sigma: Vec<f64> = (0..fine).map(|_| rng.next_f64()).collect();
            let code: Vec<f64> = (0..coarse)
                .map(|c| (0..fine).map(|f| p[c * fine + f] * sigma[f]).sum())
                .collect();
            let mut mean = vec![0.0; coarse];
            for z in 0..2 * l {
                for y in 0..2 * l {
                    for x in 0..2 * l {
                        let (f, c) = fine_and_coarse(l, [x, y, z]);
                        mean[c] += sigma[f] / 8.0;
                    }
                }
            }
            for _ in 0..20 {
                let ray = crate::dataset::random_query(&mut rng).ray();
                chords(ray.origin(), ray.direction(), 2 * l, &mut ell_f);
                chords(ray.origin(), ray.direction(), l, &mut ell_c);
                let exact: f64 = ell_f.iter().map(|&(f, len)| sigma[f as usize] * len).sum();
                let read = |v: &[f64]| {
                    ell_c
                        .iter()
                        .map(|&(c, len)| v[c as usize] * len)
                        .sum::<f64>()
                };
                err_p += (read(&code) - exact).powi(2);
                err_mean += (read(&mean) - exact).powi(2);
            }
        }
        assert!(err_p < err_mean, "{err_p} vs block mean {err_mean}");
    }

    #[test]
    fn jacobi_recovers_a_known_spectrum() {
        // A = Q diag(5, 2, 1, 0.5) Qᵀ for a rotation Q built from two Givens rotations.
        let n = 4;
        let lambda = [5.0, 2.0, 1.0, 0.5];
        let (c1, s1) = (0.6f64, 0.8f64);
        let (c2, s2) = (0.28f64, 0.96f64);
        let mut q = vec![0.0; 16];
        for i in 0..4 {
            q[i * 4 + i] = 1.0;
        }
        let rot = |q: &mut Vec<f64>, i: usize, j: usize, c: f64, s: f64| {
            for k in 0..4 {
                let (a, b) = (q[k * 4 + i], q[k * 4 + j]);
                q[k * 4 + i] = c * a - s * b;
                q[k * 4 + j] = s * a + c * b;
            }
        };
        rot(&mut q, 0, 2, c1, s1);
        rot(&mut q, 1, 3, c2, s2);
        let mut a = vec![0.0; 16];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = (0..n)
                    .map(|k| q[i * n + k] * lambda[k] * q[j * n + k])
                    .sum();
            }
        }
        let (values, vectors) = symmetric_eigen(&a, n);
        for (got, want) in values.iter().zip(lambda) {
            assert!((got - want).abs() < 1e-10, "{values:?}");
        }
        for k in 0..n {
            // A v = λ v.
            for i in 0..n {
                let av: f64 = (0..n).map(|j| a[i * n + j] * vectors[k * n + j]).sum();
                assert!((av - values[k] * vectors[k * n + i]).abs() < 1e-9);
            }
        }
    }
}
