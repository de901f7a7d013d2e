//! `trace` and `render`: throughput of rays from files, and images under a directional light.

use crate::shared::args::{CacheArgs, GridInput, MethodArgs, check_angles, parse_size};
use crate::shared::failure::{Result, bad_argument};
use crate::shared::images::{image_is_png, read_exr_tau, render_image, write_image};
use crate::shared::load::read_volume;
use crate::shared::paths::{Named, check_distinct};
use crate::shared::progress::{Ui, print_line};
use clap::Args;
use ground_truth::rays_io;
use ground_truth::render::OrthoView;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct TraceArgs {
    #[command(flatten)]
    input: GridInput,
    #[command(flatten)]
    cache: CacheArgs,
    /// Rays: CSV with header `ox,oy,oz,dx,dy,dz`, or `.npy` `[n, 6]` float32/float64.
    #[arg(long)]
    rays: PathBuf,
    /// Output: CSV `tau,optical_depth,occluded`, or `.npy` `[n, 3]` float64; one row per ray, in order.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    how: MethodArgs,
}

/// The inputs a method reads besides the grid.
fn model_input(how: &MethodArgs) -> Option<Named<'_>> {
    how.neural.model.as_deref().map(|m| ("--model", m))
}

pub fn trace(args: TraceArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    rays_io::RaysFormat::from_path(&args.out)?;
    let mut inputs = vec![
        ("--grid", args.input.grid.as_path()),
        ("--rays", &args.rays),
    ];
    inputs.extend(model_input(&args.how));
    check_distinct(&inputs, &[("--out", &args.out)])?;
    let model = args.how.load_model()?;
    let (volume, rays) = rayon::join(
        || read_volume(&args.input.grid, &args.input.read, args.cache.cache_bytes),
        || rays_io::read_rays(&args.rays),
    );
    let (volume, rays) = (volume?, rays?);
    let dense = args.how.needs_dense().then(|| volume.dense()).transpose()?;
    let results = args
        .how
        .estimator(&volume, dense.as_deref(), model.as_ref())?
        .trace(&rays)?;
    rays_io::write_throughputs(&args.out, &results)?;
    ui.say(format!(
        "traced {} rays in {:.3} s, wrote {}",
        rays.len(),
        start.elapsed().as_secs_f64(),
        args.out.display()
    ));
    Ok(())
}

#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    input: GridInput,
    #[command(flatten)]
    cache: CacheArgs,
    /// Azimuth of the light, degrees from +x towards +y.
    #[arg(long, allow_negative_numbers = true)]
    phi: f64,
    /// Polar angle of the light, degrees from +z (0: light from straight above).
    #[arg(long, allow_negative_numbers = true)]
    theta: f64,
    /// Image size, `WIDTHxHEIGHT` pixels (each at most 16384).
    #[arg(long, default_value = "512x512")]
    size: String,
    /// Rays per pixel along each axis, 1 to 16 (supersampling: s² rays per pixel).
    #[arg(long, default_value_t = 1)]
    samples: usize,
    /// Throughput image: `.exr` (linear τ as float32) or `.png` (8-bit, value = round(255·τ), linear).
    #[arg(long)]
    out: PathBuf,
    /// Also write the occluded fraction per pixel (`.png` or `.exr`, same mapping).
    #[arg(long)]
    occlusion: Option<PathBuf>,
    /// A τ image to compare this render with (an `.exr` of the same size, the exact render of
    /// the same view, say): prints the wMAPE and Lin's ρ_c of τ over the pixels, this render
    /// as the forecast.
    #[arg(long)]
    against: Option<PathBuf>,
    #[command(flatten)]
    how: MethodArgs,
}

pub fn render(args: RenderArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    let (width, height) = parse_size(&args.size)?;
    // τ and occlusion as f32, and an encoded copy of one of them.
    voxel_grid::budget::check(
        format!("--size {width}x{height}: the image"),
        width as u128 * height as u128 * 32,
    )?;
    image_is_png(&args.out)?;
    let mut outputs = vec![("--out", args.out.as_path())];
    if let Some(p) = &args.occlusion {
        image_is_png(p)?;
        outputs.push(("--occlusion", p));
    }
    let mut inputs = vec![("--grid", args.input.grid.as_path())];
    inputs.extend(model_input(&args.how));
    if let Some(p) = &args.against {
        inputs.push(("--against", p));
    }
    check_distinct(&inputs, &outputs)?;
    check_angles(args.phi, args.theta)?;
    let reference = args
        .against
        .as_ref()
        .map(|p| -> Result<Vec<f32>> {
            let (w, h, tau) = read_exr_tau(p, "--against")?;
            if (w, h) != (width, height) {
                return Err(bad_argument(format!(
                    "--against '{}' is {w}x{h}, not the --size {width}x{height} of this render",
                    p.display()
                )));
            }
            Ok(tau)
        })
        .transpose()?;
    if !(1..=16).contains(&args.samples) {
        return Err(bad_argument(format!(
            "--samples {} must lie in 1..=16",
            args.samples
        )));
    }
    let model = args.how.load_model()?;
    let volume = read_volume(&args.input.grid, &args.input.read, args.cache.cache_bytes)?;
    let view = OrthoView::new(
        volume.bounds(),
        args.phi.to_radians(),
        args.theta.to_radians(),
        width,
        height,
    );
    let dense = args.how.needs_dense().then(|| volume.dense()).transpose()?;
    let estimator = args
        .how
        .estimator(&volume, dense.as_deref(), model.as_ref())?;
    let image = render_image(estimator.as_ref(), &view, args.samples, ui)?;
    write_image(&args.out, width, height, &image.tau)?;
    if let Some(p) = &args.occlusion {
        write_image(p, width, height, &image.occlusion)?;
    }
    ui.say(format!(
        "rendered {width}x{height} ({} rays per pixel) in {:.3} s, wrote {}",
        args.samples * args.samples,
        start.elapsed().as_secs_f64(),
        args.out.display()
    ));
    if let (Some(reference), Some(p)) = (reference, &args.against) {
        let actual: Vec<f64> = reference.iter().map(|&v| v as f64).collect();
        let forecast: Vec<f64> = image.tau.iter().map(|&v| v as f64).collect();
        let wmape = metrics::wmape(&actual, &forecast)
            .map_err(|e| bad_argument(format!("--against '{}': {e}", p.display())))?;
        let concordance = metrics::concordance(&actual, &forecast)
            .map_err(|e| bad_argument(format!("--against '{}': {e}", p.display())))?;
        print_line(&format!(
            "against {}: wMAPE of τ {wmape:.3e}, Lin's ρ_c {concordance:.6}",
            p.display()
        ));
    }
    Ok(())
}
