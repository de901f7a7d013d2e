//! `trace` and `render`: throughput of rays from files, and images under a directional light.

use crate::grid_cmds::{BadArgument, read_grid};
use crate::progress::Ui;
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use ground_truth::render::{OrthoView, ThroughputImage, resolve, view_rays};
use ground_truth::{DdaTracer, Skipping, ThroughputEstimator, rays_io};
use std::path::{Path, PathBuf};
use std::time::Instant;
use voxel_grid::io::write_atomically;

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum MethodArg {
    /// The exact voxel walk.
    Dda,
    /// A trained model (`--model`), the whole grid as one volume.
    Neural,
}

/// The model used by `--method neural`.
#[derive(Args, Clone)]
pub struct NeuralArgs {
    /// A model written by `voxtau train` (for `--method neural`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Split the grid into bricks of this many voxels per axis (a power of two) and composite
    /// them; without it the whole grid is one volume (an N³ grid, N a power of two).
    #[arg(long)]
    pub brick: Option<usize>,
    /// With --brick: bits per stored latent number, 32 or 8 (8: one f32 scale per latent).
    #[arg(long, default_value_t = 32)]
    pub latent_bits: u8,
    /// With --brick: split the most detailed bricks in eight while the representation stays
    /// within this many bytes.
    #[arg(long)]
    pub max_bytes: Option<usize>,
    /// With --brick: bricks whose σ_t × edge exceeds the model's domain (16) are traced exactly,
    /// split in eight when that brings them into the domain (`split`), or read by the model anyway
    /// (`extrapolate`).
    #[arg(long, value_enum, default_value = "exact")]
    pub out_of_domain: OutOfDomainArg,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum OutOfDomainArg {
    Exact,
    Split,
    Extrapolate,
}

impl OutOfDomainArg {
    pub fn policy(self) -> compositor::OutOfDomain {
        match self {
            OutOfDomainArg::Exact => compositor::OutOfDomain::TraceExactly,
            OutOfDomainArg::Split => compositor::OutOfDomain::Split,
            OutOfDomainArg::Extrapolate => compositor::OutOfDomain::Extrapolate,
        }
    }
}

impl NeuralArgs {
    /// The compositor options for `brick`.
    pub fn options(&self, brick: usize) -> compositor::Options {
        compositor::Options {
            brick_size: brick,
            latent_bits: self.latent_bits,
            max_bytes: self.max_bytes,
            out_of_domain: self.out_of_domain.policy(),
        }
    }
}

impl NeuralArgs {
    /// The model, or an error saying that `--method neural` needs one.
    pub fn load(&self) -> Result<neural_model::model::Model> {
        let path = self
            .model
            .as_ref()
            .ok_or_else(|| BadArgument("--method neural needs --model M.safetensors".into()))?;
        Ok(neural_model::model::Model::load(path)?)
    }
}

/// How `trace` and `render` compute throughput: the method and the settings of each.
#[derive(Args, Clone)]
pub struct MethodArgs {
    /// How to compute throughput.
    #[arg(long, value_enum, default_value = "dda")]
    pub method: MethodArg,
    #[command(flatten)]
    pub neural: NeuralArgs,
    #[command(flatten)]
    pub tracer: TracerArgs,
}

impl MethodArgs {
    /// The model when the method needs one.
    pub fn load_model(&self) -> Result<Option<neural_model::model::Model>> {
        match self.method {
            MethodArg::Neural => Ok(Some(self.neural.load()?)),
            MethodArg::Dda => Ok(None),
        }
    }

