//! Every `.vol` in ../shared/reference/gt loads with the resolution and bounds its header states,
//! read here by an independent byte-level parser, and with the resolution its name states.

use voxel_grid::io::read_vol;
use voxtau_tests::reference_gt_cases;

fn le_i32(b: &[u8], at: usize) -> i32 {
    i32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn le_f32(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

#[test]
fn reference_vol_files_load_with_their_resolution_and_bounds() {
    let Some(cases) = reference_gt_cases("the reference grid check") else {
        return;
    };
    let mut checked = 0;
    for (stem, path) in cases {
        let bytes = std::fs::read(&path).unwrap();
        let grid = read_vol(&path).unwrap_or_else(|e| panic!("{e}"));
        let res = [le_i32(&bytes, 8), le_i32(&bytes, 12), le_i32(&bytes, 16)].map(|n| n as usize);
        assert_eq!(grid.resolution(), res, "{}", path.display());
        let min: [f32; 3] = std::array::from_fn(|a| le_f32(&bytes, 24 + 4 * a));
        let max: [f32; 3] = std::array::from_fn(|a| le_f32(&bytes, 36 + 4 * a));
        assert_eq!(grid.bounds().min().as_vec3().to_array(), min);
        assert_eq!(grid.bounds().max().as_vec3().to_array(), max);
        // Names like rand3_8x8x8 state the resolution.
        if let Some(dims) = stem.rsplit('_').next().filter(|d| d.contains('x')) {
            let named: Vec<usize> = dims.split('x').map(|n| n.parse().unwrap()).collect();
            assert_eq!(grid.resolution().to_vec(), named, "{stem}");
        }
        // Voxel (ix, iy, iz) is at float index (iz·ny + iy)·nx + ix after the 48-byte header.
        let [nx, ny, nz] = res;
        for &v in &[
            [0, 0, 0],
            [nx - 1, 0, 0],
            [0, ny - 1, nz - 1],
            [nx / 2, ny / 2, nz / 2],
        ] {
            let at = 48 + 4 * ((v[2] * ny + v[1]) * nx + v[0]);
            assert_eq!(grid.sigma_at(v), le_f32(&bytes, at) + 0.0, "{stem} {v:?}");
        }
        checked += 1;
    }
    assert!(checked >= 9, "only {checked} reference grids found");
}
