//! Helpers shared by voxtau's cross-crate tests: where the shared reference data lives, and
//! independent computations (written here, not taken from the code under test) to compare with.

#![forbid(unsafe_code)]

pub mod fuzz;
pub mod rational;
pub mod sparse;

use glam::DVec3;
use rayon::prelude::*;
use std::path::PathBuf;
use voxel_grid::voxelize::Mesh;

/// The shared data folder (`../shared` beside the repository, or `$VOXTAU_SHARED`), if present.
/// Tests that need it print why they are skipped when it is absent.
pub fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("VOXTAU_SHARED") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"),
    };
    dir.is_dir().then_some(dir)
}

/// `shared_dir()/rel`, or `None` with a message naming the test that skips.
pub fn shared_file(rel: &str, test: &str) -> Option<PathBuf> {
    match shared_dir().map(|d| d.join(rel)).filter(|p| p.exists()) {
        Some(p) => Some(p),
        None => {
            skip(test, rel);
            None
        }
    }
}

/// Skips a test whose shared data is missing: a message on a developer's machine, a failure
/// under CI (`CI=true`), where a silent skip would leave the reference checks unrun.
fn skip(test: &str, rel: &str) {
    let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
    assert!(
        !ci,
        "{test}: ../shared/{rel} is missing, and CI must not skip the reference checks (set VOXTAU_SHARED to the shared folder)"
    );
    eprintln!("skipping {test}: ../shared/{rel} is not available");
}

/// The reference cases in ../shared/reference/gt: `(name, grid path)` for every `.vol`, sorted,
/// or `None` (with a message naming `test`) when the folder is absent.
pub fn reference_gt_cases(test: &str) -> Option<Vec<(String, PathBuf)>> {
    let Some(dir) = shared_dir()
        .map(|d| d.join("reference/gt"))
        .filter(|d| d.is_dir())
    else {
        skip(test, "reference/gt");
        return None;
    };
    let mut cases: Vec<(String, PathBuf)> = std::fs::read_dir(&dir)
        .expect("the reference folder is readable")
        .map(|e| e.expect("a readable entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "vol"))
        .map(|p| (p.file_stem().unwrap().to_string_lossy().into_owned(), p))
        .collect();
    cases.sort();
    Some(cases)
}

/// The generalised winding number of `mesh` at `p`: the sum of the signed solid angles of its
/// triangles over 4π (van Oosterom–Strackee), by brute force in f64. 1 inside a closed outward
/// `count` rays from a sphere around `bounds` (its radius the box's diagonal) towards random
/// points of the box, each target then moved by up to ±`spill`/2 of the box's extent along its
/// diagonal (so that with `spill > 0` a few rays miss); deterministic for `seed`.
pub fn rays_into_box(
    bounds: voxel_grid::Bounds,
    count: usize,
    seed: u64,
    spill: f64,
) -> Vec<ground_truth::Ray> {
    let mut rng = voxel_grid::random::SplitMix64::new(seed);
    let (lo, hi) = (bounds.min(), bounds.max());
    let (c, r) = ((lo + hi) * 0.5, (hi - lo).length());
    (0..count)
        .map(|_| {
            let u = DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64());
            let dir = (u - 0.5).normalize_or(DVec3::X);
            let mut target =
                lo + (hi - lo) * DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64());
            if spill > 0.0 {
                target += (hi - lo) * spill * (rng.next_f64() - 0.5);
            }
            ground_truth::Ray::new(c + dir * r, target - (c + dir * r)).unwrap()
        })
        .collect()
}

/// mesh, 0 outside, fractional near holes.
pub fn winding_number(mesh: &Mesh, p: DVec3) -> f64 {
    let mut total = 0.0;
    for t in 0..mesh.triangles().len() {
        let [a, b, c] = mesh.triangle(t).map(|v| v.as_dvec3() - p);
        let (la, lb, lc) = (a.length(), b.length(), c.length());
        let numerator = a.dot(b.cross(c));
        let denominator = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
        total += 2.0 * numerator.atan2(denominator);
    }
    total / (4.0 * std::f64::consts::PI)
}

/// Winding numbers at many points, in parallel.
pub fn winding_numbers(mesh: &Mesh, points: &[DVec3]) -> Vec<f64> {
    points
        .par_iter()
        .map(|&p| winding_number(mesh, p))
        .collect()
}

