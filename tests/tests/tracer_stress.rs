//! Numerical stress: well over 100k adversarial rays — axis-aligned through faces, edges and
//! corners, origins on faces, rays through voxel edges and corners in lattice directions, origins
//! up to 2¹² box diagonals away (1e290 along an axis), direction components of ±0, subnormal (5e-324, 1e-310), tiny (1e-300,
//! 1e-30) and huge (1e30, 1e300) — through grids from 1×1×1 to 1×1×4096 and 4096×1×1 with σ_t
//! from 1e-30 to 3e38, in every skipping mode and at brick sizes 1, 3 and 8. No NaN or inf, τ in
//! [0, 1], and agreement with the f64 plane-crossing integrator.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use voxel_grid::random::SplitMix64;
use voxel_grid::{Bounds, Vec3, VoxelGrid};
use voxtau_tests::{plane_crossing_optical_depth, tracer_agrees};

/// σ_t log-uniform over [1e-30, 1e30] (or up to 3e38 with `extreme`), a third of the voxels empty.
fn extreme_grid(res: [usize; 3], bounds: Bounds, seed: u64, top: f64) -> VoxelGrid {
    let mut rng = SplitMix64::new(seed);
    VoxelGrid::from_fn(res, bounds, |_| {
        if rng.next_f64() < 0.33 {
            0.0
        } else {
            10f64.powf(-30.0 + rng.next_f64() * (top.log10() + 30.0)) as f32
        }
    })
    .unwrap()
}

/// A ray as the test knows it: the ray traced, and the ray the reference is computed on (the
/// same line, with the origin near the box, when the traced one starts far away).
struct Case {
    ray: Ray,
    reference: Ray,
}

/// Adversarial rays for a grid: positions on voxel planes (faces, edges, corners of voxels and of
/// the box), origins on the box's faces, lattice directions through voxel edges and corners,
/// far origins, and directions with extreme, subnormal or zero components.
fn adversarial_rays(grid: &VoxelGrid, count: usize, seed: u64) -> Vec<Case> {
    let mut rng = SplitMix64::new(seed);
    let lo = grid.bounds().min();
    let hi = grid.bounds().max();
    let res = grid.resolution();
    let h = (hi - lo) / DVec3::new(res[0] as f64, res[1] as f64, res[2] as f64);
    let special = [
        0.0, -0.0, 5e-324, -5e-324, 1e-310, -1e-310, 1e-300, -1e-300, 1e-30, -1e-30, 1e30, -1e30,
        1e300, -1e300, 1.0, -1.0,
    ];
    let mut rays = Vec::with_capacity(count);
    while rays.len() < count {
        let kind = rng.below(6);
        // A coordinate on a voxel plane (exactly, for the dyadic boxes used here), or anywhere.
        let coord = |a: usize, rng: &mut SplitMix64| -> f64 {
            if rng.below(2) == 0 {
                let k = rng.below(res[a] as u64 + 1) as f64;
                lo[a] + (hi[a] - lo[a]) * k / res[a] as f64
            } else {
                lo[a] + (hi[a] - lo[a]) * (rng.next_f64() * 1.4 - 0.2)
            }
        };
        let mut origin = DVec3::from_array(std::array::from_fn(|a| coord(a, &mut rng)));
        let mut direction = DVec3::ZERO;
        let mut far = None;
        match kind {
            0 => {
                // Axis-aligned, starting outside along that axis.
                let a = rng.below(3) as usize;
                let s = if rng.below(2) == 0 { 1.0 } else { -1.0 };
                direction[a] = s;
                origin[a] = if s > 0.0 { lo[a] - 1.0 } else { hi[a] + 1.0 };
            }
            1 => {
                // Components from the special set (zeros, subnormal, tiny, huge).
                for a in 0..3 {
                    direction[a] = special[rng.below(special.len() as u64) as usize];
                }
            }
            2 => {
                // Origin on a face of the box, pointing inwards-ish.
                let a = rng.below(3) as usize;
                origin[a] = if rng.below(2) == 0 { lo[a] } else { hi[a] };
                for b in 0..3 {
                    direction[b] = rng.next_f64() * 2.0 - 1.0;
                }
                direction[a] = if origin[a] == lo[a] { 1.0 } else { -1.0 } * (0.1 + rng.next_f64());
            }
            3 => {
                // Through a voxel corner, edge or face from outside the box.
                let target = DVec3::from_array(std::array::from_fn(|a| coord(a, &mut rng)));
                let start = lo
                    + (hi - lo)
                        * DVec3::new(rng.next_f64() * 3.0 - 1.0, -1.0, rng.next_f64() * 3.0 - 1.0);
                origin = start;
                direction = target - start;
            }
            4 => {
                // A lattice line: from a voxel corner, a few voxels outside the box, along small
                // whole numbers of voxels per axis, so it passes through voxel edges and corners.
                for a in 0..3 {
                    let k = rng.below(res[a] as u64 + 1) as f64;
                    origin[a] = lo[a] + k * h[a];
                    direction[a] = (rng.below(5) as f64 - 2.0) * h[a];
                }
                let back = (2 + rng.below(4)) as f64;
                origin -= direction * back;
            }
            _ => {
                // Far away: the same line as a near ray that starts before the box (four
                // diagonals before a point around the box), the origin moved back by a power of
                // two times a direction of small whole numbers: up to 2¹² diagonals for slanted
                // lines (further, the f64 origin alone moves the line by more than the tests'
                // billionth of a voxel), any distance up to 1e290 along an axis (where the tracer
                // stays exact).
                let along_axis = rng.below(3) == 0;
                for a in 0..3 {
                    direction[a] = rng.below(7) as f64 - 3.0;
                }
                if along_axis {
                    let a = rng.below(3) as usize;
                    direction = DVec3::ZERO;
                    direction[a] = if rng.below(2) == 0 { 1.0 } else { -1.0 };
                }
                let diagonal = (hi - lo).length();
                let scale = diagonal.log2().ceil() as i32;
                origin -= direction * 2f64.powi(scale + 2);
                let exponent = if along_axis {
                    10 + rng.below(950) as i32
                } else {
                    scale + 3 + rng.below(10) as i32
                };
                far = Some(origin - direction * 2f64.powi(exponent));
            }
        }
        let traced = Ray::new(far.unwrap_or(origin), direction);
        let near = Ray::new(origin, direction);
        if let (Ok(ray), Ok(reference)) = (traced, near) {
            rays.push(Case { ray, reference });
        }
    }
    rays
}

