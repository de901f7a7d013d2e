//! `.vtx` files against the grids they were encoded from: lossless files give every voxel back
//! bit for bit, quantised ones keep each voxel within half a step, and the rate controls meet
//! their byte budget or τ error — all checked voxel by voxel or ray by ray against the original.

use compositor::vtx::{self, CompactFile, CompactGrid, Rate};
use ground_truth::{DdaTracer, Skipping};
use proptest::prelude::*;
use voxel_grid::random::SplitMix64;
use voxel_grid::sparse::SparseGrid;
use voxtau_tests::sparse::{answer, grid_draws, rays, sparse_grid};

/// Voxel values of one of three kinds: any positive finite f32 (subnormals and huge values
/// included), a few distinct values (a palette), or a smooth range.
fn values(kind: u8) -> impl FnMut(&mut SplitMix64) -> f32 {
    move |rng| match kind % 3 {
        0 => f32::from_bits(1 + rng.below(0x7f7f_ffff) as u32),
        1 => [0.5f32, 3.0, 30.0][rng.below(3) as usize],
        _ => (0.01 + 4.0 * rng.next_f64()) as f32,
    }
}

fn open(bytes: Vec<u8>) -> CompactFile {
    CompactFile::from_bytes(bytes).expect("the encoder's file opens")
}

/// Every voxel of `got` is `want`'s, bit for bit.
fn same_voxels(want: &SparseGrid, got: &SparseGrid) -> Result<(), TestCaseError> {
    let (w, g) = (want.to_dense().unwrap(), got.to_dense().unwrap());
    prop_assert_eq!(w.resolution(), g.resolution());
    prop_assert_eq!(w.bounds(), g.bounds());
    for (i, (a, b)) in w.sigma_t().iter().zip(g.sigma_t()).enumerate() {
        prop_assert_eq!(a.to_bits(), b.to_bits(), "voxel {}", i);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn lossless_files_give_every_voxel_back_bit_for_bit(draw in grid_draws(), kind in any::<u8>()) {
        let (grid, seed) = (draw.grid(values(kind)), draw.seed);
        let (bytes, report) = vtx::encode(&grid, Rate::Lossless).unwrap();
        prop_assert_eq!(report.bytes, bytes.len() as u64);
        prop_assert_eq!(report.step, 0.0);
        let file = open(bytes);
        same_voxels(&grid, &file.to_sparse().unwrap())?;
        prop_assert_eq!(file.summary().unwrap(), grid.summary());
        // Traced through the smallest cache, as through the grid itself.
        let rays = rays(&grid, 200, seed ^ 3);
        let dense = grid.to_dense().unwrap();
        let want = DdaTracer::new(&dense).trace_rays(&rays);
        let cache = CompactGrid::minimum_cache_bytes(&file);
        let got = CompactGrid::new(file, cache).unwrap().trace(&rays).unwrap();
        for (i, (a, b)) in want.iter().zip(&got).enumerate() {
            prop_assert_eq!(answer(a), answer(b), "ray {}", i);
        }
    }

    #[test]
    fn a_quantised_file_keeps_zeros_and_each_voxel_within_half_a_step(
        res in prop::array::uniform3(1usize..32),
        phase in prop::array::uniform3(0usize..8),
        fill in 0.1f64..0.9,
        kind in any::<u8>(),
        step in 0.001f64..2.0,
        seed in any::<u64>(),
    ) {
        let grid = sparse_grid(res, phase, fill, 1, seed, values(kind));
        let (bytes, report) = vtx::encode(&grid, Rate::Step(step)).unwrap();
        prop_assert_eq!(report.bytes, bytes.len() as u64);
        let decoded = open(bytes).to_sparse().unwrap();
        let (w, g) = (grid.to_dense().unwrap(), decoded.to_dense().unwrap());
        for (i, (&a, &b)) in w.sigma_t().iter().zip(g.sigma_t()).enumerate() {
            if a == 0.0 || b == 0.0 {
                prop_assert_eq!(a, b, "voxel {}: occupancy changed", i);
                continue;
            }
            // Exact (a palette or constant brick), or within half a step: a quantised value
            // q·Δ, or a residual against an interpolation read back as prediction + k·Δ. A value
            // below half a step may read back anywhere in (0, Δ], never as 0.
            let (a64, b64) = (a as f64, b as f64);
            let within_half = (a64 - b64).abs() <= step / 2.0 * (1.0 + 1e-6) + a64 * 1e-7;
            let small = a64 < step / 2.0 && b64 <= step * (1.0 + 1e-6);
            prop_assert!(
                a == b || within_half || small,
                "voxel {}: σ {} decoded as {}, step {}", i, a, b, step
            );
        }
    }

    #[test]
    fn the_rate_controls_meet_their_budget_and_their_error(
        res in prop::array::uniform3(4usize..28),
        fill in 0.2f64..0.9,
        seed in any::<u64>(),
        slack in 0.2f64..0.9,
        error in 0.0005f64..0.05,
    ) {
        let grid = sparse_grid(res, [0; 3], fill, 1, seed, values(2));
        let (lossless, _) = vtx::encode(&grid, Rate::Lossless).unwrap();
        let budget = (lossless.len() as f64 * slack) as u64;
        match vtx::encode(&grid, Rate::MaxBytes(budget)) {
            Ok((bytes, report)) => {
                prop_assert!(bytes.len() as u64 <= budget, "{} bytes over a budget of {}", bytes.len(), budget);
                prop_assert_eq!(report.bytes, bytes.len() as u64);
            }
            Err(vtx::VtxError::BudgetTooSmall { smallest, .. }) => prop_assert!(smallest > budget),
            Err(e) => return Err(TestCaseError::fail(e.to_string())),
        }
        // The τ error on the probe lines, measured here with the metrics crate on the decoded
        // grid, is within the target.
        let (bytes, _) = vtx::encode(&grid, Rate::MaxError(error)).unwrap();
        let decoded = open(bytes).to_sparse().unwrap().to_dense().unwrap();
        let original = grid.to_dense().unwrap();
        let probes = vtx::probe_lines(original.bounds(), 8192);
        let want = DdaTracer::with_options(&original, Skipping::None, None).unwrap().trace_rays(&probes);
        let got = DdaTracer::with_options(&decoded, Skipping::None, None).unwrap().trace_rays(&probes);
        let (a, f): (Vec<f64>, Vec<f64>) = want
            .iter()
            .zip(&got)
            .filter(|(w, g)| w.occluded || g.occluded)
            .map(|(w, g)| (w.tau, g.tau))
            .unzip();
        if !a.is_empty() {
            let measured = metrics::wmape(&a, &f).unwrap();
            prop_assert!(measured <= error, "wMAPE {} over a target of {}", measured, error);
        }
    }
}
