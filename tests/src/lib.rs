//! Helpers shared by voxtau's cross-crate tests: where the shared reference data lives, and
//! independent computations (written here, not taken from the code under test) to compare with.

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
            eprintln!("skipping {test}: ../shared/{rel} is not available");
            None
        }
    }
}

/// The generalised winding number of `mesh` at `p`: the sum of the signed solid angles of its
/// triangles over 4π (van Oosterom–Strackee), by brute force in f64. 1 inside a closed outward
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
