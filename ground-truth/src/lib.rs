//! Exact throughput of rays through voxel grids: the ground truth every other estimate is judged by.
//!
//! A ray `o + t·d/|d|` (`t ≥ 0`, world units, optionally up to `t_max`) through a [`VoxelGrid`]
//! collects the optical depth `Σ σ_i · ℓ_i` (σ_t in 1/world units times the length of the ray
//! inside voxel `i`), its throughput `τ = exp(−optical_depth)`, and whether it crossed any voxel
//! with σ_t > 0 over a positive length (`occluded`).
//!
//! Why it is shaped like this:
//! - **f64 throughout, crossings never accumulated.** A ray is walked from where it enters the
//!   grid, in the grid's own coordinates; the time at which it meets the `n`-th voxel plane
//!   ahead along an axis is `b + n·g` (first crossing `b`, spacing `g`, each rounded once per
//!   ray), so its error stays an ulp or two however many voxels the ray crosses (an f32
//!   `t += Δt` loses ~1e-4 relative optical depth over long, nearly axis-aligned rays).
//! - **One answer, whatever skips empty space.** The plane times are a function of the ray alone,
//!   optical depth is summed per run of equal σ_t (a constant region is one exact product), and
//!   every skipping structure starts and ends its walks in empty space: every mode, and every
//!   voxel store ([`VoxelStore`]: dense, sparse, a cache of decoded bricks), gives bit-identical
//!   answers for the same voxels.
//! - **Exact where rounding would decide.** The voxel a point lies in is decided against the
//!   planes `lo + k·(hi − lo)/n` in exact arithmetic; a ray from far away has its entry found in
//!   double-double from the origin and the direction as given, so its answer is the near ray's
//!   (the bound is in [`DdaTracer`]'s docs and tested).
//! - **Robust corner cases.** Zero and negative-zero direction components never cross a plane
//!   (their plane times are +∞, and `-0.0` is treated as `0.0`); a point exactly on a plane belongs
//!   to the voxel the ray is moving into; origins inside the box, on faces, edges or corners, and
//!   rays that graze or miss are all handled by one inclusive slab test. σ_t from 1e-30 to 1e30
//!   gives finite optical depths and τ that underflows cleanly to 0; nothing returns NaN.
//! - **Skip what a scene does not need.** A ray that misses the box costs one slab test. Empty space
//!   is skipped with a BVH over boxes of occupied bricks or a brick walk ([`Skipping`]); see
//!   `BENCHMARKS.md` for which structure won.
//! - **Rays side by side.** A batch ([`DdaTracer::trace_rays`]) walks eight rays per AVX-512
//!   vector, or four per AVX2 vector, where the CPU has them (one chain of dependent steps serves
//!   all lanes, and as many σ_t loads are in flight), computing bit for bit what the one-ray walk
//!   computes; empty-space skipping hands each ray a few spans to walk, so skipping and lanes
//!   combine.
//! - **One interface.** [`ThroughputEstimator`] is what the neural model and the compositor
//!   implement too, so benchmarks and metrics compare any two methods on the same rays.
//!
//! Angles: an illumination direction is given by `(phi, theta)` in radians, `theta` the polar angle
//! from +z and `phi` the azimuth from +x towards +y; [`direction_towards_light`] is the unit vector
//! pointing *to* the light, and light travels along its negative ([`light_travel_direction`]).

#![deny(missing_docs)]

pub mod beam;
mod dda;
pub mod lattice;
pub mod mitsuba;
pub mod rays_io;
pub mod render;
pub mod shadow;

pub use beam::{Beam, BeamEstimator, BeamThroughput};
pub use dda::{
    BrickCursor, BrickTable, DdaTracer, Dense, DenseCursor, Skipping, Tracer, VoxelStore,
};
pub use glam::DVec3;

use voxel_grid::VoxelGrid;

