//! Downsampling by two, for levels of detail.
//!
//! Each coarse voxel covers 2×2×2 fine voxels and is twice their size, so the coarse grid keeps the
//! lower corner and voxel size `2h`. When a resolution is odd the coarse grid reaches half a coarse
//! voxel past the original box; the missing fine voxels are outside the medium, σ_t = 0. With that
//! convention [`Reduction::Mean`] conserves the integral of σ_t over the volume exactly (up to
//! rounding), which is what keeps optical depths of long rays unbiased; [`Reduction::Max`] is a
//! conservative bound (a majorant) for skipping and early termination.

use crate::{Bounds, VoxelGrid};
use glam::DVec3;

/// How 2×2×2 fine voxels become one coarse voxel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reduction {
    /// Mean σ_t over the 8 children (missing children count as 0).
    Mean,
    /// Largest σ_t among the children.
    Max,
}

impl VoxelGrid {
    /// The grid at half resolution (rounded up), see the module docs.
    pub fn downsample2(&self, reduction: Reduction) -> VoxelGrid {
        let res = self.resolution();
        let coarse = res.map(|n| n.div_ceil(2));
        let h = self.voxel_size();
        let min = self.bounds().min();
        let max = DVec3::from_array(std::array::from_fn(|a| {
            if res[a].is_multiple_of(2) {
                self.bounds().max()[a]
            } else {
                min[a] + (2 * coarse[a]) as f64 * h[a]
            }
        }));
        let bounds = Bounds::new(min, max).expect("growing a valid box keeps it valid");
        let s = self.sigma_t();
        VoxelGrid::from_fn(coarse, bounds, |[cx, cy, cz]| {
            let mut sum = 0.0f64;
            let mut hi = 0.0f32;
            for z in 2 * cz..(2 * cz + 2).min(res[2]) {
                for y in 2 * cy..(2 * cy + 2).min(res[1]) {
                    for x in 2 * cx..(2 * cx + 2).min(res[0]) {
                        let v = s[(z * res[1] + y) * res[0] + x];
                        sum += v as f64;
                        hi = hi.max(v);
                    }
                }
            }
            match reduction {
                Reduction::Mean => (sum / 8.0) as f32,
                Reduction::Max => hi,
            }
        })
        .expect("coarse grids are smaller than fine ones")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_max_of_even_grid() {
        let g = VoxelGrid::from_fn([2, 2, 4], Bounds::unit(), |[x, y, z]| {
            (x + 2 * y + 4 * z) as f32
        })
        .unwrap();
        let m = g.downsample2(Reduction::Mean);
        assert_eq!(m.resolution(), [1, 1, 2]);
        assert_eq!(m.sigma_t(), &[3.5, 11.5]);
        assert_eq!(m.bounds(), g.bounds());
        let x = g.downsample2(Reduction::Max);
        assert_eq!(x.sigma_t(), &[7.0, 15.0]);
    }

    #[test]
    fn odd_grids_grow_the_box_and_conserve_the_sigma_integral() {
        let b = Bounds::new(DVec3::ZERO, DVec3::new(3.0, 1.0, 1.0)).unwrap();
        let g = VoxelGrid::from_fn([3, 1, 1], b, |[x, _, _]| [1.0, 2.0, 4.0][x]).unwrap();
        let m = g.downsample2(Reduction::Mean);
        assert_eq!(m.resolution(), [2, 1, 1]);
        assert_eq!(m.bounds().max(), DVec3::new(4.0, 2.0, 2.0));
        let fine_integral: f32 = g.sigma_t().iter().sum::<f32>() * 1.0;
        let coarse_integral: f32 = m.sigma_t().iter().sum::<f32>() * 8.0;
        assert_eq!(fine_integral, coarse_integral);
    }
}
