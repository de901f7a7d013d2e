//! `voxelize`, `info` and `generate`: grid files in and out.

use crate::shared::args::{GridRead, parse_bounds};
use crate::shared::describe::describe;
use crate::shared::failure::{Result, bad_argument};
use crate::shared::load::{read_volume, summarise_grid};
use crate::shared::paths::check_distinct;
use crate::shared::progress::{Ui, print_line};
use clap::{Args, ValueEnum};
use compositor::volume::{Volume, VolumeError};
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
    /// The grid to read: `.vol`, `.npy`, `.vdb` or `.vtx`.
    input: PathBuf,
    /// The grid to write, its format by extension: `.vol`, `.npy` (σ_t only: bounds are not
    /// stored), `.vdb` (one float grid called `density`, σ_t > 0 active; needs cubic voxels) or
    /// `.vtx` (lossless; `voxtau encode` for the other rates).
    output: PathBuf,
    #[command(flatten)]
    read: GridRead,
}

/// Reads once (dense, or sparse when the dense array would be large) and writes atomically, a
/// sparse grid without its dense array: a failed conversion leaves no output, never touches the
/// input. A `.vdb` read back gives its active bounding box, so converting to `.vdb` and back drops
/// an empty border (the voxels keep their world positions).
pub fn convert(args: ConvertArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    let format = io::GridFormat::from_path(&args.output)?;
    check_distinct(&[("INPUT", &args.input)], &[("OUTPUT", &args.output)])?;
    // Held as read (dense, or sparse when large) and written without densifying.
    let mut volume = read_volume(&args.input, &args.read, None)?;
    if format == io::GridFormat::Vtx {
        let sparse = volume.sparse()?;
        let (bytes, _) = compositor::vtx::encode(&sparse, compositor::vtx::Rate::Lossless)?;
        voxel_grid::files::write_atomically(&args.output, |w| {
            std::io::Write::write_all(w, &bytes)
        })?;
        ui.say(format!(
            "wrote {} (lossless, {} bytes, {:.0} ms)",
            args.output.display(),
            bytes.len(),
            start.elapsed().as_secs_f64() * 1e3
        ));
        ui.say_with(|| describe(&sparse.summary()));
        return Ok(());
    }
    // A `.vtx` is decoded once, for writing and describing.
    if let Volume::Compact(_) = volume {
        volume = Volume::Sparse(volume.sparse()?.into_owned());
    }
    match volume.write(&args.output) {
        Err(VolumeError::Io(io::IoError::VdbUnwritable { source, .. })) => {
            return Err(bad_argument(format!(
                "'{}' cannot be converted to .vdb: {source}",
                args.input.display()
            )));
        }
        done => done?,
    }
    ui.say(format!(
        "wrote {} ({:.0} ms)",
        args.output.display(),
        start.elapsed().as_secs_f64() * 1e3
    ));
    ui.say_with(|| {
        volume
            .summary()
            .map_or_else(|e| e.to_string(), |summary| describe(&summary))
    });
    Ok(())
}

#[derive(Args)]
pub struct InfoArgs {
    /// A `.vol`, `.npy`, `.vdb` or `.vtx` grid.
    grid: PathBuf,
    #[command(flatten)]
    read: GridRead,
}

/// Streams the file (it never holds the voxels), so grids of any size the formats allow work.
pub fn info(args: InfoArgs, _ui: &Ui) -> Result<()> {
    let summary = summarise_grid(&args.grid, &args.read)?;
    print_line(&format!("file         {}", args.grid.display()));
    print_line(&describe(&summary));
    let format = io::GridFormat::from_path(&args.grid)?;
    let occupied = summary.occupied as f64 / summary.voxel_count().max(1) as f64;
    let traced = match format {
        io::GridFormat::Vtx => "from the file, through a cache of decoded bricks",
        _ if !compositor::volume::dense_fits(summary.resolution) => {
            "sparse: the occupied 8³ bricks (the dense array is over a quarter of the memory budget)"
        }
        _ if !compositor::volume::dense_is_chosen(summary.resolution, occupied) => {
            "sparse: the occupied 8³ bricks (under half the voxels are occupied, where the sparse walk is the faster)"
        }
        _ => "dense: every voxel in memory",
    };
    print_line(&format!("traced       {traced}"));
    if format == io::GridFormat::Vtx {
        let file = compositor::vtx::CompactFile::open(&args.grid).map_err(|source| {
            compositor::volume::VolumeError::Vtx {
                path: args.grid.clone(),
                source,
            }
        })?;
        let stored =
            file.stored_levels()
                .map_err(|source| compositor::volume::VolumeError::Vtx {
                    path: args.grid.clone(),
                    source,
                })?;
        print_line(&describe_compact(&file, &summary, stored.as_ref()));
    }
    Ok(())
}

