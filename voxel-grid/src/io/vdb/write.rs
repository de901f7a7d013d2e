//! Writing a grid as an OpenVDB float grid that OpenVDB (and voxtau) read back.
//!
//! The tree holds a leaf for every 8³ block with a voxel of σ_t > 0; those voxels are active,
//! the rest of the grid's extent is the background 0. Values are zip-compressed (zlib, as
//! OpenVDB's `COMPRESS_ZIP`), every node storing all its values. The transform is a uniform scale
//! and a translation, so the grid's voxels must be cubes. Reading the file back gives the grid's
//! active bounding box: the same voxels at the same world positions, without the empty border.

use super::codec::ZIP;
use super::{FLOAT_TREE, LAST_VERSION, LEAF_LOG2, LOWER_LOG2, MAGIC, NO_MASK_AND_ALL_VALS};
use super::{UPPER_LOG2, VdbError};
use crate::VoxelGrid;
use crate::files::write_atomically;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

/// Cubic voxels: the largest relative difference between axes that still counts as equal (the
/// bounds are `f32`).
const CUBIC_TOLERANCE: f64 = 1e-5;

/// Writes `grid` to `path` as a `.vdb` file with one float grid called `name`, atomically.
pub fn write_vdb(path: &Path, grid: &VoxelGrid, name: &str) -> Result<(), super::super::IoError> {
    let bytes = vdb_bytes(grid, name).map_err(|source| super::super::IoError::VdbUnwritable {
        path: path.to_owned(),
        source: Box::new(source),
    })?;
    write_atomically(path, |w| w.write_all(&bytes))?;
    Ok(())
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend(v.to_le_bytes());
}

fn put_string(out: &mut Vec<u8>, s: &str) {
    put_u32(out, s.len() as u32);
    out.extend(s.as_bytes());
}

fn put_mask(out: &mut Vec<u8>, mask: &[u64]) {
    for w in mask {
        out.extend(w.to_le_bytes());
    }
}

/// A node's values: the metadata byte "all values stored", then one zip chunk.
fn put_values(out: &mut Vec<u8>, values: &[f32]) {
    out.push(NO_MASK_AND_ALL_VALS);
    let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    // Writing to a Vec cannot fail.
    let packed = enc
        .write_all(&raw)
        .and_then(|()| enc.finish())
        .unwrap_or_default();
    out.extend((packed.len() as i64).to_le_bytes());
    out.extend(packed);
}

