//! The value codecs of OpenVDB files: a chunk is an `i64` byte count and then either the raw
//! bytes (count ≤ 0: `-count` bytes), a zlib stream (zip), or a blosc frame. Every size the file
//! declares is checked against the size the reader expects before anything is decoded, so a
//! corrupt count is an error, never a large allocation.

use super::{Cursor, VdbError};

/// `COMPRESS_ZIP`: chunks are zlib streams.
pub const ZIP: u32 = 0x1;
/// `COMPRESS_ACTIVE_MASK`: nodes store only their active values (and at most two inactive ones).
pub const ACTIVE_MASK: u32 = 0x2;
/// `COMPRESS_BLOSC`: chunks are blosc frames.
pub const BLOSC: u32 = 0x4;

/// A chunk as the file stores it, read but not yet decoded (so that many can be decoded at
/// once, in parallel).
pub enum StoredChunk {
    /// Stored uncompressed.
    Raw(Vec<u8>),
    /// Compressed: the packed bytes, where they start in the file, the decoded size expected,
    /// and whether they are a blosc frame (else a zlib stream).
    Packed {
        packed: Vec<u8>,
        at: u64,
        bytes: usize,
        blosc: bool,
        what: &'static str,
    },
}

impl StoredChunk {
    /// The chunk's decoded bytes, exactly as many as expected.
    pub fn decode(self) -> Result<Vec<u8>, VdbError> {
        match self {
            StoredChunk::Raw(raw) => Ok(raw),
            StoredChunk::Packed {
                packed,
                at,
                bytes,
                blosc,
                what,
            } => if blosc {
                blosc_decode(&packed, bytes)
            } else {
                zlib_decode(&packed, bytes)
            }
            .map_err(|detail| VdbError::Malformed { what, at, detail }),
        }
    }
}

/// Reads one chunk of `bytes` decoded bytes under `compression`, leaving it coded.
pub fn read_stored_chunk(
    cursor: &mut Cursor<'_>,
    compression: u32,
    bytes: usize,
    what: &'static str,
) -> Result<StoredChunk, VdbError> {
    if compression & (ZIP | BLOSC) == 0 {
        return Ok(StoredChunk::Raw(cursor.bytes(bytes, what)?.to_vec()));
    }
    let at = cursor.pos();
    let count = cursor.i64(what)?;
    if count <= 0 {
        // Stored uncompressed (too small, or incompressible).
        let raw = count.unsigned_abs();
        if raw != bytes as u64 {
            return Err(cursor.malformed_at(
                what,
                at,
                format!("an uncompressed chunk of {raw} bytes where {bytes} were expected"),
            ));
        }
        return Ok(StoredChunk::Raw(cursor.bytes(bytes, what)?.to_vec()));
    }
    // Neither codec grows data by more than a few bytes per block: a larger count is corrupt,
    // and is refused before anything that large is read.
    if count as u64 > bytes as u64 + bytes as u64 / 8 + 1024 {
        return Err(cursor.malformed_at(
            what,
            at,
            format!("a compressed chunk of {count} bytes for {bytes} decoded bytes"),
        ));
    }
    let packed_at = cursor.pos();
    Ok(StoredChunk::Packed {
        packed: cursor.bytes(count as usize, what)?.to_vec(),
        at: packed_at,
        bytes,
        blosc: compression & BLOSC != 0,
        what,
    })
}

/// Inflates a zlib stream that must decode to exactly `bytes` bytes.
fn zlib_decode(packed: &[u8], bytes: usize) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let mut out = Vec::with_capacity(bytes);
    // One byte more than expected, to tell a long stream from an exact one.
    flate2::read::ZlibDecoder::new(packed)
        .take(bytes as u64 + 1)
        .read_to_end(&mut out)
        .map_err(|e| format!("a zlib stream that does not inflate ({e})"))?;
    if out.len() != bytes {
        return Err(format!(
            "a zlib stream of {}{} bytes where {bytes} were expected",
            out.len().min(bytes),
            if out.len() > bytes { "+" } else { "" }
        ));
    }
    Ok(out)
}

