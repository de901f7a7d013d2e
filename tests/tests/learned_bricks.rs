//! The committed learned brick model (`models/default.safetensors`, trained by
//! `voxtau train-bricks --config configs/bricks.toml`) against the exact tracer and the
//! non-learned linear code, on volumes it never saw.

use compositor::{BrickCompositor, Compositor, Options};
use ground_truth::{DdaTracer, Ray, Skipping, ThroughputEstimator};
use metrics::Scores;
use neural_model::brick::{BrickModel, Scene, code_bytes};
use neural_model::model::Model;
use std::path::Path;
use voxel_grid::{Bounds, VoxelGrid};
use voxtau_tests::rays_into_box;

fn committed() -> BrickModel {
    BrickModel::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.safetensors"))
        .unwrap()
}

/// wMAPE of τ over the rays the exact tracer finds occluded, and the M agreement over all rays.
fn scores(grid: &VoxelGrid, estimate: &dyn ThroughputEstimator, rays: &[Ray]) -> (f64, f64) {
    let exact = DdaTracer::with_options(grid, Skipping::None, None)
        .unwrap()
        .trace_rays(rays);
    let got = estimate.trace(rays).unwrap();
    let covered: Vec<usize> = (0..rays.len()).filter(|&i| exact[i].occluded).collect();
    let a: Vec<f64> = covered.iter().map(|&i| exact[i].tau).collect();
    let f: Vec<f64> = covered.iter().map(|&i| got[i].tau).collect();
    let agree = (0..rays.len())
        .filter(|&i| exact[i].occluded == got[i].occluded)
        .count();
    (
        Scores::of(&a, &f).unwrap().wmape.unwrap(),
        agree as f64 / rays.len() as f64,
    )
}

/// A solid torus voxelised at voxel centres in a translated box, σ_t constant (never trained on:
/// the corpus draws tori in brick windows with other radii and orientations).
fn torus(res: usize, sigma: f32) -> VoxelGrid {
    let bounds = Bounds::new([2.0, -1.0, 0.5], [4.0, 1.0, 2.5]).unwrap();
    VoxelGrid::from_fn([res; 3], bounds, |[x, y, z]| {
        let p = [x, y, z].map(|i| (i as f64 + 0.5) / res as f64 - 0.5);
        // Tilted about x by 0.4 rad.
        let (c, s) = (0.4f64.cos(), 0.4f64.sin());
        let (py, pz) = (c * p[1] - s * p[2], s * p[1] + c * p[2]);
        let ring = (p[0] * p[0] + py * py).sqrt() - 0.27;
        if ring * ring + pz * pz <= 0.1 * 0.1 {
            sigma
        } else {
            0.0
        }
    })
    .unwrap()
}

fn demo_options(grid: &VoxelGrid) -> Options {
    Options {
        brick_size: 8,
        latent_bits: 8,
        max_bytes: Some(grid.sigma_t().len() * 4 / 25),
        out_of_domain: compositor::OutOfDomain::TraceExactly,
    }
}

#[test]
fn composited_tau_and_occlusion_of_held_out_volumes_are_close_to_exact() {
    let model = committed();
    let cloud = voxel_grid::generate::octave_cloud(64, 3.0, 0x4e1d).unwrap();
    for (name, grid, bound) in [
        // Measured: 0.0136 and 2e-20 (the torus fits whole within the budget); the model and
        // the rays are fixed, so the margin is for other CPUs' rounding only.
        ("multi-octave cloud", cloud, 0.015),
        ("torus σ 30", torus(64, 30.0), 1e-9),
    ] {
        let comp = BrickCompositor::new(&model, &grid, demo_options(&grid)).unwrap();
        let stats = comp.stats();
        assert!(
            stats.representation_bytes * 25 <= stats.dense_bytes,
            "{name}: {stats:?}"
        );
        let (wmape, agree) = scores(&grid, &comp, &rays_into_box(grid.bounds(), 4000, 11, 0.0));
        assert!(wmape <= bound, "{name}: wMAPE {wmape} > {bound}");
        // Random rays from every direction graze the cloud's wisps far more than a view does.
        assert!(agree >= 0.97, "{name}: M agreement {agree}");
    }
}

