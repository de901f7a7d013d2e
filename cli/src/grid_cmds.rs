//! `voxelize`, `info` and `generate`: grid files in and out.

use crate::shared::args::{GridRead, parse_bounds};
use crate::shared::describe::describe;
use crate::shared::failure::Result;
use crate::shared::load::{read_grid, summarise_grid};
use crate::shared::paths::check_distinct;
use crate::shared::progress::{Ui, print_line};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use std::time::Instant;
use voxel_grid::generate::Shape;
use voxel_grid::voxelize::{Mode, Placement, SigmaT};
use voxel_grid::{GridSummary, io};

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
    check_distinct(&[("--mesh", &args.mesh)], &[("--out", &args.out)])?;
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
    ui.say_with(|| describe(&GridSummary::of(&grid)));
    Ok(())
}

#[derive(Args)]
pub struct ConvertArgs {
    /// The grid to read: `.vol`, `.npy` or `.vdb`.
    input: PathBuf,
    /// The grid to write, its format by extension: `.vol`, `.npy` (σ_t only: bounds are not
    /// stored) or `.vdb` (one float grid called `density`, σ_t > 0 active; needs cubic voxels).
    output: PathBuf,
    #[command(flatten)]
    read: GridRead,
}

/// Reads whole and writes atomically: a failed conversion leaves no output, never touches the
/// input. A `.vdb` read back gives its active bounding box, so converting to `.vdb` and back drops
/// an empty border (the voxels keep their world positions).
pub fn convert(args: ConvertArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    io::GridFormat::from_path(&args.output)?;
    check_distinct(&[("INPUT", &args.input)], &[("OUTPUT", &args.output)])?;
    let grid = read_grid(&args.input, &args.read)?;
    io::write_grid(&args.output, &grid)?;
    ui.say(format!(
        "wrote {} ({:.0} ms)",
        args.output.display(),
        start.elapsed().as_secs_f64() * 1e3
    ));
    ui.say_with(|| describe(&GridSummary::of(&grid)));
    Ok(())
}

#[derive(Args)]
pub struct InfoArgs {
    /// A `.vol`, `.npy` or `.vdb` grid.
    grid: PathBuf,
    #[command(flatten)]
    read: GridRead,
}

/// Streams the file (it never holds the voxels), so grids of any size the formats allow work.
pub fn info(args: InfoArgs, _ui: &Ui) -> Result<()> {
    let summary = summarise_grid(&args.grid, &args.read)?;
    print_line(&format!("file         {}", args.grid.display()));
    print_line(&describe(&summary));
    Ok(())
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ShapeArg {
    Sphere,
    Torus,
    Menger,
    Cloud,
    /// A multi-octave cloud: wisps at every scale down to two voxels, hard density edges.
    OctaveCloud,
    Random,
}

impl From<ShapeArg> for Shape {
    fn from(s: ShapeArg) -> Self {
        match s {
            ShapeArg::Sphere => Shape::Sphere,
            ShapeArg::Torus => Shape::Torus,
            ShapeArg::Menger => Shape::Menger,
            ShapeArg::Cloud => Shape::Cloud,
            ShapeArg::OctaveCloud => Shape::OctaveCloud,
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
    /// Seed for the random shapes (`cloud`, `octave-cloud`, `random`).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// σ_t of solid shapes, or the largest σ_t of `cloud`, `octave-cloud` and `random` (1/world units).
    #[arg(long, default_value_t = 4.0, allow_negative_numbers = true)]
    sigma: f32,
    /// Output grid, `.vol` or `.npy`.
    #[arg(long)]
    out: PathBuf,
}

/// Streams the grid to the file a slice at a time (except `random`, which is built in memory
/// within the budget).
pub fn generate(args: GenerateArgs, ui: &Ui) -> Result<()> {
    io::GridFormat::from_path(&args.out)?;
    let spinner = ui.spinner("generating");
    let summary = voxel_grid::generate::write_generated(
        &args.out,
        args.shape.into(),
        args.res,
        args.sigma,
        args.seed,
    )?;
    spinner.finish_and_clear();
    ui.say(format!("wrote {}", args.out.display()));
    ui.say_with(|| describe(&summary));
    Ok(())
}
