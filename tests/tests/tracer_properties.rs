//! Property tests of the exact tracer: invariances of Beer–Lambert transmittance that any correct
//! tracer must satisfy, and agreement with an independent plane-crossing integrator.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use proptest::prelude::*;
use voxel_grid::{Bounds, Vec3, VoxelGrid};
use voxtau_tests::tracer_agrees;

/// An f32 in `[lo, hi)` on a grid of 2²⁰ steps (proptest's own f32 ranges can trip an assertion
/// of its sampler in debug builds).
fn f32_in(lo: f32, hi: f32) -> impl Strategy<Value = f32> + Clone {
    (0u32..1 << 20).prop_map(move |k| lo + (hi - lo) * (k as f32 / (1u32 << 20) as f32))
}

/// Small random grids over random boxes, σ_t log-uniform over six decades or zero.
fn grids() -> impl Strategy<Value = VoxelGrid> {
    (
        [1usize..6, 1usize..6, 1usize..6],
        [f32_in(-3.0, 3.0), f32_in(-3.0, 3.0), f32_in(-3.0, 3.0)],
        [f32_in(0.2, 4.0), f32_in(0.2, 4.0), f32_in(0.2, 4.0)],
        0.0f64..1.0,
        any::<u64>(),
    )
        .prop_map(|(res, min, size, fill, seed)| {
            let mut rng = voxel_grid::random::SplitMix64::new(seed);
            let n = res.iter().product();
            let sigma = (0..n)
                .map(|_| {
                    if rng.next_f64() < fill {
                        10f64.powf(rng.next_f64() * 6.0 - 3.0) as f32
                    } else {
                        0.0
                    }
                })
                .collect();
            let min = Vec3::from_array(min);
            VoxelGrid::new(
                res,
                Bounds::new(min, min + Vec3::from_array(size)).unwrap(),
                sigma,
            )
            .unwrap()
        })
}

/// A ray from a point around the grid's box towards a point in or near it, in box-relative
/// coordinates (0..1 inside the box).
fn relative_rays() -> impl Strategy<Value = ([f64; 3], [f64; 3])> {
    (
        [-1.0f64..2.0, -1.0f64..2.0, -1.0f64..2.0],
        [-0.2f64..1.2, -0.2f64..1.2, -0.2f64..1.2],
    )
}

fn world_ray(grid: &VoxelGrid, rel: ([f64; 3], [f64; 3])) -> Option<Ray> {
    let lo = grid.bounds().min();
    let ext = grid.bounds().extent();
    let a = lo + DVec3::from_array(rel.0) * ext;
    let b = lo + DVec3::from_array(rel.1) * ext;
    Ray::new(a, b - a).ok()
}

/// Every skipping structure at brick sizes 1 to 8.
fn modes() -> Vec<Skipping> {
    let mut modes = vec![Skipping::None, Skipping::Auto];
    for brick_size in [1, 2, 3, 8] {
        modes.push(Skipping::BrickDda { brick_size });
        modes.push(Skipping::BrickBvh { brick_size });
    }
    modes
}

/// What makes a ray adversarial: a direction component replaced by zero, a subnormal, a tiny or
/// a huge value, and the origin moved onto a voxel plane along one axis.
#[derive(Debug, Clone)]
struct Tweak {
    component: Option<(usize, f64)>,
    on_plane: Option<(usize, u32)>,
}

fn adversarial_tweaks() -> impl Strategy<Value = Tweak> {
    let value = prop_oneof![
        Just(0.0),
        Just(5e-324),
        Just(-5e-324),
        Just(1e-310),
        Just(-1e-300),
        Just(1e-30),
        Just(1e30),
        Just(-1e300),
    ];
    (
        proptest::option::of((0usize..3, value)),
        proptest::option::of((0usize..3, 0u32..8)),
    )
        .prop_map(|(component, on_plane)| Tweak {
            component,
            on_plane,
        })
}

