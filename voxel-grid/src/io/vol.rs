//! Mitsuba 3 `.vol` grids (see the module docs of [`super`] for the layout).

use super::{IoError, check_length, grid_err, open_with_len, read_exact, read_f32s, write_f32s};
use crate::files::write_atomically;
use crate::{Bounds, VoxelGrid, checked_voxel_count};
use glam::Vec3;
use std::fs::File;
use std::io::Write;
use std::path::Path;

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

/// Reads a Mitsuba 3 `.vol` grid (float32, one channel), bounds from the header.
pub fn read_vol(path: &Path) -> Result<VoxelGrid, IoError> {
    let (mut file, resolution, bounds) = open_vol(path)?;
    let count = checked_voxel_count(resolution).map_err(grid_err(path))?;
    let sigma_t = read_f32s(&mut file, count, path)?;
    VoxelGrid::new(resolution, bounds, sigma_t).map_err(grid_err(path))
}

/// Opens a `.vol` file, checks its header and length, and leaves it at the first voxel.
pub(super) fn open_vol(path: &Path) -> Result<(File, [usize; 3], Bounds), IoError> {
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
    // Any size the file holds: the dense reader checks MAX_VOXELS, the sparse one its bricks.
    let count = declared
        .iter()
        .fold(1u64, |a, &n| a.saturating_mul(n as u64));
    check_length(
        path,
        "the voxel data the header declares",
        count.saturating_mul(4).saturating_add(VOL_HEADER_BYTES),
        len,
    )?;
    let min = Vec3::new(f32_at(24), f32_at(28), f32_at(32));
    let max = Vec3::new(f32_at(36), f32_at(40), f32_at(44));
    let bounds = Bounds::new(min, max).map_err(grid_err(path))?;
    Ok((file, resolution, bounds))
}

/// The largest relative change of a voxel's size that rounding the bounds to the `.vol` header's
/// f32 may make.
pub const VOL_VOXEL_SIZE_TOLERANCE: f64 = 1e-6;

/// The bounds as the `.vol` header's f32 corners, or the error naming the axis whose voxel size
/// f32 cannot hold to [`VOL_VOXEL_SIZE_TOLERANCE`] (a grid far from the origin, say).
pub fn vol_bounds(
    path: &Path,
    resolution: [usize; 3],
    bounds: Bounds,
) -> Result<(Vec3, Vec3), IoError> {
    let (min, max) = (bounds.min().as_vec3(), bounds.max().as_vec3());
    for a in 0..3 {
        let n = resolution[a] as f64;
        let exact = bounds.extent()[a] / n;
        let stored = (max[a] as f64 - min[a] as f64) / n;
        let relative = (stored - exact).abs() / exact;
        // A NaN or infinite f32 extent must refuse too.
        let holds = relative <= VOL_VOXEL_SIZE_TOLERANCE && min.is_finite() && max.is_finite();
        if !holds {
            return Err(IoError::Precision {
                path: path.to_owned(),
                axis: ["x", "y", "z"][a],
                voxel_size: exact,
                stored,
            });
        }
    }
    Ok((min, max))
}

/// The 48-byte `.vol` header of a grid of `resolution` whose corners are `min`, `max` (f32, as
/// [`vol_bounds`] gives them).
pub fn vol_header(resolution: [usize; 3], (min, max): (Vec3, Vec3)) -> Vec<u8> {
    let mut out = Vec::with_capacity(VOL_HEADER_BYTES as usize);
    out.extend_from_slice(b"VOL");
    out.push(3);
    out.extend_from_slice(&1i32.to_le_bytes());
    // Resolutions above i32::MAX cannot occur: MAX_VOXELS bounds every axis.
    for n in resolution {
        out.extend_from_slice(&(n as i32).to_le_bytes());
    }
    out.extend_from_slice(&1i32.to_le_bytes());
    for v in min.to_array().into_iter().chain(max.to_array()) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// The `.vol` bytes of a grid (for tests and small grids; [`write_vol`] streams), with its
/// bounds rounded to f32 whatever they lose.
pub fn vol_bytes(grid: &VoxelGrid) -> Vec<u8> {
    let b = grid.bounds();
    let mut out = vol_header(grid.resolution(), (b.min().as_vec3(), b.max().as_vec3()));
    for s in grid.sigma_t() {
        out.extend_from_slice(&s.to_le_bytes());
    }
    out
}

/// Writes a Mitsuba 3 `.vol` grid (float32, one channel), atomically, streaming the voxels.
///
/// Refuses, before writing anything, a grid whose voxel size the f32 header cannot hold
/// ([`vol_bounds`]).
pub fn write_vol(path: &Path, grid: &VoxelGrid) -> Result<(), IoError> {
    let corners = vol_bounds(path, grid.resolution(), grid.bounds())?;
    Ok(write_atomically(path, |w| {
        w.write_all(&vol_header(grid.resolution(), corners))?;
        write_f32s(w, grid.sigma_t())
    })?)
}
