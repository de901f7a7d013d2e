//! OpenVDB `.vdb` files: float grids in, float grids out, written by voxtau's own reader and
//! writer (no C++ library, no unwinding through a parser that panics on a corrupt byte).
//!
//! What is read: file format versions 222–224 (OpenVDB 3.0 to today), grids of type
//! `Tree_float_5_4_3` (full or half precision on disk), uncompressed, zip- or blosc-compressed
//! (blosc with lz4 or zlib, byte-shuffled or not), with or without active-mask compression, and
//! linear transforms that are a uniform scale plus a translation. Anything else is a named error:
//! other value types, other tree shapes, instanced grids, rotated, sheared, non-uniform or
//! frustum transforms, other blosc codecs.
//!
//! Every count and size in the file is checked against the bytes that remain before anything is
//! allocated, and the dense grid against [`crate::budget`] and [`crate::MAX_VOXELS`].
//!
//! The dense grid is the grid's active bounding box (active voxels and active tiles): voxel
//! `(i, j, k)` of the index box holds the stored value there (active or not, tiles included, the
//! background where nothing is stored). OpenVDB puts voxel centres at integer index
//! coordinates, so the world box runs from `index_to_world(min − ½)` to
//! `index_to_world(max + ½)`.

mod codec;
mod write;

pub use write::write_vdb;

use crate::sparse::{SparseBuilder, SparseGrid};
use crate::{Bounds, DVec3, VoxelGrid};
use std::path::Path;

/// OpenVDB's magic number, the file's first 8 bytes (little-endian `i64`).
const MAGIC: i64 = 0x5644_4220;
/// The oldest file version read: per-node mask compression (OpenVDB 3.0).
const FIRST_VERSION: u32 = 222;
/// The newest file version read (OpenVDB 6 to 12).
const LAST_VERSION: u32 = 224;
/// The float tree configuration voxtau reads.
const FLOAT_TREE: &str = "Tree_float_5_4_3";
/// The type-name suffix of grids saved at half precision.
const HALF_SUFFIX: &str = "_HalfFloat";
/// The grid read when none is named.
pub const DEFAULT_GRID: &str = "density";

/// Log2 of the edge of each tree level, leaf first.
const LEAF_LOG2: u32 = 3;
const LOWER_LOG2: u32 = 4;
const UPPER_LOG2: u32 = 5;

/// Why a `.vdb` file could not be read (the path is added by [`crate::io::IoError::Vdb`]).
#[derive(Debug, thiserror::Error)]
pub enum VdbError {
    /// The file ends inside something.
    #[error("truncated: {what} at byte {at} runs past the end of the file ({len} bytes)")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Where it starts.
        at: u64,
        /// The file's length.
        len: u64,
    },
    /// A value that OpenVDB would not have written.
    #[error("corrupt: {what} at byte {at} is {detail}")]
    Malformed {
        /// What was being read.
        what: &'static str,
        /// Where.
        at: u64,
        /// What is wrong.
        detail: String,
    },
    /// Valid OpenVDB that voxtau does not read.
    #[error("{0}")]
    Unsupported(String),
    /// The grid asked for is not in the file.
    #[error("no grid named '{name}' (its grids: {available})")]
    NoSuchGrid {
        /// The name asked for.
        name: String,
        /// The grids the file holds, comma-separated.
        available: String,
    },
    /// The grid has nothing active, so it has no extent.
    #[error("grid '{0}' has no active voxels, so it has no extent to read")]
    Empty(String),
    /// The dense grid would exceed the memory budget.
    #[error(transparent)]
    Memory(#[from] crate::budget::MemoryError),
    /// The values or the extent do not make a σ_t grid (negative or NaN values, say).
    #[error("grid '{name}' is not a σ_t grid voxtau can use: {source}")]
    InvalidGrid {
        /// The grid.
        name: String,
        /// What is wrong.
        source: crate::GridError,
    },
    /// The grid's bricks are more than a sparse grid holds, or than the memory budget allows.
    #[error("grid cannot be held sparsely: {0}")]
    Sparse(Box<crate::sparse::SparseError>),
    /// The grid cannot be written as a `.vdb` voxtau reads back.
    #[error("{0}")]
    NotWritable(String),
}

