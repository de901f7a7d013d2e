//! The compositor against the exact tracer and the single-volume model.

use compositor::{BrickSegment, Compositor};
use ground_truth::{DVec3, DdaTracer, Ray, Skipping, clip_to_box};
use neural_model::estimator::NeuralVolume;
use neural_model::model::{Model, ModelConfig};
use voxel_grid::random::SplitMix64;
use voxel_grid::{Bounds, VoxelGrid};
use voxtau_tests::rays_into_box;

fn chord_model() -> Model {
    Model::new(ModelConfig::chord(64), 1).unwrap()
}

/// A random grid with about `fill` of its voxels occupied, σ up to `sigma_max`.
fn random_grid(res: [usize; 3], bounds: Bounds, fill: f64, sigma_max: f64, seed: u64) -> VoxelGrid {
    let mut rng = SplitMix64::new(seed);
    VoxelGrid::from_fn(res, bounds, |_| {
        if rng.next_f64() < fill {
            (sigma_max * rng.next_f64()) as f32
        } else {
            0.0
        }
    })
    .unwrap()
}

#[test]
fn with_bricks_of_4_the_chord_model_composites_to_the_exact_answer() {
    let model = chord_model();
    let bounds = Bounds::new([-1.0, 0.0, 2.0], [1.0, 1.5, 3.0]).unwrap();
    // 16×12×8 cubic voxels of edge 0.125, not a multiple of every brick size: padding is exercised.
    let grid = random_grid([16, 12, 8], bounds, 0.3, 20.0, 3);
    let exact = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
    for brick in [1usize, 2, 4] {
        let comp = Compositor::new(&model, &grid, brick).unwrap();
        let rays = rays_into_box(bounds, 2000, 7, 0.2);
        let (got, _) = comp.trace_counted(&rays).unwrap();
        for (ray, g) in rays.iter().zip(&got) {
            let e = exact.trace_ray(ray);
            assert!(
                (g.optical_depth - e.optical_depth).abs() <= 1e-4 * (1.0 + e.optical_depth),
                "brick {brick}: {g:?} vs {e:?}"
            );
        }
    }
}

#[test]
fn a_grid_that_fits_one_brick_equals_the_single_volume_model() {
    let model = chord_model();
    let grid = random_grid([8; 3], Bounds::unit(), 0.5, 10.0, 5);
    let single = NeuralVolume::new(&model, &grid).unwrap();
    let comp = Compositor::new(&model, &grid, 8).unwrap();
    let rays = rays_into_box(Bounds::unit(), 1000, 9, 0.2);
    let a = single.trace_rays(&rays).unwrap();
    let (b, _) = comp.trace_counted(&rays).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x.optical_depth - y.optical_depth).abs() <= 1e-5 * (1.0 + x.optical_depth));
        assert_eq!(x.occluded, y.occluded);
    }
}

#[test]
fn the_brick_walk_is_in_ray_order_and_splits_the_exact_answer() {
    let model = chord_model();
    let bounds = Bounds::new([0.0; 3], [2.0, 1.0, 1.5]).unwrap();
    let grid = random_grid([32, 16, 24], bounds, 0.4, 5.0, 11);
    let exact = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
    let comp = Compositor::new(&model, &grid, 8).unwrap();
    let edge = 2.0 / 32.0 * 8.0;
    let mut segments: Vec<BrickSegment> = Vec::new();
    let mut axis_aligned = rays_into_box(bounds, 3000, 13, 0.2);
    axis_aligned.push(Ray::new(DVec3::new(-1.0, 0.5, 0.5), DVec3::X).unwrap());
    axis_aligned.push(Ray::new(DVec3::new(0.5, 0.5, 9.0), -DVec3::Z).unwrap());
    // Along a brick face.
    axis_aligned.push(Ray::new(DVec3::new(0.5, -1.0, 0.5), DVec3::Y).unwrap());
    for ray in &axis_aligned {
        comp.walk(ray, &mut segments);
        let whole = exact.trace_ray(ray).optical_depth;
        let mut sum = 0.0;
        for (i, s) in segments.iter().enumerate() {
            assert!(s.t1 > s.t0);
            if i > 0 {
                assert_eq!(
                    s.t0,
                    segments[i - 1].t1,
                    "segments are contiguous, in order"
                );
                assert_ne!(s.cell, segments[i - 1].cell);
            }
            // The segment's midpoint lies in its brick's box.
            let mid = ray.at(0.5 * (s.t0 + s.t1));
            let b = [s.cell % 4, (s.cell / 4) % 2, s.cell / 8];
            for a in 0..3 {
                let lo = b[a] as f64 * edge;
                assert!(mid[a] >= lo - 1e-12 && mid[a] <= lo + edge + 1e-12, "{s:?}");
            }
            let part = Ray::with_t_max(ray.at(s.t0), ray.direction(), s.t1 - s.t0).unwrap();
            sum += exact.trace_ray(&part).optical_depth;
        }
        // Π τ over the bricks = τ of the whole ray.
        assert!(
            (sum - whole).abs() <= 1e-9 * (1.0 + whole),
            "{sum} vs {whole}"
        );
        let padded_hi = DVec3::new(2.0, 1.0, 1.5);
        let length = clip_to_box(ray, DVec3::ZERO, padded_hi).map_or(0.0, |(a, b)| b - a);
        let walked: f64 = segments.iter().map(|s| s.t1 - s.t0).sum();
        assert!((walked - length).abs() < 1e-12, "{walked} vs {length}");
    }
}

