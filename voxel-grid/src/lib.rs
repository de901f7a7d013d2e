//! Voxel grids of extinction coefficients, and every way into one.
//!
//! Everything else in voxtau — the exact tracer, the dataset, the neural model and the compositor —
//! reads a [`VoxelGrid`], so this crate is the one place where a grid is checked. A `VoxelGrid` can
//! only be built through constructors that validate it (finite bounds with `max > min`, every
//! resolution ≥ 1, a voxel count under [`MAX_VOXELS`] checked before anything is allocated, and every
//! σ_t finite and ≥ 0); code downstream never re-checks and never meets a NaN from here.
//!
//! The layout is Mitsuba 3's `.vol`: σ_t as `f32` in 1/world units, x fastest, so voxel
//! `(ix, iy, iz)` lives at index `(iz·ny + iy)·nx + ix` and fills the box
//! `min + [ix, ix+1]·h × [iy, iy+1]·h × [iz, iz+1]·h` with `h = (max − min) / resolution`.
//! Outside the box σ_t is zero. Keeping Mitsuba's layout means a grid written by [`io`] loads in
//! Mitsuba unchanged and a reference computed there compares voxel for voxel.
//!
//! The modules are the ways in and the derived views:
//! - [`io`]: Mitsuba `.vol` and NumPy `.npy`, strict readers and atomic writers;
//! - [`budget`]: the memory budget every input-sized allocation is checked against;
//! - [`files`]: atomic writes that leave nothing behind, and [`random`]: seeded generators —
//!   used far beyond grids, kept here because every crate depends on this one;
//! - [`voxelize`]: OBJ meshes (tobj) to grids, surface or solid, with an obvhs BVH;
//! - [`generate`]: seeded procedural shapes that need no files;
//! - [`bricks`]: sub-volumes with content hashes, for sharing identical bricks;
//! - [`morphology`]: dilate / erode / open / close of the occupancy;
//! - [`lod`]: downsampling by two for levels of detail;
//! - [`sparse`]: grids that hold only their occupied 8³ bricks, for volumes whose box is far
//!   bigger than their medium.

#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod bricks;
pub mod budget;
pub mod files;
pub mod generate;
pub mod io;
pub mod lod;
pub mod morphology;
pub mod random;
pub mod sparse;
pub mod voxelize;

pub use glam::{DVec3, Vec3};

/// The largest number of voxels a grid may hold: 2³⁰ (a 1024³ grid, 4 GiB of σ_t).
///
/// Checked before any allocation, so a lying file header or a typo in a resolution is an error
/// rather than an out-of-memory abort.
pub const MAX_VOXELS: u64 = 1 << 30;

/// Errors from building or validating a grid. Each carries the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GridError {
    #[error("resolution {resolution:?} has a zero axis; every axis needs at least one voxel")]
    /// An axis has no voxels.
    ZeroResolution {
        /// The resolution given.
        resolution: [usize; 3],
    },
    #[error(
        "resolution {resolution:?} has {count} voxels, more than the limit of {limit} (MAX_VOXELS)"
    )]
    /// More voxels than [`MAX_VOXELS`].
    TooManyVoxels {
        /// The resolution asked for.
        resolution: [usize; 3],
        /// Saturated at `u64::MAX`.
        count: u64,
        /// [`MAX_VOXELS`].
        limit: u64,
    },
    #[error(
        "bounds min {min:?} max {max:?} are invalid: they must be finite with max > min on every axis"
    )]
    /// Bounds that are not finite, or not increasing on some axis.
    InvalidBounds {
        /// The lower corner given.
        min: [f64; 3],
        /// The upper corner given.
        max: [f64; 3],
    },
    #[error(
        "bounds min {min:?} max {max:?} span more than a float can hold: max − min overflows on some axis"
    )]
    /// Finite, increasing bounds whose extent overflows.
    BoundsTooLarge {
        /// The lower corner given.
        min: [f64; 3],
        /// The upper corner given.
        max: [f64; 3],
    },
    #[error("sigma_t at voxel {voxel:?} is {value}; it must be finite and >= 0 (1/world units)")]
    /// A voxel's σ_t is negative or not finite.
    InvalidSigma {
        /// The voxel.
        voxel: [usize; 3],
        /// The value.
        value: f32,
    },
    #[error("sigma_t {value} is invalid: it must be finite and >= 0 (1/world units)")]
    /// A single σ_t value given for a whole shape is negative or not finite.
    InvalidSigmaValue {
        /// The value.
        value: f32,
    },
    #[error(
        "occupancy {value} for the {shape} shape: an occupancy is a fraction in (0, 1] and sets the cloud, octave-cloud and random shapes"
    )]
    /// An occupancy asked of a shape that has none to set, or outside `(0, 1]`.
    InvalidOccupancy {
        /// The shape's name.
        shape: &'static str,
        /// The occupancy given.
        value: f64,
    },
    #[error("{found} sigma_t values given for resolution {resolution:?}, which needs {expected}")]
    /// The number of σ_t values does not match the resolution.
    LengthMismatch {
        /// The resolution.
        resolution: [usize; 3],
        /// Values it needs.
        expected: usize,
        /// Values given.
        found: usize,
    },
    #[error("brick size {brick_size} is invalid: it must be at least 1")]
    /// A brick size of zero.
    InvalidBrickSize {
        /// The brick size given.
        brick_size: usize,
    },
}

