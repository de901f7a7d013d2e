//! The `.vtx` file: a versioned header, a range-coded brick index, and one range-coded stream per
//! chunk of bricks, each part with its CRC-32.
//!
//! Layout (little endian):
//!
//! | bytes | what |
//! | --- | --- |
//! | 8 | magic `VOXTAUvx` |
//! | 2, 2 | format version (3; files of versions 1 and 2 are read too: version 1 has no interpolated chunks, neither has zstd chunks of f32 voxels, and both adapt their models at fixed rates), flags (bit 0: a levels section follows the chunks; the other bits 0) |
//! | 3 × 4 | resolution (voxels along x, y, z) |
//! | 3, 1, 1, 3 | the brick lattice's phase, brick edge (8), chunk edge in bricks (4), zeros |
//! | 6 × 8 | bounds `xmin ymin zmin xmax ymax zmax`, f64 |
//! | 8 | quantisation step Δ (0: no quantised brick), f64 |
//! | 8 | decoder: 0 (none), then 7 zero bytes |
//! | 8 | the decoder's model hash (0 for none) |
//! | 4, 4 | palette length, constants length |
//! | 4 × n | the palette, f32 |
//! | 4 × m | the constant bricks' values, f32 |
//! | 8, 4 | index length, its CRC-32 |
//! | 4 | the header's CRC-32 (everything before) |
//! | … | the index: per brick of the lattice (x fastest) empty, constant (which) or coded; then, for each chunk that holds coded bricks, how it is coded and its length in bytes |
//! | … | per such chunk, in chunk raster order: its stream, then its CRC-32 |
//! | … | with flags bit 0: the levels section ([`super::levels`]), its length (8 bytes) and its CRC-32 (4) |
//!
//! A reader checks every part before trusting it: magic, version, the header's CRC and sizes
//! against the file's length before allocating, the index's CRC, the chunk lengths against the
//! file's length (no byte missing, none left over), and each chunk's CRC when it reads it.

use super::VtxError;
use super::codec::{CHUNK, Params};
use super::entropy::{Adaptation, Bit, Decoder, Encoder, IntegerModel};
use voxel_grid::Bounds;
use voxel_grid::sparse::{BRICK, SparseError};

/// The file's first eight bytes.
pub const MAGIC: &[u8; 8] = b"VOXTAUvx";
/// The format version this build writes.
pub const VERSION: u16 = 3;
/// The oldest format version this build reads.
pub const OLDEST_VERSION: u16 = 1;
/// Bytes of the fixed part of the header (before the palette).
const FIXED: usize = 8 + 4 + 12 + 8 + 48 + 8 + 16 + 8;

/// Per brick of the lattice: 0 empty, 1 coded (in its chunk's stream), `2 + i` constant
/// `constants[i]`.
pub(crate) type Class = u32;
pub(crate) const EMPTY: Class = 0;
pub(crate) const CODED: Class = 1;

/// How a chunk's stream is coded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ChunkKind {
    /// Range coded by `codec::ChunkCoder`.
    Predicted,
    /// Palette bricks as one byte per voxel (0 empty, `k + 1` palette value `k`), compressed by
    /// zstd: for regular structures (a Menger sponge, say) whose repeats a dictionary coder finds
    /// and a voxel's neighbourhood does not predict.
    Zstd,
    /// Quantised bricks: their occupancy, then their values coarse to fine, each a residual
    /// against an interpolation of decoded voxels (`codec::interpolate`). From version 2.
    Interpolated,
    /// Exact bricks as the chunk's f32 σ_t in raster order (little endian, 0 where empty),
    /// compressed by zstd: for fields whose values recur exactly along shifted rows (a linear
    /// ramp, a centred Gaussian), which a dictionary coder finds and a causal prediction, which
    /// leaves a few bits of residual per voxel, does not. From version 3.
    FloatZstd,
}

