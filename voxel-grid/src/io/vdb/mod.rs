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

pub use write::{write_vdb, write_vdb_sparse};

use crate::sparse::{SparseBuilder, SparseGrid};
use crate::{Bounds, DVec3, GridSummary, VoxelGrid};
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
    /// The file could not be read.
    #[error("reading it failed: {0}")]
    Read(#[source] std::io::Error),
}

/// Where a file's bytes come from: all in memory, or read from the file as the parser reaches
/// them.
pub(crate) trait Source {
    /// The file's length in bytes.
    fn len(&self) -> u64;
    /// The `n` bytes at offset `at`, which the caller has checked lie within [`Source::len`].
    fn bytes(&mut self, at: u64, n: usize) -> Result<&[u8], VdbError>;
}

impl Source for &[u8] {
    fn len(&self) -> u64 {
        <[u8]>::len(self) as u64
    }
    fn bytes(&mut self, at: u64, n: usize) -> Result<&[u8], VdbError> {
        Ok(&self[at as usize..at as usize + n])
    }
}

/// A `.vdb` file read through a window of its bytes that moves forward as the parser does, so
/// a file of any size is read in a few MiB (plus the largest single part asked for, which the
/// parser has checked against the file and the memory budget).
pub(crate) struct FileSource {
    file: std::fs::File,
    len: u64,
    /// The window: the file's bytes from `base`.
    base: u64,
    window: Vec<u8>,
    /// Bytes read ahead at a time.
    window_bytes: usize,
}

/// Leaves read, then decoded in parallel, at a time (about 4 MiB of them).
const LEAF_BATCH: usize = 1024;

/// Bytes read ahead at a time: big enough that refills cost nothing next to decoding.
const WINDOW: usize = 8 << 20;

impl FileSource {
    fn open(path: &Path) -> Result<Self, super::IoError> {
        let (file, len) = super::open_with_len(path)?;
        Ok(FileSource {
            file,
            len,
            base: 0,
            window: Vec::new(),
            window_bytes: WINDOW,
        })
    }
}

impl Source for FileSource {
    fn len(&self) -> u64 {
        self.len
    }
    fn bytes(&mut self, at: u64, n: usize) -> Result<&[u8], VdbError> {
        use std::io::{Read, Seek, SeekFrom};
        let end = self.base + self.window.len() as u64;
        if at < self.base || at + n as u64 > end {
            let want = (n.max(self.window_bytes) as u64).min(self.len - at) as usize;
            crate::budget::check("a part of the .vdb file", want as u128)?;
            self.window.clear();
            self.window.resize(want, 0);
            self.file
                .seek(SeekFrom::Start(at))
                .and_then(|_| self.file.read_exact(&mut self.window))
                .map_err(VdbError::Read)?;
            self.base = at;
        }
        let from = (at - self.base) as usize;
        Ok(&self.window[from..from + n])
    }
}

/// A little-endian reader over a file's bytes that names what it reads when it runs out.
pub(crate) struct Cursor<'s> {
    source: &'s mut dyn Source,
    pos: u64,
    /// Where the part being read ends (the file, or one grid's bytes).
    end: u64,
}

