//! Beams: a ray with a width, whose answer is the mean throughput over a square footprint.
//!
//! A pixel of a far view, or a shadow ray's cone, covers many voxel columns; its right value is
//! the mean τ over that footprint, not the τ of the one ray through its centre. A [`Beam`] is a
//! ray plus a width `w` (world units): the square of side `w` centred on the ray's origin,
//! perpendicular to its direction, with its sides along the image axes `render` uses
//! ([`image_axes`]), swept along the direction. Every line of the square travels the same
//! distances as the ray (`0 ≤ t ≤ t_max`). Its answer ([`BeamThroughput`]) is the mean τ over
//! the square and the fraction of it that is occluded.
//!
//! The exact answer is an integral; [`Supersampled`] estimates it with `k × k` stratified rays
//! through any [`ThroughputEstimator`], which converges to it as `k` grows:
//! - `k = 1` is the centre ray alone, the answer of `trace` for the ray;
//! - `k ≥ 2` puts one ray in each of the `k × k` equal squares of the footprint, at a point
//!   jittered uniformly inside it. The jitter comes from a generator seeded by the beam itself
//!   (the bits of its origin, direction, `t_max` and width), so a beam gets the same answer in
//!   any file, batch or order, and an image is the same on every run.
//!
//! [`SubBeams`] splits each beam into `k × k` beams of width `w / k` (the same squares, unjittered)
//! for a method that answers beams itself, such as a level-of-detail method, which then answers
//! each at its own footprint.

use crate::{DVec3, Ray, Throughput, ThroughputEstimator, TraceError};
use rayon::prelude::*;
use voxel_grid::random::{SplitMix64, mix64};

/// The image axes of a view along `direction` (unit): "up" is world +z projected onto the
/// plane perpendicular to the direction, or +y when |direction.z| ≥ 0.99, and "right" is
/// `direction × up`. Both are unit vectors perpendicular to the direction and to each other.
pub fn image_axes(direction: DVec3) -> (DVec3, DVec3) {
    let reference = if direction.z.abs() < 0.99 {
        DVec3::Z
    } else {
        DVec3::Y
    };
    let up = (reference - direction * reference.dot(direction)).normalize();
    (direction.cross(up), up)
}

/// A ray with a width: the square of side `width` (world units) centred on the ray's origin,
/// perpendicular to its direction, sides along [`image_axes`], swept along the direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Beam {
    ray: Ray,
    width: f64,
}

/// The largest number of rays per beam axis [`Supersampled`] and [`SubBeams`] take.
pub const MAX_SAMPLES: usize = 64;

impl Beam {
    /// A beam of `width` world units around `ray`; the width must be a finite number > 0.
    pub fn new(ray: Ray, width: f64) -> Result<Self, TraceError> {
        // The corner lines lie within `width` of the origin along each axis.
        if !(width.is_finite()
            && width > 0.0
            && ray.origin().abs().max_element() + width <= crate::MAX_ORIGIN)
        {
            return Err(TraceError::InvalidWidth { width });
        }
        Ok(Self { ray, width })
    }

    /// The centre ray.
    pub fn ray(&self) -> &Ray {
        &self.ray
    }

    /// The side of the square, world units.
    pub fn width(&self) -> f64 {
        self.width
    }

    /// The square's "right" and "up" sides, unit vectors ([`image_axes`] of the direction).
    pub fn axes(&self) -> (DVec3, DVec3) {
        image_axes(self.ray.direction())
    }

    /// The line of the square at `(a, b)`, each in `[-1/2, 1/2]` across the width along "right"
    /// and "up": the centre ray moved sideways, with the same direction and `t_max`.
    pub fn line(&self, a: f64, b: f64) -> Ray {
        let (right, up) = self.axes();
        self.ray
            .moved_to(self.ray.origin() + (right * a + up * b) * self.width)
    }

    /// The `k × k` stratified lines of the square ([module docs](self)), row by row along "up".
    pub fn sample_lines(&self, k: usize, out: &mut Vec<Ray>) {
        if k <= 1 {
            out.push(self.ray);
            return;
        }
        let mut jitter = SplitMix64::new(self.seed());
        let (right, up) = self.axes();
        let kf = k as f64;
        for j in 0..k {
            for i in 0..k {
                let a = (i as f64 + jitter.next_f64()) / kf - 0.5;
                let b = (j as f64 + jitter.next_f64()) / kf - 0.5;
                out.push(
                    self.ray
                        .moved_to(self.ray.origin() + (right * a + up * b) * self.width),
                );
            }
        }
    }

