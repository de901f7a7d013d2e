//! Reading and writing grids: Mitsuba 3 `.vol`, NumPy `.npy` and OpenVDB `.vdb` ([`vdb`]).
//!
//! Readers are strict because every number downstream trusts the grid: the header is checked, the
//! file length is compared with what the header promises *before* any voxel buffer is allocated,
//! trailing bytes are an error as well as missing ones, and σ_t goes through [`VoxelGrid::new`]'s
//! validation. Every error names the file, and says whether it is the input's fault
//! ([`IoError::is_bad_input`]). Voxels are read straight into the grid's buffer (no second copy of
//! the file in memory), after checking the memory budget ([`crate::budget`]). Writers stream through
//! [`write_atomically`]: an interrupted run never leaves a
//! half-written grid that looks finished, nor a temporary file.
//!
//! `.vol` (little endian): `b"VOL"`, version byte 3, `i32` encoding (1 = float32), `i32` xres, yres,
//! zres, `i32` channels (1), six `f32` bounds `xmin ymin zmin xmax ymax zmax`, then `f32` data at
//! `(z·yres + y)·xres + x`.
//!
//! `.npy`: little-endian `f32` (`'<f4'`), C order, shape `[z, y, x]`, format version 1.0 (2.0 and
//! 3.0 are read too). The format has no bounds: readers take them as an argument (the unit cube by
//! default, see [`read_grid`]).

use crate::budget::MemoryError;
use crate::files::{WriteError, write_atomically};
use crate::{Bounds, GridError, GridSummary, VoxelGrid, checked_voxel_count};

use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

mod npy;
pub mod vdb;
mod vol;

#[cfg(test)]
use npy::parse_npy_header;
pub use npy::{
    MAX_NPY_VALUES, npy_header, read_npy, read_npy_matrix, read_npy_matrix_of, write_npy,
    write_npy_matrix_f32, write_npy_matrix_f64,
};
use npy::{npy_header_of, open_npy_grid};
use vol::open_vol;
pub use vol::{
    VOL_HEADER_BYTES, VOL_VOXEL_SIZE_TOLERANCE, read_vol, vol_bounds, vol_bytes, vol_header,
    write_vol,
};

/// Errors from reading or writing grid files. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("cannot read '{path}': {source}")]
    /// The file cannot be opened or read.
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    #[error(
        "'{path}' is not a regular file (a directory, a FIFO or a device): grids are read from files"
    )]
    /// The path names something other than a regular file, which could block or never end.
    NotAFile {
        /// The path.
        path: PathBuf,
    },
    #[error("cannot write '{path}': {source}")]
    /// The file cannot be written.
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    #[error(
        "'{path}' is not a grid file this tool knows: use a .vol, .npy, .vdb or .vtx extension"
    )]
    /// The extension names no format voxtau knows.
    UnknownExtension {
        /// The file.
        path: PathBuf,
    },
    #[error("'{path}' is truncated: {what} needs {expected} bytes but the file has {found}")]
    /// The file ends before what its header promises.
    Truncated {
        /// The file.
        path: PathBuf,
        /// What is missing.
        what: &'static str,
        /// Bytes needed.
        expected: u64,
        /// Bytes in the file.
        found: u64,
    },
    #[error(
        "'{path}' has {extra} bytes after the voxel data the header describes ({expected} bytes expected in all)"
    )]
    /// The file goes on after its data.
    TrailingBytes {
        /// The file.
        path: PathBuf,
        /// Bytes the header accounts for.
        expected: u64,
        /// Bytes beyond them.
        extra: u64,
    },
    #[error("'{path}' is not a {format} file: it starts with {found:?}")]
    /// The file does not start with its format's magic bytes.
    BadMagic {
        /// The file.
        path: PathBuf,
        /// The format expected.
        format: &'static str,
        /// What it starts with instead.
        found: Vec<u8>,
    },
    #[error(
        "'{path}' has {format} version {version}, which is not supported (expected {supported})"
    )]
    /// A format version voxtau does not read.
    UnsupportedVersion {
        /// The file.
        path: PathBuf,
        /// The format.
        format: &'static str,
        /// The version found.
        version: u32,
        /// The versions voxtau reads.
        supported: &'static str,
    },
    #[error(
        "'{path}' uses .vol encoding {encoding} ({name}); only encoding 1 (float32) is supported"
    )]
    /// A `.vol` encoding other than float32.
    UnsupportedEncoding {
        /// The file.
        path: PathBuf,
        /// Its encoding code.
        encoding: i32,
        /// Mitsuba's name for it.
        name: &'static str,
    },
    #[error("'{path}' has {channels} channels; a σ_t grid has exactly 1")]
    /// A `.vol` with more than one channel.
    UnsupportedChannels {
        /// The file.
        path: PathBuf,
        /// Channels in the file.
        channels: i32,
    },
    #[error("'{path}' declares resolution {resolution:?}: every axis must be at least 1")]
    /// A `.vol` header with a zero or negative resolution.
    BadResolution {
        /// The file.
        path: PathBuf,
        /// The resolution given.
        resolution: [i64; 3],
    },
    #[error("'{path}' has a malformed .npy header: {reason}")]
    /// A `.npy` header that NumPy would not read, or voxtau cannot use.
    NpyHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    #[error("'{path}' holds an invalid grid: {source}")]
    /// The file's values do not make a valid grid.
    Grid {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: GridError,
    },
    #[error("cannot read '{path}' as OpenVDB: {source}")]
    /// A `.vdb` file that cannot be read.
    Vdb {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: vdb::VdbError,
    },
    #[error("a .vdb file ('{path}') cannot hold this grid: {source}")]
    /// A grid a `.vdb` file cannot hold (the grid is at fault, not the path).
    VdbUnwritable {
        /// The file that was to be written.
        path: PathBuf,
        /// The cause.
        source: Box<vdb::VdbError>,
    },
    #[error(
        "'{path}' cannot hold this grid exactly: a .vol header stores its bounds as f32, which would make the voxels {stored:e} instead of {voxel_size:e} world units along {axis}; write a .vdb or .vtx instead"
    )]
    /// Bounds an f32 header cannot hold without changing the voxel size.
    Precision {
        /// The file.
        path: PathBuf,
        /// The axis whose voxel size would change.
        axis: &'static str,
        /// The voxel size, world units.
        voxel_size: f64,
        /// The voxel size the f32 corners would give.
        stored: f64,
    },
    #[error("'{path}' is a compact .vtx file, which this reader does not decode")]
    /// A `.vtx` file given to a reader or writer of plain grids (the codec reads and writes it).
    CompactFile {
        /// The file.
        path: PathBuf,
    },
    #[error("'{path}': {source}")]
    /// The file's grid cannot be held sparsely (too many bricks, over the memory budget, or
    /// invalid σ_t).
    Sparse {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: crate::sparse::SparseError,
    },
    #[error("'{path}': {source}")]
    /// Reading the file would exceed the memory budget.
    Memory {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: MemoryError,
    },
}

