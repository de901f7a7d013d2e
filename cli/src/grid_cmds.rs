//! `voxelize`, `info`, `generate` and the interim `demo`: grid files in and out.

use crate::progress::{Ui, print_line};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};
use std::time::Instant;
use voxel_grid::generate::Shape;
use voxel_grid::voxelize::{Mode, Placement, SigmaT};
use voxel_grid::{Bounds, Vec3, VoxelGrid, io};

/// An argument value the libraries cannot check (a malformed list, say): bad input, exit 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadArgument(pub String);

/// Parses `x0,y0,z0,x1,y1,z1` into bounds.
pub fn parse_bounds(text: &str) -> Result<Bounds> {
    let values: Vec<f32> = text
        .split(',')
        .map(|v| v.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            BadArgument(format!(
                "bounds '{text}' are not six comma-separated numbers"
            ))
        })?;
    let [x0, y0, z0, x1, y1, z1] = values[..] else {
        return Err(BadArgument(format!(
            "bounds '{text}' need six numbers: xmin,ymin,zmin,xmax,ymax,zmax"
        ))
        .into());
    };
    Ok(Bounds::new(Vec3::new(x0, y0, z0), Vec3::new(x1, y1, z1))?)
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ModeArg {
    Solid,
    Surface,
}

#[derive(Args)]
pub struct VoxelizeArgs {
    /// The OBJ mesh to voxelise (polygons are triangulated, all objects merged).
    #[arg(long)]
    mesh: PathBuf,
    /// Voxels along the mesh's longest axis (voxels are cubes; other axes follow).
    #[arg(long)]
    res: usize,
    /// `solid`: surface and interior; `surface`: only voxels the triangles touch.
    #[arg(long, value_enum, default_value = "solid")]
    mode: ModeArg,
    /// σ_t of occupied voxels, 1/world units.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    sigma: f32,
    /// Use this box (`xmin,ymin,zmin,xmax,ymax,zmax`, world units) with `res` voxels per axis
    /// instead of fitting the mesh.
    #[arg(long, allow_hyphen_values = true)]
    bounds: Option<String>,
    /// Output grid, `.vol` (Mitsuba 3) or `.npy` ([z, y, x] float32).
    #[arg(long)]
    out: PathBuf,
}

pub fn voxelize(args: VoxelizeArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    io::GridFormat::from_path(&args.out)?;
    let spinner = ui.spinner("loading mesh");
    let mesh = voxel_grid::voxelize::load_obj(&args.mesh)?;
    let placement = match &args.bounds {
        Some(text) => Placement::Explicit {
            bounds: parse_bounds(text)?,
            resolution: [args.res; 3],
        },
        None => Placement::Fit {
            resolution: args.res,
        },
    };
    let mode = match args.mode {
        ModeArg::Solid => Mode::Solid,
        ModeArg::Surface => Mode::Surface,
    };
    spinner.set_message(format!("voxelising {} triangles", mesh.triangles().len()));
    let grid =
        voxel_grid::voxelize::voxelize(&mesh, placement, mode, SigmaT::Constant(args.sigma))?;
    spinner.set_message("writing");
    io::write_grid(&args.out, &grid)?;
    spinner.finish_and_clear();
    ui.say(format!(
        "wrote {} ({} triangles, {:.0} ms)",
        args.out.display(),
        mesh.triangles().len(),
        start.elapsed().as_secs_f64() * 1e3
    ));
    ui.say_with(|| describe(&grid));
    Ok(())
}

#[derive(Args)]
pub struct InfoArgs {
    /// A `.vol` or `.npy` grid.
    grid: PathBuf,
    /// Bounds for a `.npy` grid (`xmin,ymin,zmin,xmax,ymax,zmax`); the unit cube by default.
    #[arg(long, allow_hyphen_values = true)]
    bounds: Option<String>,
}

/// Reads a grid, with optional bounds for `.npy`.
pub fn read_grid(path: &Path, bounds: Option<&str>) -> Result<VoxelGrid> {
    let bounds = bounds.map(parse_bounds).transpose()?;
    Ok(io::read_grid(path, bounds)?)
}

/// A human-readable description of a grid.
pub fn describe(grid: &VoxelGrid) -> String {
    let [nx, ny, nz] = grid.resolution();
    let b = grid.bounds();
    let h = grid.voxel_size();
    let occupied = grid.occupied_count();
    let (lo, hi) = grid.sigma_range();
    let occupied_range = match grid.occupied_sigma_range() {
        Some((a, b)) => format!("{a:e} .. {b:e}"),
        None => "none (empty grid)".to_owned(),
    };
    let bytes = grid.memory_bytes();
    format!(
        "resolution   {nx} x {ny} x {nz} ({} voxels)\n\
         bounds       [{:.6}, {:.6}, {:.6}] .. [{:.6}, {:.6}, {:.6}] (world units)\n\
         voxel size   {:.6} x {:.6} x {:.6} (world units)\n\
         occupancy    {occupied} voxels with sigma_t > 0 ({:.3}%)\n\
         sigma_t      {lo:e} .. {hi:e} over all voxels; {occupied_range} over occupied (1/world units)\n\
         memory       {bytes} bytes ({:.2} MiB)",
        grid.voxel_count(),
        b.min().x,
        b.min().y,
        b.min().z,
        b.max().x,
        b.max().y,
        b.max().z,
        h.x,
        h.y,
        h.z,
        100.0 * occupied as f64 / grid.voxel_count() as f64,
        bytes as f64 / (1 << 20) as f64,
    )
}

