//! The reader against files OpenVDB wrote (`voxel-grid/tests/data/vdb`, with what OpenVDB read
//! back from each, see `make_fixtures.py`), and the writer against the reader.

use super::*;
use crate::random::SplitMix64;
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/vdb")
}

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(fixture_dir().join(name)).unwrap()
}

fn coord(v: &serde_json::Value) -> [i64; 3] {
    std::array::from_fn(|i| v[i].as_i64().unwrap())
}

/// Checks grid `name` of fixture `file` against what OpenVDB read back from it.
fn check_against_openvdb(file: &str, name: &str, grid: &VoxelGrid) {
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join(format!("{file}.json"))).unwrap(),
    )
    .unwrap();
    let e = &expected[name];
    let (lo, hi) = (coord(&e["index_min"]), coord(&e["index_max"]));
    let res = [0, 1, 2].map(|i| (hi[i] - lo[i] + 1) as usize);
    assert_eq!(grid.resolution(), res, "{file}/{name}");
    let background = e["background"].as_f64().unwrap() as f32;
    let mut want = vec![background; res.iter().product()];
    for item in e["values"].as_array().unwrap() {
        let (a, b, v) = (
            coord(&item[0]),
            coord(&item[1]),
            item[2].as_f64().unwrap() as f32,
        );
        for z in a[2].max(lo[2])..=b[2].min(hi[2]) {
            for y in a[1].max(lo[1])..=b[1].min(hi[1]) {
                for x in a[0].max(lo[0])..=b[0].min(hi[0]) {
                    let (x, y, z) = (
                        (x - lo[0]) as usize,
                        (y - lo[1]) as usize,
                        (z - lo[2]) as usize,
                    );
                    want[(z * res[1] + y) * res[0] + x] = v;
                }
            }
        }
    }
    let wrong = (0..want.len())
        .filter(|&i| grid.sigma_t()[i] != want[i])
        .count();
    assert_eq!(
        wrong, 0,
        "{file}/{name}: {wrong} voxels differ from OpenVDB's"
    );
    let active = grid.sigma_t().iter().filter(|&&s| s != background).count();
    assert!(active as u64 <= e["active_voxels"].as_u64().unwrap() + want.len() as u64);
    for (got, key) in [
        (grid.bounds().min(), "world_min"),
        (grid.bounds().max(), "world_max"),
    ] {
        for i in 0..3 {
            let w = e[key][i].as_f64().unwrap();
            assert!(
                (got[i] - w).abs() <= 1e-6 * w.abs().max(1.0),
                "{file}/{name} {key}: {got:?} vs {w}"
            );
        }
    }
}

/// The readable fixtures OpenVDB wrote, and the grids in each.
const FIXTURES: &[(&str, &[&str])] = &[
    ("block", &["density"]),
    ("sparse", &["density"]),
    ("several", &["density", "temperature", "smoke"]),
    ("half", &["density"]),
    ("translated", &["density"]),
    ("far", &["density"]),
];

#[test]
fn every_fixture_reads_back_voxel_for_voxel_and_bounds_for_bounds() {
    for &(file, grids) in FIXTURES {
        let data = fixture(&format!("{file}.vdb"));
        for name in grids {
            let grid = parse_vdb(&data, Some(name)).unwrap();
            check_against_openvdb(file, name, &grid);
        }
    }
}

#[test]
fn every_fixture_reads_sparsely_to_the_same_voxels() {
    for &(file, grids) in FIXTURES {
        let data = fixture(&format!("{file}.vdb"));
        for name in grids {
            let sparse = parse_vdb_sparse(&data, Some(name)).unwrap();
            let dense = sparse.to_dense().unwrap();
            check_against_openvdb(file, name, &dense);
            assert_eq!(
                dense,
                parse_vdb(&data, Some(name)).unwrap(),
                "{file}/{name}"
            );
        }
    }
}

#[test]
fn a_file_read_through_a_small_window_is_the_file_read_whole() {
    // The window moves forward, and back for the grid table, at every size: down to a few
    // bytes, where nearly every read refills it.
    for &(name, grids) in FIXTURES {
        let file = format!("{name}.vdb");
        let path = fixture_dir().join(&file);
        let grid = grids.first().copied();
        let whole = parse_vdb_sparse(&fixture(&file), grid);
        for window in [7, 100, 4096] {
            let mut source = FileSource::open(&path).unwrap();
            source.window_bytes = window;
            let got = parse_topology(&mut source, grid).and_then(|t| sparse(&mut source, &t));
            match (&whole, &got) {
                (Ok(a), Ok(b)) => {
                    assert_eq!(a, b, "{name} through {window} bytes");
                    // The streamed summary is the built grid's.
                    assert_eq!(summarise_vdb(&path, grid).unwrap(), b.summary(), "{name}");
                }
                (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string(), "{name}"),
                _ => panic!("{name} through {window} bytes: {whole:?} vs {got:?}"),
            }
        }
    }
}

