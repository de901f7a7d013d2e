//! Numerical stress: well over 100k adversarial rays — axis-aligned through faces, edges and
//! corners, origins on faces, direction components of ±0, ±1e-30 and ±1e30 — through grids from
//! 1×1×1 to 1×1×4096 and 4096×1×1 with σ_t from 1e-30 to 1e30. No NaN or inf, τ in [0, 1], and
//! agreement with the f64 plane-crossing integrator wherever the answer is not a rounding sliver.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use voxel_grid::generate::SplitMix64;
use voxel_grid::{Bounds, Vec3, VoxelGrid};
use voxtau_tests::plane_crossing_optical_depth;

/// σ_t log-uniform over [1e-30, 1e30], a third of the voxels empty.
fn extreme_grid(res: [usize; 3], bounds: Bounds, seed: u64) -> VoxelGrid {
    let mut rng = SplitMix64::new(seed);
    VoxelGrid::from_fn(res, bounds, |_| {
        if rng.next_f64() < 0.33 {
            0.0
        } else {
            10f64.powf(rng.next_f64() * 60.0 - 30.0) as f32
        }
    })
    .unwrap()
}

/// Adversarial rays for a grid: positions on voxel planes (faces, edges, corners of voxels and of
/// the box), origins on the box's faces, and directions with extreme or zero components.
fn adversarial_rays(grid: &VoxelGrid, count: usize, seed: u64) -> Vec<Ray> {
    let mut rng = SplitMix64::new(seed);
    let lo = grid.bounds().min().as_dvec3();
    let hi = grid.bounds().max().as_dvec3();
    let res = grid.resolution();
    let special = [0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, 1.0, -1.0];
    let mut rays = Vec::with_capacity(count);
    while rays.len() < count {
        let kind = rng.below(4);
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
        match kind {
            0 => {
                // Axis-aligned, starting outside along that axis.
                let a = rng.below(3) as usize;
                let s = if rng.below(2) == 0 { 1.0 } else { -1.0 };
                direction[a] = s;
                origin[a] = if s > 0.0 { lo[a] - 1.0 } else { hi[a] + 1.0 };
            }
            1 => {
                // Components from the special set (zeros, tiny, huge).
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
            _ => {
                // Through a voxel corner, edge or face from outside the box.
                let target = DVec3::from_array(std::array::from_fn(|a| coord(a, &mut rng)));
                let start = lo
                    + (hi - lo)
                        * DVec3::new(rng.next_f64() * 3.0 - 1.0, -1.0, rng.next_f64() * 3.0 - 1.0);
                origin = start;
                direction = target - start;
            }
        }
        if let Ok(r) = Ray::new(origin, direction) {
            rays.push(r);
        }
    }
    rays
}

#[test]
fn adversarial_rays_are_finite_bounded_and_exact() {
    let cases: Vec<(VoxelGrid, usize)> = vec![
        (extreme_grid([1, 1, 1], Bounds::unit(), 1), 15_000),
        (
            extreme_grid(
                [2, 4, 8],
                Bounds::new(Vec3::new(-2.0, 0.5, 3.0), Vec3::new(2.0, 1.5, 7.0)).unwrap(),
                2,
            ),
            20_000,
        ),
        (
            extreme_grid(
                [16, 16, 16],
                Bounds::new(Vec3::splat(-8.0), Vec3::splat(8.0)).unwrap(),
                3,
            ),
            20_000,
        ),
        (
            extreme_grid(
                [1, 1, 4096],
                Bounds::new(Vec3::ZERO, Vec3::new(1.0, 1.0, 64.0)).unwrap(),
                4,
            ),
            25_000,
        ),
        (extreme_grid([4096, 1, 1], Bounds::unit(), 5), 25_000),
    ];
    let mut total = 0;
    let mut compared = 0;
    let mut sliver = 0;
    for (case, (grid, count)) in cases.iter().enumerate() {
        let rays = adversarial_rays(grid, *count, 100 + case as u64);
        for skipping in [
            Skipping::None,
            Skipping::BrickDda { brick_size: 8 },
            Skipping::BrickBvh { brick_size: 8 },
        ] {
            let tracer = DdaTracer::with_options(grid, skipping, None).unwrap();
            let got = tracer.trace_rays(&rays);
            for (ray, t) in rays.iter().zip(&got) {
                assert!(
                    t.tau.is_finite() && t.optical_depth.is_finite(),
                    "{ray:?} {t:?}"
                );
                assert!(
                    (0.0..=1.0).contains(&t.tau) && t.optical_depth >= 0.0,
                    "{ray:?} {t:?}"
                );
                assert!(!(t.tau == 1.0 && t.optical_depth > 1e-15), "{ray:?} {t:?}");
            }
            // Against the independent integrator, on every ray and for every skipping mode
            // (skipping must change nothing but rounding). Where the
            // ray passes within rounding of a voxel edge or corner, a one-ulp sliver may land in
            // either neighbour, so there the answers may differ by the densest σ_t times a few
            // ulps of the ray's length, and the occlusion flag is not compared.
            let densest = grid.sigma_range().1 as f64;
            let span = grid.bounds().extent().length() as f64;
            for (ray, t) in rays.iter().zip(&got) {
                let (od, occluded, shortest) = plane_crossing_optical_depth(
                    grid,
                    ray.origin(),
                    ray.direction(),
                    f64::INFINITY,
                );
                let err = (t.optical_depth - od).abs();
                let reach = span + ray.origin().length();
                // Ill-conditioned rays: moving the origin by a billionth of a voxel changes the
                // answer (a near-coincidence the sliver test cannot see, such as a plane crossed
                // within rounding of where the ray leaves the box).
                let nudge = 1e-9 * grid.voxel_size().min_element() as f64;
                let ill_conditioned = (0..6).any(|k| {
                    let mut o = ray.origin();
                    o[k / 2] += if k % 2 == 0 { nudge } else { -nudge };
                    let (p, _, _) =
                        plane_crossing_optical_depth(grid, o, ray.direction(), f64::INFINITY);
                    (p - od).abs() > 1e-9 * od
                });
                if shortest < 1e-6 || ill_conditioned {
                    sliver += 1;
                    assert!(
                        err <= 1e-9 * od + densest * 1e-13 * reach,
                        "case {case} {ray:?}: {} vs {od}",
                        t.optical_depth
                    );
                    continue;
                }
                compared += 1;
                assert!(
                    err <= 1e-9 * od,
                    "case {case} {ray:?}: {} vs {od}",
                    t.optical_depth
                );
                assert_eq!(t.occluded, occluded, "case {case} {ray:?}");
                assert!((t.tau - (-od).exp()).abs() <= 1e-12);
            }
        }
        total += rays.len();
    }
    assert!(total >= 100_000);
    assert!(compared >= 20_000, "compared {compared}");
    eprintln!(
        "{total} adversarial rays; {compared} compared exactly with the plane-crossing integrator, {sliver} within sliver tolerance"
    );
}
