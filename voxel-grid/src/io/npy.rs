//! NumPy `.npy` arrays: grids `[z, y, x]` and matrices of rays and results (see [`super`]).

use super::{IoError, check_length, grid_err, open_with_len, read_exact, read_f32s, write_f32s};
use crate::files::write_atomically;
use crate::{Bounds, VoxelGrid, checked_voxel_count};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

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
    let (mut file, resolution) = open_npy_grid(path)?;
    let count = checked_voxel_count(resolution).map_err(grid_err(path))?;
    let sigma_t = read_f32s(&mut file, count, path)?;
    VoxelGrid::new(resolution, bounds, sigma_t).map_err(grid_err(path))
}

/// Opens a `.npy` grid, checks its header and length, and leaves it at the first voxel.
pub(super) fn open_npy_grid(path: &Path) -> Result<(File, [usize; 3]), IoError> {
    let npy = open_npy(path)?;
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
    if resolution.contains(&0) {
        return Err(grid_err(path)(crate::GridError::ZeroResolution {
            resolution,
        }));
    }
    // Any size the file holds: the dense reader checks MAX_VOXELS, the sparse one its bricks.
    let count = shape.iter().fold(1u64, |a, &n| a.saturating_mul(n));
    check_length(
        path,
        "the voxel data the header declares",
        npy.data_start.saturating_add(count.saturating_mul(4)),
        npy.len,
    )?;
    Ok((npy.file, resolution))
}

/// The most values [`read_npy_matrix`] accepts (2³⁰, 8 GiB as f64).
pub const MAX_NPY_VALUES: u64 = 1 << 30;

/// Reads a 2D `.npy` array of little-endian `f32` or `f64` (C order) as `(rows, values)`,
/// values row-major in f64, checking the column count against `columns`.
pub fn read_npy_matrix(path: &Path, columns: usize) -> Result<(usize, Vec<f64>), IoError> {
    let (rows, _, values) = read_npy_matrix_of(path, &[columns])?;
    Ok((rows, values))
}

/// [`read_npy_matrix`] for an array of any of the column counts `columns` (at least one), as
/// `(rows, columns, values)`.
pub fn read_npy_matrix_of(
    path: &Path,
    columns: &[usize],
) -> Result<(usize, usize, Vec<f64>), IoError> {
    let mut npy = open_npy(path)?;
    let wanted = columns
        .iter()
        .map(|c| format!("[n, {c}]"))
        .collect::<Vec<_>>()
        .join(" or ");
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
        return Err(header_err(format!("shape {:?} is not {wanted}", npy.shape)));
    };
    if !columns.iter().any(|&c| c as u64 == cols) {
        return Err(header_err(format!("shape {:?} is not {wanted}", npy.shape)));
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
    crate::budget::check_items::<f64>("the array", count as u128).map_err(|source| {
        IoError::Memory {
            path: path.to_owned(),
            source,
        }
    })?;
    let count = count as usize;
    let width = width as usize;
    let mut values = Vec::with_capacity(count);
    let mut bytes = vec![0u8; (1 << 20).min(width * count)];
    while values.len() < count {
        let n = (count - values.len()).min(bytes.len() / width);
        read_exact(&mut npy.file, &mut bytes[..width * n], path)?;
        let piece = &bytes[..width * n];
        if width == 4 {
            values.extend(
                piece
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64),
            );
        } else {
            values.extend(
                piece
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])),
            );
        }
    }
    Ok((rows as usize, cols as usize, values))
}

