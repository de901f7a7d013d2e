//! The exact tracer against exact rational arithmetic (`voxtau_tests::rational`) where rounding
//! used to decide the answer: rays along an axis within an ulp of a voxel plane, and rays from
//! far away.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use proptest::prelude::*;
use voxel_grid::random::SplitMix64;
use voxel_grid::{Bounds, Vec3, VoxelGrid};
use voxtau_tests::rational::{grid_with, plane_coordinate, rational_optical_depth};

/// Every skipping mode, so each is held to the exact answer.
const MODES: [Skipping; 5] = [
    Skipping::None,
    Skipping::Auto,
    Skipping::BrickBvh { brick_size: 2 },
    Skipping::BrickDda { brick_size: 2 },
    Skipping::BrickBvh { brick_size: 1 },
];

/// The reproducer: a 7×5×3 grid whose f32 bounds make the plane x = lo + 6·(hi − lo)/7 fall
/// between doubles; a ray along z 4.8e-17 below that plane lies in column 5 (σ = 1), not 6.
#[test]
fn a_ray_along_an_axis_half_an_ulp_from_a_plane_reads_its_own_column() {
    let bounds = Bounds::new(Vec3::new(-0.3, 0.1, 0.25), Vec3::new(0.7, 1.3, 1.0)).unwrap();
    let grid = VoxelGrid::from_fn([7, 5, 3], bounds, |[x, _, _]| match x {
        5 => 1.0,
        6 => 2.0,
        _ => 0.0,
    })
    .unwrap();
    let x = 0.557_142_845_221_928_1;
    let rays = [
        ([x, 0.7, 0.25], [0.0, 0.0, 1.0]),
        ([x, 0.7, -3.0], [0.0, 0.0, 1.0]),
        ([x, 0.7, 1.0], [5e-324, 0.0, -1.0]),
        ([x, 0.7, 9.0], [5e-324, 0.0, -1.0]),
    ];
    for (o, d) in rays {
        let (want, _) = rational_optical_depth(&grid, o, d);
        assert!((want - 0.75).abs() < 1e-15, "the reference: {want}");
        let ray = Ray::new(DVec3::from_array(o), DVec3::from_array(d)).unwrap();
        for mode in MODES {
            let t = DdaTracer::with_options(&grid, mode, None).unwrap();
            for got in [t.trace_ray(&ray), t.trace_rays(&[ray])[0]] {
                assert!(
                    (got.optical_depth - 0.75).abs() < 1e-15,
                    "{mode:?} {o:?} {d:?}: {got:?}"
                );
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Axis-parallel rays at, and one ulp either side of, every voxel plane of the two other
    /// axes (box faces included), from outside and from inside the box, in both directions:
    /// each mode's optical depth is the rational integrator's, and so is whether it is occluded.
    #[test]
    fn axis_rays_at_and_beside_every_plane_are_exact(
        res in prop::array::uniform3(1usize..7),
        lo in prop::array::uniform3(-3.0f32..3.0),
        extent in prop::array::uniform3(0.07f32..4.0),
        seed in any::<u64>(),
        axis in 0usize..3,
    ) {
        let grid = grid_with(res, lo, extent, seed);
        let tracers: Vec<DdaTracer<'_>> =
            MODES.iter().map(|&m| DdaTracer::with_options(&grid, m, None).unwrap()).collect();
        let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
        let box_lo = grid.bounds().min();
        let box_hi = grid.bounds().max();
        let mut rays = Vec::new();
        for kb in 0..=res[b] {
            for kc in 0..=res[c] {
                for (ub, uc) in [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (1, -1)] {
                    let mut o = [0.0; 3];
                    o[b] = plane_coordinate(&grid, b, kb, ub);
                    o[c] = plane_coordinate(&grid, c, kc, uc);
                    for (start, step) in [
                        (box_lo[axis] - 1.0, 1.0),
                        (box_hi[axis] + 1.0, -1.0),
                        (0.5 * (box_lo[axis] + box_hi[axis]), 1.0),
                    ] {
                        o[axis] = start;
                        let mut d = [0.0; 3];
                        d[axis] = step;
                        rays.push((o, d));
                    }
                }
            }
        }
        for (o, d) in rays {
            let (want, occluded) = rational_optical_depth(&grid, o, d);
            let ray = Ray::new(DVec3::from_array(o), DVec3::from_array(d)).unwrap();
            for (mode, t) in MODES.iter().zip(&tracers) {
                let got = t.trace_ray(&ray);
                prop_assert!(
                    (got.optical_depth - want).abs() <= 1e-13 * want.max(1e-300),
                    "{mode:?} {o:?} {d:?}: {} vs {want}", got.optical_depth
                );
                prop_assert_eq!(got.occluded, occluded, "{:?} {:?} {:?}", mode, o, d);
                prop_assert_eq!(t.trace_rays(&[ray])[0], got);
            }
        }
    }
}

/// Oblique rays through a grid, their origins pulled back along the ray: the optical depth of
/// the ray as given (the f64 origin and direction, which no longer pass exactly through the
/// point they were aimed at) against the rational integrator, within the bound the tracer
/// documents: a few units in the last place, plus 2⁻⁹⁶ of the distance to the grid in voxels.
#[test]
fn far_origins_keep_the_answer_of_the_ray_as_given() {
    let grids = [
        grid_with([4, 4, 4], [0.0; 3], [1.0; 3], 11),
        grid_with([5, 3, 7], [-0.3, 1e3, 0.7], [1.3, 0.7, 2.1], 12),
    ];
    let mut rng = SplitMix64::new(5);
    let mut worst_within_a_million = 0.0f64;
    for grid in &grids {
        let b = grid.bounds();
        let h = grid.voxel_size().min_element();
        let diagonal = b.extent().length();
        let tracer = DdaTracer::new(grid);
        for _ in 0..60 {
            let target =
                b.min() + b.extent() * DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64());
            let d = DVec3::new(
                rng.next_f64() - 0.5,
                rng.next_f64() - 0.5,
                rng.next_f64() - 0.5,
            )
            .normalize();
            for distance in [2.0, 1e4, 1e6, 1e8, 1e12, 1e15, 1e18, 1e22] {
                let o = target - d * distance * diagonal;
                let (want, _) = rational_optical_depth(grid, o.to_array(), d.to_array());
                let ray = Ray::new(o, d).unwrap();
                for got in [tracer.trace_ray(&ray), tracer.trace_rays(&[ray])[0]] {
                    let error = (got.optical_depth - want).abs() / want.max(1e-300);
                    let bound = 1e-13 + 2f64.powi(-96) * distance * diagonal / h;
                    assert!(
                        error <= bound || (got.optical_depth - want).abs() < 1e-13,
                        "{o:?} {d:?} at {distance} diagonals: {} vs {want} (relative {error:e}, bound {bound:e})",
                        got.optical_depth
                    );
                    if distance <= 1e6 {
                        worst_within_a_million = worst_within_a_million.max(error);
                    }
                }
            }
        }
    }
    assert!(worst_within_a_million <= 1e-9, "{worst_within_a_million}");
}