/// What the header says.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Header {
    /// The format version the file was written in.
    pub(crate) version: u16,
    pub(crate) resolution: [usize; 3],
    pub(crate) phase: [usize; 3],
    pub(crate) bounds: Bounds,
    pub(crate) params: Params,
    pub(crate) constants: Vec<f32>,
}

impl Header {
    /// How the file's adaptive models adapt (by its version).
    pub(crate) fn adaptation(&self) -> Adaptation {
        Adaptation::of_version(self.version)
    }

    /// Bricks along each axis.
    pub(crate) fn bricks(&self) -> [usize; 3] {
        std::array::from_fn(|a| (self.resolution[a] + self.phase[a]).div_ceil(BRICK))
    }

    /// Chunks along each axis.
    pub(crate) fn chunks(&self) -> [usize; 3] {
        self.bricks().map(|n| n.div_ceil(CHUNK))
    }
}

/// The whole file from its parts: the header, the brick classes and the chunk streams (in
/// chunk raster order, one per chunk holding coded bricks).
pub(crate) fn assemble(
    header: &Header,
    classes: &[Class],
    chunks: &[(ChunkKind, Vec<u8>)],
) -> Vec<u8> {
    let index = encode_index(header, classes, chunks);
    let mut out = Vec::with_capacity(
        FIXED
            + 4 * (header.params.palette.len() + header.constants.len())
            + 16
            + index.len()
            + chunks.iter().map(|c| c.1.len() + 4).sum::<usize>(),
    );
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&header.version.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    for n in header.resolution {
        out.extend_from_slice(&(n as u32).to_le_bytes());
    }
    out.extend(header.phase.map(|p| p as u8));
    out.extend([BRICK as u8, CHUNK as u8, 0, 0, 0]);
    for v in header
        .bounds
        .min()
        .to_array()
        .into_iter()
        .chain(header.bounds.max().to_array())
    {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&header.params.step.to_le_bytes());
    out.extend_from_slice(&[0u8; 16]);
    out.extend_from_slice(&(header.params.palette.len() as u32).to_le_bytes());
    out.extend_from_slice(&(header.constants.len() as u32).to_le_bytes());
    for v in header.params.palette.iter().chain(&header.constants) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&(index.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&index).to_le_bytes());
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out.extend_from_slice(&index);
    for (_, c) in chunks {
        out.extend_from_slice(c);
        out.extend_from_slice(&crc32fast::hash(c).to_le_bytes());
    }
    out
}

/// The models of the index stream.
struct IndexModels {
    occupied: [Bit; 8],
    coded: [Bit; 4],
    constant: IntegerModel,
    kind: Bit,
    interpolated: Bit,
    float: Bit,
    length: IntegerModel,
}

impl IndexModels {
    fn new() -> Self {
        IndexModels {
            occupied: [Bit::default(); 8],
            coded: [Bit::default(); 4],
            constant: IntegerModel::new(1),
            kind: Bit::default(),
            interpolated: Bit::default(),
            float: Bit::default(),
            length: IntegerModel::new(1),
        }
    }
}

/// The contexts of brick `i` (coordinates `b`): whether its −x, −y, −z neighbours are occupied,
/// and how many of them are coded.
fn index_contexts(
    classes: &[Class],
    bricks: [usize; 3],
    b: [usize; 3],
    i: usize,
) -> (usize, usize) {
    let strides = [1, bricks[0], bricks[0] * bricks[1]];
    let (mut occupied, mut coded) = (0, 0);
    for a in 0..3 {
        if b[a] > 0 {
            let c = classes[i - strides[a]];
            occupied |= ((c != EMPTY) as usize) << a;
            coded += (c == CODED) as usize;
        }
    }
    (occupied, coded.min(3))
}

/// Whether a file may hold interpolated chunks, and its index flags which ones are: from
/// version 2, in files with a quantisation step (a lossless file has none, and spends no bit on
/// them).
pub(crate) fn interpolation_flags(header: &Header) -> bool {
    header.version >= 2 && header.params.step > 0.0
}