impl GridError {
    /// Every grid error is the input's: a resolution, bounds or σ_t someone gave.
    pub fn is_bad_input(&self) -> bool {
        true
    }
}

/// An axis-aligned box in world units, finite with `max > min` on every axis, in f64.
///
/// f64 because a grid far from the origin must keep its voxels the size it was given: an OpenVDB
/// grid two million voxels from the origin has corners whose f32 rounding would distort a voxel
/// of 0.1 into 0.0993. Formats whose headers are f32 (`.vol`) check on writing that nothing is lost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    min: DVec3,
    max: DVec3,
}

impl Bounds {
    /// A validated box: finite corners with `max > min` on every axis (f32 corners, from a file
    /// header or a mesh, widen exactly).
    pub fn new(min: impl Into<DVec3>, max: impl Into<DVec3>) -> Result<Self, GridError> {
        let (min, max) = (min.into(), max.into());
        let ok = min.is_finite() && max.is_finite() && max.cmpgt(min).all();
        if !ok {
            return Err(GridError::InvalidBounds {
                min: min.to_array(),
                max: max.to_array(),
            });
        }
        // `max - min` must also be finite, or voxel sizes would be infinite.
        if !(max - min).is_finite() {
            return Err(GridError::BoundsTooLarge {
                min: min.to_array(),
                max: max.to_array(),
            });
        }
        Ok(Self { min, max })
    }

    /// The unit cube `[0, 1]³`.
    pub fn unit() -> Self {
        Self {
            min: DVec3::ZERO,
            max: DVec3::ONE,
        }
    }

    /// Lower corner, world units.
    pub fn min(&self) -> DVec3 {
        self.min
    }

    /// Upper corner, world units.
    pub fn max(&self) -> DVec3 {
        self.max
    }

    /// `max − min`, world units.
    pub fn extent(&self) -> DVec3 {
        self.max - self.min
    }

    /// The centre of the box, world units.
    pub fn centre(&self) -> DVec3 {
        (self.min + self.max) * 0.5
    }

    /// The coordinate of voxel plane `k` (0 ..= `n`) of axis `a` when the box holds `n` voxels
    /// along it, as the exact tracer computes it: `min + k·h` with `h = (max − min)/n`, and `max`
    /// exactly for `k = n`.
    pub fn plane(&self, a: usize, k: usize, n: usize) -> f64 {
        if k >= n {
            return self.max[a];
        }
        let (lo, hi) = (self.min[a], self.max[a]);
        lo + k as f64 * ((hi - lo) / n as f64)
    }
}

/// Checks a resolution against zero axes and [`MAX_VOXELS`]; returns the voxel count.
pub fn checked_voxel_count(resolution: [usize; 3]) -> Result<usize, GridError> {
    if resolution.contains(&0) {
        return Err(GridError::ZeroResolution { resolution });
    }
    let count = resolution.iter().map(|&n| n as u128).product::<u128>();
    if count > MAX_VOXELS as u128 {
        return Err(GridError::TooManyVoxels {
            resolution,
            count: count.min(u64::MAX as u128) as u64,
            limit: MAX_VOXELS,
        });
    }
    Ok(count as usize)
}

