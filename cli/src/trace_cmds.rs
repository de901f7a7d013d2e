//! `trace` and `render`: throughput of rays from files, and images under a directional light.

use crate::shared::args::{
    CacheArgs, GridInput, MAX_IMAGE_EDGE, MethodArgs, check_angles, parse_size,
};
use crate::shared::failure::{Result, bad_argument};
use crate::shared::images::{image_is_png, read_exr_tau, render_beam_image, write_image};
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
    /// Rays: CSV with header `ox,oy,oz,dx,dy,dz`, or `.npy` `[n, 6]` float32/float64; beams
    /// with a seventh column `width` (world units): `ox,oy,oz,dx,dy,dz,width`, `.npy` `[n, 7]`.
    #[arg(long)]
    rays: PathBuf,
    /// Output: CSV `tau,optical_depth,occluded`, or `.npy` `[n, 3]` float64; one row per ray, in
    /// order. For beams: the mean τ, `−ln` of it, and the occluded fraction.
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
        || rays_io::read_rays_or_beams(&args.rays),
    );
    let (volume, rays) = (volume?, rays?);
    let dense = args.how.needs_dense().then(|| volume.dense()).transpose()?;
    let estimator = args
        .how
        .estimator(&volume, dense.as_deref(), model.as_ref())?;
    let what = match &rays {
        rays_io::RaysOrBeams::Rays(rays) => {
            if args.how.samples != 1 {
                return Err(bad_argument(format!(
                    "--samples {} needs beams: a rays file with a width column (ox,oy,oz,dx,dy,dz,width)",
                    args.how.samples
                )));
            }
            rays_io::write_throughputs(&args.out, &estimator.trace(rays)?)?;
            "rays"
        }
        rays_io::RaysOrBeams::Beams(beams) => {
            let lod = args.how.lod(&volume, ui)?;
            let results = args
                .how
                .beam_estimator(estimator.as_ref(), lod.as_ref())?
                .trace_beams(beams)?;
            rays_io::write_beam_throughputs(&args.out, &results)?;
            "beams"
        }
    };
    ui.say(format!(
        "traced {} {what} in {:.3} s, wrote {}",
        rays.len(),
        start.elapsed().as_secs_f64(),
        args.out.display()
    ));
    Ok(())
}

/// Checks an image's memory (τ and occlusion as f32, and an encoded copy of one of them)
/// against the budget, naming it `what`.
fn check_image_budget(what: &str, width: usize, height: usize) -> Result<()> {
    voxel_grid::budget::check(what.to_owned(), width as u128 * height as u128 * 32)?;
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
    /// Image size, `WIDTHxHEIGHT` pixels (each at most 16384); 512x512 unless --footprint.
    #[arg(long, conflicts_with = "footprint")]
    size: Option<String>,
    /// Pixels this many voxels wide (each a beam of that footprint), the image as large as the
    /// grid's projected box needs (at most 16384 pixels along each axis).
    #[arg(long, allow_negative_numbers = true)]
    footprint: Option<f64>,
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
    let size = match (&args.size, args.footprint) {
        (Some(text), _) => Some(parse_size(text)?),
        (None, None) => Some((512, 512)),
        (None, Some(f)) if f.is_finite() && f > 0.0 => None,
        (None, Some(f)) => {
            return Err(bad_argument(format!(
                "--footprint {f} must be a finite number of voxels > 0"
            )));
        }
    };
    if let Some((width, height)) = size {
        check_image_budget(
            &format!("--size {width}x{height}: the image"),
            width,
            height,
        )?;
    }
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
    let model = args.how.load_model()?;
    let volume = read_volume(&args.input.grid, &args.input.read, args.cache.cache_bytes)?;
    let (phi, theta) = (args.phi.to_radians(), args.theta.to_radians());
    let view = match size {
        Some((width, height)) => OrthoView::new(volume.bounds(), phi, theta, width, height),
        None => {
            let footprint = args.footprint.expect("a footprint where no size");
            let voxel = volume.voxel_size();
            OrthoView::with_pixel(
                volume.bounds(),
                phi,
                theta,
                footprint * voxel,
                MAX_IMAGE_EDGE,
            )
            .ok_or_else(|| {
                bad_argument(format!(
                    "--footprint {footprint}: pixels of {footprint} voxels need an image over {MAX_IMAGE_EDGE} pixels wide"
                ))
            })?
        }
    };
    let (width, height) = (view.width, view.height);
    if let Some(f) = args.footprint {
        check_image_budget(
            &format!("--footprint {f}: a {width}x{height} image"),
            width,
            height,
        )?;
    }
    let reference = args
        .against
        .as_ref()
        .map(|p| -> Result<Vec<f32>> {
            let (w, h, tau) = read_exr_tau(p, "--against")?;
            if (w, h) != (width, height) {
                let size = match args.footprint {
                    Some(f) => format!("{width}x{height} (--footprint {f})"),
                    None => format!("--size {width}x{height}"),
                };
                return Err(bad_argument(format!(
                    "--against '{}' is {w}x{h}, not the {size} of this render",
                    p.display()
                )));
            }
            Ok(tau)
        })
        .transpose()?;
    let dense = args.how.needs_dense().then(|| volume.dense()).transpose()?;
    let estimator = args
        .how
        .estimator(&volume, dense.as_deref(), model.as_ref())?;
    let lod = args.how.lod(&volume, ui)?;
    let beams = args.how.beam_estimator(estimator.as_ref(), lod.as_ref())?;
    let rays_per_pixel = if args.how.method.is_lod() {
        1
    } else {
        args.how.samples * args.how.samples
    };
    let image = render_beam_image(beams.as_ref(), &view, rays_per_pixel, ui)?;
    write_image(&args.out, width, height, &image.tau)?;
    if let Some(p) = &args.occlusion {
        write_image(p, width, height, &image.occlusion)?;
    }
    ui.say(format!(
        "rendered {width}x{height} ({}) in {:.3} s, wrote {}",
        if args.how.method.is_lod() {
            format!("{} beams per pixel", args.how.samples * args.how.samples)
        } else {
            format!("{} rays per pixel", args.how.samples * args.how.samples)
        },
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