/// A hollow sphere one voxel thick (the voxels whose centre lies within half a voxel of radius
/// 0.37 of the box), one σ_t: the case where one byte per 2×2×2 block cannot say which voxels
/// are occupied.
fn one_voxel_shell(res: usize, sigma: f32) -> VoxelGrid {
    let bounds = Bounds::new([-1.0, 0.0, 0.0], [1.0, 2.0, 2.0]).unwrap();
    VoxelGrid::from_fn([res; 3], bounds, |[x, y, z]| {
        let p = [x, y, z].map(|i| (i as f64 + 0.5) / res as f64 - 0.5);
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if (r - 0.37).abs() * res as f64 <= 0.5 {
            sigma
        } else {
            0.0
        }
    })
    .unwrap()
}

#[test]
fn on_a_one_voxel_shell_occupancy_masks_make_the_composite_nearly_exact() {
    let model = committed();
    let linear = Model::linear_code().unwrap();
    // Opaque-ish (σ 30) and at dense/50: at dense/25 the whole sparse shell fits stored and
    // every method is exact, which would test nothing.
    let grid = one_voxel_shell(64, 30.0);
    let rays = rays_into_box(grid.bounds(), 4000, 21, 0.0);
    let options = Options {
        max_bytes: Some(grid.sigma_t().len() * 4 / 50),
        ..demo_options(&grid)
    };
    let learned = BrickCompositor::new(&model, &grid, options).unwrap();
    let control = BrickCompositor::block_mean(&grid, options).unwrap();
    let code = Compositor::with_options(&linear, &grid, options).unwrap();
    for c in [&learned, &control] {
        assert!(c.stats().representation_bytes <= options.max_bytes.unwrap());
        assert!(c.stats().masked_octants > 0, "{:?}", c.stats());
    }
    let (learned, learned_m) = scores(&grid, &learned, &rays);
    let (control, _) = scores(&grid, &control, &rays);
    let (code, _) = scores(&grid, &code, &rays);
    // Block means store each block's σ mass exactly (to 8 bits); a mask puts it on the occupied
    // voxels, so the control is exact but for the rounding of the means.
    assert!(control < 0.01, "control {control}");
    assert!(
        learned <= 0.5 * code,
        "learned {learned} vs linear code {code}"
    );
    assert!(learned_m >= 0.99, "M agreement {learned_m}");
}

#[test]
fn the_learned_model_beats_the_linear_code_at_equal_bytes_on_held_out_bricks() {
    let model = committed();
    let linear = Model::linear_code().unwrap();
    // Without refinement both store 64 numbers (8-bit) and one f32 per distinct brick.
    let options = Options {
        brick_size: 8,
        latent_bits: 8,
        max_bytes: None,
        out_of_domain: compositor::OutOfDomain::Extrapolate,
    };
    let (mut learned_total, mut linear_total) = (0.0, 0.0);
    for (seed, grid) in [
        (1, torus(48, 12.0)),
        (
            2,
            voxel_grid::generate::octave_cloud(48, 6.0, 0x77).unwrap(),
        ),
        (3, voxel_grid::generate::sphere(40, 20.0).unwrap()),
    ] {
        let rays = rays_into_box(grid.bounds(), 3000, seed, 0.0);
        let learned = BrickCompositor::new(&model, &grid, options).unwrap();
        let code = Compositor::with_options(&linear, &grid, options).unwrap();
        let (a, _) = scores(&grid, &learned, &rays);
        let (b, _) = scores(&grid, &code, &rays);
        // The same bytes but for the learned model's byte of octant flags per occupied brick.
        let (learned_bytes, code_bytes) = (
            learned.stats().representation_bytes,
            code.stats().representation_bytes,
        );
        let occupied = grid
            .split_into_bricks(8)
            .unwrap()
            .bricks
            .iter()
            .filter(|b| !b.is_empty)
            .count();
        assert_eq!(learned_bytes, code_bytes + occupied, "grid {seed}");
        assert!(a < b, "grid {seed}: learned {a} ≥ linear code {b}");
        learned_total += a;
        linear_total += b;
    }
    assert!(
        learned_total < 0.8 * linear_total,
        "learned {learned_total} vs linear {linear_total}"
    );
}