    /// The estimator for `grid`, behind the common interface (`model` from [`Self::load_model`]).
    pub fn estimator<'a>(
        &self,
        grid: &'a voxel_grid::VoxelGrid,
        model: Option<&'a neural_model::model::Model>,
    ) -> Result<Box<dyn ThroughputEstimator + 'a>> {
        let bad = |e: &dyn std::fmt::Display| BadArgument(e.to_string());
        Ok(match (self.method, self.neural.brick) {
            (MethodArg::Dda, _) => Box::new(self.tracer.tracer(grid)?),
            (MethodArg::Neural, None) => Box::new(
                neural_model::estimator::NeuralVolume::new(model.expect("loaded"), grid)
                    .map_err(|e| bad(&e))?,
            ),
            (MethodArg::Neural, Some(brick)) => Box::new(
                compositor::Compositor::with_options(
                    model.expect("loaded"),
                    grid,
                    self.neural.options(brick),
                )
                .map_err(|e| bad(&e))?,
            ),
        })
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum SkippingArg {
    /// By brick occupancy: none over 50% of 8³ bricks occupied, the brick BVH otherwise (default).
    Auto,
    /// Walk coarse cells and bricks, descend into non-empty ones.
    BrickDda,
    /// Find where each ray crosses boxes of non-empty bricks with a BVH, walk those stretches.
    BrickBvh,
    /// Walk every voxel.
    None,
}

/// How the exact tracer is set up, shared by the commands that trace.
#[derive(Args, Clone)]
pub struct TracerArgs {
    /// Empty-space skipping structure.
    #[arg(long, value_enum, default_value = "auto")]
    pub skipping: SkippingArg,
    /// Brick edge (voxels) for empty-space skipping.
    #[arg(long, default_value_t = 8)]
    pub brick_size: usize,
    /// Stop a ray once τ falls below this (the absolute error of τ is then below it); off by default.
    #[arg(long)]
    pub early_exit: Option<f64>,
}

impl TracerArgs {
    pub fn skipping(&self) -> Skipping {
        match self.skipping {
            SkippingArg::Auto => Skipping::Auto,
            SkippingArg::None => Skipping::None,
            SkippingArg::BrickDda => Skipping::BrickDda {
                brick_size: self.brick_size,
            },
            SkippingArg::BrickBvh => Skipping::BrickBvh {
                brick_size: self.brick_size,
            },
        }
    }

    pub fn tracer<'g>(&self, grid: &'g voxel_grid::VoxelGrid) -> Result<DdaTracer<'g>> {
        DdaTracer::with_options(grid, self.skipping(), self.early_exit)
            .map_err(|e| BadArgument(e.to_string()).into())
    }
}

#[derive(Args)]
pub struct TraceArgs {
    /// The grid, `.vol` or `.npy`.
    #[arg(long)]
    grid: PathBuf,
    /// Bounds of a `.npy` grid (`xmin,ymin,zmin,xmax,ymax,zmax`); the unit cube by default.
    #[arg(long, allow_hyphen_values = true)]
    bounds: Option<String>,
    /// Rays: CSV with header `ox,oy,oz,dx,dy,dz`, or `.npy` `[n, 6]` float32/float64.
    #[arg(long)]
    rays: PathBuf,
    /// Output: CSV `tau,optical_depth,occluded`, or `.npy` `[n, 3]` float64; one row per ray, in order.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    how: MethodArgs,
}

