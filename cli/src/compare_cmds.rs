//! `compare`: exact and neural renders of the same pixels, side by side with an error heat map,
//! and a summary of error, time and size.

use crate::grid_cmds::{BadArgument, read_grid};
use crate::progress::{Ui, print_line};
use crate::trace_cmds::{TracerArgs, parse_size, render_image, write_image};
use anyhow::{Context, Result};
use clap::Args;
use ground_truth::render::{OrthoView, ThroughputImage};
use neural_model::model::Model;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;
use voxel_grid::VoxelGrid;
use voxel_grid::io::write_atomically;

#[derive(Args)]
pub struct CompareArgs {
    /// The grid, `.vol` or `.npy`.
    #[arg(long)]
    grid: PathBuf,
    /// Bounds of a `.npy` grid (`xmin,ymin,zmin,xmax,ymax,zmax`); the unit cube by default.
    #[arg(long, allow_hyphen_values = true)]
    bounds: Option<String>,
    /// A model written by `voxtau train` (the committed default model when absent).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Brick edge in voxels (a power of two).
    #[arg(long, default_value_t = DEFAULT_BRICK)]
    brick: usize,
    /// Bits per stored latent number, 32 or 8 (8: one f32 scale per latent).
    #[arg(long, default_value_t = 32)]
    latent_bits: u8,
    /// Split the most detailed bricks in eight while the representation stays within this many
    /// bytes.
    #[arg(long)]
    max_bytes: Option<usize>,
    /// Bricks whose σ_t × edge exceeds the model's domain (16): traced exactly, or read by the
    /// model anyway.
    #[arg(long, value_enum, default_value = "exact")]
    out_of_domain: crate::trace_cmds::OutOfDomainArg,
    /// One view: light azimuth, degrees (with --theta).
    #[arg(long, allow_negative_numbers = true, requires = "theta")]
    phi: Option<f64>,
    /// One view: light polar angle, degrees (with --phi).
    #[arg(long, allow_negative_numbers = true, requires = "phi")]
    theta: Option<f64>,
    /// Several views around the volume (ignored with --phi/--theta).
    #[arg(long, default_value_t = 3)]
    views: usize,
    /// Image size, `WIDTHxHEIGHT` pixels.
    #[arg(long, default_value = "512x512")]
    size: String,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    tracer: TracerArgs,
}

/// The brick edge `compare` and the demo use unless told otherwise (see BENCHMARKS.md).
pub const DEFAULT_BRICK: usize = 8;

/// How many times smaller than the dense grid the demo's representation is (see BENCHMARKS.md).
pub const DEFAULT_COMPRESSION: usize = 25;

/// The absolute error that maps to the top of the heat map's colour bar.
pub const HEAT_SCALE: f32 = 0.1;

/// Error and cost of one view.
#[derive(Debug, Clone, Serialize)]
pub struct ViewReport {
    pub phi_degrees: f64,
    pub theta_degrees: f64,
    /// Pixels the volume covers (exact M = 1): the ones ρ_c and wMAPE are taken over.
    pub covered_pixels: usize,
    pub concordance: Option<f64>,
    pub wmape: Option<f64>,
    /// PSNR over the whole image (peak 1).
    pub psnr_db: Option<f64>,
    pub max_abs_error: Option<f64>,
    /// Fraction of all pixels whose occlusion flag agrees.
    pub occlusion_accuracy: f64,
    pub exact_seconds: f64,
    pub neural_seconds: f64,
    pub image: String,
}

/// The summary of a comparison.
#[derive(Debug, Clone, Serialize)]
pub struct CompareReport {
    pub grid_resolution: [usize; 3],
    pub brick: usize,
    pub latent_bits: u8,
    pub encode_seconds: f64,
    pub stats: compositor::Stats,
    /// Dense grid bytes over representation bytes.
    pub compression: f64,
    pub views: Vec<ViewReport>,
    /// Over all covered pixels of all views.
    pub concordance: Option<f64>,
    pub wmape: Option<f64>,
}

/// The `(φ, θ)` of `k` views (degrees): around the volume, alternating above and below.
pub fn view_angles(k: usize) -> Vec<(f64, f64)> {
    (0..k.max(1))
        .map(|i| {
            (
                30.0 + 360.0 * i as f64 / k.max(1) as f64,
                if i % 2 == 0 { 60.0 } else { 115.0 },
            )
        })
        .collect()
}