impl IoError {
    /// Whether the file (or the path the user named) is at fault, rather than the machine: every
    /// read error is the input's; a write error is when the path is (see
    /// [`WriteError::is_bad_input`]).
    pub fn is_bad_input(&self) -> bool {
        match self {
            IoError::Write { path, source } => WriteError {
                path: path.clone(),
                source: std::io::Error::from(source.kind()),
            }
            .is_bad_input(),
            _ => true,
        }
    }
}

impl From<WriteError> for IoError {
    fn from(e: WriteError) -> Self {
        IoError::Write {
            path: e.path,
            source: e.source,
        }
    }
}

/// The grid file formats voxtau reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridFormat {
    /// Mitsuba 3 binary `.vol`: carries its bounds.
    Vol,
    /// NumPy `.npy`, `f32` `[z, y, x]`: bounds are given separately.
    Npy,
    /// OpenVDB `.vdb`: a float grid, named (see [`vdb`]); its transform gives the bounds.
    Vdb,
    /// voxtau's compact file `.vtx`, read and written by its codec (the `compositor` crate),
    /// not here.
    Vtx,
}

/// A path's extension in lower case, if it has one that is text.
pub fn lowercase_extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

impl GridFormat {
    /// The format named by a path's extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self, IoError> {
        match lowercase_extension(path).as_deref() {
            Some("vol") => Ok(Self::Vol),
            Some("npy") => Ok(Self::Npy),
            Some("vdb") => Ok(Self::Vdb),
            Some("vtx") => Ok(Self::Vtx),
            _ => Err(IoError::UnknownExtension {
                path: path.to_owned(),
            }),
        }
    }
}

/// Reads a `.vol`, `.npy` or `.vdb` grid, chosen by extension. `.npy` files take `npy_bounds`
/// (the unit cube when `None`); `.vol` and `.vdb` files carry their own. A `.vdb` gives its grid
/// called `density`, or its only grid (see [`vdb::read_vdb`] to name one).
pub fn read_grid(path: &Path, npy_bounds: Option<Bounds>) -> Result<VoxelGrid, IoError> {
    read_grid_named(path, npy_bounds, None)
}

/// [`read_grid`], taking grid `vdb_grid` from a `.vdb` (`None`: as [`vdb::read_vdb`] chooses).
pub fn read_grid_named(
    path: &Path,
    npy_bounds: Option<Bounds>,
    vdb_grid: Option<&str>,
) -> Result<VoxelGrid, IoError> {
    match GridFormat::from_path(path)? {
        GridFormat::Vol => read_vol(path),
        GridFormat::Npy => read_npy(path, npy_bounds.unwrap_or_else(Bounds::unit)),
        GridFormat::Vdb => vdb::read_vdb(path, vdb_grid),
        GridFormat::Vtx => Err(IoError::CompactFile {
            path: path.to_owned(),
        }),
    }
}