/// What a grid holds, in numbers: its shape, its box and the range of its σ_t. Computed from a
/// [`VoxelGrid`] or, without holding the voxels, while streaming a file ([`io::summarise`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSummary {
    /// Voxels along x, y, z.
    pub resolution: [usize; 3],
    /// The world box.
    pub bounds: Bounds,
    /// Voxels with σ_t > 0.
    pub occupied: usize,
    /// Smallest and largest σ_t over all voxels, 1/world units.
    pub sigma_range: (f32, f32),
    /// The same over the occupied voxels, `None` when there are none.
    pub occupied_range: Option<(f32, f32)>,
}

impl GridSummary {
    /// An empty summary of a grid of `resolution` over `bounds`, to [`GridSummary::add`] to.
    pub fn start(resolution: [usize; 3], bounds: Bounds) -> Self {
        Self {
            resolution,
            bounds,
            occupied: 0,
            sigma_range: (f32::INFINITY, f32::NEG_INFINITY),
            occupied_range: None,
        }
    }

    /// Adds valid σ_t values (finite, ≥ 0) to the summary.
    pub fn add(&mut self, values: &[f32]) {
        for &s in values {
            self.sigma_range = (self.sigma_range.0.min(s), self.sigma_range.1.max(s));
            if s > 0.0 {
                self.occupied += 1;
                let (lo, hi) = self.occupied_range.unwrap_or((s, s));
                self.occupied_range = Some((lo.min(s), hi.max(s)));
            }
        }
    }

    /// Adds `count` voxels of the same valid σ_t.
    pub fn add_repeated(&mut self, value: f32, count: usize) {
        if count > 0 {
            self.add(&[value]);
            if value > 0.0 {
                self.occupied += count - 1;
            }
        }
    }

    /// The summary of a grid.
    pub fn of(grid: &VoxelGrid) -> Self {
        let mut s = Self::start(grid.resolution(), grid.bounds());
        s.add(grid.sigma_t());
        s
    }

    /// Number of voxels.
    pub fn voxel_count(&self) -> usize {
        self.resolution.iter().product()
    }

    /// Bytes the voxels take in memory as f32.
    pub fn memory_bytes(&self) -> usize {
        self.voxel_count() * std::mem::size_of::<f32>()
    }
}

/// A dense grid of extinction coefficients σ_t (1/world units) over a box (world units).
///
/// Invariants, established by every constructor: resolution ≥ 1 on each axis, at most
/// [`MAX_VOXELS`] voxels, valid [`Bounds`], every σ_t finite and ≥ 0 (and `-0.0` stored as `0.0`, so
/// equal grids have equal bits).
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGrid {
    resolution: [usize; 3],
    bounds: Bounds,
    sigma_t: Vec<f32>,
}

impl VoxelGrid {
    /// A grid from σ_t values in x-fastest order (`(iz·ny + iy)·nx + ix`).
    pub fn new(
        resolution: [usize; 3],
        bounds: Bounds,
        mut sigma_t: Vec<f32>,
    ) -> Result<Self, GridError> {
        let expected = checked_voxel_count(resolution)?;
        if sigma_t.len() != expected {
            return Err(GridError::LengthMismatch {
                resolution,
                expected,
                found: sigma_t.len(),
            });
        }
        // One branch-free pass that vectorises (hence `&`, not `contains`); the slow search for
        // the culprit only on failure.
        #[allow(clippy::manual_range_contains)]
        let all_valid = sigma_t
            .iter()
            .fold(true, |ok, &s| ok & (s >= 0.0) & (s < f32::INFINITY));
        if !all_valid {
            let (i, &value) = sigma_t
                .iter()
                .enumerate()
                .find(|(_, s)| !(**s >= 0.0 && **s < f32::INFINITY))
                .expect("an invalid value exists");
            return Err(GridError::InvalidSigma {
                voxel: unflatten(i, resolution),
                value,
            });
        }
        // Canonical zero: -0.0 and 0.0 are the same medium and must hash the same
        // (-0.0 + 0.0 is +0.0; every other value is unchanged).
        for s in &mut sigma_t {
            *s += 0.0;
        }
        Ok(Self {
            resolution,
            bounds,
            sigma_t,
        })
    }

    /// A grid with the same σ_t (1/world units) in every voxel.
    pub fn filled(resolution: [usize; 3], bounds: Bounds, sigma_t: f32) -> Result<Self, GridError> {
        let count = checked_voxel_count(resolution)?;
        if !(sigma_t.is_finite() && sigma_t >= 0.0) {
            return Err(GridError::InvalidSigmaValue { value: sigma_t });
        }
        Self::new(resolution, bounds, vec![sigma_t; count])
    }

