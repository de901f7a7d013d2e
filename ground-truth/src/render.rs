//! Orthographic throughput images under a directional light.
//!
//! For an illumination direction `(phi, theta)` (see the crate docs) the light travels along
//! `d = −direction_towards_light(phi, theta)`. The image plane is perpendicular to `d`; its "up"
//! is the world +z projected onto the plane (or +y when the light is within ~8° of the z axis),
//! "right" is `d × up`, and rows run from the top (most "up") down. The image covers the bounding
//! rectangle of the projected corners of the grid's box, with square pixels: the rectangle is
//! centred and grown along its shorter side to the image's aspect ratio. Each pixel is a
//! [`Beam`] of the pixel's width through its centre: answered by a beam estimator (a
//! level-of-detail method) as a whole, or by a ray estimator as the τ (and occlusion) of the ray
//! through its centre, or with supersampling `s` as the mean over `s × s` stratified, jittered
//! rays ([`Beam::sample_lines`]).

use crate::beam::{Beam, BeamEstimator, Supersampled, image_axes};
use crate::{DVec3, Ray, ThroughputEstimator, TraceError, light_travel_direction};
use std::ops::Range;
use voxel_grid::Bounds;

/// The camera of a directional render: where each pixel's ray starts and where it goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrthoView {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Light travel direction (unit).
    pub direction: DVec3,
    /// World position of the image's centre, on a plane in front of the volume.
    pub centre: DVec3,
    /// World vector of one pixel step to the right.
    pub right: DVec3,
    /// World vector of one pixel step down.
    pub down: DVec3,
}

impl OrthoView {
    /// The view of `bounds` for light from `(phi, theta)`, radians, at `width × height` pixels.
    pub fn new(bounds: Bounds, phi: f64, theta: f64, width: usize, height: usize) -> Self {
        let (half_u, half_v) = projected_half_extents(bounds, phi, theta);
        let pixel = (2.0 * half_u / width as f64).max(2.0 * half_v / height as f64);
        Self::centred(bounds, phi, theta, width, height, pixel)
    }

    /// The view of `bounds` for light from `(phi, theta)`, radians, with square pixels of side
    /// `pixel` (world units, > 0): as many pixels as cover the projected box (at most `max_edge`
    /// along each axis; `None` when more are needed).
    pub fn with_pixel(
        bounds: Bounds,
        phi: f64,
        theta: f64,
        pixel: f64,
        max_edge: usize,
    ) -> Option<Self> {
        let (half_u, half_v) = projected_half_extents(bounds, phi, theta);
        let edge = |half: f64| {
            let n = (2.0 * half / pixel).ceil();
            (n.is_finite() && n <= max_edge as f64).then_some((n as usize).max(1))
        };
        let (width, height) = (edge(half_u)?, edge(half_v)?);
        Some(Self::centred(bounds, phi, theta, width, height, pixel))
    }

    fn centred(
        bounds: Bounds,
        phi: f64,
        theta: f64,
        width: usize,
        height: usize,
        pixel: f64,
    ) -> Self {
        let d = light_travel_direction(phi, theta);
        let (right, up) = image_axes(d);
        let (lo, hi) = (bounds.min(), bounds.max());
        let centre = (lo + hi) * 0.5;
        // Start the rays a box diagonal before the centre so every one begins outside the volume.
        let back = (hi - lo).length();
        Self {
            width,
            height,
            direction: d,
            centre: centre - d * back,
            right: right * pixel,
            down: -up * pixel,
        }
    }

    /// The ray through image position `(x, y)` in pixels (`(0.5, 0.5)` is the centre of the top-left
    /// pixel).
    pub fn ray(&self, x: f64, y: f64) -> Result<Ray, TraceError> {
        let origin = self.centre
            + self.right * (x - self.width as f64 * 0.5)
            + self.down * (y - self.height as f64 * 0.5);
        Ray::new(origin, self.direction)
    }

    /// The side of a pixel, world units.
    pub fn pixel_size(&self) -> f64 {
        self.right.length()
    }

    /// The beam of pixel `(x, y)` (column, row from the top-left): the ray through its centre,
    /// as wide as the pixel, whose sides run along the image's axes.
    pub fn pixel_beam(&self, x: usize, y: usize) -> Beam {
        let ray = self
            .ray(x as f64 + 0.5, y as f64 + 0.5)
            .expect("view directions are unit vectors");
        Beam::new(ray, self.pixel_size()).expect("a view's pixels have a positive finite size")
    }
}

/// Half the width and height of `bounds` projected on the image plane of light from
/// `(phi, theta)`, world units.
fn projected_half_extents(bounds: Bounds, phi: f64, theta: f64) -> (f64, f64) {
    let (right, up) = image_axes(light_travel_direction(phi, theta));
    let (lo, hi) = (bounds.min(), bounds.max());
    let centre = (lo + hi) * 0.5;
    let (mut half_u, mut half_v) = (0.0f64, 0.0f64);
    for corner in 0..8 {
        let p = DVec3::new(
            if corner & 1 == 0 { lo.x } else { hi.x },
            if corner & 2 == 0 { lo.y } else { hi.y },
            if corner & 4 == 0 { lo.z } else { hi.z },
        ) - centre;
        half_u = half_u.max(p.dot(right).abs());
        half_v = half_v.max(p.dot(up).abs());
    }
    (half_u, half_v)
}

