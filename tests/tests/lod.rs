//! Beams and the level-of-detail methods against closed forms, the exact tracer and brute force.

use compositor::lod::classic::Classic;
use compositor::lod::{Lod, LodMethod};
use ground_truth::beam::{Beam, BeamEstimator, Supersampled};
use ground_truth::{DVec3, DdaTracer, Ray, ThroughputEstimator};
use voxel_grid::random::SplitMix64;
use voxel_grid::sparse::SparseGrid;
use voxel_grid::{Bounds, VoxelGrid};

/// Every level-of-detail method, learned (the committed model) and not.
const METHODS: [LodMethod; 4] = [
    LodMethod::Learned,
    LodMethod::Classic(Classic::Mip),
    LodMethod::Classic(Classic::Table),
    LodMethod::Classic(Classic::Gamma),
];

fn lods(grid: &VoxelGrid) -> Vec<(LodMethod, Lod)> {
    let sparse = SparseGrid::from_dense(grid).unwrap();
    METHODS
        .iter()
        .map(|&m| (m, Lod::build(&sparse, m, None).unwrap()))
        .collect()
}

fn beam(o: [f64; 3], d: [f64; 3], w: f64) -> Beam {
    Beam::new(
        Ray::new(DVec3::from_array(o), DVec3::from_array(d)).unwrap(),
        w,
    )
    .unwrap()
}

#[test]
fn a_beam_narrower_than_a_voxel_is_the_exact_trace_of_its_ray() {
    let mut r = SplitMix64::new(3);
    let grid = VoxelGrid::from_fn(
        [24, 20, 16],
        Bounds::new([0.0; 3], [1.2, 1.0, 0.8]).unwrap(),
        |_| {
            if r.next_f64() < 0.4 {
                (r.next_f64() * 30.0) as f32
            } else {
                0.0
            }
        },
    )
    .unwrap();
    let exact = DdaTracer::new(&grid);
    let mut rng = SplitMix64::new(9);
    let beams: Vec<Beam> = (0..300)
        .map(|_| {
            let o = [rng.next_f64() * 1.2, rng.next_f64(), -1.0];
            let d = [rng.next_f64() - 0.5, rng.next_f64() - 0.5, 1.0];
            // Voxels are 0.05 wide: a beam of under one voxel.
            beam(o, d, 0.05 * rng.next_f64().max(0.01))
        })
        .collect();
    let rays: Vec<Ray> = beams.iter().map(|b| *b.ray()).collect();
    let want = exact.trace(&rays).unwrap();
    for (method, lod) in lods(&grid) {
        let got = lod.estimator(&exact).trace_beams(&beams).unwrap();
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.tau, w.tau, "{method:?}");
            assert_eq!(g.occluded, w.occluded as u8 as f64, "{method:?}");
        }
    }
    let one = Supersampled::new(&exact, 1)
        .unwrap()
        .trace_beams(&beams)
        .unwrap();
    for (g, w) in one.iter().zip(&want) {
        assert_eq!(g.tau, w.tau);
    }
}

#[test]
fn a_beam_through_a_homogeneous_slab_is_beer_lambert() {
    // A slab of σ 4 between z = 0.25 and 0.75 of a 32³ unit grid, on cell faces of every level.
    let sigma = 4.0f32;
    let grid = VoxelGrid::from_fn([32, 32, 32], Bounds::unit(), |v| {
        if (8..24).contains(&v[2]) { sigma } else { 0.0 }
    })
    .unwrap();
    let exact = DdaTracer::new(&grid);
    let lods = lods(&grid);
    for d in [[0.0, 0.0, 1.0], [0.15, -0.1, 1.0], [-0.2, 0.05, -1.0]] {
        let dir = DVec3::from_array(d).normalize();
        let want = (-(sigma as f64) * 0.5 / dir.z.abs()).exp();
        let start = [
            0.5 - 0.4 * dir.x / dir.z.abs(),
            0.5 - 0.4 * dir.y / dir.z.abs(),
        ];
        let z0 = if dir.z > 0.0 { 0.1 } else { 0.9 };
        // Beams of 1/8 and 1/4 of the box (4 and 8 voxels): every line crosses the whole slab.
        for width in [0.125, 0.25] {
            let b = beam([start[0], start[1], z0], d, width);
            for k in [1, 3, 8] {
                let t = Supersampled::new(&exact, k)
                    .unwrap()
                    .trace_beams(&[b])
                    .unwrap()[0];
                assert!(
                    (t.tau - want).abs() < 1e-12,
                    "exact {k}: {} vs {want}",
                    t.tau
                );
                assert_eq!(t.occluded, 1.0);
            }
            for (method, lod) in &lods {
                let t = lod.estimator(&exact).trace_beams(&[b]).unwrap()[0];
                // The non-learned cells are uniform here and exact; the learned texels are box
                // filtered over the cells' shadows, which a line near a cell edge splits.
                let tolerance = if *method == LodMethod::Learned {
                    1e-2
                } else {
                    1e-9
                };
                assert!(
                    (t.tau - want).abs() < tolerance * want,
                    "{method:?} width {width} {d:?}: {} vs {want}",
                    t.tau
                );
            }
        }
    }
}