    /// The `k × k` beams of width `width / k` that tile the square, row by row along "up".
    pub fn sub_beams(&self, k: usize, out: &mut Vec<Beam>) {
        if k <= 1 {
            out.push(*self);
            return;
        }
        let kf = k as f64;
        for j in 0..k {
            for i in 0..k {
                let a = (i as f64 + 0.5) / kf - 0.5;
                let b = (j as f64 + 0.5) / kf - 0.5;
                out.push(Beam {
                    ray: self.line(a, b),
                    width: self.width / kf,
                });
            }
        }
    }

    /// The jitter's seed: a mix of every bit that defines the beam.
    fn seed(&self) -> u64 {
        let (given, _) = self.ray.given_direction();
        let words = [
            self.ray.origin().x,
            self.ray.origin().y,
            self.ray.origin().z,
            given.x,
            given.y,
            given.z,
            self.ray.t_max(),
            self.width,
        ];
        words
            .iter()
            .fold(0x6265_616d_u64, |h, w| mix64(h ^ w.to_bits()))
    }
}

/// What a beam keeps: the mean τ over its square and the fraction of it that is occluded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamThroughput {
    /// Mean throughput over the square, in [0, 1].
    pub tau: f64,
    /// Fraction of the square whose lines cross a voxel with σ_t > 0, in [0, 1].
    pub occluded: f64,
}

impl BeamThroughput {
    /// A beam that met nothing.
    pub const CLEAR: BeamThroughput = BeamThroughput {
        tau: 1.0,
        occluded: 0.0,
    };

    /// The mean of some lines' answers (none: clear).
    pub fn mean_of(lines: &[Throughput]) -> Self {
        if lines.is_empty() {
            return Self::CLEAR;
        }
        let n = lines.len() as f64;
        Self {
            tau: (lines.iter().map(|t| t.tau).sum::<f64>() / n).clamp(0.0, 1.0),
            occluded: lines.iter().filter(|t| t.occluded).count() as f64 / n,
        }
    }

    /// The mean of some beams' answers (none: clear).
    pub fn mean_of_beams(parts: &[BeamThroughput]) -> Self {
        if parts.is_empty() {
            return Self::CLEAR;
        }
        let n = parts.len() as f64;
        Self {
            tau: (parts.iter().map(|t| t.tau).sum::<f64>() / n).clamp(0.0, 1.0),
            occluded: (parts.iter().map(|t| t.occluded).sum::<f64>() / n).clamp(0.0, 1.0),
        }
    }

    /// The equivalent optical depth `−ln τ` (∞ where τ is 0).
    pub fn optical_depth(&self) -> f64 {
        -self.tau.ln() + 0.0
    }
}

/// Anything that answers "how much light survives across these beams", in input order.
pub trait BeamEstimator: Sync {
    /// The mean τ and occluded fraction of each beam, in the order given.
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError>;
}

impl<T: BeamEstimator + ?Sized> BeamEstimator for &T {
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError> {
        (**self).trace_beams(beams)
    }
}

impl<T: BeamEstimator + ?Sized> BeamEstimator for Box<T> {
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError> {
        (**self).trace_beams(beams)
    }
}

/// Lines traced at a time by the samplers: about 100 MiB of rays and answers.
const LINES_PER_BATCH: usize = 1 << 20;

/// Checks a rays-per-axis count: 1 to [`MAX_SAMPLES`].
pub fn check_samples(k: usize) -> Result<(), TraceError> {
    if (1..=MAX_SAMPLES).contains(&k) {
        Ok(())
    } else {
        Err(TraceError::InvalidSamples { samples: k })
    }
}

/// Beams answered by `k × k` stratified lines each through a ray estimator (the exact tracer:
/// the reference, exact as `k` grows).
pub struct Supersampled<E> {
    estimator: E,
    k: usize,
}

impl<E: ThroughputEstimator> Supersampled<E> {
    /// `k × k` lines per beam through `estimator`; `k` in `1..=`[`MAX_SAMPLES`].
    pub fn new(estimator: E, k: usize) -> Result<Self, TraceError> {
        check_samples(k)?;
        Ok(Self { estimator, k })
    }
}

impl<E: ThroughputEstimator> BeamEstimator for Supersampled<E> {
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError> {
        let per_beam = self.k * self.k;
        let band = (LINES_PER_BATCH / per_beam).max(1);
        let mut out = Vec::with_capacity(beams.len());
        for part in beams.chunks(band) {
            let lines: Vec<Ray> = part
                .par_iter()
                .with_min_len(64)
                .flat_map_iter(|b| {
                    let mut v = Vec::with_capacity(per_beam);
                    b.sample_lines(self.k, &mut v);
                    v
                })
                .collect();
            let answers = self.estimator.trace(&lines)?;
            out.extend(answers.chunks(per_beam).map(BeamThroughput::mean_of));
        }
        Ok(out)
    }
}