/// A little-endian reader over the file's bytes that names what it reads when it runs out.
pub(crate) struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn new(data: &'a [u8]) -> Self {
        Cursor { data, pos: 0 }
    }
    fn pos(&self) -> u64 {
        self.pos as u64
    }
    fn seek(&mut self, to: i64, what: &'static str) -> Result<(), VdbError> {
        match usize::try_from(to) {
            Ok(p) if p <= self.data.len() => {
                self.pos = p;
                Ok(())
            }
            _ => Err(self.malformed(what, format!("offset {to}, outside the file"))),
        }
    }
    fn malformed(&self, what: &'static str, detail: String) -> VdbError {
        self.malformed_at(what, self.pos(), detail)
    }
    fn malformed_at(&self, what: &'static str, at: u64, detail: String) -> VdbError {
        VdbError::Malformed { what, at, detail }
    }
    fn bytes(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], VdbError> {
        match self.data.get(self.pos..self.pos.saturating_add(n)) {
            Some(b) if self.pos.checked_add(n).is_some() => {
                self.pos += n;
                Ok(b)
            }
            _ => Err(VdbError::Truncated {
                what,
                at: self.pos(),
                len: self.data.len() as u64,
            }),
        }
    }
    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], VdbError> {
        let b = self.bytes(N, what)?;
        Ok(std::array::from_fn(|i| b[i]))
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, VdbError> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, VdbError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn i32(&mut self, what: &'static str) -> Result<i32, VdbError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    fn i64(&mut self, what: &'static str) -> Result<i64, VdbError> {
        Ok(i64::from_le_bytes(self.array(what)?))
    }
    fn f32(&mut self, what: &'static str) -> Result<f32, VdbError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &'static str) -> Result<f64, VdbError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }
    fn vec3d(&mut self, what: &'static str) -> Result<[f64; 3], VdbError> {
        Ok([self.f64(what)?, self.f64(what)?, self.f64(what)?])
    }
    fn coord(&mut self, what: &'static str) -> Result<[i32; 3], VdbError> {
        Ok([self.i32(what)?, self.i32(what)?, self.i32(what)?])
    }
    /// A `u32` count of things of at least `min_bytes` each, checked against what remains.
    fn count(&mut self, what: &'static str, min_bytes: usize) -> Result<usize, VdbError> {
        let at = self.pos();
        let n = self.u32(what)? as usize;
        let left = self.data.len() - self.pos;
        if n.saturating_mul(min_bytes.max(1)) > left {
            return Err(self.malformed_at(what, at, format!("{n}, more than the file can hold")));
        }
        Ok(n)
    }
    /// A string: `u32` length, then its bytes.
    fn string(&mut self, what: &'static str) -> Result<String, VdbError> {
        let n = self.count(what, 1)?;
        let at = self.pos();
        let b = self.bytes(n, what)?;
        String::from_utf8(b.to_vec()).map_err(|_| self.malformed_at(what, at, "not UTF-8".into()))
    }
    /// Skips a metadata table: `u32` count, then a name, a type name and a sized value each
    /// (nothing voxtau needs is only there: the extent and the precision are in the tree and the
    /// grid's type).
    fn skip_metadata(&mut self) -> Result<(), VdbError> {
        let n = self.count("the metadata count", 12)?;
        for _ in 0..n {
            self.string("a metadata name")?;
            self.string("a metadata type")?;
            let size = self.count("a metadata value size", 1)?;
            self.bytes(size, "a metadata value")?;
        }
        Ok(())
    }
}

/// One grid's entry in the file's table: where its data lies.
#[derive(Debug, Clone)]
struct Descriptor {
    name: String,
    kind: String,
    instance_of: String,
    grid_pos: i64,
    end_pos: i64,
}

