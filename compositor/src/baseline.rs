//! The downsampled-grid baseline stored as compactly as the learned bricks: a block-mean grid
//! (the mip-map level), cut into 8³ bricks, empty bricks skipped, identical bricks shared, each
//! brick's voxels at 8 bits with one f32 scale — so a row of `bench tradeoff` compares
//! representations at their honest bytes, not a learned code against a dense f32 array.

use crate::encode::Distinct;
use voxel_grid::VoxelGrid;

/// Bricks of the stored baseline, coarse voxels per edge.
const BRICK: usize = 8;

/// `v` stored as 8 bits of `peak` (its brick's largest value), as read back: the nearest k/255 of
/// it, and at least one step when positive, so occupancy survives storage.
pub(crate) fn stored_8bit_value(v: f32, peak: f32) -> f32 {
    if v > 0.0 {
        (v / peak * 255.0).round().max(1.0) * (peak / 255.0)
    } else {
        0.0
    }
}

/// `grid` as stored 8-bit bricks of 8³ (the values read back, every positive voxel at least one
/// step of its brick's scale) and the bytes that takes: a u32 index per brick plus 512 bytes and
/// an f32 scale per distinct occupied brick.
pub fn stored_8bit(grid: &VoxelGrid) -> (VoxelGrid, usize) {
    let split = grid
        .split_into_bricks(BRICK)
        .expect("the brick size is a positive constant");
    let res = grid.resolution();
    let mut sigma = vec![0.0f32; grid.sigma_t().len()];
    let mut distinct = Distinct::default();
    for brick in split.bricks.iter().filter(|b| !b.is_empty) {
        distinct.id(&brick.sigma_t);
        let peak = brick.max_sigma_t;
        let [rx, ry, _] = brick.resolution;
        let [fx, fy, fz] = brick.first_voxel;
        for (j, &v) in brick.sigma_t.iter().enumerate() {
            let (x, y, z) = (fx + j % rx, fy + (j / rx) % ry, fz + j / (rx * ry));
            sigma[x + res[0] * (y + res[1] * z)] = stored_8bit_value(v, peak);
        }
    }
    let bytes = split.bricks.len() * 4 + distinct.contents.len() * (BRICK.pow(3) + 4);
    let stored = VoxelGrid::new(res, grid.bounds(), sigma)
        .expect("rounded non-negative finite values make a valid grid");
    (stored, bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_bricks_keep_occupancy_and_count_their_bytes() {
        // 16×8×8: two bricks, one empty; the other holds 0, 1 and 255 × 0.01.
        let mut values = vec![0.0f32; 16 * 8 * 8];
        values[0] = 2.55;
        values[1] = 0.001;
        values[2] = 1.0;
        let g = VoxelGrid::new([16, 8, 8], voxel_grid::Bounds::unit(), values).unwrap();
        let (s, bytes) = stored_8bit(&g);
        assert_eq!(bytes, 2 * 4 + 516);
        let v = s.sigma_t();
        assert_eq!(v[0], 2.55);
        assert!(
            (v[1] - 0.01).abs() < 1e-6,
            "a small positive voxel keeps one step"
        );
        assert!((v[2] - 1.0).abs() <= 0.005 + 1e-6);
        assert_eq!(v[3], 0.0);
    }
}
