//! Reading and writing grids: Mitsuba 3 `.vol` and NumPy `.npy`.
//!
//! Readers are strict because every number downstream trusts the grid: the header is checked, the
//! file length is compared with what the header promises *before* any voxel buffer is allocated,
//! trailing bytes are an error as well as missing ones, and σ_t goes through [`VoxelGrid::new`]'s
//! validation. Every error names the file. Writers go through [`write_atomically`]: a temporary
//! file in the same directory, renamed into place only once complete, so an interrupted run never
//! leaves a half-written grid that looks finished.
//!
//! `.vol` (little endian): `b"VOL"`, version byte 3, `i32` encoding (1 = float32), `i32` xres, yres,
//! zres, `i32` channels (1), six `f32` bounds `xmin ymin zmin xmax ymax zmax`, then `f32` data at
//! `(z·yres + y)·xres + x`.
//!
//! `.npy`: little-endian `f32` (`'<f4'`), C order, shape `[z, y, x]`, format version 1.0 (2.0 and
//! 3.0 are read too). The format has no bounds: readers take them as an argument (the unit cube by
//! default, see [`read_grid`]).

use crate::{Bounds, GridError, VoxelGrid, checked_voxel_count};
use glam::Vec3;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// Errors from reading or writing grid files. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("cannot read '{path}': {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write '{path}': {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("'{path}' is not a grid file this tool knows: use a .vol or .npy extension")]
    UnknownExtension { path: PathBuf },
    #[error("'{path}' is truncated: {what} needs {expected} bytes but the file has {found}")]
    Truncated {
        path: PathBuf,
        what: &'static str,
        expected: u64,
        found: u64,
    },
    #[error(
        "'{path}' has {extra} bytes after the voxel data the header describes ({expected} bytes expected in all)"
    )]
    TrailingBytes {
        path: PathBuf,
        expected: u64,
        extra: u64,
    },
    #[error("'{path}' is not a {format} file: it starts with {found:?}")]
    BadMagic {
        path: PathBuf,
        format: &'static str,
        found: Vec<u8>,
    },
    #[error(
        "'{path}' has {format} version {version}, which is not supported (expected {supported})"
    )]
    UnsupportedVersion {
        path: PathBuf,
        format: &'static str,
        version: u32,
        supported: &'static str,
    },
    #[error(
        "'{path}' uses .vol encoding {encoding} ({name}); only encoding 1 (float32) is supported"
    )]
    UnsupportedEncoding {
        path: PathBuf,
        encoding: i32,
        name: &'static str,
    },
    #[error("'{path}' has {channels} channels; a σ_t grid has exactly 1")]
    UnsupportedChannels { path: PathBuf, channels: i32 },
    #[error("'{path}' declares resolution {resolution:?}: every axis must be at least 1")]
    BadResolution { path: PathBuf, resolution: [i64; 3] },
    #[error("'{path}' has a malformed .npy header: {reason}")]
    NpyHeader { path: PathBuf, reason: String },
    #[error("'{path}' holds an invalid grid: {source}")]
    Grid { path: PathBuf, source: GridError },
}

/// Mitsuba's names for the `.vol` encodings, for error messages.
fn vol_encoding_name(encoding: i32) -> &'static str {
    match encoding {
        1 => "float32",
        2 => "float16",
        3 => "uint8",
        4 => "quantized",
        _ => "unknown",
    }
}

/// Bytes in a `.vol` header.
pub const VOL_HEADER_BYTES: u64 = 48;

/// The grid file formats voxtau reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridFormat {
    /// Mitsuba 3 binary `.vol`: carries its bounds.
    Vol,
    /// NumPy `.npy`, `f32` `[z, y, x]`: bounds are given separately.
    Npy,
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
            _ => Err(IoError::UnknownExtension {
                path: path.to_owned(),
            }),
        }
    }
}

/// Reads a `.vol` or `.npy` grid, chosen by extension. `.npy` files take `npy_bounds`
/// (the unit cube when `None`); `.vol` files carry their own.
pub fn read_grid(path: &Path, npy_bounds: Option<Bounds>) -> Result<VoxelGrid, IoError> {
    match GridFormat::from_path(path)? {
        GridFormat::Vol => read_vol(path),
        GridFormat::Npy => read_npy(path, npy_bounds.unwrap_or_else(Bounds::unit)),
    }
}

