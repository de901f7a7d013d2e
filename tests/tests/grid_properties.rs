//! Property tests of the grid operations: morphology laws, brick round trips, file round trips.

use proptest::prelude::*;
use voxel_grid::morphology::Neighbourhood;
use voxel_grid::{Bounds, Vec3, VoxelGrid, io};

/// Small grids with random shape, occupancy and σ_t (including exact zeros).
fn grids() -> impl Strategy<Value = VoxelGrid> {
    ([1usize..7, 1usize..7, 1usize..7], 0.0f64..1.0, any::<u64>()).prop_map(|(res, fill, seed)| {
        let mut rng = voxel_grid::random::SplitMix64::new(seed);
        let n = res.iter().product();
        let sigma: Vec<f32> = (0..n)
            .map(|_| {
                if rng.next_f64() < fill {
                    (rng.next_f64() * 10.0) as f32 + 1e-3
                } else {
                    0.0
                }
            })
            .collect();
        let b = Bounds::new(Vec3::new(-1.0, 0.5, 2.0), Vec3::new(1.5, 0.75, 9.0)).unwrap();
        VoxelGrid::new(res, b, sigma).unwrap()
    })
}

fn neighbourhoods() -> impl Strategy<Value = Neighbourhood> {
    prop_oneof![Just(Neighbourhood::Face6), Just(Neighbourhood::Full26)]
}

fn subset(a: &VoxelGrid, b: &VoxelGrid) -> bool {
    a.occupancy()
        .iter()
        .zip(b.occupancy())
        .all(|(&x, y)| !x || y)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn erode_within_grid_within_dilate(g in grids(), n in neighbourhoods()) {
        prop_assert!(subset(&g.erode(n), &g));
        prop_assert!(subset(&g, &g.dilate(n)));
    }

    #[test]
    fn open_within_grid_within_close(g in grids(), n in neighbourhoods()) {
        prop_assert!(subset(&g.open(n), &g));
        prop_assert!(subset(&g, &g.close(n)));
    }

    #[test]
    fn open_and_close_are_idempotent(g in grids(), n in neighbourhoods()) {
        let o = g.open(n);
        prop_assert_eq!(o.open(n).occupancy(), o.occupancy());
        let c = g.close(n);
        prop_assert_eq!(c.close(n).occupancy(), c.occupancy());
    }

    #[test]
    fn morphology_keeps_sigma_of_kept_voxels(g in grids(), n in neighbourhoods()) {
        for (after, before) in g.dilate(n).sigma_t().iter().zip(g.sigma_t()) {
            if *before > 0.0 {
                prop_assert_eq!(after, before);
            }
        }
        for (after, before) in g.erode(n).sigma_t().iter().zip(g.sigma_t()) {
            prop_assert!(*after == 0.0 || after == before);
        }
    }

    #[test]
    fn bricks_reassemble_to_the_grid(g in grids(), size in 1usize..9) {
        let bricks = g.split_into_bricks(size).unwrap();
        prop_assert_eq!(bricks.reassemble(), g.clone());
        let total: usize = bricks.bricks.iter().map(|b| b.sigma_t.len()).sum();
        prop_assert_eq!(total, g.voxel_count());
        for b in &bricks.bricks {
            let max = b.sigma_t.iter().copied().fold(0.0f32, f32::max);
            prop_assert_eq!(b.max_sigma_t, max);
            prop_assert_eq!(b.is_empty, max == 0.0);
            // Brick bounds are the union of its voxels' boxes.
            let (lo, _) = g.voxel_bounds(b.first_voxel);
            prop_assert!((b.bounds.min() - lo).abs().max_element() <= 1e-5);
        }
    }

    #[test]
    fn vol_and_npy_round_trip_exactly(g in grids()) {
        let dir = std::env::temp_dir().join(format!("voxtau-prop-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let vol = dir.join("g.vol");
        io::write_grid(&vol, &g).unwrap();
        prop_assert_eq!(io::read_grid(&vol, None).unwrap(), g.clone());
        let npy = dir.join("g.npy");
        io::write_grid(&npy, &g).unwrap();
        prop_assert_eq!(io::read_grid(&npy, Some(g.bounds())).unwrap(), g);
    }

    #[test]
    fn mean_downsampling_conserves_the_sigma_integral(g in grids()) {
        let coarse = g.downsample2(voxel_grid::lod::Reduction::Mean);
        let volume = |v: &VoxelGrid| v.voxel_size().x * v.voxel_size().y * v.voxel_size().z;
        let fine: f64 = g.sigma_t().iter().map(|&s| s as f64).sum::<f64>() * volume(&g);
        let coarse_sum: f64 = coarse.sigma_t().iter().map(|&s| s as f64).sum::<f64>() * volume(&coarse);
        prop_assert!((fine - coarse_sum).abs() <= 1e-4 * fine.max(1e-6), "{} vs {}", fine, coarse_sum);
        let max = g.downsample2(voxel_grid::lod::Reduction::Max);
        prop_assert_eq!(max.sigma_range().1, g.sigma_range().1);
    }
}
