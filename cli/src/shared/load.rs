//! Reading what commands take: grids (with bounds for `.npy`) and models (or the built-in one).

use super::failure::{Result, bad_argument};
use neural_model::model::Model;
use std::path::Path;
use voxel_grid::io::{self, GridFormat};
use voxel_grid::{GridSummary, VoxelGrid};

/// The bounds a `.npy` grid is read with: `--bounds` parsed, or `None` for the unit cube. A
/// `.vol` carries its own, so `--bounds` with one is an error rather than silently ignored.
fn npy_bounds(path: &Path, bounds: Option<&str>) -> Result<Option<voxel_grid::Bounds>> {
    match (GridFormat::from_path(path)?, bounds) {
        (GridFormat::Vol, Some(_)) => Err(bad_argument(format!(
            "--bounds applies to .npy grids; '{}' is a .vol file, which carries its own bounds",
            path.display()
        ))),
        (_, text) => text.map(super::args::parse_bounds).transpose(),
    }
}

/// Reads a grid, with `--bounds` for `.npy`.
pub fn read_grid(path: &Path, bounds: Option<&str>) -> Result<VoxelGrid> {
    let bounds = npy_bounds(path, bounds)?;
    Ok(io::read_grid(path, bounds)?)
}

/// Describes a grid file without reading all of it into memory.
pub fn summarise_grid(path: &Path, bounds: Option<&str>) -> Result<GridSummary> {
    let bounds = npy_bounds(path, bounds)?;
    Ok(io::summarise(path, bounds)?)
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