#[test]
fn a_root_tile_is_one_constant_region() {
    // OpenVDB's FloatGrid.fill of 4096³ voxels: one active tile of the root, nothing else. (Held
    // sparsely it is 512³ shared bricks, half a GB of table: the parse alone is checked here.)
    let tree = parse_topology(&mut &fixture("roottile.vdb")[..], None).unwrap();
    assert!(tree.leaves.is_empty());
    assert_eq!(tree.tiles.len(), 1);
    let t = &tree.tiles[0];
    assert_eq!(
        (t.origin, t.edge, t.value, t.active),
        ([0; 3], 4096, 1.0, true)
    );
    let (lo, hi) = active_box("density", &tree.tiles, &tree.leaves).unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("roottile.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(lo, coord(&expected["density"]["index_min"]));
    assert_eq!(hi, coord(&expected["density"]["index_max"]));
    // Densely it is refused by size, naming the box.
    let e = parse_vdb(&fixture("roottile.vdb"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("4096, 4096, 4096"), "{e}");
}

#[test]
fn a_grid_far_from_the_origin_keeps_cubic_voxels_and_refuses_a_vol() {
    // OpenVDB's fixture: voxel size 0.1 at index z = -2,000,000, world z near -200,000.
    let grid = parse_vdb(&fixture("far.vdb"), None).unwrap();
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture_dir().join("far.json")).unwrap())
            .unwrap();
    let e = &expected["density"];
    for (got, key) in [
        (grid.bounds().min(), "world_min"),
        (grid.bounds().max(), "world_max"),
    ] {
        for i in 0..3 {
            let w = e[key][i].as_f64().unwrap();
            assert!((got[i] - w).abs() <= 1e-9, "{key}: {got:?} vs {w}");
        }
    }
    let size = grid.voxel_size();
    for i in 0..3 {
        assert!((size[i] - 0.1).abs() <= 1e-12, "{size:?}");
    }
    // A .vol header's f32 corners cannot hold it; a .vdb can, and reads back the same.
    let dir = std::env::temp_dir().join(format!("voxtau-far-vdb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let vol = dir.join("far.vol");
    let err = crate::io::write_grid(&vol, &grid).unwrap_err();
    assert!(matches!(err, crate::io::IoError::Precision { .. }), "{err}");
    assert!(!vol.exists());
    let again = parse_vdb(&write::vdb_bytes(&grid, "density").unwrap(), None).unwrap();
    assert_eq!(again.sigma_t(), grid.sigma_t());
    for i in 0..3 {
        assert!((again.bounds().min()[i] - grid.bounds().min()[i]).abs() <= 1e-9);
        assert!((again.voxel_size()[i] - 0.1).abs() <= 1e-12);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_default_grid_is_density_or_the_only_one() {
    let several = fixture("several.vdb");
    assert_eq!(
        grid_names(&several).unwrap(),
        ["temperature", "density", "smoke"]
    );
    let by_default = parse_vdb(&several, None).unwrap();
    check_against_openvdb("several", "density", &by_default);
    let smoke = random_grid([5, 3, 4], 1);
    let bytes = write::vdb_bytes(&smoke, "smoke").unwrap();
    assert_eq!(grid_names(&bytes).unwrap(), ["smoke"]);
    assert_eq!(
        parse_vdb(&bytes, None).unwrap(),
        parse_vdb(&bytes, Some("smoke")).unwrap()
    );
    let e = parse_vdb(&several, Some("fog")).unwrap_err().to_string();
    assert!(
        e.contains("no grid named 'fog'") && e.contains("temperature, density, smoke"),
        "{e}"
    );
}

#[test]
fn what_voxtau_does_not_read_is_a_named_error() {
    let rotated = parse_vdb(&fixture("rotated.vdb"), None)
        .unwrap_err()
        .to_string();
    assert!(rotated.contains("rotated"), "{rotated}");
    let vector = parse_vdb(&fixture("vector.vdb"), None)
        .unwrap_err()
        .to_string();
    assert!(
        vector.contains("vec3s") && vector.contains("float grids"),
        "{vector}"
    );
    let not_vdb = parse_vdb(b"VOL\x03 not a vdb file at all", None)
        .unwrap_err()
        .to_string();
    assert!(not_vdb.contains("not a .vdb file"), "{not_vdb}");
}

#[test]
fn truncated_and_byte_flipped_fixtures_are_errors_never_panics() {
    for file in ["block.vdb", "half.vdb", "several.vdb", "translated.vdb"] {
        let data = fixture(file);
        // Every cut in the header and grid table, then 400 spread over the rest.
        let step = (data.len() / 400).max(1);
        for len in (0..300).chain((300..data.len()).step_by(step)) {
            assert!(
                parse_vdb(&data[..len], None).is_err(),
                "{file} cut to {len} bytes"
            );
            assert!(
                parse_vdb_sparse(&data[..len], None).is_err(),
                "{file} cut to {len} bytes, sparse"
            );
        }
        // Through the file's moving window too (a small one, so reads cross it).
        let dir = std::env::temp_dir().join(format!("voxtau-vdb-cut-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cut = dir.join(file);
        for len in (0..data.len()).step_by(step * 8) {
            std::fs::write(&cut, &data[..len]).unwrap();
            let mut source = FileSource::open(&cut).unwrap();
            source.window_bytes = 64;
            let got = parse_topology(&mut source, None).and_then(|t| sparse(&mut source, &t));
            assert!(got.is_err(), "{file} cut to {len} bytes, from the file");
        }
        std::fs::remove_dir_all(&dir).ok();
        let mut flipped = data.clone();
        let mut read = 0;
        let mut rng = SplitMix64::new(data.len() as u64);
        let positions: Vec<usize> = (0..300)
            .chain((0..1500).map(|_| (rng.next_f64() * data.len() as f64) as usize))
            .collect();
        for &at in &positions {
            flipped[at] ^= 0xff;
            // A flipped value byte can leave a valid grid; anything else must be an error.
            if parse_vdb(&flipped, None).is_ok() {
                read += 1;
            }
            // The sparse reader must not panic either (a flipped origin can give a box only it
            // holds, so its answer may differ).
            let _ = parse_vdb_sparse(&flipped, None);
            flipped[at] = data[at];
        }
        assert!(read < positions.len(), "{file}: every flip was read");
    }
}

fn random_grid(res: [usize; 3], seed: u64) -> VoxelGrid {
    let mut rng = SplitMix64::new(seed);
    let voxel = 0.125f32;
    let lo = glam::DVec3::new(-1.5, 0.25, 3.0);
    let hi = lo + glam::DVec3::new(res[0] as f64, res[1] as f64, res[2] as f64) * voxel as f64;
    VoxelGrid::from_fn(res, Bounds::new(lo, hi).unwrap(), |_| {
        if rng.next_f64() < 0.4 {
            0.0
        } else {
            rng.next_f64() as f32 * 5.0
        }
    })
    .unwrap()
}

#[test]
fn written_grids_read_back_as_their_active_box_at_the_same_world_positions() {
    for (res, seed) in [
        ([5, 3, 4], 1),
        ([17, 9, 30], 2),
        ([1, 1, 1], 3),
        ([8, 8, 8], 4),
    ] {
        let grid = random_grid(res, seed);
        let bytes = write::vdb_bytes(&grid, "density").unwrap();
        if grid.sigma_t().iter().all(|&s| s == 0.0) {
            assert!(matches!(parse_vdb(&bytes, None), Err(VdbError::Empty(_))));
            continue;
        }
        let back = parse_vdb(&bytes, None).unwrap();
        // The active box: the voxels with σ > 0, by brute force.
        let mut lo = [usize::MAX; 3];
        let mut hi = [0; 3];
        for z in 0..res[2] {
            for y in 0..res[1] {
                for x in 0..res[0] {
                    if grid.sigma_t()[(z * res[1] + y) * res[0] + x] > 0.0 {
                        for (i, c) in [x, y, z].into_iter().enumerate() {
                            lo[i] = lo[i].min(c);
                            hi[i] = hi[i].max(c);
                        }
                    }
                }
            }
        }
        let n = [0, 1, 2].map(|i| hi[i] - lo[i] + 1);
        assert_eq!(back.resolution(), n);
        for z in 0..n[2] {
            for y in 0..n[1] {
                for x in 0..n[0] {
                    let a = grid.sigma_t()[((z + lo[2]) * res[1] + y + lo[1]) * res[0] + x + lo[0]];
                    assert_eq!(back.sigma_t()[(z * n[1] + y) * n[0] + x], a);
                }
            }
        }
        let voxel = 0.125f32;
        for (i, &first) in lo.iter().enumerate() {
            let want = grid.bounds().min()[i] + first as f64 * voxel as f64;
            assert!(
                (back.bounds().min()[i] - want).abs() < 1e-5,
                "{res:?} axis {i}"
            );
        }
    }
    let stretched = VoxelGrid::new(
        [2, 2, 2],
        Bounds::new(glam::DVec3::ZERO, glam::DVec3::new(1.0, 1.0, 2.0)).unwrap(),
        vec![1.0; 8],
    )
    .unwrap();
    let e = write::vdb_bytes(&stretched, "density")
        .unwrap_err()
        .to_string();
    assert!(e.contains("not cubes"), "{e}");
    let empty = VoxelGrid::new([2, 2, 2], Bounds::unit(), vec![0.0; 8]).unwrap();
    let e = parse_vdb(&write::vdb_bytes(&empty, "density").unwrap(), None).unwrap_err();
    assert!(e.to_string().contains("no active voxels"), "{e}");
}