/// Whether a file may hold zstd chunks of f32 voxels, and its index says which zstd chunks
/// are: from version 3.
pub(crate) fn float_zstd_flags(header: &Header) -> bool {
    header.version >= 3
}

fn encode_index(header: &Header, classes: &[Class], chunks: &[(ChunkKind, Vec<u8>)]) -> Vec<u8> {
    let mut e = Encoder::new(header.adaptation());
    let mut m = IndexModels::new();
    let bricks = header.bricks();
    let mut last_constant = 0i64;
    for (i, &class) in classes.iter().enumerate() {
        let b = [
            i % bricks[0],
            (i / bricks[0]) % bricks[1],
            i / (bricks[0] * bricks[1]),
        ];
        let (occupied_ctx, coded_ctx) = index_contexts(classes, bricks, b, i);
        e.bit(&mut m.occupied[occupied_ctx], class != EMPTY);
        if class == EMPTY {
            continue;
        }
        e.bit(&mut m.coded[coded_ctx], class == CODED);
        if class >= 2 {
            let index = (class - 2) as i64;
            m.constant.encode(&mut e, 0, index - last_constant);
            last_constant = index;
        }
    }
    for (kind, c) in chunks {
        let zstd = matches!(kind, ChunkKind::Zstd | ChunkKind::FloatZstd);
        e.bit(&mut m.kind, zstd);
        if zstd && float_zstd_flags(header) {
            e.bit(&mut m.float, *kind == ChunkKind::FloatZstd);
        } else if !zstd && interpolation_flags(header) {
            e.bit(&mut m.interpolated, *kind == ChunkKind::Interpolated);
        }
        m.length.encode(&mut e, 0, c.len() as i64);
    }
    e.finish()
}

/// What the index says: each brick's class and the byte length of each chunk holding coded
/// bricks (chunk raster order).
pub(crate) struct Index {
    pub(crate) classes: Vec<Class>,
    /// Per chunk of the chunk lattice (x fastest): its stream's offset in the file, length (0
    /// for chunks without coded bricks) and kind.
    pub(crate) chunks: Vec<(u64, u32, ChunkKind)>,
}

/// The header flag of a file with a levels section.
pub(crate) const LEVELS_FLAG: u16 = 1;
/// Bytes after a levels section: its length and its CRC-32.
pub(crate) const LEVELS_TRAILER: u64 = 12;

/// What [`read_header`] finds: the header, the index's length, CRC and offset, and whether a
/// levels section follows the chunks.
pub(crate) struct HeaderRead {
    pub(crate) header: Header,
    pub(crate) index_len: u64,
    pub(crate) index_crc: u32,
    pub(crate) header_len: usize,
    pub(crate) levels: bool,
}

