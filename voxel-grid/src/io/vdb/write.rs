//! Writing a grid as an OpenVDB float grid that OpenVDB (and voxtau) read back.
//!
//! The tree is written from a [`SparseGrid`], brick by brick, straight to the file: a brick that
//! is one value and lies wholly inside the grid becomes an active tile of its lower internal node,
//! any other occupied brick a leaf whose voxels of σ_t > 0 are active; the rest of the grid's
//! extent is the background 0. So a volume far bigger than memory as a dense array is written
//! with memory for its bricks, and a dense grid goes through the same path. A sparse grid's
//! bricks are OpenVDB's leaves: index `i` of axis `a` is voxel `i − phase[a]`. Values are
//! zip-compressed (zlib at its fastest level: σ_t's mantissas gain little from a slower one), in
//! parallel, every node storing all its values. The transform is a uniform scale and a
//! translation, so the grid's voxels must be cubes. Reading the file back gives the grid's active
//! bounding box: the same voxels at the same world positions, without the empty border.

use super::codec::ZIP;
use super::{FLOAT_TREE, LAST_VERSION, LEAF_LOG2, LOWER_LOG2, MAGIC, NO_MASK_AND_ALL_VALS};
use super::{UPPER_LOG2, VdbError};
use crate::VoxelGrid;
use crate::files::write_atomically;
use crate::sparse::{BRICK, BRICK_VOXELS, BrickContent, SparseGrid};
use std::io::{Seek, SeekFrom, Write};
use std::path::Path;

/// Cubic voxels: the largest relative difference between axes that still counts as equal (the
/// bounds are `f32`).
const CUBIC_TOLERANCE: f64 = 1e-5;

/// Leaves compressed at once (in parallel) before they are written in order.
const LEAF_BATCH: usize = 4096;

/// Writes `grid` to `path` as a `.vdb` file with one float grid called `name`, atomically.
pub fn write_vdb(path: &Path, grid: &VoxelGrid, name: &str) -> Result<(), super::super::IoError> {
    let sparse = SparseGrid::from_dense(grid)
        .map_err(|e| unwritable(path, VdbError::Sparse(Box::new(e))))?;
    write_vdb_sparse(path, &sparse, name)
}

/// Writes the sparse `grid` to `path` as a `.vdb` file with one float grid called `name`,
/// atomically, never holding more than its topology and a batch of compressed leaves.
pub fn write_vdb_sparse(
    path: &Path,
    grid: &SparseGrid,
    name: &str,
) -> Result<(), super::super::IoError> {
    let plan = Plan::new(grid, name).map_err(|e| unwritable(path, e))?;
    write_atomically(path, |w| plan.write(w))?;
    Ok(())
}

fn unwritable(path: &Path, source: VdbError) -> super::super::IoError {
    super::super::IoError::VdbUnwritable {
        path: path.to_owned(),
        source: Box::new(source),
    }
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
    let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    // Writing to a Vec cannot fail.
    let packed = enc
        .write_all(&raw)
        .and_then(|()| enc.finish())
        .unwrap_or_default();
    out.extend((packed.len() as i64).to_le_bytes());
    out.extend(packed);
}

/// An occupied brick as the tree orders it: its upper node's origin (index space), its lower
/// node's offset in the upper one, its own offset in the lower one (offsets x-major, the order
/// OpenVDB writes children in), and its lattice index.
type Placed = ([usize; 3], u32, u32, [usize; 3]);

/// How an occupied brick is written.
enum Node {
    /// An active tile of its lower internal node: the brick's one value.
    Tile(f32),
    /// A leaf: its active mask and its 512 values.
    Leaf([u64; 8], Vec<f32>),
}

/// The tree of a grid, ready to be written.
struct Plan<'a> {
    grid: &'a SparseGrid,
    name: &'a str,
    voxel: f64,
    /// Every occupied brick, in tree order.
    bricks: Vec<Placed>,
}

/// The offset (x-major) of the child holding index `o` in a node whose children are
/// `2^child_log2` wide, `2^log2` per axis.
fn child_offset(o: [usize; 3], child_log2: u32, log2: u32) -> u32 {
    let dim = |c: usize| ((c >> child_log2) & ((1 << log2) - 1)) as u32;
    (dim(o[0]) << (2 * log2)) | (dim(o[1]) << log2) | dim(o[2])
}

