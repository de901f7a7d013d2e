//! Orthographic throughput images under a directional light.
//!
//! For an illumination direction `(phi, theta)` (see the crate docs) the light travels along
//! `d = −direction_towards_light(phi, theta)`. The image plane is perpendicular to `d`; its "up"
//! is the world +z projected onto the plane (or +y when the light is within ~8° of the z axis),
//! "right" is `d × up`, and rows run from the top (most "up") down. The image covers the bounding
//! rectangle of the projected corners of the grid's box, with square pixels: the rectangle is
//! centred and grown along its shorter side to the image's aspect ratio. Each pixel is the τ (and
//! occlusion) of the ray through its centre, or the mean over an `s × s` grid of sub-pixel rays
//! with supersampling `s`.

use crate::{DVec3, Ray, Throughput, ThroughputEstimator, TraceError, light_travel_direction};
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
        let d = light_travel_direction(phi, theta);
        let reference = if d.z.abs() < 0.99 { DVec3::Z } else { DVec3::Y };
        let up = (reference - d * reference.dot(d)).normalize();
        let right = d.cross(up);
        let lo = bounds.min();
        let hi = bounds.max();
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
        let pixel = (2.0 * half_u / width as f64).max(2.0 * half_v / height as f64);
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

/// All rays of a render, `samples²` per pixel, pixel by pixel.
pub fn view_rays(view: &OrthoView, samples: usize) -> Vec<Ray> {
    view_rays_of_rows(view, samples, 0..view.height)
}

/// The rays of the pixels of rows `rows`, `samples²` per pixel, pixel by pixel.
pub fn view_rays_of_rows(view: &OrthoView, samples: usize, rows: Range<usize>) -> Vec<Ray> {
    let s = samples.max(1);
    let mut rays = Vec::with_capacity(view.width * rows.len() * s * s);
    for y in rows {
        for x in 0..view.width {
            for sy in 0..s {
                for sx in 0..s {
                    let fx = x as f64 + (sx as f64 + 0.5) / s as f64;
                    let fy = y as f64 + (sy as f64 + 0.5) / s as f64;
                    rays.push(view.ray(fx, fy).expect("view directions are unit vectors"));
                }
            }
        }
    }
    rays
}

/// Averages `samples²` consecutive results per pixel into an image.
pub fn resolve(view: &OrthoView, samples: usize, results: &[Throughput]) -> ThroughputImage {
    let per_pixel = samples.max(1).pow(2);
    let (tau, occlusion) = results
        .chunks(per_pixel)
        .map(|c| {
            let n = c.len() as f64;
            let tau = c.iter().map(|t| t.tau).sum::<f64>() / n;
            let occ = c.iter().filter(|t| t.occluded).count() as f64 / n;
            (tau as f32, occ as f32)
        })
        .unzip();
    ThroughputImage {
        width: view.width,
        height: view.height,
        tau,
        occlusion,
    }
}

/// Renders `view` with any estimator, `samples²` rays per pixel.
pub fn render(
    estimator: &dyn ThroughputEstimator,
    view: &OrthoView,
    samples: usize,
) -> Result<ThroughputImage, TraceError> {
    render_with_progress(estimator, view, samples, |_| {})
}

/// Rays traced at a time by [`render_with_progress`]: about 60 MiB of rays and results.
const RAYS_PER_BAND: usize = 1 << 20;

/// [`render`] in bands of rows of about a million rays, calling `progress(rows)` after each band:
/// memory is the image (checked against the budget first) and one band, whatever the size and the
/// supersampling.
pub fn render_with_progress(
    estimator: &dyn ThroughputEstimator,
    view: &OrthoView,
    samples: usize,
    mut progress: impl FnMut(usize),
) -> Result<ThroughputImage, TraceError> {
    let per_pixel = samples.max(1).pow(2);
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
        let rays = view_rays_of_rows(view, samples, rows.clone());
        let part = resolve(view, samples, &estimator.trace(&rays)?);
        image.tau.extend(part.tau);
        image.occlusion.extend(part.occlusion);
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
