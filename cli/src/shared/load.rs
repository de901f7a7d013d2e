//! Reading what commands take: grids (with bounds for `.npy`, a grid name for `.vdb`) and models
//! (or the built-in one).

use super::args::GridRead;
use super::failure::{Result, bad_argument};
use compositor::volume::Volume;
use neural_model::model::Model;
use std::path::Path;
use voxel_grid::io::{self, GridFormat};
use voxel_grid::{GridSummary, VoxelGrid};

/// The `.npy` bounds (`None`: the unit cube) and the `.vdb` grid name a file is read with. A
/// flag that does not apply to the file's format is an error rather than silently ignored.
fn read_options<'a>(
    path: &Path,
    read: &'a GridRead,
) -> Result<(Option<voxel_grid::Bounds>, Option<&'a str>)> {
    let format = GridFormat::from_path(path)?;
    let name = |f: GridFormat| match f {
        GridFormat::Vol => ".vol",
        GridFormat::Npy => ".npy",
        GridFormat::Vdb => ".vdb",
        GridFormat::Vtx => ".vtx",
    };
    if read.bounds.is_some() && format != GridFormat::Npy {
        return Err(bad_argument(format!(
            "--bounds applies to .npy grids; '{}' is a {} file, which carries its own bounds",
            path.display(),
            name(format)
        )));
    }
    if read.vdb_grid.is_some() && format != GridFormat::Vdb {
        return Err(bad_argument(format!(
            "--vdb-grid applies to .vdb files; '{}' is a {} file, which holds one grid",
            path.display(),
            name(format)
        )));
    }
    let bounds = read
        .bounds
        .as_deref()
        .map(super::args::parse_bounds)
        .transpose()?;
    Ok((bounds, read.vdb_grid.as_deref()))
}

/// Opens a grid of any format, with `--bounds` for `.npy`, `--vdb-grid` for `.vdb` and a brick
/// cache of `cache_bytes` for `.vtx` (`None`: the default; given for another format, an error).
pub fn read_volume(path: &Path, read: &GridRead, cache_bytes: Option<u64>) -> Result<Volume> {
    let (bounds, vdb_grid) = read_options(path, read)?;
    if cache_bytes.is_some() && GridFormat::from_path(path)? != GridFormat::Vtx {
        return Err(bad_argument(format!(
            "--cache-bytes applies to .vtx files; '{}' is read whole",
            path.display()
        )));
    }
    Ok(Volume::open(path, bounds, vdb_grid, cache_bytes)?)
}

/// Reads a grid whole (a `.vtx` decoded), with `--bounds` for `.npy` and `--vdb-grid` for `.vdb`.
pub fn read_grid(path: &Path, read: &GridRead) -> Result<VoxelGrid> {
    let (bounds, vdb_grid) = read_options(path, read)?;
    if GridFormat::from_path(path)? == GridFormat::Vtx {
        return Ok(read_volume(path, read, None)?.dense()?.into_owned());
    }
    Ok(io::read_grid_named(path, bounds, vdb_grid)?)
}

/// Describes a grid file without holding all of its voxels (a `.vol` or `.npy` streamed, a
/// `.vtx` decoded a few chunks at a time).
pub fn summarise_grid(path: &Path, read: &GridRead) -> Result<GridSummary> {
    let (bounds, vdb_grid) = read_options(path, read)?;
    if GridFormat::from_path(path)? == GridFormat::Vtx {
        return Ok(read_volume(path, read, None)?.summary()?);
    }
    Ok(io::summarise(path, bounds, vdb_grid)?)
}

/// The committed cube model (the paper's network, learned: `configs/learned.toml`), built into
/// the binary for the commands that read whole cubes (eval, t-SNE).
pub fn builtin_model() -> Result<Model> {
    const BYTES: &[u8] = include_bytes!("../../../models/cube.safetensors");
    Ok(Model::from_bytes(BYTES, Path::new("<built-in models/cube.safetensors>"))?.0)
}

/// The model at `path`, or the built-in one.
pub fn model_or_builtin(path: Option<&Path>) -> Result<Model> {
    match path {
        Some(p) => Ok(Model::load(p)?),
        None => builtin_model(),
    }
}
