//! Images out: throughput as PNG or EXR, renders with a progress bar, and the side-by-side
//! comparison with its error heat map.

use super::failure::{Failure, Result, bad_argument};
use super::progress::Ui;
use ground_truth::render::{OrthoView, ThroughputImage};
use ground_truth::{BeamEstimator, ThroughputEstimator};
use std::path::Path;
use voxel_grid::files::write_atomically;

/// The absolute error that maps to the top of the heat map's colour bar.
pub const HEAT_SCALE: f32 = 0.1;

/// The image kinds commands write: true for PNG, false for EXR, an error otherwise.
pub fn image_is_png(path: &Path) -> Result<bool> {
    match voxel_grid::io::lowercase_extension(path).as_deref() {
        Some("png") => Ok(true),
        Some("exr") => Ok(false),
        _ => Err(bad_argument(format!(
            "'{}' must end in .png or .exr",
            path.display()
        ))),
    }
}

/// Encodes an image into memory, naming `path` if the encoder fails.
fn encode(
    path: &Path,
    write: impl FnOnce(&mut std::io::Cursor<Vec<u8>>) -> image::ImageResult<()>,
) -> Result<Vec<u8>> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    write(&mut bytes).map_err(|e| {
        Failure::internal(anyhow::anyhow!("cannot encode '{}': {e}", path.display()))
    })?;
    Ok(bytes.into_inner())
}

/// The τ of an `.exr` image `voxtau render` wrote (its first channel), for `flag`'s errors.
pub fn read_exr_tau(path: &Path, flag: &str) -> Result<(usize, usize, Vec<f32>)> {
    if image_is_png(path)? {
        return Err(bad_argument(format!(
            "{flag} '{}': a reference image is an .exr (a .png holds τ to 8 bits)",
            path.display()
        )));
    }
    let len = std::fs::metadata(path)
        .map(|m| m.len())
        .map_err(|e| bad_argument(format!("{flag} '{}': {e}", path.display())))?;
    voxel_grid::budget::check(format!("{flag} '{}'", path.display()), len as u128 * 4)?;
    let img = image::open(path)
        .map_err(|e| bad_argument(format!("{flag} '{}': {e}", path.display())))?
        .into_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok((w, h, img.pixels().map(|p| p.0[0]).collect()))
}

/// Writes one channel of values in [0, 1] as PNG (8-bit, linear) or EXR (float32 RGB), atomically.
pub fn write_image(path: &Path, width: usize, height: usize, values: &[f32]) -> Result<()> {
    let is_png = image_is_png(path)?;
    let (w, h) = (width as u32, height as u32);
    voxel_grid::budget::check(
        format!("encoding a {width}x{height} image"),
        width as u128 * height as u128 * if is_png { 2 } else { 24 },
    )?;
    let bytes = if is_png {
        let pixels: Vec<u8> = values
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        let img = image::GrayImage::from_raw(w, h, pixels).expect("one value per pixel");
        encode(path, |b| img.write_to(b, image::ImageFormat::Png))?
    } else {
        let pixels: Vec<f32> = values.iter().flat_map(|&v| [v, v, v]).collect();
        let img = image::Rgb32FImage::from_raw(w, h, pixels).expect("one value per pixel");
        encode(path, |b| img.write_to(b, image::ImageFormat::OpenExr))?
    };
    write_atomically(path, |f| std::io::Write::write_all(f, &bytes))?;
    Ok(())
}

/// Renders `view` with a ray estimator, `samples²` rays per pixel, with a progress bar.
pub fn render_image(
    estimator: &dyn ThroughputEstimator,
    view: &OrthoView,
    samples: usize,
    ui: &Ui,
) -> Result<ThroughputImage> {
    let sampled = ground_truth::beam::Supersampled::new(estimator, samples)?;
    render_beam_image(&sampled, view, samples * samples, ui)
}