/// Reads the header of `bytes` (the file's first bytes, at least [`header_length`] of them).
pub(crate) fn read_header(bytes: &[u8], file_len: u64) -> Result<HeaderRead, VtxError> {
    let corrupt = |reason: String| VtxError::Corrupt { reason };
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(VtxError::NotVtx {
            found: bytes[..bytes.len().min(8)].to_vec(),
        });
    }
    if bytes.len() < FIXED + 16 {
        return Err(corrupt(format!(
            "the header needs at least {} bytes, the file has {}",
            FIXED + 16,
            file_len
        )));
    }
    let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]);
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
    let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().expect("8 bytes"));
    let f64_at = |o: usize| f64::from_le_bytes(bytes[o..o + 8].try_into().expect("8 bytes"));
    let version = u16_at(8);
    if !(OLDEST_VERSION..=VERSION).contains(&version) {
        return Err(VtxError::UnsupportedVersion { version });
    }
    let palette_len = u32_at(FIXED - 8) as usize;
    let constants_len = u32_at(FIXED - 4) as usize;
    let lists = (palette_len as u64 + constants_len as u64) * 4;
    let header_len = FIXED as u64 + lists + 16;
    if header_len > file_len || header_len > bytes.len() as u64 {
        return Err(corrupt(format!(
            "the header declares {palette_len} palette values and {constants_len} constants, more than the file holds"
        )));
    }
    let header_len = header_len as usize;
    let crc = u32_at(header_len - 4);
    if crc32fast::hash(&bytes[..header_len - 4]) != crc {
        return Err(corrupt("the header's checksum does not match".to_owned()));
    }
    let flags = u16_at(10);
    if flags & !LEVELS_FLAG != 0 || bytes[27] as usize != BRICK || bytes[28] as usize != CHUNK {
        return Err(corrupt(
            "the header's flags or brick sizes are not this version's".to_owned(),
        ));
    }
    if u64_at(88) != 0 || u64_at(96) != 0 {
        return Err(VtxError::UnknownDecoder {
            kind: bytes[88],
            hash: u64_at(96),
        });
    }
    let resolution: [usize; 3] = std::array::from_fn(|a| u32_at(12 + 4 * a) as usize);
    let phase: [usize; 3] = std::array::from_fn(|a| bytes[24 + a] as usize);
    if phase.iter().any(|&p| p >= BRICK) {
        return Err(corrupt(format!(
            "the brick lattice's phase {phase:?} is not below 8"
        )));
    }
    let bounds = Bounds::new(
        [f64_at(32), f64_at(40), f64_at(48)],
        [f64_at(56), f64_at(64), f64_at(72)],
    )
    .map_err(|e| corrupt(e.to_string()))?;
    let step = f64_at(80);
    if !(step >= 0.0 && step.is_finite()) {
        return Err(corrupt(format!(
            "the quantisation step {step} is not a finite number ≥ 0"
        )));
    }
    let floats = |start: usize, n: usize| -> Vec<f32> {
        (0..n)
            .map(|k| {
                f32::from_le_bytes(
                    bytes[start + 4 * k..start + 4 * k + 4]
                        .try_into()
                        .expect("4 bytes"),
                )
            })
            .collect()
    };
    let palette = floats(FIXED, palette_len);
    let constants = floats(FIXED + 4 * palette_len, constants_len);
    if palette
        .iter()
        .chain(&constants)
        .any(|&v| !(v > 0.0 && v.is_finite()))
    {
        return Err(corrupt(
            "a palette or constant value is not a finite σ_t > 0".to_owned(),
        ));
    }
    let index_len = u64_at(header_len - 16);
    let index_crc = u32_at(header_len - 8);
    if resolution.contains(&0) {
        return Err(corrupt(format!(
            "the resolution {resolution:?} has a zero axis"
        )));
    }
    Ok(HeaderRead {
        header: Header {
            version,
            resolution,
            phase,
            bounds,
            params: Params { step, palette },
            constants,
        },
        index_len,
        index_crc,
        header_len,
        levels: flags & LEVELS_FLAG != 0,
    })
}

/// Where the chunks of a file end: before its levels section when `levels` (the section's
/// payload then spans the returned offset to `file_len − 12`, and the length it declares is
/// returned too), at the end of the file otherwise. `trailer` is the file's last 12 bytes.
pub(crate) fn chunks_end(
    levels: bool,
    trailer: &[u8],
    data_start: u64,
    file_len: u64,
) -> Result<(u64, u64, u32), VtxError> {
    if !levels {
        return Ok((file_len, 0, 0));
    }
    if file_len < data_start + LEVELS_TRAILER || trailer.len() != LEVELS_TRAILER as usize {
        return Err(VtxError::Truncated {
            expected: data_start + LEVELS_TRAILER,
            found: file_len,
        });
    }
    let len = u64::from_le_bytes(trailer[..8].try_into().expect("8 bytes"));
    let crc = u32::from_le_bytes(trailer[8..].try_into().expect("4 bytes"));
    if len > file_len - LEVELS_TRAILER - data_start {
        return Err(VtxError::Corrupt {
            reason: format!("the levels section declares {len} bytes, more than the file holds"),
        });
    }
    Ok((file_len - LEVELS_TRAILER - len, len, crc))
}