/// Writes a `.vol`, `.npy` or `.vdb` grid, chosen by extension, atomically. `.npy` drops the
/// bounds; `.vdb` holds one grid called `density` and needs cubic voxels.
pub fn write_grid(path: &Path, grid: &VoxelGrid) -> Result<(), IoError> {
    match GridFormat::from_path(path)? {
        GridFormat::Vol => write_vol(path, grid),
        GridFormat::Npy => write_npy(path, grid),
        GridFormat::Vdb => vdb::write_vdb(path, grid, vdb::DEFAULT_GRID),
        GridFormat::Vtx => Err(IoError::CompactFile {
            path: path.to_owned(),
        }),
    }
}

/// Refuses a path that exists but is not a regular file, before anything opens it: opening a
/// FIFO with no writer blocks forever, and a device may never end.
pub fn check_regular_file(path: &Path) -> Result<(), IoError> {
    if std::fs::metadata(path).is_ok_and(|m| !m.is_file()) {
        return Err(IoError::NotAFile {
            path: path.to_owned(),
        });
    }
    Ok(())
}

/// A grid as [`read_grid_choosing`] built it.
#[derive(Debug)]
pub enum HeldGrid {
    /// Every voxel.
    Dense(VoxelGrid),
    /// The occupied 8³ bricks and the constant ones.
    Sparse(crate::sparse::SparseGrid),
}

/// Reads the grid file at `path` once (`.npy` over `npy_bounds`, the unit cube when `None`;
/// grid `vdb_grid` of a `.vdb`), held dense where `dense(resolution, occupied)` says so (given
/// the fraction of voxels occupied, or 1 when the choice must be made before reading) and
/// sparse otherwise. A grid that would not be dense even fully occupied is read straight into
/// the sparse grid — a `.vol` or `.npy` a layer of bricks (eight z-slices) at a time, a `.vdb`
/// leaf by leaf — so it never needs memory for the dense array; a `.vol` or `.npy` that may be
/// is read dense and made sparse if its occupancy says so. Only the dense grid is bounded by
/// [`crate::MAX_VOXELS`].
pub fn read_grid_choosing(
    path: &Path,
    npy_bounds: Option<Bounds>,
    vdb_grid: Option<&str>,
    dense: impl Fn([usize; 3], f64) -> bool,
) -> Result<HeldGrid, IoError> {
    check_regular_file(path)?;
    let (mut file, resolution, bounds) = match GridFormat::from_path(path)? {
        GridFormat::Vdb => return vdb::read_vdb_choosing(path, vdb_grid, dense),
        format => open_voxels(path, format, npy_bounds)?,
    };
    let sparse_err = |e| match e {
        crate::sparse::SparseError::Grid(source) => IoError::Grid {
            path: path.to_owned(),
            source,
        },
        source => IoError::Sparse {
            path: path.to_owned(),
            source,
        },
    };
    if dense(resolution, 1.0) {
        let count = checked_voxel_count(resolution).map_err(grid_err(path))?;
        let sigma_t = read_f32s(&mut file, count, path)?;
        let grid = VoxelGrid::new(resolution, bounds, sigma_t).map_err(grid_err(path))?;
        let occupied = grid.occupied_count() as f64 / count as f64;
        return Ok(if dense(resolution, occupied) {
            HeldGrid::Dense(grid)
        } else {
            HeldGrid::Sparse(crate::sparse::SparseGrid::from_dense(&grid).map_err(sparse_err)?)
        });
    }
    let mut builder =
        crate::sparse::SparseBuilder::new(resolution, bounds, [0; 3]).map_err(sparse_err)?;
    let [nx, ny, _] = resolution;
    for bz in 0..builder.bricks_per_axis()[2] {
        let values = builder.layer_slices(bz).len() * nx * ny;
        let layer = read_f32s(&mut file, values, path)?;
        builder.insert_layer(bz, &layer).map_err(sparse_err)?;
    }
    Ok(HeldGrid::Sparse(builder.finish()))
}

/// Writes a sparse grid to `path` (`.vol`, `.npy` or `.vdb` by extension), atomically, without
/// its dense array: a `.vdb` brick by brick, a `.vol` or `.npy` a z-slice at a time.
pub fn write_sparse_grid(path: &Path, grid: &crate::sparse::SparseGrid) -> Result<(), IoError> {
    match GridFormat::from_path(path)? {
        GridFormat::Vdb => vdb::write_vdb_sparse(path, grid, vdb::DEFAULT_GRID),
        GridFormat::Vtx => Err(IoError::CompactFile {
            path: path.to_owned(),
        }),
        GridFormat::Vol | GridFormat::Npy => {
            write_grid_slices(path, grid.resolution(), grid.bounds(), |z, out| {
                grid.fill_slice(z, out)
            })
            .map(|_| ())
        }
    }
}