/// Writes a `.vol` or `.npy` grid, chosen by extension, atomically. `.npy` drops the bounds.
pub fn write_grid(path: &Path, grid: &VoxelGrid) -> Result<(), IoError> {
    match GridFormat::from_path(path)? {
        GridFormat::Vol => write_vol(path, grid),
        GridFormat::Npy => write_npy(path, grid),
    }
}

/// Opens a file and returns it with its length in bytes.
fn open_with_len(path: &Path) -> Result<(File, u64), IoError> {
    let read_err = |source| IoError::Read {
        path: path.to_owned(),
        source,
    };
    let file = File::open(path).map_err(read_err)?;
    let len = file.metadata().map_err(read_err)?.len();
    Ok((file, len))
}

/// Reads exactly `buf.len()` bytes.
fn read_exact(file: &mut File, buf: &mut [u8], path: &Path) -> Result<(), IoError> {
    file.read_exact(buf).map_err(|source| IoError::Read {
        path: path.to_owned(),
        source,
    })
}

/// Checks that a file of `found` bytes holds exactly `expected` bytes.
fn check_length(path: &Path, what: &'static str, expected: u64, found: u64) -> Result<(), IoError> {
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

/// Reads `count` little-endian `f32` values from the file's current position.
fn read_f32s(file: &mut File, count: usize, path: &Path) -> Result<Vec<f32>, IoError> {
    let mut bytes = vec![0u8; count * 4];
    read_exact(file, &mut bytes, path)?;
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

fn grid_err(path: &Path) -> impl FnOnce(GridError) -> IoError + '_ {
    move |source| IoError::Grid {
        path: path.to_owned(),
        source,
    }
}

/// Reads a Mitsuba 3 `.vol` grid (float32, one channel), bounds from the header.
pub fn read_vol(path: &Path) -> Result<VoxelGrid, IoError> {
    let (mut file, len) = open_with_len(path)?;
    if len < VOL_HEADER_BYTES {
        // Name the magic first if even that is wrong: a short file of another kind.
        let mut start = vec![0u8; len.min(3) as usize];
        read_exact(&mut file, &mut start, path)?;
        if start.as_slice() != &b"VOL"[..start.len()] {
            return Err(IoError::BadMagic {
                path: path.to_owned(),
                format: "Mitsuba .vol",
                found: start,
            });
        }
        return Err(IoError::Truncated {
            path: path.to_owned(),
            what: "the .vol header",
            expected: VOL_HEADER_BYTES,
            found: len,
        });
    }
    let mut header = [0u8; VOL_HEADER_BYTES as usize];
    read_exact(&mut file, &mut header, path)?;
    if &header[0..3] != b"VOL" {
        return Err(IoError::BadMagic {
            path: path.to_owned(),
            format: "Mitsuba .vol",
            found: header[0..3].to_vec(),
        });
    }
    if header[3] != 3 {
        return Err(IoError::UnsupportedVersion {
            path: path.to_owned(),
            format: ".vol",
            version: header[3] as u32,
            supported: "3",
        });
    }
    let i32_at =
        |o: usize| i32::from_le_bytes([header[o], header[o + 1], header[o + 2], header[o + 3]]);
    let f32_at =
        |o: usize| f32::from_le_bytes([header[o], header[o + 1], header[o + 2], header[o + 3]]);
    let encoding = i32_at(4);
    if encoding != 1 {
        return Err(IoError::UnsupportedEncoding {
            path: path.to_owned(),
            encoding,
            name: vol_encoding_name(encoding),
        });
    }
    let declared = [i32_at(8) as i64, i32_at(12) as i64, i32_at(16) as i64];
    if declared.iter().any(|&n| n < 1) {
        return Err(IoError::BadResolution {
            path: path.to_owned(),
            resolution: declared,
        });
    }
    let channels = i32_at(20);
    if channels != 1 {
        return Err(IoError::UnsupportedChannels {
            path: path.to_owned(),
            channels,
        });
    }
    let resolution = declared.map(|n| n as usize);
    let count = checked_voxel_count(resolution).map_err(grid_err(path))?;
    check_length(
        path,
        "the voxel data the header declares",
        VOL_HEADER_BYTES + 4 * count as u64,
        len,
    )?;
    let min = Vec3::new(f32_at(24), f32_at(28), f32_at(32));
    let max = Vec3::new(f32_at(36), f32_at(40), f32_at(44));
    let bounds = Bounds::new(min, max).map_err(grid_err(path))?;
    let sigma_t = read_f32s(&mut file, count, path)?;
    VoxelGrid::new(resolution, bounds, sigma_t).map_err(grid_err(path))
}

/// The `.vol` bytes of a grid.
pub fn vol_bytes(grid: &VoxelGrid) -> Vec<u8> {
    let mut out = Vec::with_capacity(VOL_HEADER_BYTES as usize + 4 * grid.voxel_count());
    out.extend_from_slice(b"VOL");
    out.push(3);
    out.extend_from_slice(&1i32.to_le_bytes());
    for n in grid.resolution() {
        out.extend_from_slice(&(n as i32).to_le_bytes());
    }
    out.extend_from_slice(&1i32.to_le_bytes());
    let b = grid.bounds();
    for v in b.min().to_array().into_iter().chain(b.max().to_array()) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for s in grid.sigma_t() {
        out.extend_from_slice(&s.to_le_bytes());
    }
    out
}

/// Writes a Mitsuba 3 `.vol` grid (float32, one channel), atomically.
pub fn write_vol(path: &Path, grid: &VoxelGrid) -> Result<(), IoError> {
    // Resolutions above i32::MAX cannot occur: MAX_VOXELS bounds every axis.
    write_atomically(path, |w| w.write_all(&vol_bytes(grid)))
}

/// The parsed preamble and header of a `.npy` file, positioned at the start of the data.
struct NpyHeader {
    file: File,
    len: u64,
    data_start: u64,
    descr: String,
    shape: Vec<u64>,
}

/// Opens a `.npy` file and parses its header; rejects Fortran order.
fn open_npy(path: &Path) -> Result<NpyHeader, IoError> {
    let (mut file, len) = open_with_len(path)?;
    let header_err = |reason: String| IoError::NpyHeader {
        path: path.to_owned(),
        reason,
    };
    let truncated = |what: &'static str, expected: u64| IoError::Truncated {
        path: path.to_owned(),
        what,
        expected,
        found: len,
    };
    if len < 8 {
        let mut start = vec![0u8; len as usize];
        read_exact(&mut file, &mut start, path)?;
        if start.as_slice() != &b"\x93NUMPY"[..start.len().min(6)] {
            return Err(IoError::BadMagic {
                path: path.to_owned(),
                format: "NumPy .npy",
                found: start,
            });
        }
        return Err(truncated("the .npy preamble", 10));
    }
    let mut preamble = [0u8; 8];
    read_exact(&mut file, &mut preamble, path)?;
    if &preamble[0..6] != b"\x93NUMPY" {
        return Err(IoError::BadMagic {
            path: path.to_owned(),
            format: "NumPy .npy",
            found: preamble[0..6].to_vec(),
        });
    }
    let len_bytes: u64 = match preamble[6] {
        1 => 2,
        2 | 3 => 4,
        v => {
            return Err(IoError::UnsupportedVersion {
                path: path.to_owned(),
                format: ".npy",
                version: v as u32,
                supported: "1.0, 2.0 or 3.0",
            });
        }
    };
    if len < 8 + len_bytes {
        return Err(truncated("the .npy preamble", 8 + len_bytes));
    }
    let mut b = [0u8; 4];
    read_exact(&mut file, &mut b[..len_bytes as usize], path)?;
    let header_len = u32::from_le_bytes(b) as u64;
    let data_start = 8 + len_bytes + header_len;
    if len < data_start {
        return Err(truncated("the .npy header", data_start));
    }
    if header_len > 1 << 20 {
        return Err(header_err(format!("header length {header_len} is absurd")));
    }
    let mut header = vec![0u8; header_len as usize];
    read_exact(&mut file, &mut header, path)?;
    let header =
        String::from_utf8(header).map_err(|_| header_err("the header is not text".to_owned()))?;
    let (descr, fortran, shape) = parse_npy_header(&header).map_err(header_err)?;
    if fortran {
        return Err(header_err(
            "fortran_order is True; only C order is supported".to_owned(),
        ));
    }
    Ok(NpyHeader {
        file,
        len,
        data_start,
        descr,
        shape,
    })
}