/// Errors from building rays and tracers. Each carries the offending value.
#[derive(Debug, Clone, thiserror::Error)]
pub enum TraceError {
    #[error("ray origin {origin:?} has a non-finite component")]
    /// The origin has a NaN or infinite component.
    NonFiniteOrigin {
        /// The origin given.
        origin: [f64; 3],
    },
    #[error(
        "ray origin {origin:?} lies beyond ±{MAX_ORIGIN:e} world units, where distances along the ray overflow"
    )]
    /// The origin lies beyond ±[`MAX_ORIGIN`].
    OriginOutOfRange {
        /// The origin given.
        origin: [f64; 3],
    },
    #[error("ray direction {direction:?} has a non-finite component")]
    /// The direction has a NaN or infinite component.
    NonFiniteDirection {
        /// The direction given.
        direction: [f64; 3],
    },
    #[error("ray direction is zero; a ray needs a direction")]
    /// The direction is the zero vector.
    ZeroDirection,
    #[error("t_max {t_max} is invalid: it must be >= 0 (not NaN)")]
    /// `t_max` is negative or NaN.
    InvalidTMax {
        /// The value given.
        t_max: f64,
    },
    #[error(
        "beam width {width} is invalid: it must be a finite number > 0 (world units) that keeps the beam within ±{MAX_ORIGIN:e}"
    )]
    /// A beam width that is not a positive finite number, or so large that the beam's lines
    /// leave the range of origins.
    InvalidWidth {
        /// The width given.
        width: f64,
    },
    #[error(
        "{samples} rays per beam axis is invalid: it must lie in 1..={}",
        beam::MAX_SAMPLES
    )]
    /// A count of rays per beam axis outside `1..=MAX_SAMPLES`.
    InvalidSamples {
        /// The count given.
        samples: usize,
    },
    #[error("brick size {brick_size} is invalid: it must be at least 1")]
    /// A brick size of zero.
    InvalidBrickSize {
        /// Brick edge, voxels (at least 1).
        brick_size: usize,
    },
    #[error("early-exit threshold {epsilon} is invalid: it must lie in (0, 1)")]
    /// An early-exit threshold outside (0, 1).
    InvalidEpsilon {
        /// The threshold given.
        epsilon: f64,
    },
    /// A skipping structure would need more memory than the budget allows.
    #[error(transparent)]
    Memory(#[from] voxel_grid::budget::MemoryError),
    /// An estimator other than the exact tracer failed (a neural model's tensors, say): the
    /// cause, and whether it was the input's fault.
    #[error("{source}")]
    Estimator {
        #[source]
        /// What failed.
        source: std::sync::Arc<dyn std::error::Error + Send + Sync>,
        /// Whether the input caused it.
        bad_input: bool,
    },
}

impl TraceError {
    /// An estimator's failure, classified by the estimator.
    pub fn estimator(
        bad_input: bool,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        TraceError::Estimator {
            source: std::sync::Arc::new(source),
            bad_input,
        }
    }

    /// Whether the input (a ray, an option, a grid too large for a structure) is at fault.
    pub fn is_bad_input(&self) -> bool {
        match self {
            TraceError::Estimator { bad_input, .. } => *bad_input,
            _ => true,
        }
    }
}

/// Bytes of memory the budget charges a ray being traced: the ray, its answer and their share of
/// the batch's buffers.
pub const BYTES_PER_TRACED_RAY: u128 = 96;

/// The largest origin coordinate a [`Ray`] accepts, world units. Beyond it the distance from the
/// origin to a grid (at most 3.4e38 from zero, f32 bounds) could overflow f64 along a slanted ray;
/// within it every entry and exit distance of a box is finite.
pub const MAX_ORIGIN: f64 = 1e300;

/// A validated ray: `origin + t·direction` with `direction` of unit length, `0 ≤ t ≤ t_max`.
///
/// The direction as given is kept too: where a ray from far away enters a grid is computed from
/// it and the origin exactly (the unit direction's rounding would move a ray from 10¹⁵ box sizes
/// away by a tenth of the box).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    origin: DVec3,
    direction: DVec3,
    /// The direction as given (`-0.0` as `0.0`) and its length.
    given: DVec3,
    given_length: f64,
    t_max: f64,
}

impl Ray {
    /// A ray from `origin` along `direction` (any non-zero length; normalised here in f64, so
    /// components from 1e-30 to 1e30 are fine). Distances are world units along the direction.
    pub fn new(origin: DVec3, direction: DVec3) -> Result<Self, TraceError> {
        Self::with_t_max(origin, direction, f64::INFINITY)
    }

    /// A ray that ends at distance `t_max` (world units) from its origin.
    pub fn with_t_max(origin: DVec3, direction: DVec3, t_max: f64) -> Result<Self, TraceError> {
        if !origin.is_finite() {
            return Err(TraceError::NonFiniteOrigin {
                origin: origin.to_array(),
            });
        }
        if origin.abs().max_element() > MAX_ORIGIN {
            return Err(TraceError::OriginOutOfRange {
                origin: origin.to_array(),
            });
        }
        if !direction.is_finite() {
            return Err(TraceError::NonFiniteDirection {
                direction: direction.to_array(),
            });
        }
        if t_max.is_nan() || t_max < 0.0 {
            return Err(TraceError::InvalidTMax { t_max });
        }
        // Scale before squaring so 1e-300 or 1e300 components neither underflow nor overflow.
        let scale = direction.abs().max_element();
        if scale == 0.0 {
            return Err(TraceError::ZeroDirection);
        }
        let scaled = direction / scale;
        let scaled_length = scaled.length();
        // `+ 0.0` turns -0.0 into +0.0, so zero components have one sign.
        let unit = scaled / scaled_length + DVec3::ZERO;
        Ok(Self {
            origin,
            direction: unit,
            given: direction + DVec3::ZERO,
            // Finite unless the direction's length overflows f64 (components near 1e308).
            given_length: scale * scaled_length,
            t_max,
        })
    }