/// A rendered image: τ and the occluded fraction per pixel, row-major from the top-left.
#[derive(Debug, Clone, PartialEq)]
pub struct ThroughputImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Mean τ over each pixel's rays, in [0, 1].
    pub tau: Vec<f32>,
    /// Fraction of each pixel's rays that were occluded, in [0, 1].
    pub occlusion: Vec<f32>,
}

/// All rays of a render, `samples²` per pixel ([`Beam::sample_lines`]), pixel by pixel.
pub fn view_rays(view: &OrthoView, samples: usize) -> Vec<Ray> {
    let mut rays = Vec::with_capacity(view.width * view.height * samples.max(1).pow(2));
    for beam in view_beams_of_rows(view, 0..view.height) {
        beam.sample_lines(samples, &mut rays);
    }
    rays
}

/// The beams of the pixels of rows `rows`, pixel by pixel.
pub fn view_beams_of_rows(view: &OrthoView, rows: Range<usize>) -> Vec<Beam> {
    rows.flat_map(|y| (0..view.width).map(move |x| view.pixel_beam(x, y)))
        .collect()
}

/// Renders `view` with any estimator, `samples²` stratified rays per pixel.
pub fn render(
    estimator: &dyn ThroughputEstimator,
    view: &OrthoView,
    samples: usize,
) -> Result<ThroughputImage, TraceError> {
    render_with_progress(estimator, view, samples, |_| {})
}

/// [`render`] calling `progress(rows)` after each band of rows ([`render_beams_with_progress`]).
pub fn render_with_progress(
    estimator: &dyn ThroughputEstimator,
    view: &OrthoView,
    samples: usize,
    progress: impl FnMut(usize),
) -> Result<ThroughputImage, TraceError> {
    let sampled = Supersampled::new(estimator, samples.max(1))?;
    render_beams_with_progress(&sampled, view, samples.max(1).pow(2), progress)
}

/// Rays traced at a time by [`render_beams_with_progress`]: about 100 MiB of rays and results.
const RAYS_PER_BAND: usize = 1 << 20;

/// Renders `view` with a beam estimator, one beam per pixel, in bands of rows of about a million
/// rays (`rays_per_pixel` of them per pixel, for the band's size), calling `progress(rows)` after
/// each band: memory is the image (checked against the budget first) and one band, whatever the
/// size and the supersampling.
pub fn render_beams_with_progress(
    estimator: &dyn BeamEstimator,
    view: &OrthoView,
    rays_per_pixel: usize,
    mut progress: impl FnMut(usize),
) -> Result<ThroughputImage, TraceError> {
    let per_pixel = rays_per_pixel.max(1);
    let pixels = view.width as u128 * view.height as u128;
    // The image, and one band: a small image's band is all its rays.
    let band_rays = (pixels * per_pixel as u128).min(RAYS_PER_BAND as u128);
    voxel_grid::budget::check(
        format!("a {}x{} image", view.width, view.height),
        pixels * 8 + band_rays * crate::BYTES_PER_TRACED_RAY,
    )?;
    let per_row = (view.width * per_pixel).max(1);
    let band = (RAYS_PER_BAND / per_row).max(1);
    let mut image = ThroughputImage {
        width: view.width,
        height: view.height,
        tau: Vec::with_capacity(pixels as usize),
        occlusion: Vec::with_capacity(pixels as usize),
    };
    let mut y = 0;
    while y < view.height {
        let rows = y..(y + band).min(view.height);
        let beams = view_beams_of_rows(view, rows.clone());
        for t in estimator.trace_beams(&beams)? {
            image.tau.push(t.tau as f32);
            image.occlusion.push(t.occluded as f32);
        }
        progress(rows.len());
        y = rows.end;
    }
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DdaTracer;
    use voxel_grid::VoxelGrid;

    #[test]
    fn view_along_z_covers_the_box_with_square_pixels() {
        let v = OrthoView::new(Bounds::unit(), 0.0, 0.0, 10, 20);
        assert!((v.direction - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-12);
        // Box 1 × 1 seen from above into a 10 × 20 image: pixel 0.1, image 1 × 2 world units.
        assert!((v.right.length() - 0.1).abs() < 1e-12);
        assert!((v.down.length() - 0.1).abs() < 1e-12);
    }

    #[test]
    fn render_of_a_slab_is_beer_lambert_inside_and_clear_outside() {
        let g = VoxelGrid::filled([4, 4, 4], Bounds::unit(), 1.5).unwrap();
        let tracer = DdaTracer::new(&g);
        // Light from +z: every ray through the square crosses depth 1.
        let view = OrthoView::new(g.bounds(), 0.3, 0.0, 8, 16);
        let img = render(&tracer, &view, 2).unwrap();
        let inside = (-1.5f64).exp() as f32;
        // Columns 0..8 of the middle rows 4..12 see the box; the rows above and below are empty.
        assert!(
            (img.tau[8 * 8 + 3] - inside).abs() < 1e-6,
            "{}",
            img.tau[8 * 8 + 3]
        );
        assert_eq!(img.occlusion[8 * 8 + 3], 1.0);
        assert_eq!(img.tau[0], 1.0);
        assert_eq!(img.occlusion[15 * 8], 0.0);
    }
}