pub fn info(args: InfoArgs, _ui: &Ui) -> Result<()> {
    let grid = read_grid(&args.grid, args.bounds.as_deref())?;
    print_line(&format!("file         {}", args.grid.display()));
    print_line(&describe(&grid));
    Ok(())
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ShapeArg {
    Sphere,
    Torus,
    Menger,
    Cloud,
    Random,
}

impl From<ShapeArg> for Shape {
    fn from(s: ShapeArg) -> Self {
        match s {
            ShapeArg::Sphere => Shape::Sphere,
            ShapeArg::Torus => Shape::Torus,
            ShapeArg::Menger => Shape::Menger,
            ShapeArg::Cloud => Shape::Cloud,
            ShapeArg::Random => Shape::Random,
        }
    }
}

#[derive(Args)]
pub struct GenerateArgs {
    /// Which shape (all fill the unit cube).
    #[arg(long, value_enum)]
    shape: ShapeArg,
    /// Voxels per axis.
    #[arg(long)]
    res: usize,
    /// Seed for the random shapes (`cloud`, `random`).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// σ_t of solid shapes, or the largest σ_t of `cloud` and `random` (1/world units).
    #[arg(long, default_value_t = 4.0, allow_negative_numbers = true)]
    sigma: f32,
    /// Output grid, `.vol` or `.npy`.
    #[arg(long)]
    out: PathBuf,
}

pub fn generate(args: GenerateArgs, ui: &Ui) -> Result<()> {
    io::GridFormat::from_path(&args.out)?;
    let spinner = ui.spinner("generating");
    let grid = voxel_grid::generate::generate(args.shape.into(), args.res, args.sigma, args.seed)?;
    io::write_grid(&args.out, &grid)?;
    spinner.finish_and_clear();
    ui.say(format!("wrote {}", args.out.display()));
    ui.say_with(|| describe(&grid));
    Ok(())
}

#[derive(Args)]
pub struct DemoArgs {
    /// Voxelise this OBJ mesh (64 voxels along its longest axis) instead of the built-in cloud.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Where to write the demo's files.
    #[arg(long, default_value = "voxtau-demo")]
    out: PathBuf,
}

pub fn demo(args: DemoArgs, ui: &Ui) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create the output folder '{}'", args.out.display()))?;
    let (grid, path) = match &args.mesh {
        Some(mesh_path) => {
            let spinner = ui.spinner("voxelising mesh");
            let mesh = voxel_grid::voxelize::load_obj(mesh_path)?;
            let grid = voxel_grid::voxelize::voxelize(
                &mesh,
                Placement::Fit { resolution: 64 },
                Mode::Solid,
                SigmaT::Constant(30.0),
            )?;
            spinner.finish_and_clear();
            (grid, args.out.join("mesh.vol"))
        }
        None => (
            voxel_grid::generate::cloud(64, 4.0, 1)?,
            args.out.join("cloud.vol"),
        ),
    };
    io::write_grid(&path, &grid)?;
    print_line(&format!("wrote {}", path.display()));
    print_line(&describe(&grid));
    // Exact and neural renders of three views with the built-in model, and the trade-off table.
    let model = crate::bench_cmds::builtin_model()?;
    let options = crate::bench_cmds::demo_options(&grid);
    let tracer_args = crate::trace_cmds::TracerArgs {
        skipping: crate::trace_cmds::SkippingArg::Auto,
        brick_size: 8,
        early_exit: None,
    };
    let compare = crate::compare_cmds::compare(
        &grid,
        &model,
        options,
        &crate::compare_cmds::view_angles(3),
        (512, 512),
        &tracer_args,
        &args.out,
        ui,
    )?;
    let rows = crate::bench_cmds::tradeoff(&grid, &model, &[4, 8, 16], 3, ui)?;
    crate::bench_cmds::write_tradeoff(&args.out, &rows)?;
    let report = format!(
        "# voxtau demo\n\nScene: {} ({}).\n\n{}\n## Run time against error\n\nOn the 262,144 rays of a 512×512 view at (φ, θ) = (30°, 60°); errors against the exact DDA over the rays it finds occluded.\n\n{}\nFiles: `view_*.png` (exact | neural | |error| heat map with its colour bar), `view_*_{{exact,neural,error}}.exr` (linear f32), `summary.json`, `tradeoff.json`, the grid itself.\n",
        path.display(),
        describe(&grid).lines().next().unwrap_or(""),
        crate::compare_cmds::markdown(&compare),
        crate::bench_cmds::tradeoff_markdown(&rows),
    );
    let report_path = args.out.join("report.md");
    io::write_atomically(&report_path, |w| {
        std::io::Write::write_all(w, report.as_bytes())
    })?;
    print_line(&format!(
        "over the covered pixels of {} views: rho_c {:.4}, wMAPE {:.4} (paper: 0.961 / 0.049 at size 4, 0.920 / 0.093 at size 8)",
        compare.views.len(),
        compare.concordance.unwrap_or(f64::NAN),
        compare.wmape.unwrap_or(f64::NAN)
    ));
    print_line(&format!("report: {}", report_path.display()));
    Ok(())
}