    /// The same ray from another origin (inside ±[`MAX_ORIGIN`], which the caller ensures).
    pub(crate) fn moved_to(&self, origin: DVec3) -> Ray {
        debug_assert!(origin.is_finite() && origin.abs().max_element() <= MAX_ORIGIN);
        Ray { origin, ..*self }
    }

    /// The direction as given (not normalised), and its length (possibly infinite for
    /// components near f64's range).
    pub(crate) fn given_direction(&self) -> (DVec3, f64) {
        (self.given, self.given_length)
    }

    /// The origin, world units.
    pub fn origin(&self) -> DVec3 {
        self.origin
    }

    /// The unit direction.
    pub fn direction(&self) -> DVec3 {
        self.direction
    }

    /// The largest `t`, world units (infinite unless set).
    pub fn t_max(&self) -> f64 {
        self.t_max
    }

    /// The point at distance `t` (world units).
    pub fn at(&self, t: f64) -> DVec3 {
        self.origin + self.direction * t
    }
}

/// What a ray keeps after crossing a volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Throughput {
    /// `exp(−optical_depth)`, in [0, 1].
    pub tau: f64,
    /// `∫σ_t ds` along the ray, dimensionless, finite and ≥ 0.
    pub optical_depth: f64,
    /// The ray crossed a voxel with σ_t > 0 over a positive length.
    pub occluded: bool,
    /// Steps of the exact walk: voxel planes crossed (a crossing through an edge or corner counts
    /// once per axis), including those of empty voxels it was not able to skip; 0 for estimates.
    pub voxels_visited: u32,
}

impl Throughput {
    /// A ray that met nothing.
    pub const CLEAR: Throughput = Throughput {
        tau: 1.0,
        optical_depth: 0.0,
        occluded: false,
        voxels_visited: 0,
    };
}

/// Anything that answers "how much light survives along these rays", in input order.
pub trait ThroughputEstimator: Sync {
    /// Throughput of each ray, in the order given. The exact tracer never fails; approximate
    /// estimators may (a model's computation), and say why.
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError>;
}

impl<T: ThroughputEstimator + ?Sized> ThroughputEstimator for &T {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        (**self).trace(rays)
    }
}

/// The slab test: the parameter interval `[t0, t1]` (clipped to `[0, t_max]`) where `ray` is
/// inside the closed box `[lo, hi]`, or `None` when it misses. Zero direction components use the
/// origin's position alone, so rays parallel to a face are inside exactly when the origin is.
pub fn clip_to_box(ray: &Ray, lo: DVec3, hi: DVec3) -> Option<(f64, f64)> {
    clip_with_reciprocal(ray, ray.direction.recip(), lo, hi)
}

/// [`clip_to_box`] given the direction's reciprocal `inv`, for clipping one ray against many
/// boxes. A zero component has a reciprocal of ±∞: its times are ±∞ (the origin inside or
/// outside the slab) or NaN (the origin on a face), which `f64::max`/`min` ignore — so the slab
/// constrains nothing exactly when the origin lies in it, closed faces included. A subnormal
/// component also has an infinite reciprocal but does cross its slab's faces, possibly at a finite
/// distance (an origin a few subnormals from a face): its times are divided out instead, which is
/// exact where the product would give ∞ or NaN.
#[inline(always)]
pub(crate) fn clip_with_reciprocal(
    ray: &Ray,
    inv: DVec3,
    lo: DVec3,
    hi: DVec3,
) -> Option<(f64, f64)> {
    let mut t0 = 0.0f64;
    let mut t1 = ray.t_max;
    for a in 0..3 {
        let (near, far) = slab_times(ray, inv, lo, hi, a);
        t0 = t0.max(near);
        t1 = t1.min(far);
    }
    (t0 <= t1).then_some((t0, t1))
}

