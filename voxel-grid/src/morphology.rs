//! Binary morphology of the occupancy (σ_t > 0): dilate, erode, open, close.
//!
//! Used to grow simple structures into complex ones for the dataset. Neighbourhoods are the 6 face
//! neighbours or the 26 face/edge/corner neighbours, always with the voxel itself. At the edge of the
//! grid the neighbourhood is clipped to the grid: voxels outside the grid are neither occupied nor
//! empty, they simply do not count. That keeps the neighbour relation symmetric, so dilation and
//! erosion are adjoint and the textbook laws hold exactly, also at the boundary:
//! erode ⊆ grid ⊆ dilate, open ⊆ grid ⊆ close, and open and close are idempotent.
//!
//! σ_t after an operation:
//! - a voxel that stays occupied keeps its σ_t;
//! - a voxel that becomes empty gets 0;
//! - a voxel that becomes occupied (dilation, and the dilation inside open and close) gets the mean
//!   σ_t of the occupied voxels in its neighbourhood before that dilation step.

use crate::VoxelGrid;

/// Which voxels count as neighbours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Neighbourhood {
    /// The 6 voxels sharing a face.
    Face6,
    /// The 26 voxels sharing a face, an edge or a corner.
    Full26,
}

/// A morphological operation on occupancy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MorphOp {
    /// Adds every empty voxel with an occupied neighbour.
    Dilate,
    /// Removes every occupied voxel with an empty neighbour.
    Erode,
    /// Erosion, then dilation: removes specks and thin parts.
    Open,
    /// Dilation, then erosion: fills small holes and gaps.
    Close,
}

/// Offsets of a neighbourhood, excluding the voxel itself.
fn offsets(n: Neighbourhood) -> Vec<[i64; 3]> {
    let mut out = Vec::new();
    for dz in -1i64..=1 {
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                let l1 = dx.abs() + dy.abs() + dz.abs();
                if l1 == 0 || (n == Neighbourhood::Face6 && l1 > 1) {
                    continue;
                }
                out.push([dx, dy, dz]);
            }
        }
    }
    out
}

/// Calls `f(flat_index)` for every in-grid neighbour of `voxel` (not the voxel itself).
#[inline]
fn for_neighbours(res: [usize; 3], voxel: [usize; 3], offs: &[[i64; 3]], mut f: impl FnMut(usize)) {
    for o in offs {
        let x = voxel[0] as i64 + o[0];
        let y = voxel[1] as i64 + o[1];
        let z = voxel[2] as i64 + o[2];
        if x < 0 || y < 0 || z < 0 || x >= res[0] as i64 || y >= res[1] as i64 || z >= res[2] as i64
        {
            continue;
        }
        f(((z as usize * res[1]) + y as usize) * res[0] + x as usize);
    }
}

fn dilate_sigma(sigma_t: &[f32], res: [usize; 3], offs: &[[i64; 3]]) -> Vec<f32> {
    let mut out = sigma_t.to_vec();
    for (i, s) in out.iter_mut().enumerate() {
        if *s > 0.0 {
            continue;
        }
        let (mut sum, mut count) = (0.0f64, 0u32);
        for_neighbours(res, crate::unflatten(i, res), offs, |j| {
            if sigma_t[j] > 0.0 {
                sum += sigma_t[j] as f64;
                count += 1;
            }
        });
        if count > 0 {
            *s = (sum / count as f64) as f32;
            // A mean of positive f32 values cannot round to zero unless they are subnormal-tiny;
            // keep the voxel occupied all the same so occupancy follows the set algebra exactly.
            if *s == 0.0 {
                *s = f32::from_bits(1);
            }
        }
    }
    out
}

fn erode_sigma(sigma_t: &[f32], res: [usize; 3], offs: &[[i64; 3]]) -> Vec<f32> {
    let mut out = sigma_t.to_vec();
    for (i, s) in out.iter_mut().enumerate() {
        if *s == 0.0 {
            continue;
        }
        let mut keep = true;
        for_neighbours(res, crate::unflatten(i, res), offs, |j| {
            keep &= sigma_t[j] > 0.0
        });
        if !keep {
            *s = 0.0;
        }
    }
    out
}