/// blosc frame flags (byte 2 of its header).
const BLOSC_SHUFFLE: u8 = 0x1;
const BLOSC_MEMCPYED: u8 = 0x2;
const BLOSC_BITSHUFFLE: u8 = 0x4;
const BLOSC_DELTA: u8 = 0x8;
const BLOSC_NO_SPLIT: u8 = 0x10;
const BLOSC_HEADER: usize = 16;
/// blosc splits a block into one stream per byte of a value only for values of at most this
/// many bytes.
const BLOSC_MAX_SPLITS: usize = 16;

/// Decodes a blosc (version 1 format) frame that must decode to exactly `bytes` bytes: frames
/// copied verbatim, and frames of LZ4 or zlib blocks with or without byte shuffling, which is what
/// OpenVDB writes. Bit shuffling, delta coding and the blosclz, snappy and zstd codecs are named
/// errors.
pub fn blosc_decode(frame: &[u8], bytes: usize) -> Result<Vec<u8>, String> {
    if frame.len() < BLOSC_HEADER {
        return Err(format!(
            "a blosc frame of {} bytes, shorter than its header",
            frame.len()
        ));
    }
    let word = |i: usize| u32::from_le_bytes([frame[i], frame[i + 1], frame[i + 2], frame[i + 3]]);
    let (version, flags, typesize) = (frame[0], frame[2], frame[3] as usize);
    let (nbytes, blocksize, cbytes) = (word(4) as usize, word(8) as usize, word(12) as usize);
    if version == 0 || version > 4 {
        return Err(format!(
            "blosc format version {version}, which voxtau does not read"
        ));
    }
    if nbytes != bytes {
        return Err(format!(
            "a blosc frame of {nbytes} bytes where {bytes} were expected"
        ));
    }
    if cbytes != frame.len() {
        return Err(format!(
            "a blosc frame that says it is {cbytes} bytes long in a chunk of {}",
            frame.len()
        ));
    }
    if flags & BLOSC_MEMCPYED != 0 {
        return match frame.get(BLOSC_HEADER..BLOSC_HEADER + nbytes) {
            Some(data) => Ok(data.to_vec()),
            None => Err("a copied blosc frame shorter than its data".into()),
        };
    }
    if flags & (BLOSC_BITSHUFFLE | BLOSC_DELTA) != 0 {
        return Err(format!(
            "blosc flags {flags:#04x} (bit shuffling or delta coding), which voxtau does not read"
        ));
    }
    let codec = flags >> 5;
    if codec != 1 && codec != 3 {
        let name = ["blosclz", "lz4", "snappy", "zlib", "zstd"]
            .get(codec as usize)
            .copied()
            .unwrap_or("unknown");
        return Err(format!(
            "blosc codec {codec} ({name}); voxtau reads blosc frames of lz4 or zlib"
        ));
    }
    if typesize == 0 || blocksize == 0 || blocksize > nbytes.max(1) {
        return Err(format!(
            "a blosc header with value size {typesize} and block size {blocksize} for {nbytes} bytes"
        ));
    }
    let blocks = nbytes.div_ceil(blocksize);
    let starts_end = BLOSC_HEADER + 4 * blocks;
    if frame.len() < starts_end {
        return Err("a blosc frame shorter than its block table".into());
    }
    let mut out = vec![0u8; nbytes];
    let mut block = vec![0u8; blocksize];
    for b in 0..blocks {
        let size = blocksize.min(nbytes - b * blocksize);
        let leftover = size < blocksize;
        let streams = if flags & BLOSC_NO_SPLIT == 0
            && !leftover
            && typesize <= BLOSC_MAX_SPLITS
            && size % typesize == 0
        {
            typesize
        } else {
            1
        };
        let per_stream = size / streams;
        let mut at = word(BLOSC_HEADER + 4 * b) as usize;
        for s in 0..streams {
            let dst = &mut block[s * per_stream..(s + 1) * per_stream];
            let Some(head) = frame.get(at..at + 4) else {
                return Err(format!("blosc block {b} starts past the frame's end"));
            };
            let packed = i32::from_le_bytes([head[0], head[1], head[2], head[3]]);
            at += 4;
            let packed = usize::try_from(packed)
                .map_err(|_| format!("blosc block {b} has a negative stream size {packed}"))?;
            let Some(src) = frame.get(at..at + packed) else {
                return Err(format!("blosc block {b} runs past the frame's end"));
            };
            at += packed;
            if packed == per_stream {
                dst.copy_from_slice(src);
            } else if codec == 1 {
                match lz4_flex::block::decompress_into(src, dst) {
                    Ok(n) if n == per_stream => {}
                    Ok(n) => {
                        return Err(format!(
                            "blosc block {b} decodes to {n} bytes, not {per_stream}"
                        ));
                    }
                    Err(e) => return Err(format!("blosc block {b} is not valid lz4 ({e})")),
                }
            } else {
                dst.copy_from_slice(&zlib_decode(src, per_stream)?);
            }
        }
        let target = &mut out[b * blocksize..b * blocksize + size];
        if flags & BLOSC_SHUFFLE != 0 && typesize > 1 {
            unshuffle(&block[..size], typesize, target);
        } else {
            target.copy_from_slice(&block[..size]);
        }
    }
    Ok(out)
}