impl<'a> Plan<'a> {
    fn new(grid: &'a SparseGrid, name: &'a str) -> Result<Self, VdbError> {
        let res = grid.resolution();
        let bounds = grid.bounds();
        let (lo, hi) = (bounds.min(), bounds.max());
        let size = [0, 1, 2].map(|i| (hi[i] - lo[i]) / res[i] as f64);
        if size
            .iter()
            .any(|&s| (s - size[0]).abs() > CUBIC_TOLERANCE * size[0])
        {
            return Err(VdbError::NotWritable(format!(
                "its voxels are {size:?} world units, not cubes (an OpenVDB transform voxtau \
                 reads is a uniform scale)"
            )));
        }
        if name.is_empty() || name.contains('\u{1e}') {
            return Err(VdbError::NotWritable(format!("grid name {name:?}")));
        }
        let [nx, ny, nz] = grid.bricks_per_axis();
        let table = grid.table();
        let mut bricks = Vec::new();
        for bz in 0..nz {
            for by in 0..ny {
                for bx in 0..nx {
                    if table[(bz * ny + by) * nx + bx] == 0 {
                        continue;
                    }
                    let b = [bx, by, bz];
                    let o = b.map(|c| c * BRICK);
                    let upper_shift = UPPER_LOG2 + LOWER_LOG2 + LEAF_LOG2;
                    bricks.push((
                        o.map(|c| c >> upper_shift << upper_shift),
                        child_offset(o, LOWER_LOG2 + LEAF_LOG2, UPPER_LOG2),
                        child_offset(o, LEAF_LOG2, LOWER_LOG2),
                        b,
                    ));
                }
            }
        }
        bricks.sort_unstable();
        Ok(Plan {
            grid,
            name,
            voxel: size[0],
            bricks,
        })
    }

    /// The value of brick `b` when it is written as a tile: constant and wholly inside the grid.
    fn tile(&self, b: [usize; 3]) -> Option<f32> {
        match self.grid.brick(b) {
            BrickContent::Constant(v)
                if self.grid.brick_voxels(b).iter().all(|r| r.len() == BRICK) =>
            {
                Some(v)
            }
            _ => None,
        }
    }

    /// How brick `b` is written: a tile when it is constant and wholly inside the grid, else a
    /// leaf of its mask and values (OpenVDB order, x slowest).
    fn node(&self, b: [usize; 3]) -> Node {
        if let Some(v) = self.tile(b) {
            return Node::Tile(v);
        }
        let covers = self.grid.brick_voxels(b);
        let content = self.grid.brick(b);
        let phase = self.grid.phase();
        let mut mask = [0u64; 8];
        let mut values = vec![0.0f32; BRICK_VOXELS];
        for z in covers[2].clone() {
            for y in covers[1].clone() {
                for x in covers[0].clone() {
                    let l: [usize; 3] =
                        std::array::from_fn(|a| [x, y, z][a] + phase[a] - b[a] * BRICK);
                    let v = match content {
                        BrickContent::Empty => 0.0,
                        BrickContent::Constant(v) => v,
                        BrickContent::Voxels(voxels) => {
                            voxels[(l[2] * BRICK + l[1]) * BRICK + l[0]]
                        }
                    };
                    let n = (l[0] << 6) | (l[1] << 3) | l[2];
                    values[n] = v;
                    if v > 0.0 {
                        mask[n >> 6] |= 1 << (n & 63);
                    }
                }
            }
        }
        Node::Leaf(mask, values)
    }

    /// The grid's bytes up to its buffers: compression, metadata, transform and topology.
    fn topology(&self) -> Vec<u8> {
        let mut g = Vec::new();
        put_u32(&mut g, ZIP);
        put_u32(&mut g, 2);
        for (key, value) in [("class", "fog volume"), ("creator", "voxtau")] {
            put_string(&mut g, key);
            put_string(&mut g, "string");
            put_string(&mut g, value);
        }
        put_string(&mut g, "UniformScaleTranslateMap");
        let lo = self.grid.bounds().min();
        let phase = self.grid.phase();
        let voxel = self.voxel;
        // Index 0's centre: voxel 0 is index `phase`.
        let translation = [0, 1, 2].map(|i| lo[i] + (0.5 - phase[i] as f64) * voxel);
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
        let uppers = self.bricks.chunk_by(|a, b| a.0 == b.0);
        put_u32(&mut g, uppers.clone().count() as u32);
        let upper_slots = 1usize << (3 * UPPER_LOG2);
        let lower_slots = 1usize << (3 * LOWER_LOG2);
        for upper in uppers {
            for c in upper[0].0 {
                g.extend((c as i32).to_le_bytes());
            }
            let mut child_mask = vec![0u64; upper_slots / 64];
            for &(_, n, _, _) in upper {
                child_mask[(n >> 6) as usize] |= 1 << (n & 63);
            }
            put_mask(&mut g, &child_mask);
            put_mask(&mut g, &vec![0u64; upper_slots / 64]);
            put_values(&mut g, &vec![0.0; upper_slots]);
            for lower in upper.chunk_by(|a, b| a.1 == b.1) {
                let mut child_mask = vec![0u64; lower_slots / 64];
                let mut tile_mask = vec![0u64; lower_slots / 64];
                let mut tiles = vec![0.0f32; lower_slots];
                let mut leaf_masks = Vec::new();
                for &(_, _, n, b) in lower {
                    let bit = 1u64 << (n & 63);
                    match self.node(b) {
                        Node::Tile(v) => {
                            tile_mask[(n >> 6) as usize] |= bit;
                            tiles[n as usize] = v;
                        }
                        Node::Leaf(mask, _) => {
                            child_mask[(n >> 6) as usize] |= bit;
                            leaf_masks.push(mask);
                        }
                    }
                }
                put_mask(&mut g, &child_mask);
                put_mask(&mut g, &tile_mask);
                put_values(&mut g, &tiles);
                for mask in &leaf_masks {
                    put_mask(&mut g, mask);
                }
            }
        }
        g
    }