    /// A grid whose σ_t at voxel `[ix, iy, iz]` is `sigma_at(voxel)`.
    pub fn from_fn(
        resolution: [usize; 3],
        bounds: Bounds,
        mut sigma_at: impl FnMut([usize; 3]) -> f32,
    ) -> Result<Self, GridError> {
        let count = checked_voxel_count(resolution)?;
        let mut sigma_t = Vec::with_capacity(count);
        for iz in 0..resolution[2] {
            for iy in 0..resolution[1] {
                for ix in 0..resolution[0] {
                    sigma_t.push(sigma_at([ix, iy, iz]));
                }
            }
        }
        Self::new(resolution, bounds, sigma_t)
    }

    /// Voxels along x, y, z.
    pub fn resolution(&self) -> [usize; 3] {
        self.resolution
    }

    /// The world box the grid fills.
    pub fn bounds(&self) -> Bounds {
        self.bounds
    }

    /// σ_t per voxel, 1/world units, x fastest.
    pub fn sigma_t(&self) -> &[f32] {
        &self.sigma_t
    }

    /// Consumes the grid, returning its σ_t values.
    pub fn into_sigma_t(self) -> Vec<f32> {
        self.sigma_t
    }

    /// Number of voxels.
    pub fn voxel_count(&self) -> usize {
        self.sigma_t.len()
    }

    /// Edge lengths of one voxel, world units.
    pub fn voxel_size(&self) -> DVec3 {
        self.bounds.extent() / self.resolution_vec()
    }

    /// The resolution as a float vector.
    pub fn resolution_vec(&self) -> DVec3 {
        DVec3::new(
            self.resolution[0] as f64,
            self.resolution[1] as f64,
            self.resolution[2] as f64,
        )
    }

    /// Flat index of voxel `[ix, iy, iz]` (x fastest).
    #[inline]
    pub fn index(&self, voxel: [usize; 3]) -> usize {
        (voxel[2] * self.resolution[1] + voxel[1]) * self.resolution[0] + voxel[0]
    }

    /// σ_t of voxel `[ix, iy, iz]`, 1/world units. Panics if the voxel is outside the grid.
    #[inline]
    pub fn sigma_at(&self, voxel: [usize; 3]) -> f32 {
        assert!(
            voxel.iter().zip(self.resolution).all(|(&i, n)| i < n),
            "voxel {voxel:?} outside resolution {:?}",
            self.resolution
        );
        self.sigma_t[self.index(voxel)]
    }

    /// The world box of voxel `[ix, iy, iz]`.
    pub fn voxel_bounds(&self, voxel: [usize; 3]) -> (DVec3, DVec3) {
        let h = self.voxel_size();
        let lo = DVec3::new(voxel[0] as f64, voxel[1] as f64, voxel[2] as f64);
        (self.bounds.min + lo * h, self.bounds.min + (lo + 1.0) * h)
    }

    /// The world position of the centre of voxel `[ix, iy, iz]`.
    pub fn voxel_centre(&self, voxel: [usize; 3]) -> DVec3 {
        let h = self.voxel_size();
        let c = DVec3::new(voxel[0] as f64, voxel[1] as f64, voxel[2] as f64) + 0.5;
        self.bounds.min + c * h
    }

    /// Number of voxels with σ_t > 0.
    pub fn occupied_count(&self) -> usize {
        self.sigma_t.iter().filter(|&&s| s > 0.0).count()
    }

    /// Smallest and largest σ_t over all voxels, 1/world units.
    pub fn sigma_range(&self) -> (f32, f32) {
        self.sigma_t
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &s| {
                (lo.min(s), hi.max(s))
            })
    }

    /// Smallest and largest σ_t over the occupied voxels (σ_t > 0), or `None` if all are empty.
    pub fn occupied_sigma_range(&self) -> Option<(f32, f32)> {
        let (lo, hi) = self
            .sigma_t
            .iter()
            .filter(|&&s| s > 0.0)
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &s| {
                (lo.min(s), hi.max(s))
            });
        (lo <= hi).then_some((lo, hi))
    }

    /// Bytes the grid holds in memory (σ_t storage plus the struct itself).
    pub fn memory_bytes(&self) -> usize {
        self.sigma_t.len() * std::mem::size_of::<f32>() + std::mem::size_of::<Self>()
    }

    /// Occupancy (σ_t > 0) per voxel, x fastest.
    pub fn occupancy(&self) -> Vec<bool> {
        self.sigma_t.iter().map(|&s| s > 0.0).collect()
    }

    /// The same voxels over another box.
    pub fn with_bounds(mut self, bounds: Bounds) -> Self {
        self.bounds = bounds;
        self
    }
}