#[test]
fn empty_bricks_are_never_queried_and_deduplication_changes_nothing() {
    let model = chord_model();
    // A 32³ grid with two identical occupied bricks (and the rest empty), brick 8.
    let mut rng = SplitMix64::new(17);
    let pattern: Vec<f32> = (0..512).map(|_| 6.0 * rng.next_f64() as f32).collect();
    let grid = VoxelGrid::from_fn([32; 3], Bounds::unit(), |[x, y, z]| {
        let inside = |b: [usize; 3]| (0..3).all(|a| [x, y, z][a] / 8 == b[a]);
        if inside([1, 1, 1]) || inside([2, 1, 1]) {
            pattern[x % 8 + 8 * (y % 8 + 8 * (z % 8))]
        } else {
            0.0
        }
    })
    .unwrap();
    let comp = Compositor::new(&model, &grid, 8).unwrap();
    let stats = comp.stats();
    assert_eq!(
        (stats.bricks, stats.occupied_bricks, stats.unique_latents),
        (64, 2, 1)
    );
    let rays = rays_into_box(Bounds::unit(), 4000, 19, 0.2);
    let (got, queries) = comp.trace_counted(&rays).unwrap();
    // Count by the walk: one query per crossing of an occupied brick, none for empty ones.
    let occupied = [1 + 4 * (1 + 4), 2 + 4 * (1 + 4)];
    let mut segments = Vec::new();
    let mut expected = 0;
    for r in &rays {
        comp.walk(r, &mut segments);
        expected += segments
            .iter()
            .filter(|s| occupied.contains(&s.cell))
            .count();
    }
    assert_eq!(queries, expected);
    // Without deduplication: each occupied brick encoded as its own volume and composited by hand.
    let brick_grid = |b: usize| {
        let x0 = 8 * (1 + b);
        let sigma: Vec<f32> = (0..512)
            .map(|i| grid.sigma_at([x0 + i % 8, 8 + (i / 8) % 8, 8 + i / 64]))
            .collect();
        let lo = [x0 as f32 / 32.0, 0.25, 0.25];
        VoxelGrid::new(
            [8; 3],
            Bounds::new(
                voxel_grid::Vec3::from(lo),
                voxel_grid::Vec3::new(lo[0] + 0.25, 0.5, 0.5),
            )
            .unwrap(),
            sigma,
        )
        .unwrap()
    };
    let (b0, b1) = (brick_grid(0), brick_grid(1));
    let (v0, v1) = (
        NeuralVolume::new(&model, &b0).unwrap(),
        NeuralVolume::new(&model, &b1).unwrap(),
    );
    let (a0, a1) = (v0.trace_rays(&rays).unwrap(), v1.trace_rays(&rays).unwrap());
    for i in 0..rays.len() {
        let od = a0[i].optical_depth + a1[i].optical_depth;
        assert!(
            (got[i].optical_depth - od).abs() <= 1e-5 * (1.0 + od),
            "{i}: {} vs {od}",
            got[i].optical_depth
        );
        assert_eq!(got[i].occluded, a0[i].occluded || a1[i].occluded);
    }
}

#[test]
fn bricks_outside_the_model_domain_are_traced_exactly_and_bad_settings_are_errors() {
    let model = chord_model();
    // σ 1000 in a unit cube, bricks of 8 of 16: σ_local = 500 > 16.
    let grid = random_grid([16; 3], Bounds::unit(), 0.2, 1000.0, 23);
    let comp = Compositor::new(&model, &grid, 8).unwrap();
    assert_eq!(comp.stats().exact_bricks, comp.stats().occupied_bricks);
    let exact = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
    let rays = rays_into_box(Bounds::unit(), 500, 29, 0.2);
    let (got, queries) = comp.trace_counted(&rays).unwrap();
    assert_eq!(queries, 0);
    for (r, g) in rays.iter().zip(&got) {
        let e = exact.trace_ray(r);
        assert!((g.optical_depth - e.optical_depth).abs() <= 1e-9 * (1.0 + e.optical_depth));
        assert_eq!(g.occluded, e.occluded);
    }
    assert!(matches!(
        Compositor::new(&model, &grid, 3),
        Err(compositor::CompositorError::InvalidBrickSize { brick_size: 3 })
    ));
    let stretched = VoxelGrid::new(
        [4; 3],
        Bounds::new([0.0; 3], [1.0, 2.0, 1.0]).unwrap(),
        vec![1.0; 64],
    )
    .unwrap();
    let e = Compositor::new(&model, &stretched, 2)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("cubic voxels"), "{e}");
}