/// Writes an `.npy` file of dtype `descr` and `shape` whose data `values` writes, atomically.
fn write_npy_with(
    path: &Path,
    descr: &str,
    shape: &[usize],
    values: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), IoError> {
    Ok(write_atomically(path, |w| {
        w.write_all(&npy_header_of(descr, shape))?;
        values(w)
    })?)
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
    write_npy_with(path, "<f4", &[rows, columns], |w| write_f32s(w, values))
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

/// Parses the Python-literal header dict: `{'descr': '<f4', 'fortran_order': False, 'shape': (z, y, x), }`,
/// as NumPy's reader does (`ast.literal_eval`, then exactly the keys `descr`, `fortran_order` and
/// `shape`): any spacing and a trailing comma, single or double quotes, a tuple of non-negative
/// integers (`(n,)`, `()`, `_` separators, Python 2's `L` suffix), `True`/`False`; later duplicate
/// keys win. Anything else — another key, a missing one, a list for a shape, a NUL byte — is an
/// error, as it is for NumPy.
pub(super) fn parse_npy_header(header: &str) -> Result<(String, bool, Vec<u64>), String> {
    #[derive(Debug, Clone, PartialEq)]
    enum Value {
        Str(String),
        Bool(bool),
        Int(u64),
        Tuple(Vec<u64>),
    }
    struct Parser<'a> {
        rest: &'a str,
    }
    impl<'a> Parser<'a> {
        fn skip_space(&mut self) {
            self.rest = self
                .rest
                .trim_start_matches([' ', '\t', '\n', '\r', '\x0c']);
        }
        fn eat(&mut self, c: char) -> bool {
            self.skip_space();
            match self.rest.strip_prefix(c) {
                Some(r) => {
                    self.rest = r;
                    true
                }
                None => false,
            }
        }
        fn expect(&mut self, c: char) -> Result<(), String> {
            if self.eat(c) {
                Ok(())
            } else {
                Err(format!("expected '{c}' at {:?}", self.snippet()))
            }
        }
        fn snippet(&self) -> String {
            self.rest.chars().take(24).collect()
        }
        fn string(&mut self) -> Result<String, String> {
            self.skip_space();
            let quote = match self.rest.chars().next() {
                Some(q @ ('\'' | '"')) => q,
                _ => return Err(format!("expected a quoted string at {:?}", self.snippet())),
            };
            let body = &self.rest[1..];
            let end = body
                .find(quote)
                .ok_or_else(|| "a string is not closed".to_owned())?;
            let text = &body[..end];
            if text.contains(['\\', '\n']) {
                return Err(format!("string {text:?} has an escape or a line break"));
            }
            self.rest = &body[end + 1..];
            Ok(text.to_owned())
        }
        fn integer(&mut self) -> Result<u64, String> {
            self.skip_space();
            let digits: &str = {
                let end = self
                    .rest
                    .find(|c: char| !(c.is_ascii_digit() || c == '_'))
                    .unwrap_or(self.rest.len());
                &self.rest[..end]
            };
            // Python's integer literal: digits with single `_` between them, no leading zeros
            // (but for zero itself).
            let malformed = digits.is_empty()
                || digits.starts_with('_')
                || digits.ends_with('_')
                || digits.contains("__");
            let leading_zero = digits.len() > 1
                && digits.starts_with('0')
                && !digits.trim_matches(['0', '_']).is_empty();
            let valid = !malformed && !leading_zero;
            if !valid {
                return Err(format!(
                    "shape entry {:?} is not a non-negative integer",
                    self.snippet()
                ));
            }
            self.rest = &self.rest[digits.len()..];
            if let Some(r) = self.rest.strip_prefix(['L', 'l']) {
                self.rest = r;
            }
            digits
                .replace('_', "")
                .parse::<u64>()
                .map_err(|_| format!("shape entry {digits} is too large"))
        }
        fn value(&mut self) -> Result<Value, String> {
            self.skip_space();
            if self.rest.starts_with(['\'', '"']) {
                return Ok(Value::Str(self.string()?));
            }
            for (word, b) in [("True", true), ("False", false)] {
                if let Some(r) = self.rest.strip_prefix(word)
                    && !r.starts_with(|c: char| c.is_alphanumeric() || c == '_')
                {
                    self.rest = r;
                    return Ok(Value::Bool(b));
                }
            }
            if self.eat('(') {
                let mut items = Vec::new();
                let mut trailing_comma = false;
                while !self.eat(')') {
                    items.push(self.integer()?);
                    trailing_comma = self.eat(',');
                    if !trailing_comma {
                        self.expect(')')?;
                        break;
                    }
                }
                // `(n)` is the integer n, not a tuple: NumPy rejects it as a shape.
                if items.len() == 1 && !trailing_comma {
                    return Err("shape (n) is not a tuple; a one-axis shape is (n,)".to_owned());
                }
                return Ok(Value::Tuple(items));
            }
            if self.rest.starts_with(|c: char| c.is_ascii_digit()) {
                return Ok(Value::Int(self.integer()?));
            }
            Err(format!("unexpected value at {:?}", self.snippet()))
        }
    }
    if header.contains('\0') {
        return Err("the header contains a NUL byte".to_owned());
    }
    let mut p = Parser { rest: header };
    p.expect('{')?;
    let mut entries: Vec<(String, Value)> = Vec::new();
    while !p.eat('}') {
        let key = p.string()?;
        p.expect(':')?;
        let value = p.value()?;
        entries.retain(|(k, _)| *k != key);
        entries.push((key, value));
        if !p.eat(',') {
            p.expect('}')?;
            break;
        }
    }
    p.skip_space();
    if !p.rest.is_empty() {
        return Err(format!("unexpected text after the dict: {:?}", p.snippet()));
    }
    let mut keys: Vec<&str> = entries.iter().map(|(k, _)| k.as_str()).collect();
    keys.sort_unstable();
    if keys != ["descr", "fortran_order", "shape"] {
        return Err(format!(
            "the keys are {keys:?}; a .npy header has exactly 'descr', 'fortran_order' and 'shape'"
        ));
    }
    let get = |key: &str| &entries.iter().find(|(k, _)| k == key).expect("checked").1;
    let Value::Str(descr) = get("descr").clone() else {
        return Err("descr is not a string".to_owned());
    };
    let Value::Bool(fortran) = *get("fortran_order") else {
        return Err("fortran_order is neither True nor False".to_owned());
    };
    let Value::Tuple(shape) = get("shape").clone() else {
        return Err("shape is not a tuple of integers".to_owned());
    };
    Ok((descr, fortran, shape))
}

/// The `.npy` (version 1.0) header for an `f32` array of `shape`, padded so data starts on a
/// 64-byte boundary.
pub fn npy_header(shape: &[usize]) -> Vec<u8> {
    npy_header_of("<f4", shape)
}

/// The `.npy` (version 1.0) header for an array of dtype `descr` and `shape`.
pub(super) fn npy_header_of(descr: &str, shape: &[usize]) -> Vec<u8> {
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
        write_f32s(w, grid.sigma_t())
    })
}