/// Undoes blosc's byte shuffle: `shuffled` holds byte 0 of every value, then byte 1 of every
/// value, …; bytes past the last whole value are kept as they are.
fn unshuffle(shuffled: &[u8], typesize: usize, out: &mut [u8]) {
    let values = shuffled.len() / typesize;
    if values == 0 {
        out.copy_from_slice(shuffled);
        return;
    }
    for (j, plane) in shuffled[..values * typesize]
        .chunks_exact(values)
        .enumerate()
    {
        for (i, &byte) in plane.iter().enumerate() {
            out[i * typesize + j] = byte;
        }
    }
    out[values * typesize..].copy_from_slice(&shuffled[values * typesize..]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unshuffle_transposes_value_bytes_and_keeps_the_tail() {
        // Three 4-byte values 0x03020100, 0x13121110, 0x23222120 shuffled, plus two tail bytes.
        let shuffled = [
            0x00, 0x10, 0x20, 0x01, 0x11, 0x21, 0x02, 0x12, 0x22, 0x03, 0x13, 0x23, 0xaa, 0xbb,
        ];
        let mut out = [0u8; 14];
        unshuffle(&shuffled, 4, &mut out);
        assert_eq!(
            out,
            [
                0x00, 0x01, 0x02, 0x03, 0x10, 0x11, 0x12, 0x13, 0x20, 0x21, 0x22, 0x23, 0xaa, 0xbb
            ]
        );
    }

    #[test]
    fn a_copied_blosc_frame_is_its_data_and_bad_headers_are_errors() {
        let mut frame = vec![2u8, 1, BLOSC_MEMCPYED, 4];
        frame.extend(8u32.to_le_bytes());
        frame.extend(8u32.to_le_bytes());
        frame.extend(24u32.to_le_bytes());
        frame.extend(1..=8u8);
        assert_eq!(
            blosc_decode(&frame, 8).unwrap(),
            (1..=8u8).collect::<Vec<_>>()
        );
        assert!(
            blosc_decode(&frame, 12)
                .unwrap_err()
                .contains("12 were expected")
        );
        assert!(
            blosc_decode(&frame[..20], 8)
                .unwrap_err()
                .contains("says it is 24")
        );
        let mut zstd = frame.clone();
        zstd[2] = 4 << 5;
        assert!(blosc_decode(&zstd, 8).unwrap_err().contains("zstd"));
    }

    #[test]
    fn zlib_chunks_must_inflate_to_the_expected_size() {
        use std::io::Write;
        let data: Vec<u8> = (0..1000u32).map(|i| (i % 7) as u8).collect();
        let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        enc.write_all(&data).unwrap();
        let packed = enc.finish().unwrap();
        assert_eq!(zlib_decode(&packed, 1000).unwrap(), data);
        assert!(zlib_decode(&packed, 999).unwrap_err().contains("999+"));
        assert!(zlib_decode(&packed, 1001).is_err());
        assert!(zlib_decode(&packed[..packed.len() / 2], 1000).is_err());
    }
}