/// Reads a NumPy `.npy` grid: little-endian `f32`, C order, shape `[z, y, x]`, over `bounds`.
pub fn read_npy(path: &Path, bounds: Bounds) -> Result<VoxelGrid, IoError> {
    let mut npy = open_npy(path)?;
    let header_err = |reason: String| IoError::NpyHeader {
        path: path.to_owned(),
        reason,
    };
    if npy.descr != "<f4" {
        return Err(header_err(format!(
            "dtype '{}' is not supported; a σ_t grid is little-endian float32 ('<f4')",
            npy.descr
        )));
    }
    let shape = &npy.shape;
    if shape.len() != 3 {
        return Err(header_err(format!(
            "shape {shape:?} has {} axes; a grid is [z, y, x]",
            shape.len()
        )));
    }
    let as_usize = |n: u64| usize::try_from(n).unwrap_or(usize::MAX);
    let resolution = [as_usize(shape[2]), as_usize(shape[1]), as_usize(shape[0])];
    let count = checked_voxel_count(resolution).map_err(grid_err(path))?;
    check_length(
        path,
        "the voxel data the header declares",
        npy.data_start + 4 * count as u64,
        npy.len,
    )?;
    let sigma_t = read_f32s(&mut npy.file, count, path)?;
    VoxelGrid::new(resolution, bounds, sigma_t).map_err(grid_err(path))
}