/// Appends a levels section of `payload` to a whole file `bytes` (one without a section),
/// flagging it in the header.
pub(crate) fn append_levels(bytes: &mut Vec<u8>, payload: &[u8]) -> Result<(), VtxError> {
    let read = read_header(bytes, bytes.len() as u64)?;
    if read.levels {
        return Err(VtxError::Corrupt {
            reason: "the file already has a levels section".to_owned(),
        });
    }
    let header_len = read.header_len;
    bytes[10..12].copy_from_slice(&LEVELS_FLAG.to_le_bytes());
    let crc = crc32fast::hash(&bytes[..header_len - 4]);
    bytes[header_len - 4..header_len].copy_from_slice(&crc.to_le_bytes());
    bytes.extend_from_slice(payload);
    bytes.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    Ok(())
}

/// Decodes the index (`bytes`, already checked against its CRC) of a file with `header`; the
/// chunks start at `data_start` and the file is `file_len` bytes.
pub(crate) fn decode_index(
    header: &Header,
    bytes: &[u8],
    data_start: u64,
    file_len: u64,
) -> Result<Index, VtxError> {
    let corrupt = |reason: String| VtxError::Corrupt { reason };
    let bricks = header.bricks();
    let count = bricks.iter().map(|&n| n as u128).product::<u128>();
    if count > voxel_grid::sparse::MAX_BRICKS as u128 {
        return Err(VtxError::Grid(SparseError::TooManyBricks {
            resolution: header.resolution,
            bricks: count.min(u64::MAX as u128) as u64,
        }));
    }
    voxel_grid::budget::check_items::<Class>("the brick index of a .vtx file", count)
        .map_err(|e| VtxError::Grid(SparseError::Memory(e)))?;
    let count = count as usize;
    let mut d = Decoder::new(bytes, header.adaptation())
        .map_err(|_| corrupt("the index is not whole words".to_owned()))?;
    let mut m = IndexModels::new();
    let mut classes = vec![EMPTY; count];
    let invalid = |_| corrupt("the brick index does not decode".to_owned());
    let mut last_constant = 0i64;
    for i in 0..count {
        let b = [
            i % bricks[0],
            (i / bricks[0]) % bricks[1],
            i / (bricks[0] * bricks[1]),
        ];
        let (occupied_ctx, coded_ctx) = index_contexts(&classes, bricks, b, i);
        if !d.bit(&mut m.occupied[occupied_ctx]).map_err(invalid)? {
            continue;
        }
        classes[i] = if d.bit(&mut m.coded[coded_ctx]).map_err(invalid)? {
            CODED
        } else {
            let index = last_constant + m.constant.decode(&mut d, 0).map_err(invalid)?;
            if index < 0 || index as usize >= header.constants.len() {
                return Err(corrupt(format!(
                    "brick {b:?} names constant {index} of {}",
                    header.constants.len()
                )));
            }
            last_constant = index;
            2 + index as Class
        };
    }
    let chunk_dims = header.chunks();
    let mut chunks = vec![(0u64, 0u32, ChunkKind::Predicted); chunk_dims.iter().product()];
    let mut offset = data_start;
    for (c, slot) in chunks.iter_mut().enumerate() {
        let cc = voxel_grid::unflatten(c, chunk_dims);
        if !chunk_bricks(header, cc).any(|i| classes[i] == CODED) {
            continue;
        }
        let kind = if d.bit(&mut m.kind).map_err(invalid)? {
            if float_zstd_flags(header) && d.bit(&mut m.float).map_err(invalid)? {
                ChunkKind::FloatZstd
            } else {
                ChunkKind::Zstd
            }
        } else if interpolation_flags(header) && d.bit(&mut m.interpolated).map_err(invalid)? {
            ChunkKind::Interpolated
        } else {
            ChunkKind::Predicted
        };
        let len = m.length.decode(&mut d, 0).map_err(invalid)?;
        if len <= 0 || len as u64 > file_len {
            return Err(corrupt(format!("chunk {cc:?} declares {len} bytes")));
        }
        let len = len as u64;
        if offset + len + 4 > file_len {
            return Err(VtxError::Truncated {
                expected: offset + len + 4,
                found: file_len,
            });
        }
        *slot = (offset, len as u32, kind);
        offset += len + 4;
    }
    if offset != file_len {
        return Err(if offset > file_len {
            VtxError::Truncated {
                expected: offset,
                found: file_len,
            }
        } else {
            corrupt(format!("{} bytes follow the last chunk", file_len - offset))
        });
    }
    Ok(Index { classes, chunks })
}