/// The header and the grid table.
fn read_descriptors(cursor: &mut Cursor<'_>) -> Result<(u32, Vec<Descriptor>), VdbError> {
    let magic = cursor.i64("the magic number")?;
    if magic != MAGIC {
        return Err(cursor.malformed_at(
            "the magic number",
            0,
            format!("{magic:#x}, not OpenVDB's {MAGIC:#x}: this is not a .vdb file"),
        ));
    }
    let version = cursor.u32("the file version")?;
    if !(FIRST_VERSION..=LAST_VERSION).contains(&version) {
        return Err(VdbError::Unsupported(format!(
            "file format version {version}: voxtau reads versions {FIRST_VERSION} to \
             {LAST_VERSION} (OpenVDB 3 and later)"
        )));
    }
    let _library = (
        cursor.u32("the library version")?,
        cursor.u32("the library version")?,
    );
    if cursor.u8("the grid-offsets flag")? == 0 {
        return Err(VdbError::Unsupported(
            "a file written as a stream, without grid offsets".into(),
        ));
    }
    cursor.bytes(36, "the file's UUID")?;
    cursor.skip_metadata()?;
    let at = cursor.pos();
    let count = cursor.i32("the grid count")?;
    if count < 0 || count as usize > cursor.data.len() {
        return Err(cursor.malformed_at("the grid count", at, count.to_string()));
    }
    let mut grids = Vec::with_capacity(count as usize);
    for _ in 0..count {
        let mut name = cursor.string("a grid name")?;
        // Duplicate names are made unique with a record-separator suffix.
        if let Some(i) = name.find('\u{1e}') {
            name.truncate(i);
        }
        let kind = cursor.string("a grid type")?;
        let instance_of = cursor.string("a grid's instance parent")?;
        let grid_pos = cursor.i64("a grid's offset")?;
        let _block_pos = cursor.i64("a grid's block offset")?;
        let end_pos = cursor.i64("a grid's end offset")?;
        if !(cursor.pos() as i64 <= grid_pos && grid_pos <= end_pos) {
            return Err(cursor.malformed(
                "a grid's offsets",
                format!("{grid_pos}..{end_pos}, not after its descriptor"),
            ));
        }
        grids.push(Descriptor {
            name,
            kind,
            instance_of,
            grid_pos,
            end_pos,
        });
        cursor.seek(end_pos, "a grid's end offset")?;
    }
    Ok((version, grids))
}

/// The names of the grids in a `.vdb` file, in file order.
pub fn grid_names(data: &[u8]) -> Result<Vec<String>, VdbError> {
    Ok(read_descriptors(&mut Cursor::new(data))?
        .1
        .into_iter()
        .map(|d| d.name)
        .collect())
}

/// A node mask: `bits` bits in little-endian 64-bit words.
fn mask(cursor: &mut Cursor<'_>, bits: usize, what: &'static str) -> Result<Vec<u64>, VdbError> {
    Ok(cursor
        .bytes(bits / 8, what)?
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(std::array::from_fn(|i| c[i])))
        .collect())
}

fn is_on(mask: &[u64], i: usize) -> bool {
    mask[i >> 6] >> (i & 63) & 1 == 1
}

/// How a grid's values are stored.
struct Storage {
    compression: u32,
    half: bool,
    background: f32,
}

/// Per-node metadata of active-mask compression: which inactive values are stored.
const NO_MASK_OR_INACTIVE_VALS: u8 = 0;
// 1, NO_MASK_AND_MINUS_BG, needs no case: it is the default of the first inactive value.
const NO_MASK_AND_ONE_INACTIVE_VAL: u8 = 2;
const MASK_AND_NO_INACTIVE_VALS: u8 = 3;
const MASK_AND_ONE_INACTIVE_VAL: u8 = 4;
const MASK_AND_TWO_INACTIVE_VALS: u8 = 5;
const NO_MASK_AND_ALL_VALS: u8 = 6;

