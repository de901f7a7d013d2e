//! Mesh voxelisation against an independent inside test: the generalised winding number of each
//! voxel centre, computed by brute force in this crate (`voxtau_tests::winding_number`). Reads the
//! meshes from ../shared/models and skips, saying so, when they are absent.

use glam::DVec3;
use std::collections::VecDeque;
use voxel_grid::random::SplitMix64;
use voxel_grid::voxelize::{Mode, Placement, SigmaT, load_obj, voxelize};
use voxel_grid::{VoxelGrid, unflatten};
use voxtau_tests::{shared_file, winding_numbers};

/// Solid voxelisation of a shared mesh at `res` along its longest axis.
fn solid(mesh_rel: &str, res: usize) -> Option<(voxel_grid::voxelize::Mesh, VoxelGrid)> {
    let path = shared_file(mesh_rel, "voxelize accuracy")?;
    let mesh = load_obj(&path).unwrap();
    let grid = voxelize(
        &mesh,
        Placement::Fit { resolution: res },
        Mode::Solid,
        SigmaT::Constant(1.0),
    )
    .unwrap();
    Some((mesh, grid))
}

/// Fraction of voxels (all, or `sample` drawn at random) whose occupancy equals `winding ≥ 0.5`
/// at the voxel centre.
fn winding_agreement(mesh_rel: &str, res: usize, sample: Option<usize>) -> Option<f64> {
    let (mesh, grid) = solid(mesh_rel, res)?;
    let n = grid.voxel_count();
    let indices: Vec<usize> = match sample {
        None => (0..n).collect(),
        Some(k) => {
            let mut rng = SplitMix64::new(2024);
            (0..k).map(|_| rng.below(n as u64) as usize).collect()
        }
    };
    let centres: Vec<DVec3> = indices
        .iter()
        .map(|&i| grid.voxel_centre(unflatten(i, grid.resolution())))
        .collect();
    let w = winding_numbers(&mesh, &centres);
    let agree = indices
        .iter()
        .zip(&w)
        .filter(|&(&i, &w)| (grid.sigma_t()[i] > 0.0) == (w >= 0.5))
        .count();
    let fraction = agree as f64 / indices.len() as f64;
    eprintln!(
        "{mesh_rel} at {res}: {:.4}% of {} voxels agree",
        100.0 * fraction,
        indices.len()
    );
    Some(fraction)
}

#[test]
fn closed_mesh_spot_agrees_with_winding_number_on_every_voxel_at_64() {
    if let Some(f) = winding_agreement("models/spot.obj", 64, None) {
        assert!(f >= 0.995, "spot agreement {f}");
    }
}

#[test]
fn open_bunny_agrees_with_winding_number_at_64() {
    // 69k triangles: a random sample of voxels keeps the brute-force reference affordable.
    if let Some(f) = winding_agreement("models/stanford-bunny.obj", 64, Some(6000)) {
        assert!(f >= 0.99, "bunny agreement {f}");
    }
}

#[test]
fn open_teapot_and_multi_shell_suzanne_agree_with_winding_number() {
    for mesh in ["models/teapot.obj", "models/suzanne.obj"] {
        if let Some(f) = winding_agreement(mesh, 64, Some(12000)) {
            assert!(f >= 0.99, "{mesh} agreement {f}");
        }
    }
}

/// Sizes of the 6-connected components of voxels where `member(i)` holds.
fn components(res: [usize; 3], member: impl Fn(usize) -> bool) -> Vec<usize> {
    let n = res.iter().product();
    let mut seen = vec![false; n];
    let mut sizes = Vec::new();
    for start in 0..n {
        if seen[start] || !member(start) {
            continue;
        }
        seen[start] = true;
        let mut queue = VecDeque::from([start]);
        let mut size = 0;
        while let Some(i) = queue.pop_front() {
            size += 1;
            let v = unflatten(i, res);
            for a in 0..3 {
                for d in [-1i64, 1] {
                    let c = v[a] as i64 + d;
                    if c < 0 || c >= res[a] as i64 {
                        continue;
                    }
                    let mut w = v;
                    w[a] = c as usize;
                    let j = (w[2] * res[1] + w[1]) * res[0] + w[0];
                    if !seen[j] && member(j) {
                        seen[j] = true;
                        queue.push_back(j);
                    }
                }
            }
        }
        sizes.push(size);
    }
    sizes
}

#[test]
fn bunny_is_one_solid_piece_without_cavities_or_tunnels() {
    let Some((_, grid)) = solid("models/stanford-bunny.obj", 64) else {
        return;
    };
    let res = grid.resolution();
    let s = grid.sigma_t();
    // One body. (Thin flaps of the open base rim whose connecting voxels have centres outside may
    // stand apart as a few voxels of their own; they are mesh, not noise.)
    let solid_parts = components(res, |i| s[i] > 0.0);
    let total: usize = solid_parts.iter().sum();
    let largest = *solid_parts.iter().max().unwrap();
    assert!(
        largest as f64 >= 0.999 * total as f64,
        "solid pieces: {solid_parts:?}"
    );
    // Pad the grid with an empty layer so all outside space is one component: any further empty
    // component is a cavity — missing interior.
    let padded = [res[0] + 2, res[1] + 2, res[2] + 2];
    let empty = |i: usize| {
        let [x, y, z] = unflatten(i, padded);
        let inner =
            (1..=res[0]).contains(&x) && (1..=res[1]).contains(&y) && (1..=res[2]).contains(&z);
        !inner || s[((z - 1) * res[1] + (y - 1)) * res[0] + (x - 1)] == 0.0
    };
    let empty_parts = components(padded, empty);
    assert_eq!(
        empty_parts.len(),
        1,
        "empty components (cavities): {:?}",
        &empty_parts[1..]
    );
    // No tunnel through the body: a column through the middle of the body is solid all along its
    // run between the first and last solid voxel (the bunny's torso is convex enough there).
    let (nx, ny, nz) = (res[0], res[1], res[2]);
    let (x, z) = (nx / 2, nz / 2);
    let column: Vec<bool> = (0..ny).map(|y| s[(z * ny + y) * nx + x] > 0.0).collect();
    let first = column.iter().position(|&o| o).unwrap();
    let last = column.iter().rposition(|&o| o).unwrap();
    assert!(
        column[first..=last].iter().all(|&o| o),
        "gap in the torso column {column:?}"
    );
}