#[test]
fn splitting_within_a_budget_is_exact_when_unbounded_and_respects_the_budget_otherwise() {
    use compositor::Options;
    let model = chord_model();
    let grid = random_grid(
        [32, 16, 24],
        Bounds::new([0.0; 3], [2.0, 1.0, 1.5]).unwrap(),
        0.3,
        10.0,
        31,
    );
    let exact = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
    let rays = rays_into_box(grid.bounds(), 2000, 37, 0.2);
    // Unbounded: every brick with detail below its 4³ code is split into exact 4³ sub-bricks.
    let options = |bits, max_bytes| Options {
        brick_size: 8,
        latent_bits: bits,
        max_bytes,
        out_of_domain: compositor::OutOfDomain::TraceExactly,
    };
    let all = Compositor::with_options(&model, &grid, options(32, Some(usize::MAX / 2))).unwrap();
    assert_eq!(all.stats().split_bricks, all.stats().occupied_bricks);
    let (got, _) = all.trace_counted(&rays).unwrap();
    for (r, g) in rays.iter().zip(&got) {
        let e = exact.trace_ray(r);
        assert!(
            (g.optical_depth - e.optical_depth).abs() <= 1e-4 * (1.0 + e.optical_depth),
            "{g:?} vs {e:?}"
        );
    }
    // A budget between "no splits" and "all splits" is respected, and splits some bricks.
    let none = Compositor::with_options(&model, &grid, options(32, None))
        .unwrap()
        .stats();
    let budget = (none.representation_bytes + all.stats().representation_bytes) / 2;
    let some = Compositor::with_options(&model, &grid, options(32, Some(budget)))
        .unwrap()
        .stats();
    assert!(
        some.representation_bytes <= budget,
        "{some:?} over {budget}"
    );
    assert!(
        some.split_bricks > 0 && some.split_bricks < some.occupied_bricks,
        "{some:?}"
    );
    // 8-bit latents: a quarter of the latent bytes; each code value moves by at most half a step
    // (its latent's largest value / 254), so a ray's optical depth moves by at most
    // Σ chord × half-step ≤ √3 · max σ_local / 254 per brick crossed (here 5/254·√3 ≈ 0.034),
    // and over many rays the errors mostly cancel.
    let full = Compositor::with_options(&model, &grid, options(32, None)).unwrap();
    let small = Compositor::with_options(&model, &grid, options(8, None)).unwrap();
    assert_eq!(
        small.stats().representation_bytes - small.stats().bricks * 4,
        small.stats().unique_latents * (64 + 4)
    );
    let (a, _) = full.trace_counted(&rays).unwrap();
    let (b, _) = small.trace_counted(&rays).unwrap();
    let (mut moved, mut total) = (0.0, 0.0);
    for (x, y) in a.iter().zip(&b) {
        let d = (x.optical_depth - y.optical_depth).abs();
        assert!(d <= 9.0 * 0.034, "{x:?} vs {y:?}");
        moved += d;
        total += x.optical_depth;
    }
    assert!(moved < 0.01 * total, "{moved} of {total}");
    assert!(matches!(
        Compositor::with_options(&model, &grid, options(16, None)),
        Err(compositor::CompositorError::InvalidLatentBits { bits: 16 })
    ));
}

#[test]
fn out_of_domain_bricks_can_be_split_into_the_domain() {
    use compositor::{Options, OutOfDomain};
    let model = chord_model();
    // σ up to 60 in a unit cube, bricks of 8 of 16 (edge 0.5): σ_local up to 30, halved to 15.
    let grid = random_grid([16; 3], Bounds::unit(), 0.3, 60.0, 41);
    let options = Options {
        brick_size: 8,
        latent_bits: 32,
        max_bytes: None,
        out_of_domain: OutOfDomain::Split,
    };
    let comp = Compositor::with_options(&model, &grid, options).unwrap();
    let stats = comp.stats();
    assert!(stats.out_of_domain_bricks > 0, "{stats:?}");
    assert_eq!(stats.exact_bricks, 0);
    assert_eq!(stats.split_bricks, stats.out_of_domain_bricks);
    // Sub-bricks of 4³ are exact for the chord model: the composite is the exact answer.
    let exact = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
    let rays = rays_into_box(Bounds::unit(), 1000, 43, 0.2);
    let (got, queries) = comp.trace_counted(&rays).unwrap();
    assert!(queries > 0);
    for (r, g) in rays.iter().zip(&got) {
        let e = exact.trace_ray(r);
        assert!(
            (g.optical_depth - e.optical_depth).abs() <= 1e-4 * (1.0 + e.optical_depth),
            "{g:?} vs {e:?}"
        );
    }
}