impl VoxelGrid {
    /// Applies a morphological operation to the occupancy; see the module docs for σ_t.
    pub fn morph(&self, op: MorphOp, neighbourhood: Neighbourhood) -> VoxelGrid {
        let offs = offsets(neighbourhood);
        let res = self.resolution();
        let s = self.sigma_t();
        let sigma_t = match op {
            MorphOp::Dilate => dilate_sigma(s, res, &offs),
            MorphOp::Erode => erode_sigma(s, res, &offs),
            MorphOp::Open => dilate_sigma(&erode_sigma(s, res, &offs), res, &offs),
            MorphOp::Close => erode_sigma(&dilate_sigma(s, res, &offs), res, &offs),
        };
        VoxelGrid::new(res, self.bounds(), sigma_t).expect("morphology keeps σ_t finite and >= 0")
    }

    /// Grows the occupancy by one neighbourhood.
    pub fn dilate(&self, n: Neighbourhood) -> VoxelGrid {
        self.morph(MorphOp::Dilate, n)
    }

    /// Shrinks the occupancy by one neighbourhood.
    pub fn erode(&self, n: Neighbourhood) -> VoxelGrid {
        self.morph(MorphOp::Erode, n)
    }

    /// Erode then dilate: removes features thinner than the neighbourhood.
    pub fn open(&self, n: Neighbourhood) -> VoxelGrid {
        self.morph(MorphOp::Open, n)
    }

    /// Dilate then erode: fills gaps thinner than the neighbourhood.
    pub fn close(&self, n: Neighbourhood) -> VoxelGrid {
        self.morph(MorphOp::Close, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Bounds;

    fn single(res: usize, at: [usize; 3], sigma: f32) -> VoxelGrid {
        VoxelGrid::from_fn(
            [res; 3],
            Bounds::unit(),
            |v| if v == at { sigma } else { 0.0 },
        )
        .unwrap()
    }

    #[test]
    fn dilating_one_voxel_gives_the_neighbourhood_with_its_sigma() {
        let g = single(5, [2, 2, 2], 3.0);
        let d6 = g.dilate(Neighbourhood::Face6);
        assert_eq!(d6.occupied_count(), 7);
        assert_eq!(d6.sigma_at([2, 2, 3]), 3.0);
        assert_eq!(d6.sigma_at([2, 3, 3]), 0.0);
        let d26 = g.dilate(Neighbourhood::Full26);
        assert_eq!(d26.occupied_count(), 27);
        assert_eq!(d26.sigma_at([1, 1, 1]), 3.0);
        // Corner voxel: the neighbourhood is clipped to the grid.
        assert_eq!(
            single(5, [0, 0, 0], 1.0)
                .dilate(Neighbourhood::Full26)
                .occupied_count(),
            8
        );
    }

    #[test]
    fn new_voxels_get_the_mean_of_occupied_neighbours() {
        let g =
            VoxelGrid::from_fn([3, 1, 1], Bounds::unit(), |[x, _, _]| [2.0, 0.0, 4.0][x]).unwrap();
        assert_eq!(g.dilate(Neighbourhood::Face6).sigma_t(), &[2.0, 3.0, 4.0]);
    }

    #[test]
    fn erosion_removes_thin_parts_and_open_removes_a_lone_voxel() {
        let g = single(5, [2, 2, 2], 3.0);
        assert_eq!(g.erode(Neighbourhood::Face6).occupied_count(), 0);
        assert_eq!(g.open(Neighbourhood::Face6).occupied_count(), 0);
        // A full grid does not erode at its boundary: outside voxels do not count.
        let full = VoxelGrid::filled([3, 3, 3], Bounds::unit(), 1.0).unwrap();
        assert_eq!(full.erode(Neighbourhood::Full26), full);
        // A hole of one voxel is closed, with the mean σ of its neighbours.
        let holed = VoxelGrid::from_fn([3, 3, 3], Bounds::unit(), |v| {
            if v == [1, 1, 1] { 0.0 } else { 2.0 }
        })
        .unwrap();
        assert_eq!(
            holed.close(Neighbourhood::Face6),
            VoxelGrid::filled([3, 3, 3], Bounds::unit(), 2.0).unwrap()
        );
    }
}