/// Voxel index `[ix, iy, iz]` of flat index `i` (x fastest).
#[inline]
pub fn unflatten(i: usize, resolution: [usize; 3]) -> [usize; 3] {
    let ix = i % resolution[0];
    let rest = i / resolution[0];
    [ix, rest % resolution[1], rest / resolution[1]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_invalid_grids_with_the_value() {
        let b = Bounds::unit();
        assert_eq!(
            VoxelGrid::new([0, 1, 1], b, vec![]),
            Err(GridError::ZeroResolution {
                resolution: [0, 1, 1]
            })
        );
        assert!(matches!(
            VoxelGrid::filled([2048, 2048, 2048], b, 1.0),
            Err(GridError::TooManyVoxels { .. })
        ));
        let err = VoxelGrid::new([2, 1, 1], b, vec![1.0, f32::NAN]).unwrap_err();
        assert!(
            matches!(err, GridError::InvalidSigma { voxel: [1, 0, 0], value } if value.is_nan())
        );
        assert_eq!(
            VoxelGrid::new([1, 2, 1], b, vec![0.5, -1.0]),
            Err(GridError::InvalidSigma {
                voxel: [0, 1, 0],
                value: -1.0
            })
        );
        assert!(matches!(
            VoxelGrid::new([1, 1, 1], b, vec![f32::INFINITY]),
            Err(GridError::InvalidSigma { .. })
        ));
        assert!(matches!(
            VoxelGrid::new([2, 2, 2], b, vec![0.0; 7]),
            Err(GridError::LengthMismatch {
                expected: 8,
                found: 7,
                ..
            })
        ));
        for (min, max) in [
            (DVec3::ZERO, DVec3::new(1.0, 0.0, 1.0)),
            (DVec3::ONE, DVec3::ZERO),
            (DVec3::ZERO, DVec3::new(f64::NAN, 1.0, 1.0)),
        ] {
            assert!(matches!(
                Bounds::new(min, max),
                Err(GridError::InvalidBounds { .. })
            ));
        }
        // Finite and ordered, but the extent overflows: its own message, not "must be finite".
        let e = Bounds::new(DVec3::splat(-1.7e308), DVec3::splat(1.7e308)).unwrap_err();
        assert!(matches!(e, GridError::BoundsTooLarge { .. }), "{e}");
        assert!(e.to_string().contains("overflows"), "{e}");
    }

    #[test]
    fn layout_is_x_fastest_and_voxel_boxes_tile_the_bounds() {
        let b = Bounds::new(DVec3::new(-1.0, 0.0, 2.0), DVec3::new(1.0, 3.0, 6.0)).unwrap();
        let g =
            VoxelGrid::from_fn([2, 3, 4], b, |[x, y, z]| (x + 10 * y + 100 * z) as f32).unwrap();
        assert_eq!(g.sigma_t()[1], 1.0);
        assert_eq!(g.sigma_t()[2], 10.0);
        assert_eq!(g.sigma_t()[6], 100.0);
        assert_eq!(g.sigma_at([1, 2, 3]), 321.0);
        assert_eq!(unflatten(g.index([1, 2, 3]), [2, 3, 4]), [1, 2, 3]);
        assert_eq!(g.voxel_size(), DVec3::ONE);
        assert_eq!(
            g.voxel_bounds([1, 2, 3]),
            (DVec3::new(0.0, 2.0, 5.0), b.max())
        );
        assert_eq!(g.voxel_centre([0, 0, 0]), DVec3::new(-0.5, 0.5, 2.5));
    }

    #[test]
    fn negative_zero_is_stored_as_zero() {
        let g = VoxelGrid::new([1, 1, 1], Bounds::unit(), vec![-0.0]).unwrap();
        assert_eq!(g.sigma_t()[0].to_bits(), 0);
        assert_eq!(g.occupied_count(), 0);
        assert_eq!(g.occupied_sigma_range(), None);
    }
}
