//! Grids in words: what `info`, `voxelize`, `generate` and the demo print.

use voxel_grid::GridSummary;

/// A human-readable description of a grid.
pub fn describe(s: &GridSummary) -> String {
    let [nx, ny, nz] = s.resolution;
    let b = s.bounds;
    let h = b.extent() / voxel_grid::DVec3::new(nx as f64, ny as f64, nz as f64);
    let (lo, hi) = s.sigma_range;
    let occupied_range = match s.occupied_range {
        Some((a, b)) => format!("{a:e} .. {b:e}"),
        None => "none (empty grid)".to_owned(),
    };
    let bytes = s.memory_bytes();
    format!(
        "resolution   {nx} x {ny} x {nz} ({} voxels)\n\
         bounds       [{:.6}, {:.6}, {:.6}] .. [{:.6}, {:.6}, {:.6}] (world units)\n\
         voxel size   {:.6} x {:.6} x {:.6} (world units)\n\
         occupancy    {} voxels with sigma_t > 0 ({:.3}%)\n\
         sigma_t      {lo:e} .. {hi:e} over all voxels; {occupied_range} over occupied (1/world units)\n\
         memory       {bytes} bytes ({:.2} MiB)",
        s.voxel_count(),
        b.min().x,
        b.min().y,
        b.min().z,
        b.max().x,
        b.max().y,
        b.max().z,
        h.x,
        h.y,
        h.z,
        s.occupied,
        100.0 * s.occupied as f64 / s.voxel_count() as f64,
        bytes as f64 / (1 << 20) as f64,
    )
}