impl Tweak {
    fn apply(&self, grid: &VoxelGrid, ray: Ray) -> Ray {
        let mut origin = ray.origin();
        let mut direction = ray.direction();
        if let Some((a, k)) = self.on_plane {
            let res = grid.resolution()[a];
            let lo = grid.bounds().min()[a];
            let h = grid.voxel_size()[a];
            origin[a] = lo + (k as usize % (res + 1)) as f64 * h;
        }
        if let Some((a, v)) = self.component {
            direction[a] = v;
        }
        Ray::new(origin, direction).unwrap_or(ray)
    }
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()) + 1e-300
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2048))]

    #[test]
    fn agrees_with_the_plane_crossing_integrator(g in grids(), r in relative_rays(), tweak in adversarial_tweaks()) {
        let Some(ray) = world_ray(&g, r) else { return Ok(()) };
        let ray = tweak.apply(&g, ray);
        let answers: Vec<_> = modes()
            .into_iter()
            .map(|m| DdaTracer::with_options(&g, m, None).unwrap().trace_ray(&ray))
            .collect();
        if let Err(message) = tracer_agrees(&g, &ray, &ray, false, &answers) {
            return Err(TestCaseError::fail(message));
        }
        for t in answers {
            prop_assert!((0.0..=1.0).contains(&t.tau));
        }
    }

    #[test]
    fn scaling_sigma_by_k_and_the_box_by_one_over_k_keeps_tau(g in grids(), r in relative_rays(), j in -8i32..8, fine in prop_oneof![Just(1.0f32), f32_in(0.5, 2.0)]) {
        // A power of two scales the f32 bounds and σ_t exactly; other factors are checked to the
        // f32 rounding of the scaled inputs themselves.
        let k = 2f32.powi(j) * fine;
        let Some(ray) = world_ray(&g, r) else { return Ok(()) };
        let b = g.bounds();
        let scaled_box = Bounds::new((b.min() / k as f64).as_vec3(), (b.max() / k as f64).as_vec3()).unwrap();
        let scaled = VoxelGrid::new(g.resolution(), scaled_box, g.sigma_t().iter().map(|s| s * k).collect()).unwrap();
        let Some(scaled_ray) = world_ray(&scaled, r) else { return Ok(()) };
        let a = DdaTracer::new(&g).trace_ray(&ray);
        let s = DdaTracer::new(&scaled).trace_ray(&scaled_ray);
        // Inexact factors change the problem itself: the scaled f32 planes move by an ulp or so,
        // so each crossing shifts by ~1e-7 of the box and the answers may differ by the densest
        // σ_t times such a length (seen: 1.4e-4 relative with σ_t 710 beside 1.0, both answers
        // equal to the plane-crossing integrator's for their own grid).
        let (tolerance, slack) = if fine == 1.0 {
            (1e-12, 0.0)
        } else {
            (1e-4, g.sigma_range().1 as f64 * b.extent().length() * 1e-6)
        };
        prop_assert!(
            (a.optical_depth - s.optical_depth).abs()
                <= tolerance * a.optical_depth.max(s.optical_depth) + slack,
            "{} vs {}", a.optical_depth, s.optical_depth
        );
    }

    #[test]
    fn refining_voxels_into_eight_children_keeps_tau(g in grids(), r in relative_rays()) {
        let Some(ray) = world_ray(&g, r) else { return Ok(()) };
        let [nx, ny, nz] = g.resolution();
        let fine = VoxelGrid::from_fn([2 * nx, 2 * ny, 2 * nz], g.bounds(), |[x, y, z]| g.sigma_at([x / 2, y / 2, z / 2])).unwrap();
        let a = DdaTracer::new(&g).trace_ray(&ray);
        let f = DdaTracer::new(&fine).trace_ray(&ray);
        prop_assert!(close(a.optical_depth, f.optical_depth, 1e-9), "{} vs {}", a.optical_depth, f.optical_depth);
    }

    #[test]
    fn tau_of_the_whole_is_the_product_of_its_parts(g in grids(), r in relative_rays(), split in 0.0f64..1.0) {
        let Some(ray) = world_ray(&g, r) else { return Ok(()) };
        let tracer = DdaTracer::new(&g);
        let whole = tracer.trace_ray(&ray);
        let s = split * 3.0 * g.bounds().extent().length();
        let first = Ray::with_t_max(ray.origin(), ray.direction(), s).unwrap();
        let rest = Ray::new(ray.at(s), ray.direction()).unwrap();
        let (a, b) = (tracer.trace_ray(&first), tracer.trace_ray(&rest));
        prop_assert!(close(whole.optical_depth, a.optical_depth + b.optical_depth, 1e-9));
        prop_assert!(close(whole.tau, a.tau * b.tau, 1e-9));
    }

    #[test]
    fn tau_through_the_grid_is_the_product_over_its_bricks(g in grids(), r in relative_rays(), size in 1usize..4, corner in [-8i32..8, -8i32..8, -8i32..8]) {
        // Brick boxes are f32 like every grid's, so put the voxel planes on exactly representable
        // values (voxel edge 1/4, corner on a multiple of 1/4): then every brick face is exactly a
        // grid plane and the product must hold to rounding.
        let min = Vec3::from_array(corner.map(|c| c as f32 * 0.25));
        let res = g.resolution();
        let size_world = Vec3::new(res[0] as f32, res[1] as f32, res[2] as f32) * 0.25;
        let g = g.with_bounds(Bounds::new(min, min + size_world).unwrap());
        let Some(ray) = world_ray(&g, r) else { return Ok(()) };
        let whole = DdaTracer::new(&g).trace_ray(&ray);
        let bricks = g.split_into_bricks(size).unwrap();
        let mut od = 0.0;
        for b in &bricks.bricks {
            od += DdaTracer::new(&b.to_grid()).trace_ray(&ray).optical_depth;
        }
        prop_assert!(close(whole.optical_depth, od, 1e-9), "{} vs {}", whole.optical_depth, od);
    }

    #[test]
    fn a_reversed_segment_has_the_same_tau(g in grids(), r in relative_rays()) {
        let lo = g.bounds().min();
        let ext = g.bounds().extent();
        let a = lo + DVec3::from_array(r.0) * ext;
        let b = lo + DVec3::from_array(r.1) * ext;
        let len = (b - a).length();
        if len == 0.0 { return Ok(()) }
        let tracer = DdaTracer::new(&g);
        let fwd = tracer.trace_ray(&Ray::with_t_max(a, b - a, len).unwrap());
        let back = tracer.trace_ray(&Ray::with_t_max(b, a - b, len).unwrap());
        prop_assert!(close(fwd.optical_depth, back.optical_depth, 1e-9), "{} vs {}", fwd.optical_depth, back.optical_depth);
    }

    #[test]
    fn tau_never_increases_when_sigma_increases(g in grids(), r in relative_rays(), voxel in any::<prop::sample::Index>(), add in f32_in(0.0, 10.0)) {
        let Some(ray) = world_ray(&g, r) else { return Ok(()) };
        let mut sigma = g.sigma_t().to_vec();
        let i = voxel.index(sigma.len());
        sigma[i] += add;
        let denser = VoxelGrid::new(g.resolution(), g.bounds(), sigma).unwrap();
        let a = DdaTracer::new(&g).trace_ray(&ray);
        let d = DdaTracer::new(&denser).trace_ray(&ray);
        prop_assert!(d.tau <= a.tau, "{} > {}", d.tau, a.tau);
        prop_assert!((0.0..=1.0).contains(&d.tau));
    }
}