/// Renders `view` with `estimator`, one beam per pixel (`rays_per_pixel` rays each, for the size
/// of a band), in bands of rows, with a progress bar.
pub fn render_beam_image(
    estimator: &dyn BeamEstimator,
    view: &OrthoView,
    rays_per_pixel: usize,
    ui: &Ui,
) -> Result<ThroughputImage> {
    let bar = ui.bar(view.height as u64, "rendering");
    let image = ground_truth::render::render_beams_with_progress(
        estimator,
        view,
        rays_per_pixel,
        |rows| bar.inc(rows as u64),
    )?;
    bar.finish_and_clear();
    Ok(image)
}

/// A colour for `v` in [0, 1]: black → purple → orange → yellow.
fn heat(v: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [0.0, 0.0, 0.0],
        [0.33, 0.05, 0.45],
        [0.8, 0.2, 0.3],
        [0.98, 0.6, 0.05],
        [1.0, 1.0, 0.6],
    ];
    let x = v.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let t = x - i as f32;
    std::array::from_fn(|c| ((STOPS[i][c] * (1.0 - t) + STOPS[i + 1][c] * t) * 255.0).round() as u8)
}

/// One panel of a comparison image: τ in grey, or an absolute error as a heat map.
pub struct Panel<'a> {
    /// The label drawn above it.
    pub label: String,
    /// One value per pixel, rows top to bottom.
    pub values: &'a [f32],
    /// A heat map (error, 0 → [`HEAT_SCALE`]) rather than grey (τ, 0 → 1).
    pub heat: bool,
}

/// Panels of `width`×`height` side by side, each labelled in the image, with the heat map's
/// colour bar on the right.
pub fn write_panels(path: &Path, width: usize, height: usize, panels: &[Panel]) -> Result<()> {
    let (gap, bar, strip) = (8, 24, 22);
    let total_w = panels.len() * (width + gap) + bar;
    let total_h = height + strip;
    voxel_grid::budget::check(
        format!("a {total_w}x{total_h} comparison image"),
        total_w as u128 * total_h as u128 * 6,
    )?;
    let mut img =
        image::RgbImage::from_pixel(total_w as u32, total_h as u32, image::Rgb([40, 40, 40]));
    let grey = |v: f32| {
        let g = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        [g, g, g]
    };
    for (p, panel) in panels.iter().enumerate() {
        let x0 = p * (width + gap);
        for y in 0..height {
            for x in 0..width {
                let v = panel.values[y * width + x];
                let c = if panel.heat {
                    heat(v / HEAT_SCALE)
                } else {
                    grey(v)
                };
                img.put_pixel((x0 + x) as u32, (strip + y) as u32, image::Rgb(c));
            }
        }
    }
    // The colour bar: HEAT_SCALE at the top, 0 at the bottom, ticks at quarters.
    let x0 = panels.len() * (width + gap);
    for y in 0..height {
        let v = 1.0 - y as f32 / (height.max(2) - 1) as f32;
        let tick = (0..=4).any(|q| (y as i64 - (q * (height - 1) / 4) as i64).abs() <= 1);
        for x in 0..bar {
            let c = if tick && x < 6 {
                [255, 255, 255]
            } else {
                heat(v)
            };
            img.put_pixel((x0 + x) as u32, (strip + y) as u32, image::Rgb(c));
        }
    }
    label_panels(&mut img, width + gap, panels)?;
    let bytes = encode(path, |b| img.write_to(b, image::ImageFormat::Png))?;
    write_atomically(path, |f| std::io::Write::write_all(f, &bytes))?;
    Ok(())
}

/// Draws each panel's label in the strip above it (the shipped font).
fn label_panels(img: &mut image::RgbImage, pitch: usize, panels: &[Panel]) -> Result<()> {
    use plotters::prelude::*;
    super::plots::register_font();
    let (w, h) = img.dimensions();
    let root = BitMapBackend::with_buffer(img.as_mut(), (w, h)).into_drawing_area();
    let style = ("sans-serif", 15).into_font().color(&WHITE);
    for (p, panel) in panels.iter().enumerate() {
        root.draw(&Text::new(
            panel.label.clone(),
            ((p * pitch + 4) as i32, 3),
            style.clone(),
        ))
        .map_err(|e| Failure::internal(anyhow::anyhow!("drawing a panel label: {e}")))?;
    }
    root.present()
        .map_err(|e| Failure::internal(anyhow::anyhow!("drawing the panel labels: {e}")))?;
    Ok(())
}