/// Opens a grid file that stores its voxels as an array (`.vol`, or `.npy` over `npy_bounds`,
/// the unit cube when `None`), at its first voxel, with its resolution and bounds. A `.vtx` is
/// refused (the codec reads it); a `.vdb`, a tree, is read by [`vdb`].
fn open_voxels(
    path: &Path,
    format: GridFormat,
    npy_bounds: Option<Bounds>,
) -> Result<(File, [usize; 3], Bounds), IoError> {
    match format {
        GridFormat::Vol => open_vol(path),
        GridFormat::Npy => {
            let (file, resolution) = open_npy_grid(path)?;
            Ok((file, resolution, npy_bounds.unwrap_or_else(Bounds::unit)))
        }
        GridFormat::Vtx => Err(IoError::CompactFile {
            path: path.to_owned(),
        }),
        GridFormat::Vdb => Err(IoError::Vdb {
            path: path.to_owned(),
            source: vdb::VdbError::Unsupported(
                "a .vdb holds a tree of nodes, not an array of voxels".into(),
            ),
        }),
    }
}

/// Opens a file and returns it with its length in bytes.
pub(super) fn open_with_len(path: &Path) -> Result<(File, u64), IoError> {
    check_regular_file(path)?;
    let read_err = |source| IoError::Read {
        path: path.to_owned(),
        source,
    };
    let file = File::open(path).map_err(read_err)?;
    let len = file.metadata().map_err(read_err)?.len();
    Ok((file, len))
}

/// Reads exactly `buf.len()` bytes.
pub(super) fn read_exact(file: &mut File, buf: &mut [u8], path: &Path) -> Result<(), IoError> {
    file.read_exact(buf).map_err(|source| IoError::Read {
        path: path.to_owned(),
        source,
    })
}

/// Checks that a file of `found` bytes holds exactly `expected` bytes.
pub(super) fn check_length(
    path: &Path,
    what: &'static str,
    expected: u64,
    found: u64,
) -> Result<(), IoError> {
    if found < expected {
        return Err(IoError::Truncated {
            path: path.to_owned(),
            what,
            expected,
            found,
        });
    }
    if found > expected {
        return Err(IoError::TrailingBytes {
            path: path.to_owned(),
            expected,
            extra: found - expected,
        });
    }
    Ok(())
}

/// Reads `count` little-endian `f32` values from the file's current position, straight into the
/// returned buffer (in pieces of 1 MiB), after checking the memory budget. Errors name `path`.
pub fn read_f32s(file: &mut File, count: usize, path: &Path) -> Result<Vec<f32>, IoError> {
    crate::budget::check_items::<f32>("the voxels", count as u128).map_err(|source| {
        IoError::Memory {
            path: path.to_owned(),
            source,
        }
    })?;
    let mut values = Vec::with_capacity(count);
    let mut bytes = vec![0u8; (1 << 20).min(4 * count)];
    while values.len() < count {
        let n = (count - values.len()).min(bytes.len() / 4);
        read_exact(file, &mut bytes[..4 * n], path)?;
        values.extend(
            bytes[..4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        );
    }
    Ok(values)
}

pub(super) fn grid_err(path: &Path) -> impl FnOnce(GridError) -> IoError + '_ {
    move |source| IoError::Grid {
        path: path.to_owned(),
        source,
    }
}

/// Writes σ_t values as little-endian f32, through the writer's buffer (a MiB at a time, never
/// a copy of them all).
pub fn write_f32s(w: &mut impl Write, values: &[f32]) -> std::io::Result<()> {
    let mut bytes = Vec::with_capacity(4 * values.len().min(1 << 18));
    for chunk in values.chunks(1 << 18) {
        bytes.clear();
        bytes.extend(chunk.iter().flat_map(|s| s.to_le_bytes()));
        w.write_all(&bytes)?;
    }
    Ok(())
}

