//! Sparse grids against dense ones: the same voxels give bit-identical answers, whatever holds
//! them, with random occupancy, constant tiles and rays.

use ground_truth::{DVec3, Ray, Skipping, Tracer};
use proptest::prelude::*;
use voxel_grid::sparse::{BRICK_VOXELS, SparseBuilder};
use voxel_grid::{Bounds, Vec3};
use voxtau_tests::sparse::{answer, grid_draws, rays};

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]

    #[test]
    fn sparse_and_dense_answers_are_bit_identical(draw in grid_draws()) {
        let (sparse, seed) = (draw.grid(|rng| (0.2 + 3.0 * rng.next_f64()) as f32), draw.seed);
        let dense = sparse.to_dense().unwrap();
        let rays = rays(&sparse, 600, seed ^ 1);
        for skipping in [Skipping::Auto, Skipping::None, Skipping::BrickBvh { brick_size: 8 }, Skipping::BrickBvh { brick_size: 3 }, Skipping::BrickDda { brick_size: 8 }] {
            let d = Tracer::build(ground_truth::Dense(std::borrow::Cow::Borrowed(&dense)), skipping, None).unwrap();
            let s = Tracer::build(&sparse, skipping, None).unwrap();
            let want = d.trace_rays(&rays);
            let got = s.trace_rays(&rays);
            for (i, r) in rays.iter().enumerate() {
                prop_assert_eq!(answer(&got[i]), answer(&want[i]), "{:?} ray {}: {:?}", skipping, i, r);
                prop_assert_eq!(answer(&s.trace_ray(r)), answer(&want[i]), "{:?} one ray {}", skipping, i);
            }
        }
    }
}

/// One constant tile over the whole of a 4096³ box (an OpenVDB root tile): no voxels stored,
/// and a ray through it is σ times its length.
#[test]
fn a_tile_over_a_huge_box_holds_no_voxels_and_traces_exactly() {
    let n = 1024;
    let bounds = Bounds::new(Vec3::ZERO, Vec3::splat(n as f32)).unwrap();
    let mut b = SparseBuilder::new([n; 3], bounds, [0; 3]).unwrap();
    b.fill([0..n, 0..n, 0..n], 0.5).unwrap();
    let grid = b.finish();
    assert_eq!(grid.voxel_bricks(), 0);
    assert!(grid.pool().len() <= 2 * BRICK_VOXELS);
    let t = Tracer::build(&grid, Skipping::Auto, None).unwrap();
    let ray = Ray::new(DVec3::new(-5.0, 100.25, 7.5), DVec3::new(1.0, 0.5, 0.25)).unwrap();
    let (t0, t1) = ground_truth::clip_to_box(&ray, DVec3::ZERO, DVec3::splat(n as f64)).unwrap();
    let got = t.trace_rays(&[ray])[0];
    let want = 0.5 * (t1 - t0);
    assert!(
        (got.optical_depth - want).abs() <= 1e-12 * want,
        "{got:?} vs {want}"
    );
}