/// The most values [`read_npy_matrix`] accepts (2³⁰, 8 GiB as f64).
pub const MAX_NPY_VALUES: u64 = 1 << 30;

/// Reads a 2D `.npy` array of little-endian `f32` or `f64` (C order) as `(rows, columns, values)`,
/// values row-major in f64, checking the column count against `columns`.
pub fn read_npy_matrix(path: &Path, columns: usize) -> Result<(usize, Vec<f64>), IoError> {
    let mut npy = open_npy(path)?;
    let header_err = |reason: String| IoError::NpyHeader {
        path: path.to_owned(),
        reason,
    };
    let width: u64 = match npy.descr.as_str() {
        "<f4" => 4,
        "<f8" => 8,
        other => {
            return Err(header_err(format!(
                "dtype '{other}' is not supported; use little-endian float32 ('<f4') or float64 ('<f8')"
            )));
        }
    };
    let [rows, cols] = npy.shape[..] else {
        return Err(header_err(format!(
            "shape {:?} is not [n, {columns}]",
            npy.shape
        )));
    };
    if cols != columns as u64 {
        return Err(header_err(format!(
            "shape {:?} is not [n, {columns}]",
            npy.shape
        )));
    }
    let count = rows.saturating_mul(cols);
    if count > MAX_NPY_VALUES {
        return Err(header_err(format!(
            "{count} values are more than the limit of {MAX_NPY_VALUES}"
        )));
    }
    check_length(
        path,
        "the array data the header declares",
        npy.data_start + width * count,
        npy.len,
    )?;
    let mut bytes = vec![0u8; (width * count) as usize];
    read_exact(&mut npy.file, &mut bytes, path)?;
    let values = if width == 4 {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect()
    } else {
        bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    Ok((rows as usize, values))
}

/// Writes an `.npy` file of dtype `descr` and `shape` whose data `values` writes, atomically.
fn write_npy_with(
    path: &Path,
    descr: &str,
    shape: &[usize],
    values: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), IoError> {
    write_atomically(path, |w| {
        w.write_all(&npy_header_of(descr, shape))?;
        values(w)
    })
}

/// Writes a 2D `.npy` array of little-endian `f32` (`'<f4'`), `rows × columns`, atomically.
pub fn write_npy_matrix_f32(
    path: &Path,
    rows: usize,
    columns: usize,
    values: &[f32],
) -> Result<(), IoError> {
    assert_eq!(
        values.len(),
        rows * columns,
        "a matrix of {rows} × {columns} values"
    );
    write_npy_with(path, "<f4", &[rows, columns], |w| {
        values
            .iter()
            .try_for_each(|v| w.write_all(&v.to_le_bytes()))
    })
}

/// Writes a 2D `.npy` array of little-endian `f64` (`'<f8'`), `rows × columns`, atomically.
pub fn write_npy_matrix_f64(
    path: &Path,
    rows: usize,
    columns: usize,
    values: &[f64],
) -> Result<(), IoError> {
    assert_eq!(
        values.len(),
        rows * columns,
        "a matrix of {rows} × {columns} values"
    );
    write_npy_with(path, "<f8", &[rows, columns], |w| {
        values
            .iter()
            .try_for_each(|v| w.write_all(&v.to_le_bytes()))
    })
}

/// Parses the Python-literal header dict: `{'descr': '<f4', 'fortran_order': False, 'shape': (z, y, x), }`.
fn parse_npy_header(header: &str) -> Result<(String, bool, Vec<u64>), String> {
    let body = header.trim_end_matches(['\n', ' ', '\0']).trim();
    let body = body
        .strip_prefix('{')
        .and_then(|b| b.strip_suffix('}'))
        .ok_or_else(|| format!("expected a {{...}} dict, found {body:?}"))?;
    let value_of = |key: &str| -> Result<&str, String> {
        let pat = format!("'{key}'");
        let at = body
            .find(&pat)
            .ok_or_else(|| format!("the key '{key}' is missing"))?;
        let rest = body[at + pat.len()..].trim_start();
        rest.strip_prefix(':')
            .map(str::trim_start)
            .ok_or_else(|| format!("the key '{key}' has no value"))
    };
    let descr_v = value_of("descr")?;
    let descr = descr_v
        .strip_prefix('\'')
        .and_then(|r| r.split('\'').next())
        .ok_or_else(|| format!("descr is not a string: {descr_v:?}"))?
        .to_owned();
    let fortran_v = value_of("fortran_order")?;
    let fortran = if fortran_v.starts_with("False") {
        false
    } else if fortran_v.starts_with("True") {
        true
    } else {
        return Err(format!(
            "fortran_order is neither True nor False: {fortran_v:?}"
        ));
    };
    let shape_v = value_of("shape")?;
    let inner = shape_v
        .strip_prefix('(')
        .and_then(|r| r.split(')').next())
        .ok_or_else(|| format!("shape is not a tuple: {shape_v:?}"))?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.trim_end_matches('L')
                .parse::<u64>()
                .map_err(|_| format!("shape entry {s:?} is not a non-negative integer"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((descr, fortran, shape))
}

/// The `.npy` (version 1.0) header for an `f32` array of `shape`, padded so data starts on a
/// 64-byte boundary.
pub fn npy_header(shape: &[usize]) -> Vec<u8> {
    npy_header_of("<f4", shape)
}

/// The `.npy` (version 1.0) header for an array of dtype `descr` and `shape`.
fn npy_header_of(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|n| n.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    let unpadded = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    dict.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Writes a NumPy `.npy` grid (`'<f4'`, shape `[z, y, x]`), atomically. The bounds are not stored.
pub fn write_npy(path: &Path, grid: &VoxelGrid) -> Result<(), IoError> {
    let [nx, ny, nz] = grid.resolution();
    write_npy_with(path, "<f4", &[nz, ny, nx], |w| {
        grid.sigma_t()
            .iter()
            .try_for_each(|s| w.write_all(&s.to_le_bytes()))
    })
}

/// Writes a file through a temporary sibling and renames it into place once `write` succeeded and
/// the data reached the disk, so readers see either the old file or the complete new one.
pub fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), IoError> {
    let write_err = |source| IoError::Write {
        path: path.to_owned(),
        source,
    };
    let file_name = path.file_name().ok_or_else(|| {
        write_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path has no file name",
        ))
    })?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".tmp-{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = (|| {
        let mut w = BufWriter::new(File::create(&tmp)?);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(source) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(write_err(source));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("voxel-grid-io-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn sample_grid() -> VoxelGrid {
        let b = Bounds::new(Vec3::new(-1.0, 2.0, 0.5), Vec3::new(3.0, 2.5, 0.75)).unwrap();
        VoxelGrid::from_fn([3, 2, 5], b, |[x, y, z]| {
            (x as f32) * 0.5 + y as f32 * 1e-3 + z as f32 * 7.0
        })
        .unwrap()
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

        // A header that claims a huge grid must not allocate it.
        let mut huge = good[..48].to_vec();
        huge[8..12].copy_from_slice(&i32::MAX.to_le_bytes());
        huge[12..16].copy_from_slice(&i32::MAX.to_le_bytes());
        let p = write_bytes(&d, "huge.vol", &huge);
        assert!(matches!(
            read_vol(&p),
            Err(IoError::Grid {
                source: GridError::TooManyVoxels { .. },
                ..
            })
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
            assert!(
                matches!(
                    e,
                    IoError::Grid {
                        source: GridError::InvalidSigma {
                            voxel: [2, 0, 0],
                            ..
                        },
                        ..
                    }
                ),
                "{e}"
            );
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
}