pub fn trace(args: TraceArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    rays_io::RaysFormat::from_path(&args.out)?;
    let model = args.how.load_model()?;
    let (grid, rays) = rayon::join(
        || read_grid(&args.grid, args.bounds.as_deref()),
        || rays_io::read_rays(&args.rays),
    );
    let (grid, rays) = (grid?, rays?);
    let results = args.how.estimator(&grid, model.as_ref())?.trace(&rays)?;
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
    /// The grid, `.vol` or `.npy`.
    #[arg(long)]
    grid: PathBuf,
    /// Bounds of a `.npy` grid (`xmin,ymin,zmin,xmax,ymax,zmax`); the unit cube by default.
    #[arg(long, allow_hyphen_values = true)]
    bounds: Option<String>,
    /// Azimuth of the light, degrees from +x towards +y.
    #[arg(long, allow_negative_numbers = true)]
    phi: f64,
    /// Polar angle of the light, degrees from +z (0: light from straight above).
    #[arg(long, allow_negative_numbers = true)]
    theta: f64,
    /// Image size, `WIDTHxHEIGHT` pixels.
    #[arg(long, default_value = "512x512")]
    size: String,
    /// Rays per pixel along each axis (supersampling: s² rays per pixel).
    #[arg(long, default_value_t = 1)]
    samples: usize,
    /// Throughput image: `.exr` (linear τ as float32) or `.png` (8-bit, value = round(255·τ), linear).
    #[arg(long)]
    out: PathBuf,
    /// Also write the occluded fraction per pixel (`.png` or `.exr`, same mapping).
    #[arg(long)]
    occlusion: Option<PathBuf>,
    #[command(flatten)]
    how: MethodArgs,
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_size(text: &str) -> Result<(usize, usize)> {
    let bad = || {
        BadArgument(format!(
            "image size '{text}' is not WIDTHxHEIGHT with both in 1..=16384"
        ))
    };
    let (w, h) = text.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (usize, usize) = (
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    );
    if !(1..=16384).contains(&w) || !(1..=16384).contains(&h) {
        return Err(bad().into());
    }
    Ok((w, h))
}

/// The image kinds `render` writes: true for PNG, false for EXR, an error otherwise.
fn image_is_png(path: &Path) -> Result<bool> {
    match voxel_grid::io::lowercase_extension(path).as_deref() {
        Some("png") => Ok(true),
        Some("exr") => Ok(false),
        _ => Err(BadArgument(format!("'{}' must end in .png or .exr", path.display())).into()),
    }
}

/// Writes one channel of values in [0, 1] as PNG (8-bit, linear) or EXR (float32 RGB), atomically.
pub fn write_image(path: &Path, width: usize, height: usize, values: &[f32]) -> Result<()> {
    let is_png = image_is_png(path)?;
    let (w, h) = (width as u32, height as u32);
    let result = if is_png {
        let pixels: Vec<u8> = values
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        let img = image::GrayImage::from_raw(w, h, pixels).expect("one value per pixel");
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, image::ImageFormat::Png)
            .map(|_| bytes.into_inner())
    } else {
        let pixels: Vec<f32> = values.iter().flat_map(|&v| [v, v, v]).collect();
        let img = image::Rgb32FImage::from_raw(w, h, pixels).expect("one value per pixel");
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, image::ImageFormat::OpenExr)
            .map(|_| bytes.into_inner())
    };
    let bytes = result.with_context(|| format!("cannot encode '{}'", path.display()))?;
    write_atomically(path, |f| std::io::Write::write_all(f, &bytes))?;
    Ok(())
}

/// Renders `view` with `estimator` in bands of rows, with a progress bar.
pub fn render_image(
    estimator: &dyn ThroughputEstimator,
    view: &OrthoView,
    samples: usize,
    ui: &Ui,
) -> Result<ThroughputImage> {
    let rays = view_rays(view, samples);
    let per_row = view.width * samples.max(1).pow(2);
    let bar = ui.bar(view.height as u64, "rendering");
    let band = 32;
    let mut results = Vec::with_capacity(rays.len());
    for chunk in rays.chunks(per_row * band) {
        results.extend(estimator.trace(chunk)?);
        bar.inc((chunk.len() / per_row) as u64);
    }
    bar.finish_and_clear();
    Ok(resolve(view, samples, &results))
}

pub fn render(args: RenderArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    let (width, height) = parse_size(&args.size)?;
    image_is_png(&args.out)?;
    if let Some(p) = &args.occlusion {
        image_is_png(p)?;
    }
    if !(args.phi.is_finite() && args.theta.is_finite()) {
        return Err(BadArgument(format!(
            "angles phi {} and theta {} must be finite",
            args.phi, args.theta
        ))
        .into());
    }
    if args.samples == 0 || args.samples > 16 {
        return Err(BadArgument(format!("samples {} must lie in 1..=16", args.samples)).into());
    }
    let model = args.how.load_model()?;
    let grid = read_grid(&args.grid, args.bounds.as_deref())?;
    let view = OrthoView::new(
        grid.bounds(),
        args.phi.to_radians(),
        args.theta.to_radians(),
        width,
        height,
    );
    let estimator = args.how.estimator(&grid, model.as_ref())?;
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
    Ok(())
}