/// Beams answered as the mean of their `k × k` sub-beams ([`Beam::sub_beams`]) by a beam
/// estimator.
pub struct SubBeams<B> {
    estimator: B,
    k: usize,
}

impl<B: BeamEstimator> SubBeams<B> {
    /// `k × k` sub-beams per beam through `estimator`; `k` in `1..=`[`MAX_SAMPLES`].
    pub fn new(estimator: B, k: usize) -> Result<Self, TraceError> {
        check_samples(k)?;
        Ok(Self { estimator, k })
    }
}

impl<B: BeamEstimator> BeamEstimator for SubBeams<B> {
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError> {
        if self.k == 1 {
            return self.estimator.trace_beams(beams);
        }
        let per_beam = self.k * self.k;
        let band = (LINES_PER_BATCH / per_beam).max(1);
        let mut out = Vec::with_capacity(beams.len());
        for part in beams.chunks(band) {
            let mut subs = Vec::with_capacity(part.len() * per_beam);
            for b in part {
                b.sub_beams(self.k, &mut subs);
            }
            let answers = self.estimator.trace_beams(&subs)?;
            out.extend(answers.chunks(per_beam).map(BeamThroughput::mean_of_beams));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn beam(o: [f64; 3], d: [f64; 3], w: f64) -> Beam {
        Beam::new(
            Ray::new(DVec3::from_array(o), DVec3::from_array(d)).unwrap(),
            w,
        )
        .unwrap()
    }

    #[test]
    fn image_axes_are_orthonormal_and_match_the_render_convention() {
        for d in [
            DVec3::new(0.0, 0.0, -1.0),
            DVec3::new(0.3, -0.5, 0.81).normalize(),
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(0.0, 0.1, 0.995).normalize(),
        ] {
            let (r, u) = image_axes(d);
            assert!((r.length() - 1.0).abs() < 1e-12 && (u.length() - 1.0).abs() < 1e-12);
            assert!(r.dot(d).abs() < 1e-12 && u.dot(d).abs() < 1e-12 && r.dot(u).abs() < 1e-12);
            // "up" leans towards +z (or +y near the poles).
            let reference = if d.z.abs() < 0.99 { DVec3::Z } else { DVec3::Y };
            assert!(u.dot(reference) > 0.0);
        }
    }

    #[test]
    fn widths_that_are_not_positive_finite_numbers_are_refused() {
        let r = Ray::new(DVec3::ZERO, DVec3::X).unwrap();
        for w in [0.0, -1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(matches!(
                Beam::new(r, w),
                Err(TraceError::InvalidWidth { .. })
            ));
        }
        assert!(matches!(
            check_samples(0),
            Err(TraceError::InvalidSamples { samples: 0 })
        ));
    }

    #[test]
    fn sample_lines_are_stratified_seeded_and_inside_the_square() {
        let b = beam([0.1, 0.2, -3.0], [0.2, 0.1, 1.0], 0.5);
        let (right, up) = b.axes();
        let mut lines = Vec::new();
        b.sample_lines(4, &mut lines);
        assert_eq!(lines.len(), 16);
        for (n, l) in lines.iter().enumerate() {
            let off = l.origin() - b.ray().origin();
            assert!(off.dot(b.ray().direction()).abs() < 1e-12);
            let (a, c) = (off.dot(right) / 0.5 + 0.5, off.dot(up) / 0.5 + 0.5);
            // Line n lies in stratum (n % 4, n / 4).
            assert!(
                (a * 4.0).floor() as usize == n % 4 && (c * 4.0).floor() as usize == n / 4,
                "{n}: {a} {c}"
            );
            assert_eq!(l.direction(), b.ray().direction());
        }
        let mut again = Vec::new();
        b.sample_lines(4, &mut again);
        assert_eq!(lines, again, "the jitter is seeded by the beam");
        let mut one = Vec::new();
        b.sample_lines(1, &mut one);
        assert_eq!(one, vec![*b.ray()]);
    }

    #[test]
    fn sub_beams_tile_the_square() {
        let b = beam([0.0, 0.0, 0.0], [1.0, 2.0, 3.0], 0.9);
        let mut subs = Vec::new();
        b.sub_beams(3, &mut subs);
        assert_eq!(subs.len(), 9);
        let centre: DVec3 = subs.iter().map(|s| s.ray().origin()).sum::<DVec3>() / 9.0;
        assert!((centre - b.ray().origin()).length() < 1e-12);
        assert!(subs.iter().all(|s| (s.width() - 0.3).abs() < 1e-15));
    }
}