/// A node's `count` values (`value_mask` selects the active ones), as OpenVDB's
/// `readCompressedValues` stores them.
fn node_values(
    cursor: &mut Cursor<'_>,
    storage: &Storage,
    value_mask: &[u64],
    count: usize,
) -> Result<Vec<f32>, VdbError> {
    let at = cursor.pos();
    let meta = cursor.u8("a node's compression metadata")?;
    if meta > NO_MASK_AND_ALL_VALS {
        return Err(cursor.malformed_at(
            "a node's compression metadata",
            at,
            format!("{meta}, not 0 to 6"),
        ));
    }
    let bg = storage.background;
    let mut inactive = [
        if meta == NO_MASK_OR_INACTIVE_VALS {
            bg
        } else {
            -bg
        },
        bg,
    ];
    if matches!(
        meta,
        NO_MASK_AND_ONE_INACTIVE_VAL | MASK_AND_ONE_INACTIVE_VAL | MASK_AND_TWO_INACTIVE_VALS
    ) {
        inactive[0] = cursor.f32("a node's inactive value")?;
        if meta == MASK_AND_TWO_INACTIVE_VALS {
            inactive[1] = cursor.f32("a node's inactive value")?;
        }
    }
    let selection = if matches!(
        meta,
        MASK_AND_NO_INACTIVE_VALS | MASK_AND_ONE_INACTIVE_VAL | MASK_AND_TWO_INACTIVE_VALS
    ) {
        Some(mask(cursor, count, "a node's selection mask")?)
    } else {
        None
    };
    let active_only = storage.compression & codec::ACTIVE_MASK != 0 && meta != NO_MASK_AND_ALL_VALS;
    let stored = if active_only {
        value_mask.iter().map(|w| w.count_ones() as usize).sum()
    } else {
        count
    };
    let width = if storage.half { 2 } else { 4 };
    // OpenVDB's half reader writes no chunk at all for no values; the float one writes an
    // empty chunk.
    let raw = if storage.half && stored == 0 {
        Vec::new()
    } else {
        codec::read_chunk(
            cursor,
            storage.compression,
            stored * width,
            "a node's values",
        )?
    };
    let values: Vec<f32> = if storage.half {
        raw.chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect()
    } else {
        raw.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    if !active_only {
        return Ok(values);
    }
    let mut next = values.into_iter();
    Ok((0..count)
        .map(|i| {
            if is_on(value_mask, i) {
                next.next().unwrap_or(bg)
            } else {
                let pick = selection.as_ref().is_some_and(|s| is_on(s, i));
                inactive[pick as usize]
            }
        })
        .collect())
}

/// A constant region: a tile of an internal node or the root.
struct Tile {
    origin: [i64; 3],
    edge: i64,
    value: f32,
    active: bool,
}

/// A leaf: 8³ values, x slowest.
struct Leaf {
    origin: [i64; 3],
    mask: Vec<u64>,
    values: Vec<f32>,
}

/// The origin of child `n` of a node at `origin` whose children are `2^child_log2` wide and
/// which has `2^log2` children per axis (offsets x-major, as OpenVDB orders them).
fn child_origin(origin: [i64; 3], n: usize, log2: u32, child_log2: u32) -> [i64; 3] {
    let dim = 1usize << log2;
    let (x, y, z) = (n >> (2 * log2), (n >> log2) & (dim - 1), n & (dim - 1));
    [
        origin[0] + ((x as i64) << child_log2),
        origin[1] + ((y as i64) << child_log2),
        origin[2] + ((z as i64) << child_log2),
    ]
}

/// Reads an internal node's topology (masks, tile values, then its children's), recording tiles
/// and leaves (whose values come later, with the buffers).
fn internal_topology(
    cursor: &mut Cursor<'_>,
    storage: &Storage,
    origin: [i64; 3],
    log2: u32,
    tiles: &mut Vec<Tile>,
    leaves: &mut Vec<Leaf>,
) -> Result<(), VdbError> {
    let slots = 1usize << (3 * log2);
    let child_mask = mask(cursor, slots, "an internal node's child mask")?;
    let value_mask = mask(cursor, slots, "an internal node's value mask")?;
    let values = node_values(cursor, storage, &value_mask, slots)?;
    let child_log2 = if log2 == UPPER_LOG2 {
        LOWER_LOG2 + LEAF_LOG2
    } else {
        LEAF_LOG2
    };
    for (n, &value) in values.iter().enumerate() {
        let active = is_on(&value_mask, n);
        if !is_on(&child_mask, n) && (active || value != storage.background) {
            tiles.push(Tile {
                origin: child_origin(origin, n, log2, child_log2),
                edge: 1 << child_log2,
                value,
                active,
            });
        }
    }
    for n in (0..slots).filter(|&n| is_on(&child_mask, n)) {
        let child = child_origin(origin, n, log2, child_log2);
        if log2 == UPPER_LOG2 {
            internal_topology(cursor, storage, child, LOWER_LOG2, tiles, leaves)?;
        } else {
            leaves.push(Leaf {
                origin: child,
                mask: mask(cursor, 512, "a leaf's value mask")?,
                values: Vec::new(),
            });
        }
    }
    Ok(())
}

/// The transform's voxel size and the world position of index (0, 0, 0).
fn read_transform(cursor: &mut Cursor<'_>) -> Result<(f64, [f64; 3]), VdbError> {
    let kind = cursor.string("the transform's type")?;
    let (scale, translation) = match kind.as_str() {
        "UniformScaleTranslateMap" | "ScaleTranslateMap" => {
            let translation = cursor.vec3d("the transform")?;
            let scale = cursor.vec3d("the transform")?;
            for _ in 0..4 {
                cursor.vec3d("the transform")?;
            }
            (scale, translation)
        }
        "UniformScaleMap" | "ScaleMap" => {
            let scale = cursor.vec3d("the transform")?;
            for _ in 0..4 {
                cursor.vec3d("the transform")?;
            }
            (scale, [0.0; 3])
        }
        "TranslationMap" => ([1.0; 3], cursor.vec3d("the transform")?),
        "AffineMap" => {
            let m: Vec<f64> = (0..16)
                .map(|_| cursor.f64("the transform"))
                .collect::<Result<_, _>>()?;
            // Row-vector convention: world = index · M, translation in the last row.
            let off_diagonal = (0..3)
                .flat_map(|r| (0..3).map(move |c| (r, c)))
                .any(|(r, c)| r != c && m[4 * r + c].abs() > 1e-9 * m[0].abs());
            if off_diagonal {
                return Err(VdbError::Unsupported(
                    "a rotated or sheared transform: voxtau reads grids whose index axes are \
                     the world axes (a uniform scale and a translation)"
                        .into(),
                ));
            }
            ([m[0], m[5], m[10]], [m[12], m[13], m[14]])
        }
        other => {
            return Err(VdbError::Unsupported(format!(
                "a transform of type {other}: voxtau reads linear transforms that are a uniform \
                 scale and a translation"
            )));
        }
    };
    let s = scale[0];
    let uniform = scale
        .iter()
        .all(|&v| v.is_finite() && v > 0.0 && (v - s).abs() <= 1e-6 * s);
    if !uniform || !translation.iter().all(|t| t.is_finite()) {
        return Err(VdbError::Unsupported(format!(
            "a transform with voxel size {scale:?} and translation {translation:?}: voxtau reads \
             cubic voxels of positive, finite size"
        )));
    }
    Ok((s, translation))
}

/// The grid named `name` of a `.vdb` file's bytes, dense over its active bounding box. Without a
/// name: the grid called [`DEFAULT_GRID`], or the file's only grid.
pub fn parse_vdb(data: &[u8], name: Option<&str>) -> Result<VoxelGrid, VdbError> {
    let t = parse_tree(data, name)?;
    dense(
        &t.name,
        &t.tiles,
        &t.leaves,
        t.background,
        t.voxel_size,
        t.translation,
    )
}

/// The grid of [`parse_vdb`] as a sparse grid: leaves become bricks and tiles constant bricks,
/// with no array over the active bounding box, which may be far bigger than memory.
pub fn parse_vdb_sparse(data: &[u8], name: Option<&str>) -> Result<SparseGrid, VdbError> {
    let t = parse_tree(data, name)?;
    sparse(&t)
}

/// A float grid's tree as read: tiles, leaves with their values, and where it lies.
struct Tree {
    name: String,
    tiles: Vec<Tile>,
    leaves: Vec<Leaf>,
    background: f32,
    voxel_size: f64,
    translation: [f64; 3],
}

fn parse_tree(data: &[u8], name: Option<&str>) -> Result<Tree, VdbError> {
    let mut cursor = Cursor::new(data);
    let (_version, grids) = read_descriptors(&mut cursor)?;
    let chosen = match name {
        Some(name) => grids.iter().find(|d| d.name == name),
        None => grids
            .iter()
            .find(|d| d.name == DEFAULT_GRID)
            .or(if grids.len() == 1 {
                grids.first()
            } else {
                None
            }),
    };
    let Some(d) = chosen.cloned() else {
        let names: Vec<&str> = grids.iter().map(|d| d.name.as_str()).collect();
        return Err(VdbError::NoSuchGrid {
            name: name.unwrap_or(DEFAULT_GRID).into(),
            available: if names.is_empty() {
                "none".into()
            } else {
                names.join(", ")
            },
        });
    };
    let name = d.name.as_str();
    let half = d.kind.ends_with(HALF_SUFFIX);
    let tree = d.kind.strip_suffix(HALF_SUFFIX).unwrap_or(&d.kind);
    if tree != FLOAT_TREE {
        return Err(VdbError::Unsupported(format!(
            "grid '{name}' is of type {}; voxtau reads float grids ({FLOAT_TREE})",
            d.kind
        )));
    }
    if !d.instance_of.is_empty() {
        return Err(VdbError::Unsupported(format!(
            "grid '{name}' is an instance of grid '{}' (shared trees are not read)",
            d.instance_of
        )));
    }
    // The grid's own bytes end where its descriptor says.
    let end = usize::try_from(d.end_pos)
        .unwrap_or(usize::MAX)
        .min(data.len());
    let mut cursor = Cursor::new(&data[..end]);
    cursor.seek(d.grid_pos, "a grid's offset")?;
    let at = cursor.pos();
    let compression = cursor.u32("the grid's compression flags")?;
    if compression & !(codec::ZIP | codec::ACTIVE_MASK | codec::BLOSC) != 0 {
        return Err(cursor.malformed_at(
            "the grid's compression flags",
            at,
            format!("{compression:#x}"),
        ));
    }
    cursor.skip_metadata()?;
    let (voxel_size, translation) = read_transform(&mut cursor)?;
    let at = cursor.pos();
    let buffers = cursor.u32("the tree's buffer count")?;
    if buffers != 1 {
        return Err(cursor.malformed_at("the tree's buffer count", at, buffers.to_string()));
    }
    let background = cursor.f32("the background value")?;
    let storage = Storage {
        compression,
        half,
        background,
    };
    let root_tiles = cursor.count("the root's tile count", 17)?;
    let root_children = cursor.count("the root's child count", 12 + 8192)?;
    let (mut tiles, mut leaves) = (Vec::new(), Vec::new());
    for _ in 0..root_tiles {
        let origin = cursor.coord("a root tile's origin")?.map(i64::from);
        let value = cursor.f32("a root tile's value")?;
        let active = cursor.u8("a root tile's state")? != 0;
        tiles.push(Tile {
            origin,
            edge: 1 << (UPPER_LOG2 + LOWER_LOG2 + LEAF_LOG2),
            value,
            active,
        });
    }
    for _ in 0..root_children {
        let origin = cursor.coord("a root child's origin")?.map(i64::from);
        internal_topology(
            &mut cursor,
            &storage,
            origin,
            UPPER_LOG2,
            &mut tiles,
            &mut leaves,
        )?;
    }
    // The buffers: each leaf's mask again and its values, in topology order.
    for leaf in &mut leaves {
        let at = cursor.pos();
        let again = mask(&mut cursor, 512, "a leaf's value mask")?;
        if again != leaf.mask {
            return Err(cursor.malformed_at(
                "a leaf's value mask",
                at,
                "different from the one in the tree's topology".into(),
            ));
        }
        leaf.values = node_values(&mut cursor, &storage, &leaf.mask, 512)?;
    }
    Ok(Tree {
        name: name.to_owned(),
        tiles,
        leaves,
        background,
        voxel_size,
        translation,
    })
}

/// The active bounding box (index space, inclusive) of `tiles` and `leaves`.
fn active_box(
    name: &str,
    tiles: &[Tile],
    leaves: &[Leaf],
) -> Result<([i64; 3], [i64; 3]), VdbError> {
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    let mut grow = |a: [i64; 3], b: [i64; 3]| {
        for i in 0..3 {
            lo[i] = lo[i].min(a[i]);
            hi[i] = hi[i].max(b[i]);
        }
    };
    for t in tiles.iter().filter(|t| t.active) {
        grow(t.origin, t.origin.map(|o| o + t.edge - 1));
    }
    for leaf in leaves {
        for n in (0..512).filter(|&n| is_on(&leaf.mask, n)) {
            let p = child_origin(leaf.origin, n, LEAF_LOG2, 0);
            grow(p, p);
        }
    }
    if lo[0] > hi[0] {
        return Err(VdbError::Empty(name.into()));
    }
    Ok((lo, hi))
}

/// The world box of the index box `lo..=hi` (voxel centres at integer index coordinates).
fn world_bounds(
    name: &str,
    (lo, hi): ([i64; 3], [i64; 3]),
    voxel_size: f64,
    translation: [f64; 3],
) -> Result<Bounds, VdbError> {
    let world = |i: usize, c: f64| c * voxel_size + translation[i];
    let min = [0, 1, 2].map(|i| world(i, lo[i] as f64 - 0.5));
    let max = [0, 1, 2].map(|i| world(i, hi[i] as f64 + 0.5));
    Bounds::new(DVec3::from(min), DVec3::from(max)).map_err(|source| VdbError::InvalidGrid {
        name: name.into(),
        source,
    })
}

/// The sparse grid over the active bounding box of `tree`: the lattice's phase puts OpenVDB's
/// leaves (8³, at multiples of 8 in index space) on its bricks.
fn sparse(tree: &Tree) -> Result<SparseGrid, VdbError> {
    let name = tree.name.as_str();
    let (lo, hi) = active_box(name, &tree.tiles, &tree.leaves)?;
    let bounds = world_bounds(name, (lo, hi), tree.voxel_size, tree.translation)?;
    let res = [0, 1, 2].map(|i| (hi[i] - lo[i] + 1) as usize);
    let phase = lo.map(|l| l.rem_euclid(8) as usize);
    let invalid = |e: crate::sparse::SparseError| match e {
        crate::sparse::SparseError::Grid(source) => VdbError::InvalidGrid {
            name: name.into(),
            source,
        },
        other => VdbError::Sparse(Box::new(other)),
    };
    let mut b = SparseBuilder::new(res, bounds, phase).map_err(invalid)?;
    let grid_range = |from: i64, to: i64, i: usize| {
        let a = (from.max(lo[i]) - lo[i]) as usize;
        let z = (to.min(hi[i]) - lo[i] + 1).max(0) as usize;
        a..z.max(a)
    };
    if tree.background != 0.0 {
        b.fill(std::array::from_fn(|i| 0..res[i]), tree.background)
            .map_err(invalid)?;
    }
    for t in &tree.tiles {
        let region = std::array::from_fn(|i| grid_range(t.origin[i], t.origin[i] + t.edge - 1, i));
        b.fill(region, t.value).map_err(invalid)?;
    }
    let per_axis = b.bricks_per_axis();
    for leaf in &tree.leaves {
        // The leaf's brick, and its values x fastest (OpenVDB stores them x slowest); voxels
        // outside the active box are dropped by the builder.
        let brick: [i64; 3] =
            std::array::from_fn(|i| (leaf.origin[i] - lo[i] + phase[i] as i64).div_euclid(8));
        if (0..3).any(|i| brick[i] < 0 || brick[i] as usize >= per_axis[i]) {
            continue;
        }
        let mut values = [0.0f32; crate::sparse::BRICK_VOXELS];
        for (n, &v) in leaf.values.iter().enumerate() {
            let (x, y, z) = (n >> 6, (n >> 3) & 7, n & 7);
            values[(z * 8 + y) * 8 + x] = v;
        }
        b.insert(brick.map(|c| c as usize), &values)
            .map_err(invalid)?;
    }
    Ok(b.finish())
}

/// The dense grid over the active bounding box of `tiles` and `leaves`.
fn dense(
    name: &str,
    tiles: &[Tile],
    leaves: &[Leaf],
    background: f32,
    voxel_size: f64,
    translation: [f64; 3],
) -> Result<VoxelGrid, VdbError> {
    let (lo, hi) = active_box(name, tiles, leaves)?;
    let res = [0, 1, 2].map(|i| (hi[i] - lo[i] + 1) as u64);
    let count = res.iter().fold(1u128, |a, &r| a * r as u128);
    if count > crate::MAX_VOXELS as u128 {
        return Err(VdbError::Unsupported(format!(
            "grid '{name}' has an active bounding box of {res:?} voxels, more than the limit \
             of {} (MAX_VOXELS)",
            crate::MAX_VOXELS
        )));
    }
    let res = res.map(|r| r as usize);
    crate::budget::check_items::<f32>("the .vdb grid's voxels", count)?;
    let mut sigma = vec![background; count as usize];
    let index = |p: [i64; 3]| -> Option<usize> {
        let q = [0, 1, 2].map(|i| p[i] - lo[i]);
        (0..3)
            .all(|i| q[i] >= 0 && (q[i] as usize) < res[i])
            .then(|| (q[2] as usize * res[1] + q[1] as usize) * res[0] + q[0] as usize)
    };
    for t in tiles {
        let a = [0, 1, 2].map(|i| t.origin[i].max(lo[i]));
        let b = [0, 1, 2].map(|i| (t.origin[i] + t.edge - 1).min(hi[i]));
        if (0..3).any(|i| a[i] > b[i]) {
            continue;
        }
        for z in a[2]..=b[2] {
            for y in a[1]..=b[1] {
                let (Some(from), Some(to)) = (index([a[0], y, z]), index([b[0], y, z])) else {
                    continue;
                };
                sigma[from..=to].fill(t.value);
            }
        }
    }
    for leaf in leaves {
        for (n, &v) in leaf.values.iter().enumerate() {
            if let Some(i) = index(child_origin(leaf.origin, n, LEAF_LOG2, 0)) {
                sigma[i] = v;
            }
        }
    }
    let bounds = world_bounds(name, (lo, hi), voxel_size, translation)?;
    VoxelGrid::new(res, bounds, sigma).map_err(|source| VdbError::InvalidGrid {
        name: name.into(),
        source,
    })
}

/// Reads grid `name` of the `.vdb` file at `path` as a sparse grid (see [`parse_vdb_sparse`]).
pub fn read_vdb_sparse(path: &Path, name: Option<&str>) -> Result<SparseGrid, super::IoError> {
    let data = read_file(path)?;
    parse_vdb_sparse(&data, name).map_err(|source| super::IoError::Vdb {
        path: path.to_owned(),
        source,
    })
}

/// A `.vdb` grid as [`read_vdb_choosing`] built it.
pub enum VdbGrid {
    /// Every voxel of the active bounding box.
    Dense(VoxelGrid),
    /// The occupied bricks and tiles.
    Sparse(SparseGrid),
}

/// Reads grid `name` of the `.vdb` file at `path` once, dense where `dense(resolution)` says so
/// (the active bounding box's voxels) and sparse otherwise, building only the one chosen.
pub fn read_vdb_choosing(
    path: &Path,
    name: Option<&str>,
    dense: impl FnOnce([usize; 3]) -> bool,
) -> Result<VdbGrid, super::IoError> {
    let data = read_file(path)?;
    let in_file = |source| super::IoError::Vdb {
        path: path.to_owned(),
        source,
    };
    let t = parse_tree(&data, name).map_err(in_file)?;
    let (lo, hi) = active_box(&t.name, &t.tiles, &t.leaves).map_err(in_file)?;
    let resolution = std::array::from_fn(|i| (hi[i] - lo[i] + 1) as usize);
    Ok(if dense(resolution) {
        VdbGrid::Dense(
            self::dense(
                &t.name,
                &t.tiles,
                &t.leaves,
                t.background,
                t.voxel_size,
                t.translation,
            )
            .map_err(in_file)?,
        )
    } else {
        VdbGrid::Sparse(sparse(&t).map_err(in_file)?)
    })
}

/// Reads grid `name` of the `.vdb` file at `path` (see [`parse_vdb`] for `None`).
pub fn read_vdb(path: &Path, name: Option<&str>) -> Result<VoxelGrid, super::IoError> {
    let data = read_file(path)?;
    parse_vdb(&data, name).map_err(|source| super::IoError::Vdb {
        path: path.to_owned(),
        source,
    })
}

/// The whole file, after checking the memory budget.
fn read_file(path: &Path) -> Result<Vec<u8>, super::IoError> {
    let (_, len) = super::open_with_len(path)?;
    crate::budget::check("the .vdb file", len as u128).map_err(|source| {
        super::IoError::Memory {
            path: path.to_owned(),
            source,
        }
    })?;
    std::fs::read(path).map_err(|source| super::IoError::Read {
        path: path.to_owned(),
        source,
    })
}

#[cfg(test)]
mod tests;