/// The exact optical depth by a different algorithm from the DDA: collect every voxel-plane
/// crossing of the clipped ray, sort them, and sum σ_t × length per piece, looking σ_t up at each
/// piece's midpoint. Returns `(optical depth, occluded, shortest piece / voxel size)`; the last
/// says how ambiguous the answer is: which voxel a sliver (a ray within rounding of a voxel edge
/// or corner, or of missing the box) falls into depends on rounding, and with σ_t up to 1e30 a
/// sliver can carry any optical depth.
pub fn plane_crossing_optical_depth(
    grid: &voxel_grid::VoxelGrid,
    origin: DVec3,
    direction: DVec3,
    t_max: f64,
) -> (f64, bool, f64) {
    let scale = direction.abs().max_element();
    let d = direction / scale;
    let d = d / d.length();
    let lo = grid.bounds().min();
    let hi = grid.bounds().max();
    let res = grid.resolution();
    let h = (hi - lo) / DVec3::new(res[0] as f64, res[1] as f64, res[2] as f64);
    // Clip to the closed box (a zero component: inside exactly when the origin is).
    let (mut t0, mut t1) = (0.0f64, t_max);
    for a in 0..3 {
        if d[a] == 0.0 {
            if origin[a] < lo[a] || origin[a] > hi[a] {
                return (0.0, false, f64::INFINITY);
            }
        } else {
            let ta = (lo[a] - origin[a]) / d[a];
            let tb = (hi[a] - origin[a]) / d[a];
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    if t0 >= t1 {
        // A near miss by less than a sliver is as ambiguous as a sliver.
        let gap = if t1 >= 0.0 {
            (t0 - t1) / h.min_element()
        } else {
            f64::INFINITY
        };
        return (0.0, false, if gap < 1e-6 { 0.0 } else { f64::INFINITY });
    }
    let mut ts = vec![t0, t1];
    for a in 0..3 {
        if d[a] == 0.0 {
            continue;
        }
        for k in 0..=res[a] {
            let t = (lo[a] + k as f64 * h[a] - origin[a]) / d[a];
            if t > t0 && t < t1 {
                ts.push(t);
            }
        }
    }
    ts.sort_by(f64::total_cmp);
    let mut od = 0.0;
    let mut occluded = false;
    let mut shortest = f64::INFINITY;
    let min_h = h.min_element();
    for w in ts.windows(2) {
        let len = w[1] - w[0];
        // Coincident crossings (a ray through a voxel edge or corner) count as slivers too: one
        // ulp either way moves a piece into a neighbouring voxel.
        shortest = shortest.min(len / min_h);
        if len <= 0.0 {
            continue;
        }
        let mid = origin + d * (0.5 * (w[0] + w[1]));
        // A midpoint exactly on a plane (a direction component too small to move it off in f64)
        // lies in the voxel the ray is heading into.
        let v: [usize; 3] = std::array::from_fn(|a| {
            let x = (mid[a] - lo[a]) / h[a];
            let i = if x == x.floor() && d[a] < 0.0 {
                x - 1.0
            } else {
                x.floor()
            };
            (i.max(0.0) as usize).min(res[a] - 1)
        });
        let s = grid.sigma_at(v) as f64;
        if s > 0.0 {
            od += s * len;
            occluded = true;
        }
    }
    (od, occluded, shortest)
}

/// Checks the tracer's answers for `traced` (one per skipping mode) against the plane-crossing
/// integrator on `reference`, the same line (with its origin near the box when `far`: the
/// traced ray then starts far away and the integrator, which works in the ray's own parameter,
/// would be no more accurate than that distance allows).
///
/// A well-conditioned ray — no sliver (see [`plane_crossing_optical_depth`]) and the same answer
/// for rays displaced by its rounding — must match to 1e-9 relative, occlusion included: `Ok(true)`.
/// Otherwise every answer must lie within the answers of the displaced rays (the origin moved by
/// a billionth of a voxel, or by 64 ulps of a far origin, along each axis), give or take the
/// densest σ_t times 1e-13 of the ray's reach: `Ok(false)`. `Err` says what disagreed.
pub fn tracer_agrees(
    grid: &voxel_grid::VoxelGrid,
    reference: &ground_truth::Ray,
    traced: &ground_truth::Ray,
    far: bool,
    answers: &[ground_truth::Throughput],
) -> Result<bool, String> {
    let direction = reference.direction();
    let t_max = reference.t_max();
    let (od, occluded, shortest) =
        plane_crossing_optical_depth(grid, reference.origin(), direction, t_max);
    // Along an axis a far origin is moved to the box exactly (see `DdaTracer`): no displacement.
    let along_axis = direction.to_array().iter().filter(|&&c| c != 0.0).count() == 1;
    let voxel = grid.voxel_size().min_element();
    let nudge = if far && !along_axis {
        (64.0 * f64::EPSILON * traced.origin().abs().max_element()).max(1e-9 * voxel)
    } else {
        1e-9 * voxel
    };
    let densest = grid.sigma_range().1 as f64;
    let diagonal = grid.bounds().extent().length();
    if nudge * 2.0 >= diagonal {
        // So far away that its rounding alone moves the line by more than the box: any chord.
        for t in answers {
            if t.optical_depth > densest * diagonal * (1.0 + 1e-9) {
                return Err(format!(
                    "{traced:?}: {} beyond the densest σ_t times the diagonal",
                    t.optical_depth
                ));
            }
        }
        return Ok(false);
    }
    let displaced: Vec<f64> = (0..6)
        .map(|k| {
            let mut o = reference.origin();
            o[k / 2] += if k % 2 == 0 { nudge } else { -nudge };
            plane_crossing_optical_depth(grid, o, direction, t_max).0
        })
        .collect();
    let conditioned = shortest >= 1e-6 && displaced.iter().all(|&p| (p - od).abs() <= 1e-9 * od);
    if conditioned {
        for t in answers {
            if (t.optical_depth - od).abs() > 1e-9 * od || t.occluded != occluded {
                return Err(format!(
                    "{traced:?}: {} (occluded {}) vs {od} (occluded {occluded})",
                    t.optical_depth, t.occluded
                ));
            }
            if (t.tau - (-od).exp()).abs() > 1e-12 {
                return Err(format!("{traced:?}: tau {} vs exp(-{od})", t.tau));
            }
        }
        return Ok(true);
    }
    let lo = displaced.iter().fold(od, |m, &p| m.min(p));
    let hi = displaced.iter().fold(od, |m, &p| m.max(p));
    let reach = diagonal + reference.origin().length();
    let tolerance = 1e-9 * hi + densest * 1e-13 * reach;
    for t in answers {
        if t.optical_depth < lo - tolerance || t.optical_depth > hi + tolerance {
            return Err(format!(
                "{traced:?}: {} outside [{lo}, {hi}] ± {tolerance} (undisplaced {od})",
                t.optical_depth
            ));
        }
    }
    Ok(false)
}