    /// Writes the file: header, no file metadata, one grid descriptor, the grid. The grid's end
    /// offset and the file's UUID (a hash of the grid's bytes) are written last, over
    /// placeholders.
    fn write<W: Write + Seek>(&self, out: &mut W) -> std::io::Result<()> {
        let topology = self.topology();
        let mut head = Vec::new();
        head.extend(MAGIC.to_le_bytes());
        put_u32(&mut head, LAST_VERSION);
        put_u32(&mut head, 10); // library major version the format matches
        put_u32(&mut head, 0);
        head.push(1); // grid offsets follow
        let uuid_at = head.len();
        head.extend([b'0'; 36]);
        put_u32(&mut head, 0); // file metadata entries
        put_u32(&mut head, 1); // grids
        put_string(&mut head, self.name);
        put_string(&mut head, FLOAT_TREE);
        put_string(&mut head, ""); // not an instance
        let grid_pos = (head.len() + 24) as u64;
        let block_pos = grid_pos + topology.len() as u64;
        for offset in [grid_pos, block_pos, 0] {
            head.extend(offset.to_le_bytes());
        }
        let end_at = head.len() - 8;
        out.write_all(&head)?;
        out.write_all(&topology)?;
        let mut hash = Fingerprint::new();
        hash.add(&topology);
        let mut end = block_pos;
        let leaves: Vec<[usize; 3]> = self
            .bricks
            .iter()
            .map(|p| p.3)
            .filter(|&b| self.tile(b).is_none())
            .collect();
        for batch in leaves.chunks(LEAF_BATCH) {
            use rayon::prelude::*;
            let packed: Vec<Vec<u8>> = batch
                .par_iter()
                .map(|&b| {
                    let mut bytes = Vec::new();
                    if let Node::Leaf(mask, values) = self.node(b) {
                        put_mask(&mut bytes, &mask);
                        put_values(&mut bytes, &values);
                    }
                    bytes
                })
                .collect();
            for bytes in packed {
                out.write_all(&bytes)?;
                hash.add(&bytes);
                end += bytes.len() as u64;
            }
        }
        out.seek(SeekFrom::Start(end_at as u64))?;
        out.write_all(&end.to_le_bytes())?;
        out.seek(SeekFrom::Start(uuid_at as u64))?;
        out.write_all(hash.uuid().as_bytes())?;
        out.seek(SeekFrom::End(0))?;
        Ok(())
    }
}

/// The bytes of a `.vdb` file holding `grid` (for tests and in-memory use).
#[cfg(test)]
pub(crate) fn vdb_bytes(grid: &VoxelGrid, name: &str) -> Result<Vec<u8>, VdbError> {
    let sparse = SparseGrid::from_dense(grid).map_err(|e| VdbError::Sparse(Box::new(e)))?;
    let mut out = std::io::Cursor::new(Vec::new());
    Plan::new(&sparse, name)?
        .write(&mut out)
        .expect("writing to memory");
    Ok(out.into_inner())
}

/// A UUID-shaped name derived from the grid's bytes (OpenVDB only compares it for identity),
/// hashed eight bytes at a time.
struct Fingerprint([u64; 2]);

impl Fingerprint {
    fn new() -> Self {
        Fingerprint([0xcbf2_9ce4_8422_2325, 0x8422_2325_cbf2_9ce4])
    }

    fn add(&mut self, bytes: &[u8]) {
        for word in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..word.len()].copy_from_slice(word);
            let w = u64::from_le_bytes(w) ^ word.len() as u64;
            self.0[0] = crate::random::mix64(self.0[0] ^ w);
            self.0[1] = crate::random::mix64(self.0[1].rotate_left(17) ^ w);
        }
    }

    fn uuid(&self) -> String {
        let hex = format!("{:016x}{:016x}", self.0[0], self.0[1]);
        format!(
            "{}-{}-{}-{}-{}",
            &hex[0..8],
            &hex[8..12],
            &hex[12..16],
            &hex[16..20],
            &hex[20..32]
        )
    }
}