#[test]
fn bytes_are_the_index_plus_the_distinct_codes_plus_the_stored_sub_bricks() {
    let model = committed();
    let grid = voxel_grid::generate::octave_cloud(40, 4.0, 9).unwrap();
    let edge = (grid.bounds().max().x - grid.bounds().min().x) as f64 / 40.0 * 8.0;
    // The parts computed here: 5³ bricks, the occupied ones' codes, distinct (scale, numbers).
    let local: Vec<f32> = grid
        .sigma_t()
        .iter()
        .map(|&v| (v as f64 * edge) as f32)
        .collect();
    let scene = Scene::of([40; 3], &local);
    let codes = model.encode(&scene, [40; 3], &local, 8).unwrap();
    let mut distinct: Vec<(u32, Vec<u32>)> = codes
        .iter()
        .map(|c| {
            (
                c.scale.to_bits(),
                c.latent.iter().map(|v| v.to_bits()).collect(),
            )
        })
        .collect();
    distinct.sort();
    distinct.dedup();
    // A byte of flags per occupied brick says which octants read the interpolated block means.
    let expected = 125 * 4 + distinct.len() * code_bytes(8) + scene.occupied.len();
    assert_eq!(code_bytes(8), 64 + 4);
    let plain = Options {
        max_bytes: None,
        ..demo_options(&grid)
    };
    let stats = BrickCompositor::new(&model, &grid, plain).unwrap().stats();
    assert_eq!(stats.representation_bytes, expected);
    assert_eq!(stats.unique_latents, distinct.len());
    assert_eq!(stats.raw_bricks, 0);
    // With a budget: a refined brick's table costs 8·4 + 2 + 4 bytes, an octant's occupancy mask
    // 64 bits, a distinct octant at 4 bits 32 + 4 bytes and at 8 bits 64 + 4; the total stays
    // within the budget and is the sum of those parts.
    let budget = expected + 3000;
    let refined = BrickCompositor::new(
        &model,
        &grid,
        Options {
            max_bytes: Some(budget),
            ..plain
        },
    )
    .unwrap()
    .stats();
    assert!(refined.representation_bytes <= budget);
    assert!(refined.raw_bricks > 0);
    assert!(
        refined.masked_octants
            + refined.residual_octants
            + refined.coarse_octants
            + refined.stored_octants
            > 0
    );
    assert_eq!(
        refined.representation_bytes - expected,
        refined.raw_bricks * 38
            + refined.masked_octants * 8
            + refined.residual_octants * 44
            + refined.coarse_octants * 36
            + refined.stored_octants * 68,
        "{refined:?}"
    );
}

#[test]
fn the_learned_model_beats_its_non_learned_control_where_bytes_are_scarce() {
    let model = committed();
    // Budgets where the ladder cannot store every octant (the torus is sparse: it fits whole
    // at dense/40), so what the decoder writes counts.
    let at = |grid: &VoxelGrid, compression: usize| Options {
        max_bytes: Some(grid.sigma_t().len() * 4 / compression),
        ..demo_options(grid)
    };
    let torus = torus(64, 30.0);
    let cloud =
        voxel_grid::generate::generate(voxel_grid::generate::Shape::Cloud, 64, 8.0, 0x33).unwrap();
    for (name, grid, compression, ratio) in [
        // Measured: 0.33× on the torus, 0.98× on the smooth cloud (where each octant reads the
        // interpolation its probes prefer).
        ("torus σ 30", &torus, 100, 0.4),
        ("smooth cloud", &cloud, 40, 1.0),
    ] {
        let options = at(grid, compression);
        let rays = rays_into_box(grid.bounds(), 4000, 5, 0.0);
        let learned = BrickCompositor::new(&model, grid, options).unwrap();
        let control = BrickCompositor::block_mean(grid, options).unwrap();
        for c in [&learned, &control] {
            assert!(c.stats().representation_bytes <= options.max_bytes.unwrap());
        }
        let (a, _) = scores(grid, &learned, &rays);
        let (b, _) = scores(grid, &control, &rays);
        assert!(a <= ratio * b, "{name}: learned {a} vs control {b}");
        if name == "smooth cloud" {
            // Where the decoder is no better than the interpolation, octants read the latter.
            assert!(
                learned.stats().interpolated_octants > 0,
                "{:?}",
                learned.stats()
            );
        }
    }
}