/// The [`GridSummary`] of a `.vol` or `.npy` grid file (`.npy` over `npy_bounds`, the unit cube
/// when `None`), read in pieces: it validates every voxel as [`read_grid`] does but never holds
/// more than a MiB of them, so it describes grids of any size the format allows. A `.vdb` grid
/// (`vdb_grid`, or the default one) is read leaf by leaf, holding its topology.
pub fn summarise(
    path: &Path,
    npy_bounds: Option<Bounds>,
    vdb_grid: Option<&str>,
) -> Result<GridSummary, IoError> {
    check_regular_file(path)?;
    let (mut file, resolution, bounds) = match GridFormat::from_path(path)? {
        GridFormat::Vdb => return vdb::summarise_vdb(path, vdb_grid),
        format => open_voxels(path, format, npy_bounds)?,
    };
    let count: usize = resolution.iter().product();
    let mut summary = GridSummary::start(resolution, bounds);
    let mut bytes = vec![0u8; (1 << 20).min(4 * count)];
    let mut values = Vec::with_capacity(bytes.len() / 4);
    let mut done = 0;
    while done < count {
        let n = (count - done).min(bytes.len() / 4);
        read_exact(&mut file, &mut bytes[..4 * n], path)?;
        values.clear();
        values.extend(
            bytes[..4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        );
        if let Some(i) = values
            .iter()
            .position(|s| !(*s >= 0.0 && *s < f32::INFINITY))
        {
            return Err(IoError::Grid {
                path: path.to_owned(),
                source: GridError::InvalidSigma {
                    voxel: crate::unflatten(done + i, resolution),
                    value: values[i],
                },
            });
        }
        summary.add(&values);
        done += n;
    }
    Ok(summary)
}

/// Writes a grid of `resolution` over `bounds` (`.vol` or `.npy` by extension, atomically) whose
/// voxels `slice` produces one z-slice at a time (`slice(z, out)` fills `out`, `nx·ny` values, x
/// fastest), without ever holding the whole grid; returns its summary. Every value must be finite
/// and ≥ 0 (checked).
pub fn write_grid_slices(
    path: &Path,
    resolution: [usize; 3],
    bounds: Bounds,
    mut slice: impl FnMut(usize, &mut [f32]),
) -> Result<GridSummary, IoError> {
    let format = GridFormat::from_path(path)?;
    if format == GridFormat::Vtx {
        return Err(IoError::CompactFile {
            path: path.to_owned(),
        });
    }
    let [nx, ny, nz] = resolution;
    if format == GridFormat::Vdb {
        // The tree is built from the slices a layer of bricks (8 slices) at a time.
        let sparse_err = |source| IoError::Sparse {
            path: path.to_owned(),
            source,
        };
        let mut builder =
            crate::sparse::SparseBuilder::new(resolution, bounds, [0; 3]).map_err(sparse_err)?;
        let mut layer = Vec::new();
        for bz in 0..builder.bricks_per_axis()[2] {
            let slices = builder.layer_slices(bz);
            layer.resize(slices.len() * nx * ny, 0.0);
            for (z, out) in slices.zip(layer.chunks_exact_mut(nx * ny)) {
                slice(z, out);
            }
            builder.insert_layer(bz, &layer).map_err(sparse_err)?;
        }
        let grid = builder.finish();
        vdb::write_vdb_sparse(path, &grid, vdb::DEFAULT_GRID)?;
        return Ok(grid.summary());
    }
    checked_voxel_count(resolution).map_err(grid_err(path))?;
    let header = match format {
        GridFormat::Vol => vol_header(resolution, vol_bounds(path, resolution, bounds)?),
        GridFormat::Npy => npy_header_of("<f4", &[nz, ny, nx]),
        GridFormat::Vdb | GridFormat::Vtx => Vec::new(), // written, or refused, above
    };
    let mut summary = GridSummary::start(resolution, bounds);
    let mut invalid = None;
    write_atomically(path, |w| {
        w.write_all(&header)?;
        let mut values = vec![0.0f32; nx * ny];
        for z in 0..nz {
            slice(z, &mut values);
            if let Some(i) = values
                .iter()
                .position(|s| !(*s >= 0.0 && *s < f32::INFINITY))
            {
                invalid = Some((crate::unflatten(z * nx * ny + i, resolution), values[i]));
                return Err(std::io::Error::other("an invalid σ_t value"));
            }
            for s in &mut values {
                *s += 0.0;
            }
            summary.add(&values);
            write_f32s(w, &values)?;
        }
        Ok(())
    })
    .map_err(|e| match invalid {
        Some((voxel, value)) => IoError::Grid {
            path: path.to_owned(),
            source: GridError::InvalidSigma { voxel, value },
        },
        None => e.into(),
    })?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    fn tmp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("voxel-grid-io-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn sample_grid() -> VoxelGrid {
        let b = Bounds::new(DVec3::new(-1.0, 2.0, 0.5), DVec3::new(3.0, 2.5, 0.75)).unwrap();
        VoxelGrid::from_fn([3, 2, 5], b, |[x, y, z]| {
            (x as f32) * 0.5 + y as f32 * 1e-3 + z as f32 * 7.0
        })
        .unwrap()
    }

    /// Whether `e` names an invalid σ_t at `at`.
    fn invalid_at(e: &IoError, at: [usize; 3]) -> bool {
        matches!(
            e,
            IoError::Grid {
                source: GridError::InvalidSigma { voxel, .. },
                ..
            } if *voxel == at
        )
    }

    #[test]
    fn vol_and_npy_read_sparse_hold_the_voxels_read_dense() {
        let d = tmp_dir("sparse-read");
        // Axes off the brick size, empty, constant and mixed bricks.
        let grid = VoxelGrid::from_fn([13, 9, 20], Bounds::unit(), |[x, y, z]| {
            if z >= 16 {
                2.5
            } else if (x * 7 + y * 3 + z * 5) % 4 == 0 && x > 8 {
                (x + y + z) as f32 * 0.5
            } else {
                0.0
            }
        })
        .unwrap();
        for ext in ["vol", "npy"] {
            let p = d.join(format!("g.{ext}"));
            write_grid(&p, &grid).unwrap();
            let Ok(HeldGrid::Sparse(sparse)) = read_grid_choosing(&p, None, None, |_, _| false)
            else {
                panic!("{ext}: not sparse");
            };
            assert_eq!(sparse.to_dense().unwrap(), grid, "{ext}");
            assert!(sparse.voxel_bricks() < sparse.occupied_bricks(), "{ext}");
            let Ok(HeldGrid::Dense(dense)) = read_grid_choosing(&p, None, None, |_, _| true) else {
                panic!("{ext}: not dense");
            };
            assert_eq!(dense, grid, "{ext}");
        }
        // A bad value deep in the file is named by its voxel, read sparsely too.
        let mut bytes = vol_bytes(&grid);
        let at = 48 + 4 * grid.index([3, 4, 17]);
        bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        let p = write_bytes(&d, "nan.vol", &bytes);
        let e = read_grid_choosing(&p, None, None, |_, _| false).unwrap_err();
        assert!(invalid_at(&e, [3, 4, 17]), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn vol_round_trip_is_exact_and_header_matches_the_format() {
        let d = tmp_dir("vol");
        let p = d.join("g.vol");
        let g = sample_grid();
        write_vol(&p, &g).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[0..4], b"VOL\x03");
        assert_eq!(i32::from_le_bytes(bytes[4..8].try_into().unwrap()), 1);
        assert_eq!(i32::from_le_bytes(bytes[8..12].try_into().unwrap()), 3);
        assert_eq!(i32::from_le_bytes(bytes[16..20].try_into().unwrap()), 5);
        assert_eq!(f32::from_le_bytes(bytes[36..40].try_into().unwrap()), 3.0);
        // voxel (1, 1, 2) at (2*2 + 1)*3 + 1 = 16
        let v = f32::from_le_bytes(bytes[48 + 16 * 4..48 + 17 * 4].try_into().unwrap());
        assert_eq!(v, 0.5 + 1e-3 + 14.0);
        assert_eq!(bytes.len(), 48 + 30 * 4);
        assert_eq!(read_vol(&p).unwrap(), g);
        assert_eq!(read_grid(&p, None).unwrap(), g);
        // No temporary file left behind.
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1);
    }

    #[test]
    fn npy_round_trip_is_exact() {
        let d = tmp_dir("npy");
        let p = d.join("g.npy");
        let g = sample_grid();
        write_npy(&p, &g).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
        assert!(header.contains("'shape': (5, 2, 3)"), "{header}");
        let back = read_npy(&p, g.bounds()).unwrap();
        assert_eq!(back, g);
        assert_eq!(read_grid(&p, None).unwrap().bounds(), Bounds::unit());
    }

    #[test]
    fn npy_header_parser_accepts_numpy_spellings() {
        let (d, f, s) =
            parse_npy_header("{'descr': '<f4', 'fortran_order': False, 'shape': (4, 5, 6), }   \n")
                .unwrap();
        assert_eq!((d.as_str(), f, s), ("<f4", false, vec![4, 5, 6]));
        let (_, _, s) =
            parse_npy_header("{'shape':(7,), 'fortran_order':True, 'descr':'<f8'}").unwrap();
        assert_eq!(s, vec![7]);
        assert!(parse_npy_header("{'descr': '<f4'}").is_err());
        assert!(
            parse_npy_header("{'descr': '<f4', 'fortran_order': False, 'shape': (a, 2)}").is_err()
        );
    }

    fn write_bytes(d: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn malformed_vol_files_are_named_errors() {
        let d = tmp_dir("bad-vol");
        let good = vol_bytes(&sample_grid());

        let p = write_bytes(&d, "short.vol", &good[..20]);
        let e = read_vol(&p).unwrap_err();
        assert!(
            matches!(
                e,
                IoError::Truncated {
                    expected: 48,
                    found: 20,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("short.vol"));

        let mut bad = good.clone();
        bad[0] = b'X';
        let p = write_bytes(&d, "magic.vol", &bad);
        assert!(matches!(read_vol(&p), Err(IoError::BadMagic { .. })));

        let mut bad = good.clone();
        bad[3] = 2;
        let p = write_bytes(&d, "version.vol", &bad);
        assert!(matches!(
            read_vol(&p),
            Err(IoError::UnsupportedVersion { version: 2, .. })
        ));

        let mut bad = good.clone();
        bad[4..8].copy_from_slice(&3i32.to_le_bytes());
        let p = write_bytes(&d, "enc.vol", &bad);
        let e = read_vol(&p).unwrap_err();
        assert!(e.to_string().contains("uint8"), "{e}");

        let mut bad = good.clone();
        bad[20..24].copy_from_slice(&3i32.to_le_bytes());
        let p = write_bytes(&d, "chan.vol", &bad);
        assert!(matches!(
            read_vol(&p),
            Err(IoError::UnsupportedChannels { channels: 3, .. })
        ));

        let p = write_bytes(&d, "data.vol", &good[..good.len() - 4]);
        assert!(matches!(read_vol(&p), Err(IoError::Truncated { .. })));

        let mut long = good.clone();
        long.extend_from_slice(&[0; 8]);
        let p = write_bytes(&d, "long.vol", &long);
        assert!(matches!(
            read_vol(&p),
            Err(IoError::TrailingBytes { extra: 8, .. })
        ));

        // A header that claims a huge grid must not allocate it: the file cannot hold it.
        let mut huge = good[..48].to_vec();
        huge[8..12].copy_from_slice(&i32::MAX.to_le_bytes());
        huge[12..16].copy_from_slice(&i32::MAX.to_le_bytes());
        let p = write_bytes(&d, "huge.vol", &huge);
        assert!(matches!(
            read_vol(&p),
            Err(IoError::Truncated { found: 48, .. })
        ));
        let mut lying = good[..48].to_vec();
        lying[8..12].copy_from_slice(&1000i32.to_le_bytes());
        let p = write_bytes(&d, "lying.vol", &lying);
        assert!(matches!(read_vol(&p), Err(IoError::Truncated { .. })));

        let mut neg = good.clone();
        neg[12..16].copy_from_slice(&(-2i32).to_le_bytes());
        let p = write_bytes(&d, "negres.vol", &neg);
        assert!(matches!(read_vol(&p), Err(IoError::BadResolution { .. })));

        for (name, value) in [("nan.vol", f32::NAN), ("neg.vol", -1.0)] {
            let mut bad = good.clone();
            bad[48 + 8..48 + 12].copy_from_slice(&value.to_le_bytes());
            let p = write_bytes(&d, name, &bad);
            let e = read_vol(&p).unwrap_err();
            assert!(invalid_at(&e, [2, 0, 0]), "{e}");
        }

        let mut bad = good.clone();
        bad[36..40].copy_from_slice(&(-5.0f32).to_le_bytes());
        let p = write_bytes(&d, "bounds.vol", &bad);
        assert!(matches!(
            read_vol(&p),
            Err(IoError::Grid {
                source: GridError::InvalidBounds { .. },
                ..
            })
        ));

        assert!(matches!(
            read_vol(&d.join("missing.vol")),
            Err(IoError::Read { .. })
        ));
        assert!(matches!(
            read_grid(&d.join("x.raw"), None),
            Err(IoError::UnknownExtension { .. })
        ));
    }

    #[test]
    fn malformed_npy_files_are_named_errors() {
        let d = tmp_dir("bad-npy");
        let g = sample_grid();
        let p = d.join("good.npy");
        write_npy(&p, &g).unwrap();
        let good = std::fs::read(&p).unwrap();

        let p = write_bytes(&d, "short.npy", &good[..good.len() - 1]);
        assert!(matches!(
            read_npy(&p, Bounds::unit()),
            Err(IoError::Truncated { .. })
        ));
        let p = write_bytes(&d, "tiny.npy", &good[..5]);
        assert!(matches!(
            read_npy(&p, Bounds::unit()),
            Err(IoError::Truncated { .. })
        ));
        let p = write_bytes(&d, "header.npy", &good[..40]);
        assert!(matches!(
            read_npy(&p, Bounds::unit()),
            Err(IoError::Truncated { .. })
        ));

        let mut bad = good.clone();
        let at = bad.windows(3).position(|w| w == b"<f4").unwrap();
        bad[at..at + 3].copy_from_slice(b">f4");
        let p = write_bytes(&d, "be.npy", &bad);
        let e = read_npy(&p, Bounds::unit()).unwrap_err();
        assert!(e.to_string().contains(">f4"), "{e}");

        let mut bad = good.clone();
        bad[1] = b'X';
        let p = write_bytes(&d, "magic.npy", &bad);
        assert!(matches!(
            read_npy(&p, Bounds::unit()),
            Err(IoError::BadMagic { .. })
        ));

        let mut bad = good.clone();
        let at = bad.windows(5).position(|w| w == b"False").unwrap();
        bad[at..at + 5].copy_from_slice(b"True ");
        let p = write_bytes(&d, "fortran.npy", &bad);
        assert!(matches!(
            read_npy(&p, Bounds::unit()),
            Err(IoError::NpyHeader { .. })
        ));

        let mut bad = good.clone();
        let n = bad.len();
        bad[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
        let p = write_bytes(&d, "nan.npy", &bad);
        assert!(matches!(
            read_npy(&p, Bounds::unit()),
            Err(IoError::Grid {
                source: GridError::InvalidSigma {
                    voxel: [2, 1, 4],
                    ..
                },
                ..
            })
        ));
    }

    /// Header texts and whether NumPy 2.4 accepts them (`np.load` of each, run once by hand): the
    /// parser must agree, in both directions.
    #[test]
    fn npy_headers_are_accepted_exactly_where_numpy_accepts_them() {
        let cases = [
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), }",
                true,
            ),
            (
                "{\"descr\": \"<f4\", \"fortran_order\": False, \"shape\": (2, 3, 4)}",
                true,
            ),
            (
                "{'descr':'<f4','fortran_order':False,'shape':(2,3,4)}",
                true,
            ),
            (
                "{'descr': '<f4',\n 'fortran_order': False,\n 'shape': (2, 3, 4)}",
                true,
            ),
            (
                "{'descr': '>f4', 'fortran_order': False, 'shape': (2, 3, 4), 'descr': '<f4'}",
                true,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2L, 3, 4)}",
                true,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), 'x': 1}",
                false,
            ),
            ("{'descr': '<f4', 'shape': (2, 3, 4)}", false),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': [2, 3, 4]}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (24)}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (-2, 3, 4)}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2.0, 3, 4)}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': 0, 'shape': (2, 3, 4)}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4)}\0",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4)} xx",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (02, 3, 4)}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (True, 3, 4)}",
                false,
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), 'shapex': (1,)}",
                false,
            ),
        ];
        for (header, numpy_accepts) in cases {
            let parsed = parse_npy_header(header);
            assert_eq!(parsed.is_ok(), numpy_accepts, "{header:?}: {parsed:?}");
            if let Ok((descr, fortran, shape)) = parsed {
                assert_eq!(
                    (descr.as_str(), fortran, shape),
                    ("<f4", false, vec![2, 3, 4])
                );
            }
        }
        // One-axis and empty shapes, and `_` separators, as Python writes them.
        let one = parse_npy_header("{'descr': '<f8', 'fortran_order': True, 'shape': (1_000,)}");
        assert_eq!(one.unwrap(), ("<f8".to_owned(), true, vec![1000]));
        let scalar = parse_npy_header("{'descr': '<f4', 'fortran_order': False, 'shape': ()}");
        assert_eq!(scalar.unwrap().2, Vec::<u64>::new());
    }

    #[test]
    fn summaries_stream_what_reading_finds_and_refuse_what_reading_refuses() {
        let d = tmp_dir("summary");
        let g = sample_grid();
        for name in ["s.vol", "s.npy"] {
            let p = d.join(name);
            write_grid(&p, &g).unwrap();
            let bounds = (name == "s.npy").then_some(g.bounds());
            assert_eq!(summarise(&p, bounds, None).unwrap(), GridSummary::of(&g));
        }
        let mut bad = vol_bytes(&g);
        bad[48 + 8..48 + 12].copy_from_slice(&f32::NAN.to_le_bytes());
        let p = write_bytes(&d, "nan.vol", &bad);
        let (a, b) = (
            read_vol(&p).unwrap_err(),
            summarise(&p, None, None).unwrap_err(),
        );
        assert_eq!(a.to_string(), b.to_string());
        let p = write_bytes(&d, "short.vol", &vol_bytes(&g)[..60]);
        assert!(matches!(
            summarise(&p, None, None),
            Err(IoError::Truncated { .. })
        ));
    }

    #[test]
    fn slices_write_the_grid_that_from_fn_builds() {
        let d = tmp_dir("slices");
        let b = Bounds::new(DVec3::new(-1.0, 0.0, 2.0), DVec3::new(2.0, 1.0, 4.0)).unwrap();
        let f = |[x, y, z]: [usize; 3]| (x * 100 + y * 10 + z) as f32;
        let want = VoxelGrid::from_fn([3, 4, 5], b, f).unwrap();
        for name in ["w.vol", "w.npy"] {
            let p = d.join(name);
            let summary = write_grid_slices(&p, [3, 4, 5], b, |z, out| {
                for (i, v) in out.iter_mut().enumerate() {
                    *v = f([i % 3, i / 3, z]);
                }
            })
            .unwrap();
            assert_eq!(summary, GridSummary::of(&want));
            assert_eq!(read_grid(&p, Some(b)).unwrap(), want);
        }
        // An invalid value is an error naming the voxel, and nothing is left behind.
        let p = d.join("bad.vol");
        let e = write_grid_slices(&p, [2, 2, 2], b, |z, out| {
            out.fill(if z == 1 { -1.0 } else { 0.0 })
        })
        .unwrap_err();
        assert!(
            matches!(
                e,
                IoError::Grid {
                    source: GridError::InvalidSigma {
                        voxel: [0, 0, 1],
                        ..
                    },
                    ..
                }
            ),
            "{e}"
        );
        assert!(!p.exists());
    }
}