impl<'s> Cursor<'s> {
    fn new(source: &'s mut dyn Source) -> Self {
        let end = source.len();
        Cursor {
            source,
            pos: 0,
            end,
        }
    }
    fn pos(&self) -> u64 {
        self.pos
    }
    fn seek(&mut self, to: i64, what: &'static str) -> Result<(), VdbError> {
        match u64::try_from(to) {
            Ok(p) if p <= self.end => {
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
    /// Bytes that remain before the end.
    fn left(&self) -> u64 {
        self.end - self.pos
    }
    fn bytes(&mut self, n: usize, what: &'static str) -> Result<&[u8], VdbError> {
        let at = self.pos;
        self.skip(n, what)?;
        self.source.bytes(at, n)
    }
    /// Skips `n` bytes without reading them.
    fn skip(&mut self, n: usize, what: &'static str) -> Result<(), VdbError> {
        if n as u64 > self.left() {
            return Err(VdbError::Truncated {
                what,
                at: self.pos,
                len: self.end,
            });
        }
        self.pos += n as u64;
        Ok(())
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
        if n.saturating_mul(min_bytes.max(1)) as u64 > self.left() {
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
            self.skip(size, "a metadata value")?;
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
    cursor.skip(36, "the file's UUID")?;
    cursor.skip_metadata()?;
    let at = cursor.pos();
    let count = cursor.i32("the grid count")?;
    if count < 0 || count as u64 > cursor.left() {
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
pub fn grid_names(mut data: &[u8]) -> Result<Vec<String>, VdbError> {
    Ok(read_descriptors(&mut Cursor::new(&mut data))?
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

/// Per-node metadata of active-mask compression (OpenVDB's `NO_MASK_OR_INACTIVE_VALS` = 0 …
/// `NO_MASK_AND_ALL_VALS` = 6): which inactive values are stored besides the active ones.
#[derive(Clone, Copy)]
struct NodeMetadata {
    /// Inactive values stored after the byte (0, 1 or 2); without any, the first is the
    /// background, negated unless the byte is 0.
    inactive_values: u8,
    /// Whether a selection mask follows (which inactive voxels take the second value).
    selection_mask: bool,
    /// Whether every value is stored, active or not.
    all_values: bool,
}

impl NodeMetadata {
    fn from_byte(byte: u8) -> Option<Self> {
        let (inactive_values, selection_mask, all_values) = match byte {
            0 | 1 => (0, false, false),
            2 => (1, false, false),
            3 => (0, true, false),
            4 => (1, true, false),
            5 => (2, true, false),
            6 => (0, false, true),
            _ => return None,
        };
        Some(Self {
            inactive_values,
            selection_mask,
            all_values,
        })
    }
}

/// The metadata byte of a node whose values are all stored.
const NO_MASK_AND_ALL_VALS: u8 = 6;

/// A node's `count` values (`value_mask` selects the active ones), as OpenVDB's
/// `readCompressedValues` stores them.
fn node_values(
    cursor: &mut Cursor<'_>,
    storage: &Storage,
    value_mask: &[u64],
    count: usize,
) -> Result<Vec<f32>, VdbError> {
    StoredValues::read(cursor, storage, value_mask, count)?.decode(storage, value_mask)
}

/// A node's values as read, their chunk not yet decoded.
struct StoredValues {
    count: usize,
    inactive: [f32; 2],
    selection: Option<Vec<u64>>,
    active_only: bool,
    chunk: Option<codec::StoredChunk>,
}

impl StoredValues {
    fn read(
        cursor: &mut Cursor<'_>,
        storage: &Storage,
        value_mask: &[u64],
        count: usize,
    ) -> Result<Self, VdbError> {
        let at = cursor.pos();
        let byte = cursor.u8("a node's compression metadata")?;
        let Some(meta) = NodeMetadata::from_byte(byte) else {
            return Err(cursor.malformed_at(
                "a node's compression metadata",
                at,
                format!("{byte}, not 0 to 6"),
            ));
        };
        let bg = storage.background;
        let mut inactive = [if byte == 0 { bg } else { -bg }, bg];
        for value in inactive.iter_mut().take(meta.inactive_values as usize) {
            *value = cursor.f32("a node's inactive value")?;
        }
        let selection = if meta.selection_mask {
            Some(mask(cursor, count, "a node's selection mask")?)
        } else {
            None
        };
        let active_only = storage.compression & codec::ACTIVE_MASK != 0 && !meta.all_values;
        let stored = if active_only {
            value_mask.iter().map(|w| w.count_ones() as usize).sum()
        } else {
            count
        };
        let width = if storage.half { 2 } else { 4 };
        // OpenVDB's half reader writes no chunk at all for no values; the float one writes an
        // empty chunk.
        let chunk = if storage.half && stored == 0 {
            None
        } else {
            Some(codec::read_stored_chunk(
                cursor,
                storage.compression,
                stored * width,
                "a node's values",
            )?)
        };
        Ok(StoredValues {
            count,
            inactive,
            selection,
            active_only,
            chunk,
        })
    }

    /// The node's values: the chunk decoded, and the inactive ones filled in.
    fn decode(self, storage: &Storage, value_mask: &[u64]) -> Result<Vec<f32>, VdbError> {
        let raw = match self.chunk {
            Some(chunk) => chunk.decode()?,
            None => Vec::new(),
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
        if !self.active_only {
            return Ok(values);
        }
        let bg = storage.background;
        let mut next = values.into_iter();
        Ok((0..self.count)
            .map(|i| {
                if is_on(value_mask, i) {
                    next.next().unwrap_or(bg)
                } else {
                    let pick = self.selection.as_ref().is_some_and(|s| is_on(s, i));
                    self.inactive[pick as usize]
                }
            })
            .collect())
    }
}

/// A constant region: a tile of an internal node or the root.
struct Tile {
    origin: [i64; 3],
    edge: i64,
    value: f32,
    active: bool,
}

/// A leaf of the topology: where it is and which of its 8³ voxels (x slowest) are active; its
/// values come later, with the buffers.
struct Leaf {
    origin: [i64; 3],
    mask: [u64; 8],
}

/// A leaf's value mask.
fn leaf_mask(cursor: &mut Cursor<'_>) -> Result<[u64; 8], VdbError> {
    let b = cursor.bytes(64, "a leaf's value mask")?;
    Ok(std::array::from_fn(|w| {
        u64::from_le_bytes(std::array::from_fn(|i| b[8 * w + i]))
    }))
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
                mask: leaf_mask(cursor)?,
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
pub fn parse_vdb(mut data: &[u8], name: Option<&str>) -> Result<VoxelGrid, VdbError> {
    let t = parse_topology(&mut data, name)?;
    dense(&mut data, &t)
}

/// The grid of [`parse_vdb`] as a sparse grid: leaves become bricks and tiles constant bricks,
/// with no array over the active bounding box, which may be far bigger than memory.
pub fn parse_vdb_sparse(mut data: &[u8], name: Option<&str>) -> Result<SparseGrid, VdbError> {
    let t = parse_topology(&mut data, name)?;
    sparse(&mut data, &t)
}

/// A float grid's tree as read up to its buffers: tiles, leaves (their masks), and where it
/// lies; the leaves' values are read after, one at a time, by [`Tree::each_leaf`].
struct Tree {
    name: String,
    tiles: Vec<Tile>,
    leaves: Vec<Leaf>,
    background: f32,
    voxel_size: f64,
    translation: [f64; 3],
    storage: Storage,
    /// The active bounding box, index space, inclusive.
    active: ([i64; 3], [i64; 3]),
    /// Where the buffers start, and where the grid's bytes end.
    buffers: u64,
    end: u64,
}

impl Tree {
    /// The active box's voxel count.
    fn voxels(&self) -> u128 {
        region_voxels(self.active.0, self.active.1)
    }

    /// The voxels of the active box's resolution.
    fn resolution(&self) -> [usize; 3] {
        let (lo, hi) = self.active;
        std::array::from_fn(|i| (hi[i] - lo[i] + 1) as usize)
    }

    /// Tile `t` clipped to the active box (index space, inclusive), if they meet.
    fn clipped(&self, t: &Tile) -> Option<([i64; 3], [i64; 3])> {
        let (lo, hi) = self.active;
        let a = [0, 1, 2].map(|i| t.origin[i].max(lo[i]));
        let b = [0, 1, 2].map(|i| (t.origin[i] + t.edge - 1).min(hi[i]));
        (0..3).all(|i| a[i] <= b[i]).then_some((a, b))
    }

    /// Reads the buffers: each leaf's mask again and its 512 values, handed to `each` in
    /// topology order (x slowest), so no more than one leaf's values are held.
    fn each_leaf(
        &self,
        source: &mut dyn Source,
        mut each: impl FnMut(&Leaf, &[f32]) -> Result<(), VdbError>,
    ) -> Result<(), VdbError> {
        let mut cursor = Cursor {
            source,
            pos: self.buffers,
            end: self.end,
        };
        // Read in order, decoded a batch at a time in parallel, handed over in order.
        for batch in self.leaves.chunks(LEAF_BATCH) {
            let mut stored = Vec::with_capacity(batch.len());
            let mut failed = None;
            for leaf in batch {
                let at = cursor.pos();
                let read = leaf_mask(&mut cursor).and_then(|mask| {
                    if mask != leaf.mask {
                        return Err(cursor.malformed_at(
                            "a leaf's value mask",
                            at,
                            "different from the one in the tree's topology".into(),
                        ));
                    }
                    StoredValues::read(&mut cursor, &self.storage, &leaf.mask, 512)
                });
                match read {
                    Ok(s) => stored.push(s),
                    Err(e) => {
                        failed = Some(e);
                        break;
                    }
                }
            }
            use rayon::prelude::*;
            let decoded: Vec<Result<Vec<f32>, VdbError>> = stored
                .into_par_iter()
                .zip(batch)
                .map(|(s, leaf)| s.decode(&self.storage, &leaf.mask))
                .collect();
            for (values, leaf) in decoded.into_iter().zip(batch) {
                each(leaf, &values?)?;
            }
            if let Some(e) = failed {
                return Err(e);
            }
        }
        Ok(())
    }
}

fn parse_topology(source: &mut dyn Source, name: Option<&str>) -> Result<Tree, VdbError> {
    let mut cursor = Cursor::new(source);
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
    cursor.end = u64::try_from(d.end_pos).unwrap_or(u64::MAX).min(cursor.end);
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
    let active = active_box(name, &tiles, &leaves)?;
    Ok(Tree {
        name: name.to_owned(),
        tiles,
        leaves,
        active,
        background,
        voxel_size,
        translation,
        buffers: cursor.pos(),
        end: cursor.end,
        storage,
    })
}

/// The voxels of the index region `a..=b`.
fn region_voxels(a: [i64; 3], b: [i64; 3]) -> u128 {
    (0..3).map(|i| (b[i] - a[i] + 1) as u128).product()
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
        // Voxel n = (x·8 + y)·8 + z: word x of the mask holds the 64 (y, z) of that x, byte y
        // of a word the 8 z of that y.
        let Some(x_lo) = leaf.mask.iter().position(|&w| w != 0) else {
            continue;
        };
        let x_hi = 7 - leaf.mask.iter().rev().position(|&w| w != 0).unwrap_or(0);
        let yz = leaf.mask.iter().fold(0u64, |a, &w| a | w);
        let y_lo = yz.trailing_zeros() as usize / 8;
        let y_hi = 7 - yz.leading_zeros() as usize / 8;
        let z = (0..8).fold(0u8, |a, y| a | (yz >> (8 * y)) as u8);
        let (z_lo, z_hi) = (z.trailing_zeros() as usize, 7 - z.leading_zeros() as usize);
        let o = leaf.origin;
        grow(
            [o[0] + x_lo as i64, o[1] + y_lo as i64, o[2] + z_lo as i64],
            [o[0] + x_hi as i64, o[1] + y_hi as i64, o[2] + z_hi as i64],
        );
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

/// The sparse grid over the active bounding box of `tree`, its leaves read one at a time from
/// `source`: the lattice's phase puts OpenVDB's leaves (8³, at multiples of 8 in index space) on
/// its bricks.
fn sparse(source: &mut dyn Source, tree: &Tree) -> Result<SparseGrid, VdbError> {
    let name = tree.name.as_str();
    let (lo, hi) = tree.active;
    let bounds = world_bounds(name, (lo, hi), tree.voxel_size, tree.translation)?;
    let res = tree.resolution();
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
    tree.each_leaf(source, |leaf, leaf_values| {
        // The leaf's brick, and its values x fastest (OpenVDB stores them x slowest); voxels
        // outside the active box are dropped by the builder.
        let brick: [i64; 3] =
            std::array::from_fn(|i| (leaf.origin[i] - lo[i] + phase[i] as i64).div_euclid(8));
        if (0..3).any(|i| brick[i] < 0 || brick[i] as usize >= per_axis[i]) {
            return Ok(());
        }
        let mut values = [0.0f32; crate::sparse::BRICK_VOXELS];
        for (n, &v) in leaf_values.iter().enumerate() {
            let (x, y, z) = (n >> 6, (n >> 3) & 7, n & 7);
            values[(z * 8 + y) * 8 + x] = v;
        }
        b.insert(brick.map(|c| c as usize), &values)
            .map_err(invalid)
    })?;
    Ok(b.finish())
}

/// The dense grid over the active bounding box of `tree`, its leaves read one at a time from
/// `source`.
fn dense(source: &mut dyn Source, tree: &Tree) -> Result<VoxelGrid, VdbError> {
    let name = tree.name.as_str();
    let (lo, hi) = tree.active;
    let res = tree.resolution();
    let count = tree.voxels();
    if count > crate::MAX_VOXELS as u128 {
        return Err(VdbError::Unsupported(format!(
            "grid '{name}' has an active bounding box of {res:?} voxels, more than the limit \
             of {} (MAX_VOXELS)",
            crate::MAX_VOXELS
        )));
    }
    crate::budget::check_items::<f32>("the .vdb grid's voxels", count)?;
    let mut sigma = vec![tree.background; count as usize];
    let index = |p: [i64; 3]| -> Option<usize> {
        let q = [0, 1, 2].map(|i| p[i] - lo[i]);
        (0..3)
            .all(|i| q[i] >= 0 && (q[i] as usize) < res[i])
            .then(|| (q[2] as usize * res[1] + q[1] as usize) * res[0] + q[0] as usize)
    };
    for t in &tree.tiles {
        let Some((a, b)) = tree.clipped(t) else {
            continue;
        };
        for z in a[2]..=b[2] {
            for y in a[1]..=b[1] {
                let (Some(from), Some(to)) = (index([a[0], y, z]), index([b[0], y, z])) else {
                    continue;
                };
                sigma[from..=to].fill(t.value);
            }
        }
    }
    tree.each_leaf(source, |leaf, values| {
        for (n, &v) in values.iter().enumerate() {
            if let Some(i) = index(child_origin(leaf.origin, n, LEAF_LOG2, 0)) {
                sigma[i] = v;
            }
        }
        Ok(())
    })?;
    let bounds = world_bounds(name, (lo, hi), tree.voxel_size, tree.translation)?;
    VoxelGrid::new(res, bounds, sigma).map_err(|source| VdbError::InvalidGrid {
        name: name.into(),
        source,
    })
}

/// Reads grid `name` of the `.vdb` file at `path` as a sparse grid (see [`parse_vdb_sparse`]),
/// through a window of the file's bytes.
pub fn read_vdb_sparse(path: &Path, name: Option<&str>) -> Result<SparseGrid, super::IoError> {
    read_with(path, name, sparse)
}

/// The summary of grid `name` of the `.vdb` file at `path` (what [`read_vdb_sparse`]'s grid would
/// report), read leaf by leaf without building the grid, so it needs the memory of the
/// topology alone. σ_t is validated as the readers do.
pub fn summarise_vdb(path: &Path, name: Option<&str>) -> Result<GridSummary, super::IoError> {
    read_with(path, name, |source, tree| {
        let name = tree.name.as_str();
        let resolution = tree.resolution();
        let (lo, hi) = tree.active;
        let bounds = world_bounds(name, (lo, hi), tree.voxel_size, tree.translation)?;
        let invalid = |voxel: [i64; 3], value: f32| VdbError::InvalidGrid {
            name: name.into(),
            source: crate::GridError::InvalidSigma {
                voxel: std::array::from_fn(|i| (voxel[i] - lo[i]) as usize),
                value,
            },
        };
        let valid = |v: f32| (0.0..f32::INFINITY).contains(&v);
        let mut summary = GridSummary::start(resolution, bounds);
        let total = tree.voxels();
        let mut covered = 0u128;
        for t in &tree.tiles {
            let Some((a, b)) = tree.clipped(t) else {
                continue;
            };
            if !valid(t.value) {
                return Err(invalid(a, t.value));
            }
            let count = region_voxels(a, b);
            summary.add_repeated(t.value + 0.0, count as usize);
            covered += count;
        }
        let mut inside = Vec::with_capacity(512);
        tree.each_leaf(source, |leaf, values| {
            inside.clear();
            for (n, &v) in values.iter().enumerate() {
                let p = child_origin(leaf.origin, n, LEAF_LOG2, 0);
                if (0..3).all(|i| lo[i] <= p[i] && p[i] <= hi[i]) {
                    if !valid(v) {
                        return Err(invalid(p, v));
                    }
                    inside.push(v + 0.0);
                }
            }
            summary.add(&inside);
            covered += inside.len() as u128;
            Ok(())
        })?;
        if covered > total {
            return Err(VdbError::Malformed {
                what: "the tree",
                at: tree.buffers,
                detail: "nodes that overlap".into(),
            });
        }
        if covered < total {
            if !valid(tree.background) {
                return Err(invalid(lo, tree.background));
            }
            summary.add_repeated(tree.background + 0.0, (total - covered) as usize);
        }
        Ok(summary)
    })
}

/// Reads the topology of grid `name` of the `.vdb` file at `path`, through a window of its
/// bytes, then builds what `build` makes of it, the leaves'
/// values read straight into it.
fn read_with<T>(
    path: &Path,
    name: Option<&str>,
    build: impl FnOnce(&mut dyn Source, &Tree) -> Result<T, VdbError>,
) -> Result<T, super::IoError> {
    let mut source = FileSource::open(path)?;
    let in_file = |source| super::IoError::Vdb {
        path: path.to_owned(),
        source,
    };
    let tree = parse_topology(&mut source, name).map_err(in_file)?;
    build(&mut source, &tree).map_err(in_file)
}

/// Reads grid `name` of the `.vdb` file at `path` once, through a window of its bytes, dense
/// where `dense(resolution, occupied)` says so (the active bounding box's voxels, and the
/// fraction of them the topology marks active) and sparse otherwise, building only the one
/// chosen: the topology is read first, then each leaf's values straight into the grid.
pub fn read_vdb_choosing(
    path: &Path,
    name: Option<&str>,
    dense: impl FnOnce([usize; 3], f64) -> bool,
) -> Result<super::HeldGrid, super::IoError> {
    read_with(path, name, |source, tree| {
        let resolution = tree.resolution();
        let mut active: u128 = tree
            .leaves
            .iter()
            .map(|l| l.mask.iter().map(|w| w.count_ones() as u128).sum::<u128>())
            .sum();
        for t in tree.tiles.iter().filter(|t| t.active) {
            if let Some((a, b)) = tree.clipped(t) {
                active += region_voxels(a, b);
            }
        }
        Ok(if dense(resolution, active as f64 / tree.voxels() as f64) {
            super::HeldGrid::Dense(self::dense(source, tree)?)
        } else {
            super::HeldGrid::Sparse(sparse(source, tree)?)
        })
    })
}

/// Reads grid `name` of the `.vdb` file at `path` (see [`parse_vdb`] for `None`).
pub fn read_vdb(path: &Path, name: Option<&str>) -> Result<VoxelGrid, super::IoError> {
    read_with(path, name, dense)
}

#[cfg(test)]
mod tests;