/// Where the ray enters and leaves the slab `lo[a]..=hi[a]` (see [`clip_with_reciprocal`]).
#[inline(always)]
pub(crate) fn slab_times(ray: &Ray, inv: DVec3, lo: DVec3, hi: DVec3, a: usize) -> (f64, f64) {
    let o = ray.origin[a];
    let (first, second) = if inv[a] < 0.0 {
        (hi[a], lo[a])
    } else {
        (lo[a], hi[a])
    };
    if inv[a].is_finite() {
        ((first - o) * inv[a], (second - o) * inv[a])
    } else {
        let u = ray.direction[a];
        ((first - o) / u, (second - o) / u)
    }
}

/// The unit vector towards a light at polar angle `theta` (from +z) and azimuth `phi` (from +x
/// towards +y), radians.
pub fn direction_towards_light(phi: f64, theta: f64) -> DVec3 {
    DVec3::new(
        theta.sin() * phi.cos(),
        theta.sin() * phi.sin(),
        theta.cos(),
    )
}

/// The direction light from `(phi, theta)` travels in: `−direction_towards_light(phi, theta)`.
pub fn light_travel_direction(phi: f64, theta: f64) -> DVec3 {
    -direction_towards_light(phi, theta)
}

/// The grid's box in f64, world units.
pub fn grid_box(grid: &VoxelGrid) -> (DVec3, DVec3) {
    (grid.bounds().min(), grid.bounds().max())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_are_validated_and_normalised_in_f64() {
        let r = Ray::new(DVec3::ZERO, DVec3::new(1e30, 0.0, -1e30)).unwrap();
        assert!((r.direction().length() - 1.0).abs() < 1e-15);
        let tiny = Ray::new(DVec3::ZERO, DVec3::new(1e-300, -0.0, 0.0)).unwrap();
        assert_eq!(tiny.direction(), DVec3::X);
        assert_eq!(tiny.direction().y.to_bits(), 0, "-0.0 normalised to +0.0");
        assert!(matches!(
            Ray::new(DVec3::ZERO, DVec3::ZERO),
            Err(TraceError::ZeroDirection)
        ));
        assert!(matches!(
            Ray::new(DVec3::new(f64::NAN, 0.0, 0.0), DVec3::X),
            Err(TraceError::NonFiniteOrigin { .. })
        ));
        assert!(matches!(
            Ray::new(DVec3::ZERO, DVec3::new(f64::INFINITY, 0.0, 0.0)),
            Err(TraceError::NonFiniteDirection { .. })
        ));
        assert!(matches!(
            Ray::with_t_max(DVec3::ZERO, DVec3::X, -1.0),
            Err(TraceError::InvalidTMax { .. })
        ));
    }

    #[test]
    fn slab_test_handles_faces_edges_and_misses() {
        let (lo, hi) = (DVec3::ZERO, DVec3::ONE);
        let r = Ray::new(DVec3::new(-1.0, 0.5, 0.5), DVec3::X).unwrap();
        assert_eq!(clip_to_box(&r, lo, hi), Some((1.0, 2.0)));
        // Along a face: inside (closed box).
        let r = Ray::new(DVec3::new(-1.0, 1.0, 0.5), DVec3::X).unwrap();
        assert_eq!(clip_to_box(&r, lo, hi), Some((1.0, 2.0)));
        // Just outside a face: miss.
        let r = Ray::new(DVec3::new(-1.0, 1.0 + 1e-12, 0.5), DVec3::X).unwrap();
        assert_eq!(clip_to_box(&r, lo, hi), None);
        // Origin inside: starts at 0.
        let r = Ray::new(DVec3::splat(0.5), DVec3::new(0.0, 0.0, -1.0)).unwrap();
        assert_eq!(clip_to_box(&r, lo, hi), Some((0.0, 0.5)));
        // Pointing away.
        let r = Ray::new(DVec3::splat(2.0), DVec3::ONE).unwrap();
        assert_eq!(clip_to_box(&r, lo, hi), None);
        // Grazing a corner: a single point.
        let r = Ray::new(DVec3::new(-1.0, 1.0, 0.5), DVec3::new(1.0, -1.0, 0.0)).unwrap();
        let (t0, t1) = clip_to_box(&r, lo, hi).unwrap();
        assert!((t1 - t0).abs() < 1e-12);
    }

    #[test]
    fn angle_convention() {
        let l = direction_towards_light(0.0, 0.0);
        assert!((l - DVec3::Z).length() < 1e-15);
        let l = direction_towards_light(std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2);
        assert!((l - DVec3::Y).length() < 1e-15);
        assert!(
            (light_travel_direction(0.3, 1.1) + direction_towards_light(0.3, 1.1)).length() == 0.0
        );
    }
}