pub fn run(args: CompareArgs, ui: &Ui) -> Result<()> {
    let (width, height) = parse_size(&args.size)?;
    let model = match &args.model {
        Some(p) => Model::load(p)?,
        None => crate::bench_cmds::builtin_model()?,
    };
    let grid = read_grid(&args.grid, args.bounds.as_deref())?;
    let angles = match (args.phi, args.theta) {
        (Some(p), Some(t)) => vec![(p, t)],
        _ => view_angles(args.views),
    };
    if angles
        .iter()
        .any(|(p, t)| !(p.is_finite() && t.is_finite()))
    {
        return Err(BadArgument("angles must be finite".into()).into());
    }
    let report = compare(
        &grid,
        &model,
        compositor::Options {
            brick_size: args.brick,
            latent_bits: args.latent_bits,
            max_bytes: args.max_bytes,
            out_of_domain: args.out_of_domain.policy(),
        },
        &angles,
        (width, height),
        &args.tracer,
        &args.out,
        ui,
    )?;
    print_line(&markdown(&report));
    ui.say(format!("wrote {}", args.out.join("summary.md").display()));
    Ok(())
}

/// Renders every view both ways, writes the images and `summary.{json,md}` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn compare(
    grid: &VoxelGrid,
    model: &Model,
    options: compositor::Options,
    angles: &[(f64, f64)],
    (width, height): (usize, usize),
    tracer_args: &TracerArgs,
    out: &Path,
    ui: &Ui,
) -> Result<CompareReport> {
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the output folder '{}'", out.display()))?;
    let tracer = tracer_args.tracer(grid)?;
    let start = Instant::now();
    let comp = compositor::Compositor::with_options(model, grid, options)
        .map_err(|e| BadArgument(e.to_string()))?;
    let encode_seconds = start.elapsed().as_secs_f64();
    let stats = comp.stats();
    let mut views = Vec::new();
    let (mut all_exact, mut all_neural) = (Vec::new(), Vec::new());
    for &(phi, theta) in angles {
        let view = OrthoView::new(
            grid.bounds(),
            phi.to_radians(),
            theta.to_radians(),
            width,
            height,
        );
        let t = Instant::now();
        let exact = render_image(&tracer, &view, 1, ui)?;
        let exact_seconds = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let neural = render_image(&comp, &view, 1, ui)?;
        let neural_seconds = t.elapsed().as_secs_f64();
        let name = format!("view_phi{phi:.0}_theta{theta:.0}");
        write_image(
            &out.join(format!("{name}_exact.exr")),
            width,
            height,
            &exact.tau,
        )?;
        write_image(
            &out.join(format!("{name}_neural.exr")),
            width,
            height,
            &neural.tau,
        )?;
        let error: Vec<f32> = exact
            .tau
            .iter()
            .zip(&neural.tau)
            .map(|(a, b)| (a - b).abs())
            .collect();
        write_image(
            &out.join(format!("{name}_error.exr")),
            width,
            height,
            &error,
        )?;
        let png = out.join(format!("{name}.png"));
        write_side_by_side(&png, width, height, &exact, &neural, &error)?;
        let covered: Vec<usize> = (0..exact.tau.len())
            .filter(|&i| exact.occlusion[i] > 0.5)
            .collect();
        let a: Vec<f64> = covered.iter().map(|&i| exact.tau[i] as f64).collect();
        let f: Vec<f64> = covered.iter().map(|&i| neural.tau[i] as f64).collect();
        let full_a: Vec<f64> = exact.tau.iter().map(|&v| v as f64).collect();
        let full_f: Vec<f64> = neural.tau.iter().map(|&v| v as f64).collect();
        let agree = exact
            .occlusion
            .iter()
            .zip(&neural.occlusion)
            .filter(|(a, b)| (**a > 0.5) == (**b > 0.5))
            .count();
        views.push(ViewReport {
            phi_degrees: phi,
            theta_degrees: theta,
            covered_pixels: covered.len(),
            concordance: metrics::concordance(&a, &f).ok(),
            wmape: metrics::wmape(&a, &f).ok(),
            psnr_db: metrics::psnr(&full_a, &full_f, 1.0).ok(),
            max_abs_error: metrics::max_abs_error(&full_a, &full_f).ok(),
            occlusion_accuracy: agree as f64 / exact.occlusion.len().max(1) as f64,
            exact_seconds,
            neural_seconds,
            image: png.file_name().unwrap().to_string_lossy().into_owned(),
        });
        all_exact.extend(a);
        all_neural.extend(f);
    }
    let report = CompareReport {
        grid_resolution: grid.resolution(),
        brick: options.brick_size,
        latent_bits: options.latent_bits,
        encode_seconds,
        stats,
        compression: stats.dense_bytes as f64 / stats.representation_bytes.max(1) as f64,
        views,
        concordance: metrics::concordance(&all_exact, &all_neural).ok(),
        wmape: metrics::wmape(&all_exact, &all_neural).ok(),
    };
    let json = serde_json::to_string_pretty(&report)?;
    write_atomically(&out.join("summary.json"), |w| {
        std::io::Write::write_all(w, json.as_bytes())
    })?;
    let md = markdown(&report);
    write_atomically(&out.join("summary.md"), |w| {
        std::io::Write::write_all(w, md.as_bytes())
    })?;
    Ok(report)
}