#[test]
fn adversarial_rays_are_finite_bounded_and_exact() {
    let cases: Vec<(VoxelGrid, usize)> = vec![
        (extreme_grid([1, 1, 1], Bounds::unit(), 1, 1e30), 15_000),
        (
            extreme_grid(
                [2, 4, 8],
                Bounds::new(Vec3::new(-2.0, 0.5, 3.0), Vec3::new(2.0, 1.5, 7.0)).unwrap(),
                2,
                3e38,
            ),
            20_000,
        ),
        (
            extreme_grid(
                [16, 16, 16],
                Bounds::new(Vec3::splat(-8.0), Vec3::splat(8.0)).unwrap(),
                3,
                1e30,
            ),
            20_000,
        ),
        (
            extreme_grid(
                [1, 1, 4096],
                Bounds::new(Vec3::ZERO, Vec3::new(1.0, 1.0, 64.0)).unwrap(),
                4,
                1e30,
            ),
            25_000,
        ),
        (extreme_grid([4096, 1, 1], Bounds::unit(), 5, 3e38), 25_000),
        (
            extreme_grid(
                [8, 8, 8],
                Bounds::new(Vec3::new(1e7, 0.0, 0.0), Vec3::new(1e7 + 1.0, 1.0, 1.0)).unwrap(),
                6,
                3e38,
            ),
            10_000,
        ),
    ];
    let modes = [
        Skipping::None,
        Skipping::Auto,
        Skipping::BrickDda { brick_size: 1 },
        Skipping::BrickDda { brick_size: 3 },
        Skipping::BrickDda { brick_size: 8 },
        Skipping::BrickBvh { brick_size: 1 },
        Skipping::BrickBvh { brick_size: 3 },
        Skipping::BrickBvh { brick_size: 8 },
    ];
    let (mut total, mut exact, mut bracketed) = (0, 0, 0);
    for (case, (grid, count)) in cases.iter().enumerate() {
        let rays = adversarial_rays(grid, *count, 100 + case as u64);
        let traced: Vec<Ray> = rays.iter().map(|c| c.ray).collect();
        let references: Vec<Ray> = rays.iter().map(|c| c.reference).collect();
        let far: Vec<bool> = rays.iter().map(|c| c.ray != c.reference).collect();
        let tracers: Vec<DdaTracer<'_>> = modes
            .iter()
            .map(|&m| DdaTracer::with_options(grid, m, None).unwrap())
            .collect();
        let results: Vec<_> = tracers.iter().map(|t| t.trace_rays(&traced)).collect();
        for (i, reference) in references.iter().enumerate() {
            for (mode, got) in modes.iter().zip(&results) {
                let t = got[i];
                assert!(
                    t.tau.is_finite() && t.optical_depth.is_finite(),
                    "case {case} {mode:?} {:?} {t:?}",
                    traced[i]
                );
                assert!(
                    (0.0..=1.0).contains(&t.tau) && t.optical_depth >= 0.0,
                    "case {case} {mode:?} {:?} {t:?}",
                    traced[i]
                );
                assert!(!(t.tau == 1.0 && t.optical_depth > 1e-15), "{t:?}");
            }
            let answers: Vec<_> = results.iter().map(|r| r[i]).collect();
            match tracer_agrees(grid, reference, &traced[i], far[i], &answers) {
                Ok(true) => exact += 1,
                Ok(false) => bracketed += 1,
                Err(message) => panic!("case {case}: {message}"),
            }
        }
        total += rays.len();
        // The reference itself on the traced rays: finite wherever the tracer is.
        for r in traced.iter().take(100) {
            let (od, _, _) =
                plane_crossing_optical_depth(grid, r.origin(), r.direction(), f64::INFINITY);
            assert!(od.is_finite());
        }
    }
    assert!(total >= 100_000);
    assert!(exact >= 20_000, "compared exactly {exact}");
    eprintln!(
        "{total} adversarial rays × {} modes; {exact} equal to the plane-crossing integrator, {bracketed} within the answers of rays displaced by their rounding",
        modes.len()
    );
}
