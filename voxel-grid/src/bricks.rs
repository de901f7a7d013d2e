//! Sub-volumes ("bricks") of edge `brick_size` voxels, for empty-space skipping and for encoding
//! large volumes piece by piece.
//!
//! Bricks tile the grid from voxel `[0, 0, 0]`; the last brick along an axis is smaller when the
//! resolution is not a multiple of `brick_size`. Each brick keeps its own σ_t (a copy), its world
//! bounds, whether it is empty (every σ_t = 0), its largest σ_t and a 64-bit content hash of its
//! resolution and σ_t bits. Equal bricks have equal hashes, so a consumer can key a cache on the
//! hash — and must compare [`Brick::sigma_t`] on a hash match, since distinct bricks may collide.

use crate::{Bounds, GridError, VoxelGrid};
use glam::DVec3;

/// One sub-volume of a grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Brick {
    /// Brick index `[bx, by, bz]` in the brick lattice.
    pub brick_index: [usize; 3],
    /// Index of the brick's first voxel in the parent grid.
    pub first_voxel: [usize; 3],
    /// Voxels along x, y, z (at most `brick_size`; smaller at the far edges).
    pub resolution: [usize; 3],
    /// World box of the brick.
    pub bounds: Bounds,
    /// True when every σ_t in the brick is zero.
    pub is_empty: bool,
    /// Largest σ_t in the brick, 1/world units.
    pub max_sigma_t: f32,
    /// Hash of the resolution and σ_t bits: equal bricks have equal hashes.
    pub content_hash: u64,
    /// σ_t of the brick's voxels, x fastest, 1/world units.
    pub sigma_t: Vec<f32>,
}

impl Brick {
    /// The brick as a grid of its own, over its world bounds.
    pub fn to_grid(&self) -> VoxelGrid {
        VoxelGrid::new(self.resolution, self.bounds, self.sigma_t.clone())
            .expect("a brick holds a validated part of a grid")
    }

    /// True when both bricks hold the same voxels (resolution and σ_t), wherever they are.
    pub fn same_content(&self, other: &Brick) -> bool {
        self.content_hash == other.content_hash
            && self.resolution == other.resolution
            && self.sigma_t == other.sigma_t
    }
}

/// A grid split into bricks, in x-fastest brick order.
#[derive(Debug, Clone, PartialEq)]
pub struct BrickGrid {
    /// Brick edge, voxels.
    pub brick_size: usize,
    /// Bricks along x, y, z.
    pub bricks_per_axis: [usize; 3],
    /// Resolution of the parent grid.
    pub grid_resolution: [usize; 3],
    /// Bounds of the parent grid.
    pub grid_bounds: Bounds,
    /// The bricks, brick index `(bz·by_count + by)·bx_count + bx`.
    pub bricks: Vec<Brick>,
}

/// 64-bit FNV-1a over the brick's resolution and σ_t bits (σ_t is canonical: no `-0.0`).
pub fn content_hash(resolution: [usize; 3], sigma_t: &[f32]) -> u64 {
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= b as u64;
            h = h.wrapping_mul(PRIME);
        }
    };
    for n in resolution {
        eat(&(n as u64).to_le_bytes());
    }
    for s in sigma_t {
        eat(&s.to_bits().to_le_bytes());
    }
    h
}

impl VoxelGrid {
    /// Splits the grid into bricks of edge `brick_size` voxels (smaller at the far edges).
    pub fn split_into_bricks(&self, brick_size: usize) -> Result<BrickGrid, GridError> {
        if brick_size == 0 {
            return Err(GridError::InvalidBrickSize { brick_size });
        }
        let res = self.resolution();
        let per_axis = res.map(|n| n.div_ceil(brick_size));
        let mut bricks = Vec::with_capacity(per_axis.iter().product());
        for bz in 0..per_axis[2] {
            for by in 0..per_axis[1] {
                for bx in 0..per_axis[0] {
                    let bi = [bx, by, bz];
                    let first = bi.map(|b| b * brick_size);
                    let brick_res: [usize; 3] =
                        std::array::from_fn(|a| brick_size.min(res[a] - first[a]));
                    let mut sigma_t = Vec::with_capacity(brick_res.iter().product());
                    for z in 0..brick_res[2] {
                        for y in 0..brick_res[1] {
                            let row = self.index([first[0], first[1] + y, first[2] + z]);
                            sigma_t.extend_from_slice(&self.sigma_t()[row..row + brick_res[0]]);
                        }
                    }
                    // Brick faces on the grid's own voxel planes; the last brick ends exactly on
                    // the grid's max.
                    let bounds_of = self.bounds();
                    let plane = |a: usize, k: usize| bounds_of.plane(a, k, res[a]);
                    let lower = DVec3::from_array(std::array::from_fn(|a| plane(a, first[a])));
                    let upper = DVec3::from_array(std::array::from_fn(|a| {
                        plane(a, first[a] + brick_res[a])
                    }));
                    let bounds = Bounds::new(lower, upper)?;
                    let max_sigma_t = sigma_t.iter().copied().fold(0.0f32, f32::max);
                    bricks.push(Brick {
                        brick_index: bi,
                        first_voxel: first,
                        resolution: brick_res,
                        bounds,
                        is_empty: max_sigma_t == 0.0,
                        max_sigma_t,
                        content_hash: content_hash(brick_res, &sigma_t),
                        sigma_t,
                    });
                }
            }
        }
        Ok(BrickGrid {
            brick_size,
            bricks_per_axis: per_axis,
            grid_resolution: res,
            grid_bounds: self.bounds(),
            bricks,
        })
    }
}