/// The bytes of a `.vdb` file holding `grid`.
pub(crate) fn vdb_bytes(grid: &VoxelGrid, name: &str) -> Result<Vec<u8>, VdbError> {
    let [nx, ny, nz] = grid.resolution();
    let bounds = grid.bounds();
    let (lo, hi) = (bounds.min(), bounds.max());
    let size = [0, 1, 2].map(|i| (hi[i] - lo[i]) / grid.resolution()[i] as f64);
    if size
        .iter()
        .any(|&s| (s - size[0]).abs() > CUBIC_TOLERANCE * size[0])
    {
        return Err(VdbError::NotWritable(format!(
            "its voxels are {size:?} world units, not cubes (an OpenVDB transform voxtau reads \
             is a uniform scale)"
        )));
    }
    if name.is_empty() || name.contains('\u{1e}') {
        return Err(VdbError::NotWritable(format!("grid name {name:?}")));
    }
    let voxel = size[0];
    let sigma = grid.sigma_t();
    let leaf_edge = 1usize << LEAF_LOG2;
    // Leaves with something in them, keyed by their upper node, lower node and own origin
    // (each in x-major order, the order OpenVDB writes children in).
    type Key = (u64, u64, u64);
    let child_key = |o: [usize; 3], log2: u32| -> u64 {
        let dim = |c: usize| ((c >> log2) & ((1 << log2_children(log2)) - 1)) as u64;
        (dim(o[0]) << (2 * log2_children(log2))) | (dim(o[1]) << log2_children(log2)) | dim(o[2])
    };
    // A leaf's value mask and its 512 values.
    type LeafData = (Vec<u64>, Vec<f32>);
    let mut leaves: BTreeMap<([usize; 3], Key), LeafData> = BTreeMap::new();
    for bz in (0..nz).step_by(leaf_edge) {
        for by in (0..ny).step_by(leaf_edge) {
            for bx in (0..nx).step_by(leaf_edge) {
                let mut mask = vec![0u64; 8];
                let mut values = vec![0.0f32; 512];
                for n in 0..512 {
                    let (x, y, z) = (bx + (n >> 6), by + ((n >> 3) & 7), bz + (n & 7));
                    if x < nx && y < ny && z < nz {
                        let v = sigma[(z * ny + y) * nx + x];
                        values[n] = v;
                        if v > 0.0 {
                            mask[n >> 6] |= 1 << (n & 63);
                        }
                    }
                }
                if mask.iter().any(|&w| w != 0) {
                    let o = [bx, by, bz];
                    let upper = o.map(|c| c >> (UPPER_LOG2 + LOWER_LOG2 + LEAF_LOG2));
                    let key = (
                        0,
                        child_key(o, LOWER_LOG2 + LEAF_LOG2),
                        child_key(o, LEAF_LOG2),
                    );
                    leaves.insert((upper, key), (mask, values));
                }
            }
        }
    }
    let upper_shift = UPPER_LOG2 + LOWER_LOG2 + LEAF_LOG2;
    // Upper node → lower node → its leaves (offset in the lower node, content).
    type Lowers<'a> = BTreeMap<u64, Vec<(u64, &'a LeafData)>>;
    let mut uppers: BTreeMap<[usize; 3], Lowers<'_>> = BTreeMap::new();
    for ((upper, (_, lower, leaf)), content) in &leaves {
        uppers
            .entry(*upper)
            .or_default()
            .entry(*lower)
            .or_default()
            .push((*leaf, content));
    }
    // The grid: compression, metadata, transform, topology, buffers.
    let mut g = Vec::new();
    put_u32(&mut g, ZIP);
    put_u32(&mut g, 2);
    for (key, value) in [("class", "fog volume"), ("creator", "voxtau")] {
        put_string(&mut g, key);
        put_string(&mut g, "string");
        put_string(&mut g, value);
    }
    put_string(&mut g, "UniformScaleTranslateMap");
    let translation = [0, 1, 2].map(|i| lo[i] + 0.5 * voxel);
    for v in [
        translation,
        [voxel; 3],
        [voxel; 3],
        [1.0 / voxel; 3],
        [1.0 / (voxel * voxel); 3],
        [0.5 / voxel; 3],
    ] {
        for c in v {
            g.extend(c.to_le_bytes());
        }
    }
    put_u32(&mut g, 1); // buffer count
    g.extend(0.0f32.to_le_bytes()); // background
    put_u32(&mut g, 0); // root tiles
    put_u32(&mut g, uppers.len() as u32);
    let upper_slots = 1usize << (3 * UPPER_LOG2);
    let lower_slots = 1usize << (3 * LOWER_LOG2);
    let mut ordered_leaves = Vec::new();
    for (upper, lowers) in &uppers {
        for c in upper {
            g.extend(((c << upper_shift) as i32).to_le_bytes());
        }
        let mut child_mask = vec![0u64; upper_slots / 64];
        for &n in lowers.keys() {
            child_mask[(n >> 6) as usize] |= 1 << (n & 63);
        }
        put_mask(&mut g, &child_mask);
        put_mask(&mut g, &vec![0u64; upper_slots / 64]);
        put_values(&mut g, &vec![0.0; upper_slots]);
        for children in lowers.values() {
            let mut child_mask = vec![0u64; lower_slots / 64];
            for (n, _) in children {
                child_mask[(n >> 6) as usize] |= 1 << (n & 63);
            }
            put_mask(&mut g, &child_mask);
            put_mask(&mut g, &vec![0u64; lower_slots / 64]);
            put_values(&mut g, &vec![0.0; lower_slots]);
            for (_, (mask, values)) in children {
                put_mask(&mut g, mask);
                ordered_leaves.push((mask, values));
            }
        }
    }
    let block_offset = g.len();
    for (mask, values) in ordered_leaves {
        put_mask(&mut g, mask);
        put_values(&mut g, values);
    }
    // The file: header, no file metadata, one grid descriptor, the grid.
    let mut out = Vec::with_capacity(g.len() + 256);
    out.extend(MAGIC.to_le_bytes());
    put_u32(&mut out, LAST_VERSION);
    put_u32(&mut out, 10); // library major version the format matches
    put_u32(&mut out, 0);
    out.push(1); // grid offsets follow
    out.extend(uuid_of(&g).as_bytes());
    put_u32(&mut out, 0); // file metadata entries
    put_u32(&mut out, 1); // grids
    put_string(&mut out, name);
    put_string(&mut out, FLOAT_TREE);
    put_string(&mut out, ""); // not an instance
    let grid_pos = (out.len() + 24) as i64;
    for offset in [
        grid_pos,
        grid_pos + block_offset as i64,
        grid_pos + g.len() as i64,
    ] {
        out.extend(offset.to_le_bytes());
    }
    out.extend(g);
    Ok(out)
}

/// The number of children per axis, log2, of the node whose children are `2^child_log2` wide.
fn log2_children(child_log2: u32) -> u32 {
    if child_log2 == LEAF_LOG2 {
        LOWER_LOG2
    } else {
        UPPER_LOG2
    }
}

/// A UUID-shaped name derived from the grid's bytes (OpenVDB only compares it for identity).
fn uuid_of(bytes: &[u8]) -> String {
    let mut h = [0xcbf2_9ce4_8422_2325u64, 0x8422_2325_cbf2_9ce4];
    for &b in bytes {
        for (k, v) in h.iter_mut().enumerate() {
            *v = (*v ^ b as u64).wrapping_mul(0x0100_0000_01b3 + 2 * k as u64);
        }
    }
    let hex = format!("{:016x}{:016x}", h[0], h[1]);
    format!(
        "{}-{}-{}-{}-{}",
        &hex[0..8],
        &hex[8..12],
        &hex[12..16],
        &hex[16..20],
        &hex[20..32]
    )
}