/// How a compact file is coded, in words.
fn describe_compact(
    file: &compositor::vtx::CompactFile,
    summary: &GridSummary,
    stored: Option<&compositor::vtx::levels::StoredLevel>,
) -> String {
    let [bx, by, bz] = file.bricks_per_axis();
    let chunks = file.chunk_counts();
    let quality = if file.step() > 0.0 {
        format!(
            "lossy: σ_t quantised at Δ = {:e} (1/world units) where not exact",
            file.step()
        )
    } else {
        "lossless: every voxel exact".to_owned()
    };
    format!(
        "vtx format   version {}, {} bytes on disk ({:.1}× smaller than the dense f32 grid)\n\
         quality      {quality}\n\
         bricks       {bx} x {by} x {bz} of 8³: {} coded, {} constant, the rest empty; {} chunks of 4³ bricks ({} zstd of palette bytes, {} zstd of f32, {} interpolated)\n\
         palette      {}\n\
         decoder      none (no model weights)\n\
         decoded      {} bytes of bricks for a cache holding all of them\n\
         levels       {}",
        file.version(),
        file.len(),
        summary.memory_bytes() as f64 / file.len().max(1) as f64,
        file.coded_bricks(),
        file.constant_bricks(),
        chunks.coded,
        chunks.zstd_palette,
        chunks.zstd_float,
        chunks.interpolated,
        match file.palette().len() {
            0 => "none".to_owned(),
            n => format!("{n} values"),
        },
        file.decoded_bytes(),
        match stored {
            Some(stored) => format!(
                "learned level-of-detail codes of level {} ({} cells of {}³ voxels) and coarser: {} bytes ({:.1} % of the file)",
                stored.level,
                stored.cells.len(),
                1u32 << stored.level,
                file.levels_bytes(),
                100.0 * file.levels_bytes() as f64 / file.len().max(1) as f64
            ),
            None => "none (--method lod-learned builds them in memory; encode --lod stores them)"
                .to_owned(),
        },
    )
}

/// `--shape`: the generator's shapes by their names (the generator's docs say what each is).
fn shape_parser() -> impl clap::builder::TypedValueParser<Value = Shape> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    let values = Shape::ALL.map(|shape| {
        let value = PossibleValue::new(shape.name());
        match shape {
            Shape::OctaveCloud => value.help(
                "A multi-octave cloud: wisps at every scale down to two voxels, hard density edges",
            ),
            _ => value,
        }
    });
    PossibleValuesParser::new(values).map(|name| {
        Shape::ALL
            .into_iter()
            .find(|shape| shape.name() == name)
            .expect("clap accepts only the listed names")
    })
}

#[derive(Args)]
pub struct GenerateArgs {
    /// Which shape (all fill the unit cube).
    #[arg(long, value_parser = shape_parser())]
    shape: Shape,
    /// Voxels per axis.
    #[arg(long)]
    res: usize,
    /// Seed for the random shapes (`cloud`, `octave-cloud`, `random`).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// σ_t of solid shapes, or the largest σ_t of `cloud`, `octave-cloud` and `random` (1/world units).
    #[arg(long, default_value_t = 4.0, allow_negative_numbers = true)]
    sigma: f32,
    /// The fraction of voxels occupied, in (0, 1], for `cloud`, `octave-cloud` (the cloud's
    /// level is shifted to reach it, to within a percent or so) and `random` (exactly).
    #[arg(long)]
    occupancy: Option<f64>,
    /// Output grid: `.vol` or `.npy` (dense, up to 1024³), or `.vdb` (sparse: only the occupied
    /// bricks are ever held, so far bigger grids fit).
    #[arg(long)]
    out: PathBuf,
}

/// Streams the grid to the file a slice at a time, or builds it sparse for a `.vdb` (except
/// `random`, which is built in memory within the budget).
pub fn generate(args: GenerateArgs, ui: &Ui) -> Result<()> {
    let format = io::GridFormat::from_path(&args.out)?;
    // The flags are the input: their errors name them, not the file that would have been written.
    let voxels = (args.res as u128).pow(3);
    if args.res == 0 {
        return Err(bad_argument(
            "--res 0: a grid needs at least one voxel per axis",
        ));
    }
    let sparse = format == io::GridFormat::Vdb && args.shape != Shape::Random;
    let bricks = (args.res as u128).div_ceil(8).pow(3);
    if sparse && bricks > voxel_grid::sparse::MAX_BRICKS as u128 {
        return Err(bad_argument(format!(
            "--res {} gives {bricks} bricks of 8³, more than the sparse limit of {}",
            args.res,
            voxel_grid::sparse::MAX_BRICKS
        )));
    }
    if !sparse && voxels > voxel_grid::MAX_VOXELS as u128 {
        return Err(bad_argument(format!(
            "--res {} gives {voxels} voxels, more than the limit of {} (a .vdb holds larger \
             grids sparsely)",
            args.res,
            voxel_grid::MAX_VOXELS
        )));
    }
    if let Some(fraction) = args.occupancy {
        let settable = matches!(
            args.shape,
            Shape::Cloud | Shape::OctaveCloud | Shape::Random
        );
        if !(settable && fraction > 0.0 && fraction <= 1.0) {
            return Err(bad_argument(format!(
                "--occupancy {fraction}: it is a fraction in (0, 1] and applies to the cloud, \
                 octave-cloud and random shapes"
            )));
        }
    }
    if !(args.sigma.is_finite() && args.sigma >= 0.0) {
        return Err(bad_argument(format!(
            "--sigma {} is invalid: σ_t must be finite and >= 0 (1/world units)",
            args.sigma
        )));
    }
    let spinner = ui.spinner("generating");
    let summary = voxel_grid::generate::write_generated(
        &args.out,
        args.shape,
        args.res,
        args.sigma,
        args.seed,
        args.occupancy,
    )?;
    spinner.finish_and_clear();
    ui.say(format!("wrote {}", args.out.display()));
    ui.say_with(|| describe(&summary));
    Ok(())
}