impl BrickGrid {
    /// The brick at brick index `[bx, by, bz]`.
    pub fn brick(&self, brick_index: [usize; 3]) -> &Brick {
        let [nx, ny, _] = self.bricks_per_axis;
        &self.bricks[(brick_index[2] * ny + brick_index[1]) * nx + brick_index[0]]
    }

    /// Puts the bricks back together into the grid they came from, voxel for voxel.
    pub fn reassemble(&self) -> VoxelGrid {
        let [nx, ny, nz] = self.grid_resolution;
        let mut sigma_t = vec![0.0f32; nx * ny * nz];
        for b in &self.bricks {
            let [bx, by, bz] = b.resolution;
            for z in 0..bz {
                for y in 0..by {
                    let dst = ((b.first_voxel[2] + z) * ny + b.first_voxel[1] + y) * nx
                        + b.first_voxel[0];
                    let src = (z * by + y) * bx;
                    sigma_t[dst..dst + bx].copy_from_slice(&b.sigma_t[src..src + bx]);
                }
            }
        }
        VoxelGrid::new(self.grid_resolution, self.grid_bounds, sigma_t)
            .expect("bricks hold validated parts of a grid")
    }

    /// Number of bricks that are not empty.
    pub fn occupied_bricks(&self) -> usize {
        self.bricks.iter().filter(|b| !b.is_empty).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_tiles_the_grid_with_smaller_far_bricks() {
        let b = Bounds::new(DVec3::ZERO, DVec3::new(5.0, 3.0, 2.0)).unwrap();
        let g = VoxelGrid::from_fn(
            [5, 3, 2],
            b,
            |[x, y, z]| if x == 4 { (y + z) as f32 } else { 0.0 },
        )
        .unwrap();
        let bg = g.split_into_bricks(2).unwrap();
        assert_eq!(bg.bricks_per_axis, [3, 2, 1]);
        let last = bg.brick([2, 1, 0]);
        assert_eq!(last.resolution, [1, 1, 2]);
        assert_eq!(last.first_voxel, [4, 2, 0]);
        assert_eq!(last.bounds.min(), DVec3::new(4.0, 2.0, 0.0));
        assert_eq!(last.bounds.max(), DVec3::new(5.0, 3.0, 2.0));
        assert_eq!(last.sigma_t, vec![2.0, 3.0]);
        assert_eq!(last.max_sigma_t, 3.0);
        assert!(!last.is_empty);
        assert!(bg.brick([0, 0, 0]).is_empty);
        assert_eq!(bg.occupied_bricks(), 2);
        assert_eq!(bg.reassemble(), g);
        assert!(matches!(
            g.split_into_bricks(0),
            Err(GridError::InvalidBrickSize { .. })
        ));
    }

    #[test]
    fn identical_bricks_share_a_hash_and_different_ones_do_not() {
        let g = VoxelGrid::from_fn(
            [4, 4, 4],
            Bounds::unit(),
            |[x, _, _]| if x < 2 { 1.0 } else { 2.0 },
        )
        .unwrap();
        let bg = g.split_into_bricks(2).unwrap();
        let a = bg.brick([0, 0, 0]);
        let b = bg.brick([0, 1, 1]);
        let c = bg.brick([1, 0, 0]);
        assert!(a.same_content(b));
        assert_eq!(a.content_hash, b.content_hash);
        assert_ne!(a.content_hash, c.content_hash);
        assert!(!a.same_content(c));
        assert_ne!(
            content_hash([1, 1, 2], &[1.0, 1.0]),
            content_hash([2, 1, 1], &[1.0, 1.0])
        );
    }
}