/// The lattice indices of the bricks of chunk `c` (in raster order).
pub(crate) fn chunk_bricks(header: &Header, c: [usize; 3]) -> impl Iterator<Item = usize> + use<> {
    let bricks = header.bricks();
    let range: [std::ops::Range<usize>; 3] =
        std::array::from_fn(|a| CHUNK * c[a]..(CHUNK * (c[a] + 1)).min(bricks[a]));
    let [rx, ry, rz] = range;
    rz.flat_map(move |z| {
        let rx = rx.clone();
        ry.clone()
            .flat_map(move |y| rx.clone().map(move |x| (z * bricks[1] + y) * bricks[0] + x))
    })
}

/// Recomputes every checksum of `bytes` (a `.vtx` whose header and index still parse) in place,
/// so a mutated payload reaches the decoders instead of stopping at a CRC: what the fuzz suite
/// uses. Returns false, changing nothing, when the header's lengths do not fit the bytes.
pub fn reseal(bytes: &mut [u8]) -> bool {
    if bytes.len() < FIXED + 16 || &bytes[..8] != MAGIC {
        return false;
    }
    let u32_at = |b: &[u8], o: usize| u32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes"));
    let lists = (u32_at(bytes, FIXED - 8) as u64 + u32_at(bytes, FIXED - 4) as u64) * 4;
    let header_len = FIXED as u64 + lists + 16;
    if header_len > bytes.len() as u64 {
        return false;
    }
    let header_len = header_len as usize;
    let index_len = u64::from_le_bytes(
        bytes[header_len - 16..header_len - 8]
            .try_into()
            .expect("8 bytes"),
    );
    if index_len > (bytes.len() - header_len) as u64 {
        return false;
    }
    let index_end = header_len + index_len as usize;
    let index_crc = crc32fast::hash(&bytes[header_len..index_end]);
    bytes[header_len - 8..header_len - 4].copy_from_slice(&index_crc.to_le_bytes());
    let header_crc = crc32fast::hash(&bytes[..header_len - 4]);
    bytes[header_len - 4..header_len].copy_from_slice(&header_crc.to_le_bytes());
    let file_len = bytes.len() as u64;
    let Ok(read) = read_header(bytes, file_len) else {
        return true;
    };
    let trailer_at = bytes.len().saturating_sub(LEVELS_TRAILER as usize);
    let Ok((end, levels_len, _)) = chunks_end(
        read.levels,
        &bytes[trailer_at..],
        index_end as u64,
        file_len,
    ) else {
        return true;
    };
    if read.levels {
        let (o, l) = (end as usize, levels_len as usize);
        let crc = crc32fast::hash(&bytes[o..o + l]);
        bytes[o + l + 8..o + l + 12].copy_from_slice(&crc.to_le_bytes());
    }
    let Ok(index) = decode_index(
        &read.header,
        &bytes[header_len..index_end],
        index_end as u64,
        end,
    ) else {
        return true;
    };
    for &(offset, chunk_len, _) in &index.chunks {
        if chunk_len > 0 {
            let (o, l) = (offset as usize, chunk_len as usize);
            let crc = crc32fast::hash(&bytes[o..o + l]);
            bytes[o + l..o + l + 4].copy_from_slice(&crc.to_le_bytes());
        }
    }
    true
}
