//! The demo's far view: one view whose pixels each cover many voxels, answered by the exact
//! reference (16 × 16 rays per pixel), the learned level of detail and the mip-map, side by side
//! with their error maps.

use super::failure::Result;
use super::images::{Panel, write_panels};
use super::progress::Ui;
use compositor::lod::classic::Classic;
use compositor::lod::{Lod, LodMethod};
use ground_truth::ThroughputEstimator;
use ground_truth::beam::{BeamEstimator, Supersampled};
use ground_truth::render::{OrthoView, ThroughputImage, render_beams_with_progress};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;
use voxel_grid::sparse::SparseGrid;

/// What the far view measured.
#[derive(Debug, Clone, Serialize)]
pub struct FarView {
    /// Voxels per pixel.
    pub footprint: f64,
    pub width: usize,
    pub height: usize,
    /// wMAPE of pixel τ over the covered pixels (reference τ < 0.999).
    pub learned_wmape: f64,
    pub mip_wmape: f64,
    /// The same for exact 4 × 4 rays per pixel, the cheaper exact answer.
    pub exact4_wmape: f64,
    /// Seconds to render each (the level-of-detail methods' pyramids built before).
    pub reference_seconds: f64,
    pub learned_seconds: f64,
    pub mip_seconds: f64,
    pub exact4_seconds: f64,
    /// Bytes the learned levels (level 3 and coarser) add to a `.vtx` (`encode --lod`).
    pub levels_bytes: usize,
}

/// Rays per pixel axis of the reference.
const REFERENCE_SAMPLES: usize = 16;
/// The level `encode --lod` stores by default.
const STORED_LEVEL: u32 = 3;

fn timed(
    estimator: &dyn BeamEstimator,
    view: &OrthoView,
    rays: usize,
) -> Result<(ThroughputImage, f64)> {
    let start = Instant::now();
    let image = render_beams_with_progress(estimator, view, rays, |_| {})?;
    Ok((image, start.elapsed().as_secs_f64()))
}

/// wMAPE of `got` against `want` over the pixels `want` sees covered.
fn covered_wmape(want: &[f32], got: &[f32]) -> f64 {
    let (mut err, mut total) = (0.0f64, 0.0f64);
    for (&a, &f) in want.iter().zip(got) {
        if a < 0.999 {
            err += (a as f64 - f as f64).abs();
            total += a as f64;
        }
    }
    err / total.max(f64::MIN_POSITIVE)
}

/// Each pixel of an image `width` wide repeated `k × k` times.
fn enlarge(values: &[f32], width: usize, k: usize) -> Vec<f32> {
    let height = values.len() / width.max(1);
    let mut out = Vec::with_capacity(values.len() * k * k);
    for y in 0..height * k {
        for x in 0..width * k {
            out.push(values[(y / k) * width + x / k]);
        }
    }
    out
}

/// Renders the far view of `grid` (traced exactly by `exact`) at `footprint` voxels per pixel
/// from `(phi, theta)` degrees into `path` (a PNG of the three images and two error maps, each
/// pixel drawn as a square of screen pixels).
pub fn far_view(
    grid: &SparseGrid,
    exact: &dyn ThroughputEstimator,
    voxel: f64,
    footprint: f64,
    (phi, theta): (f64, f64),
    path: &Path,
    ui: &Ui,
) -> Result<FarView> {
    let spinner = ui.spinner("the far view: levels of detail");
    let learned = Lod::build(grid, LodMethod::Learned, None)?;
    let mip = Lod::build(grid, LodMethod::Classic(Classic::Mip), None)?;
    let view = OrthoView::with_pixel(
        grid.bounds(),
        phi.to_radians(),
        theta.to_radians(),
        footprint * voxel,
        4096,
    )
    .expect("a far view of a grid this size fits 4096 pixels");
    spinner.set_message("the far view: rendering");
    let reference = Supersampled::new(exact, REFERENCE_SAMPLES)?;
    let (want, reference_seconds) =
        timed(&reference, &view, REFERENCE_SAMPLES * REFERENCE_SAMPLES)?;
    let (got, learned_seconds) = timed(&*learned.estimator(exact), &view, 1)?;
    let (flat, mip_seconds) = timed(&*mip.estimator(exact), &view, 1)?;
    let (four, exact4_seconds) = timed(&Supersampled::new(exact, 4)?, &view, 16)?;
    let levels_bytes = match learned.stored_level(STORED_LEVEL)? {
        Some(stored) => compositor::vtx::levels::encode_section(grid.resolution(), &stored).len(),
        None => 0,
    };
    spinner.finish_and_clear();
    let error = |img: &ThroughputImage| -> Vec<f32> {
        want.tau
            .iter()
            .zip(&img.tau)
            .map(|(a, b)| (a - b).abs())
            .collect()
    };
    let k = (256 / view.width.max(1)).clamp(1, 16);
    let big = |v: &[f32]| enlarge(v, view.width, k);
    let (e_learned, e_mip) = (error(&got), error(&flat));
    let panels = [
        (
            format!("exact {REFERENCE_SAMPLES}×{REFERENCE_SAMPLES}"),
            big(&want.tau),
            false,
        ),
        ("learned level of detail".to_owned(), big(&got.tau), false),
        ("mip-map".to_owned(), big(&flat.tau), false),
        ("|error|, learned".to_owned(), big(&e_learned), true),
        ("|error|, mip-map".to_owned(), big(&e_mip), true),
    ];
    let panels: Vec<Panel> = panels
        .iter()
        .map(|(label, values, heat)| Panel {
            label: label.clone(),
            values,
            heat: *heat,
        })
        .collect();
    write_panels(path, view.width * k, view.height * k, &panels)?;
    Ok(FarView {
        footprint,
        width: view.width,
        height: view.height,
        learned_wmape: covered_wmape(&want.tau, &got.tau),
        mip_wmape: covered_wmape(&want.tau, &flat.tau),
        exact4_wmape: covered_wmape(&want.tau, &four.tau),
        reference_seconds,
        learned_seconds,
        mip_seconds,
        exact4_seconds,
        levels_bytes,
    })
}