#[test]
fn a_beams_exact_mean_converges_as_its_rays_grow() {
    // Opaque-ish x < 0.5 (16 voxels of 32), a beam along z a third over it: the mean τ is
    // (1/3)·e^(−σL) + 2/3. Stratified rays miss it by at most one column of strata: 1/k of the
    // contrast.
    let sigma_l = 2.5f64;
    let grid = VoxelGrid::from_fn(
        [32, 32, 8],
        Bounds::new([0.0; 3], [1.0, 1.0, 0.25]).unwrap(),
        |v| {
            if v[0] < 16 {
                (sigma_l / 0.25) as f32
            } else {
                0.0
            }
        },
    )
    .unwrap();
    let exact = DdaTracer::new(&grid);
    let width = 0.3;
    let b = beam([0.5 + width / 6.0, 0.41, -1.0], [0.0, 0.0, 1.0], width);
    let want = (-sigma_l).exp() / 3.0 + 2.0 / 3.0;
    let contrast = 1.0 - (-sigma_l).exp();
    let mut errors = Vec::new();
    for k in [1, 2, 4, 8, 16, 32, 64] {
        let t = Supersampled::new(&exact, k)
            .unwrap()
            .trace_beams(&[b])
            .unwrap()[0];
        let e = (t.tau - want).abs();
        assert!(e <= contrast / k as f64 + 1e-12, "k {k}: error {e}");
        errors.push(e);
    }
    assert!(errors[6] < 0.02 * contrast && errors[6] <= errors[0] && errors[0] > 0.1 * contrast);
}

#[test]
fn the_mip_map_of_a_constant_grid_is_exact_at_every_level() {
    let grid = VoxelGrid::filled(
        [64, 64, 32],
        Bounds::new([0.0; 3], [2.0, 2.0, 1.0]).unwrap(),
        1.5,
    )
    .unwrap();
    let sparse = SparseGrid::from_dense(&grid).unwrap();
    let lod = Lod::build(&sparse, LodMethod::Classic(Classic::Mip), None).unwrap();
    for l in 1..=lod.pyramid().top() {
        assert!(
            lod.pyramid().level(l).stats.iter().all(|s| s.mean == 1.5),
            "level {l}"
        );
    }
    let exact = DdaTracer::new(&grid);
    let estimator = lod.estimator(&exact);
    let mut rng = SplitMix64::new(4);
    for _ in 0..200 {
        let o = [rng.next_f64() * 2.0, rng.next_f64() * 2.0, -0.5];
        let d = DVec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, 1.0);
        let ray = Ray::new(DVec3::from_array(o), d).unwrap();
        let want = exact.trace_ray(&ray);
        for width in [0.07, 0.15, 0.3, 1.0, 5.0] {
            let t = estimator
                .trace_beams(&[Beam::new(ray, width).unwrap()])
                .unwrap()[0];
            assert!(
                (t.tau - want.tau).abs() <= 1e-12 + 1e-9 * want.tau,
                "width {width}: {} vs {}",
                t.tau,
                want.tau
            );
        }
    }
}

/// wMAPE of `got` against `want`.
fn wmape(want: &[f64], got: &[f64]) -> f64 {
    let err: f64 = want.iter().zip(got).map(|(a, b)| (a - b).abs()).sum();
    err / want.iter().sum::<f64>()
}

#[test]
fn the_committed_model_beats_the_mip_map_on_held_back_bricks() {
    // Volumes of 32³ voxels tiled from corpus windows the model never trained on (their own
    // seed), at optical depths per voxel from 0.01 to 0.3; beams of 8 voxels (level 3) at random
    // directions, against 16 × 16 exact rays each.
    let windows = neural_model::brick::corpus::patterns(0x7e57_b10c, 24);
    let w = neural_model::brick::corpus::WINDOW;
    let mut rng = SplitMix64::new(11);
    let (mut want, mut learned, mut mip) = (Vec::new(), Vec::new(), Vec::new());
    for v in 0..3 {
        let scale = 0.01 * 30f64.powf(rng.next_f64());
        let n = 2 * w;
        let pick: [usize; 8] = std::array::from_fn(|k| (8 * v + k) % 24);
        let grid = VoxelGrid::from_fn([n; 3], Bounds::unit(), |[x, y, z]| {
            let k = x / w + 2 * (y / w) + 4 * (z / w);
            let i = (x % w) + w * ((y % w) + w * (z % w));
            (windows[pick[k] * w * w * w + i] as f64 * scale * n as f64) as f32
        })
        .unwrap();
        let exact = DdaTracer::new(&grid);
        let sparse = SparseGrid::from_dense(&grid).unwrap();
        let beams: Vec<Beam> = (0..400)
            .map(|_| {
                let z = 2.0 * rng.next_f64() - 1.0;
                let phi = std::f64::consts::TAU * rng.next_f64();
                let s = (1.0 - z * z).sqrt();
                let d = DVec3::new(s * phi.cos(), s * phi.sin(), z);
                let target = DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64()) * 0.6
                    + DVec3::splat(0.2);
                Beam::new(Ray::new(target - d * 2.0, d).unwrap(), 8.0 / n as f64).unwrap()
            })
            .collect();
        let reference = Supersampled::new(&exact, 16)
            .unwrap()
            .trace_beams(&beams)
            .unwrap();
        let covered: Vec<usize> = (0..beams.len())
            .filter(|&i| reference[i].tau < 0.999)
            .collect();
        let answer = |m: LodMethod| {
            let lod = Lod::build(&sparse, m, None).unwrap();
            lod.estimator(&exact).trace_beams(&beams).unwrap()
        };
        let (l, m) = (
            answer(LodMethod::Learned),
            answer(LodMethod::Classic(Classic::Mip)),
        );
        for &i in &covered {
            want.push(reference[i].tau);
            learned.push(l[i].tau);
            mip.push(m[i].tau);
        }
    }
    let (e_learned, e_mip) = (wmape(&want, &learned), wmape(&want, &mip));
    assert!(want.len() > 500, "{} covered beams", want.len());
    assert!(
        e_learned < e_mip,
        "learned {e_learned} against the mip-map's {e_mip}"
    );
}