/// The summary as Markdown.
pub fn markdown(r: &CompareReport) -> String {
    let f = |x: Option<f64>| x.map_or("—".to_owned(), |v| format!("{v:.4}"));
    let mut s = format!(
        "# Exact vs neural throughput\n\nGrid {}×{}×{}, bricks of {} voxels: {} bricks, {} occupied, {} split in eight, {} distinct latents of {}-bit numbers, {} traced exactly (outside the model's σ domain). Representation {} bytes against {} dense ({:.1}× smaller); encoding took {:.3} s.\n\nρ_c and wMAPE are over the pixels the volume covers (exact M = 1); PSNR over the whole image. Images: exact | neural | |error| (black 0 → yellow {HEAT_SCALE} and above; colour bar on the right).\n\n| view (φ, θ) | covered pixels | ρ_c | wMAPE | PSNR (dB) | max error | M accuracy | exact (s) | neural (s) | image |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        r.grid_resolution[0],
        r.grid_resolution[1],
        r.grid_resolution[2],
        r.brick,
        r.stats.bricks,
        r.stats.occupied_bricks,
        r.stats.split_bricks,
        r.stats.unique_latents,
        r.latent_bits,
        r.stats.exact_bricks,
        r.stats.representation_bytes,
        r.stats.dense_bytes,
        r.compression,
        r.encode_seconds,
    );
    for v in &r.views {
        s.push_str(&format!(
            "| ({:.0}°, {:.0}°) | {} | {} | {} | {} | {} | {:.4} | {:.3} | {:.3} | {} |\n",
            v.phi_degrees,
            v.theta_degrees,
            v.covered_pixels,
            f(v.concordance),
            f(v.wmape),
            v.psnr_db.map_or("—".to_owned(), |p| format!("{p:.1}")),
            f(v.max_abs_error),
            v.occlusion_accuracy,
            v.exact_seconds,
            v.neural_seconds,
            v.image
        ));
    }
    s.push_str(&format!(
        "| all views | | {} | {} | | | | | | |\n\nThe paper (Gillooly et al., CVMP 2023) reports ρ_c 0.961 / wMAPE 0.049 at cube size 4 and 0.920 / 0.093 at size 8.\n",
        f(r.concordance),
        f(r.wmape)
    ));
    s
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

/// exact | neural | heat map of |error| | colour bar, as one PNG.
fn write_side_by_side(
    path: &Path,
    width: usize,
    height: usize,
    exact: &ThroughputImage,
    neural: &ThroughputImage,
    error: &[f32],
) -> Result<()> {
    let gap = 8;
    let bar = 24;
    let total_w = 3 * width + 3 * gap + bar;
    let mut img =
        image::RgbImage::from_pixel(total_w as u32, height as u32, image::Rgb([40, 40, 40]));
    let grey = |v: f32| {
        let g = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        [g, g, g]
    };
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            img.put_pixel(x as u32, y as u32, image::Rgb(grey(exact.tau[i])));
            img.put_pixel(
                (width + gap + x) as u32,
                y as u32,
                image::Rgb(grey(neural.tau[i])),
            );
            img.put_pixel(
                (2 * (width + gap) + x) as u32,
                y as u32,
                image::Rgb(heat(error[i] / HEAT_SCALE)),
            );
        }
    }
    // The colour bar: HEAT_SCALE at the top, 0 at the bottom, ticks at quarters.
    let x0 = 3 * (width + gap);
    for y in 0..height {
        let v = 1.0 - y as f32 / (height.max(2) - 1) as f32;
        let tick = (0..=4).any(|q| (y as i64 - (q * (height - 1) / 4) as i64).abs() <= 1);
        for x in 0..bar {
            let c = if tick && x < 6 {
                [255, 255, 255]
            } else {
                heat(v)
            };
            img.put_pixel((x0 + x) as u32, y as u32, image::Rgb(c));
        }
    }
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .with_context(|| format!("cannot encode '{}'", path.display()))?;
    write_atomically(path, |f| std::io::Write::write_all(f, bytes.get_ref()))?;
    Ok(())
}
