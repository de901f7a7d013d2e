//! The compact file (`.vtx`): a grid's bricks, entropy coded, that a tracer reads back brick by
//! brick through a bounded cache, without ever building the dense grid.
//!
//! Why it is shaped like this (the measurements are in `BENCHMARKS.md`, "the codec and its
//! peers"):
//! - **Bricks, as every other store.** The file keeps the sparse grid's lattice of 8³ bricks:
//!   empty bricks cost a fraction of a bit in the index, constant ones (tiles, solid interiors)
//!   their value, and the rest are coded in chunks of 4³ bricks, each chunk one independent
//!   stream — so a reader decodes only the chunks a ray crosses ([`CompactGrid`]).
//! - **Prediction, then range coding.** Every voxel is coded as the residual of a prediction from
//!   its already-decoded neighbours under adaptive probabilities ([`entropy`], on constriction's
//!   range coder): occupancy under a context of ten neighbours, values as 3-D Lorenzo residuals.
//!   That is what makes a lossless voxelised mesh a fraction of its `xz`, and a lossy cloud a
//!   fraction of NanoVDB's quantised leaves at the same error.
//! - **Lossy where it is cheap in τ.** Lossy bricks quantise σ_t uniformly at one step Δ (zeros
//!   stay zero, so no ray's occlusion changes); the rate control picks Δ for a byte budget or an
//!   error on fixed probe lines ([`Rate`]).
//! - **Checked, never trusted.** A versioned header, a CRC-32 per part, every length against the
//!   file's before anything is allocated, every decoded σ_t validated ([`file`]).

mod cache;
pub(crate) mod codec;
pub(crate) mod entropy;
pub mod file;
pub mod levels;

pub use cache::CompactGrid;
use cache::ResidentBricks;
pub use file::{MAGIC, VERSION};
use ground_truth::{Skipping, Tracer};

use codec::{CHUNK, ChunkCoder, Mode, Params, Place};
use entropy::{Decoder, Encoder};
use file::{CODED, ChunkKind, Class, EMPTY, Header, Index};
use rayon::prelude::*;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use voxel_grid::sparse::{
    BRICK, BRICK_VOXELS, BrickContent, SparseBuilder, SparseError, SparseGrid,
};

/// Errors from writing or reading a compact file. Each says whether it is the input's fault.
#[derive(Debug, thiserror::Error)]
pub enum VtxError {
    #[error("cannot read '{path}': {source}")]
    /// The file cannot be opened or read.
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    #[error("not a .vtx file: it starts with {found:?}")]
    /// The file does not start with the magic bytes.
    NotVtx {
        /// Its first bytes.
        found: Vec<u8>,
    },
    #[error(
        "format version {version} is not supported (this build reads versions {} to {})",
        file::OLDEST_VERSION,
        file::VERSION
    )]
    /// A format version this build does not read.
    UnsupportedVersion {
        /// The version found.
        version: u16,
    },
    #[error("the file is truncated: it needs {expected} bytes but has {found}")]
    /// The file ends before what it declares.
    Truncated {
        /// Bytes needed.
        expected: u64,
        /// Bytes in the file.
        found: u64,
    },
    #[error("the file is corrupt: {reason}")]
    /// A checksum, length or value that is not what a writer writes.
    Corrupt {
        /// What is wrong.
        reason: String,
    },
    #[error(
        "the file names decoder {kind} (model hash {hash:016x}), which this build of voxtau does not have"
    )]
    /// The file needs a decoder this binary lacks.
    UnknownDecoder {
        /// The decoder's kind.
        kind: u8,
        /// The hash of the model it names.
        hash: u64,
    },
    #[error("--max-bytes {budget} is below the smallest file this grid can be: {smallest} bytes")]
    /// A byte budget no file of this grid meets.
    BudgetTooSmall {
        /// The budget.
        budget: u64,
        /// The smallest file the encoder can write.
        smallest: u64,
    },
    #[error(
        "a cache of {cache_bytes} bytes is too small: a ray can cross {minimum} bytes of decoded bricks (raise --cache-bytes)"
    )]
    /// A brick cache smaller than what one ray needs.
    CacheTooSmall {
        /// The cache asked for.
        cache_bytes: u64,
        /// What one ray can need.
        minimum: u64,
    },
    #[error("quantisation step {step} is invalid: it must be a finite number > 0 (1/world units)")]
    /// A quantisation step that is not a positive number.
    InvalidStep {
        /// The step given.
        step: f64,
    },
    #[error("--max-error {error} is invalid: it must be a finite number > 0")]
    /// An error target that is not a positive number.
    InvalidErrorTarget {
        /// The target given.
        error: f64,
    },
    #[error(transparent)]
    /// The grid the file holds cannot be built (its size, or the memory budget).
    Grid(#[from] SparseError),
    #[error(transparent)]
    /// Tracing the probe lines failed.
    Trace(#[from] ground_truth::TraceError),
}

impl VtxError {
    /// Whether the input (the file, the grid, an option) is at fault: every error here is.
    pub fn is_bad_input(&self) -> bool {
        match self {
            VtxError::Trace(e) => e.is_bad_input(),
            _ => true,
        }
    }
}

/// How the encoder trades bytes for error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// Every voxel exact.
    Lossless,
    /// The most accurate file of at most this many bytes.
    MaxBytes(u64),
    /// The smallest file whose wMAPE of τ over the encoder's probe lines is at most this.
    MaxError(f64),
    /// Quantised at exactly this step Δ (1/world units): the benchmarks' fixed points.
    Step(f64),
}

/// Appends the levels section `stored` to the whole file `bytes` (one written by [`encode`]).
pub fn append_levels(bytes: &mut Vec<u8>, stored: &levels::StoredLevel) -> Result<(), VtxError> {
    let read = file::read_header(bytes, bytes.len() as u64)?;
    let payload = levels::encode_section(read.header.resolution, stored);
    file::append_levels(bytes, &payload)
}

/// What the encoder wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EncodeReport {
    /// Bytes of the file.
    pub bytes: u64,
    /// The quantisation step Δ (0: lossless), 1/world units.
    pub step: f64,
    /// wMAPE of τ over the probe lines, against the grid encoded (0 for lossless).
    pub probe_wmape: f64,
    /// Probe lines the error was measured on.
    pub probe_lines: usize,
    /// Bricks of the lattice.
    pub bricks: usize,
    /// Bricks with medium.
    pub occupied_bricks: usize,
    /// Constant bricks (one value each).
    pub constant_bricks: usize,
    /// Coded bricks per mode: palette, exact float, quantised.
    pub palette_bricks: usize,
    /// Coded bricks stored as exact f32.
    pub float_bricks: usize,
    /// Coded bricks quantised at the step.
    pub quantised_bricks: usize,
    /// Encodes tried by the rate control.
    pub attempts: usize,
}

/// The most distinct nonzero values a grid may have for its bricks to be coded as palette
/// indices.
pub const MAX_PALETTE: usize = 256;

/// The distinct nonzero values of a grid, if there are at most [`MAX_PALETTE`] (sorted).
fn palette_of(grid: &SparseGrid) -> Option<Vec<f32>> {
    let mut seen = HashSet::new();
    let [nx, ny, nz] = grid.bricks_per_axis();
    for bz in 0..nz {
        for by in 0..ny {
            for bx in 0..nx {
                match grid.brick([bx, by, bz]) {
                    BrickContent::Empty => {}
                    BrickContent::Constant(v) => {
                        seen.insert(v.to_bits());
                    }
                    BrickContent::Voxels(values) => {
                        for &v in values.iter() {
                            if v > 0.0 {
                                seen.insert(v.to_bits());
                                if seen.len() > MAX_PALETTE {
                                    return None;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    let mut palette: Vec<f32> = seen.into_iter().map(f32::from_bits).collect();
    palette.sort_by(f32::total_cmp);
    (palette.len() <= MAX_PALETTE).then_some(palette)
}

/// The in-grid voxel range of each axis of lattice brick `b`, brick-local.
fn inside(header: &Header, b: [usize; 3]) -> [(usize, usize); 3] {
    std::array::from_fn(|a| {
        let first = (b[a] * BRICK) as i64 - header.phase[a] as i64;
        let start = (-first).max(0) as usize;
        let end = (header.resolution[a] as i64 - first).min(BRICK as i64) as usize;
        (start, end)
    })
}

fn brick_coords(header: &Header, i: usize) -> [usize; 3] {
    let n = header.bricks();
    [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])]
}

/// One encode of `grid` at `params` (Δ = 0: lossless): the file and its mode counts, and its
/// decoded bricks where their pool takes at most `kept_bytes`.
fn encode_once(grid: &SparseGrid, params: &Params, constants: &[f32], kept_bytes: u64) -> Encoded {
    encode_in_version(grid, params, constants, file::VERSION, kept_bytes)
}

/// One encode of a grid: the file's bytes, its coded bricks per mode, and (when asked for) its
/// bricks as a reader decodes them, all resident: the encoder reconstructs what the decoder
/// will, voxel for voxel.
struct Encoded {
    bytes: Vec<u8>,
    counts: [usize; 3],
    decoded: Option<ResidentBricks>,
}

/// [`encode_once`] in format `version` (from 1, which has no interpolated chunks, to
/// [`file::VERSION`]).
fn encode_in_version(
    grid: &SparseGrid,
    params: &Params,
    constants: &[f32],
    version: u16,
    kept_bytes: u64,
) -> Encoded {
    let header = Header {
        version,
        resolution: grid.resolution(),
        phase: grid.phase(),
        bounds: grid.bounds(),
        params: params.clone(),
        constants: constants.to_vec(),
    };
    let bricks = header.bricks();
    let classes: Vec<Class> = (0..bricks.iter().product::<usize>())
        .into_par_iter()
        .map(|i| match grid.brick(brick_coords(&header, i)) {
            BrickContent::Empty => EMPTY,
            BrickContent::Voxels(_) => CODED,
            BrickContent::Constant(v) => {
                2 + constants
                    .binary_search_by(|c| c.total_cmp(&v))
                    .expect("every constant is listed") as Class
            }
        })
        .collect();
    let chunk_dims = header.chunks();
    let chunk_count = chunk_dims.iter().product::<usize>();
    // Kept, the decoded bricks go into one pool, chunk after chunk, each chunk's coded bricks in
    // coding order: `slots` gives each its slot (not kept where the pool would take more than
    // `kept_bytes`, or pass the memory budget).
    let fixed = cache::fixed_slots(&header);
    let coded_bricks = classes.iter().filter(|&&c| c == CODED).count();
    let mut pool = ((fixed + coded_bricks) as u64 * (BRICK_VOXELS * 4) as u64 <= kept_bytes)
        .then(|| cache::new_pool(&header, coded_bricks, "the decoded bricks").ok())
        .flatten();
    let mut slots = Vec::new();
    let mut outputs: Vec<Option<&mut [f32]>> = Vec::with_capacity(chunk_count);
    match pool.as_mut() {
        Some(pool) => {
            slots = vec![0u32; classes.len()];
            let mut next = fixed;
            let mut rest = &mut pool[fixed * BRICK_VOXELS..];
            for c in 0..chunk_count {
                let first = next;
                for i in file::chunk_bricks(&header, voxel_grid::unflatten(c, chunk_dims)) {
                    if classes[i] == CODED {
                        slots[i] = next as u32;
                        next += 1;
                    }
                }
                let (out, later) =
                    std::mem::take(&mut rest).split_at_mut((next - first) * BRICK_VOXELS);
                outputs.push(Some(out));
                rest = later;
            }
        }
        None => outputs.resize_with(chunk_count, || None),
    }
    let coded: Vec<(CodedChunk, [usize; 3])> = outputs
        .into_par_iter()
        .enumerate()
        .filter_map(|(c, out)| {
            let cc = voxel_grid::unflatten(c, chunk_dims);
            encode_chunk(grid, &header, &classes, cc, out)
        })
        .collect();
    let mut counts = [0usize; 3];
    for (_, n) in &coded {
        for k in 0..3 {
            counts[k] += n[k];
        }
    }
    let chunks: Vec<CodedChunk> = coded.into_iter().map(|(c, _)| c).collect();
    Encoded {
        bytes: file::assemble(&header, &classes, &chunks),
        counts,
        decoded: pool.map(|pool| ResidentBricks::new(&header, &classes, pool, |i| slots[i])),
    }
}

/// A chunk's stream and how it is coded.
type CodedChunk = (ChunkKind, Vec<u8>);

/// Copies the voxels of the brick at `place` out of a chunk's buffer (`sigma`, chunk voxels,
/// x fastest) into `voxels` (brick voxels, x fastest; those beyond the grid stay as they are).
fn copy_brick(sigma: &[f32], place: &Place, voxels: &mut [f32]) {
    let (x0, x1) = place.inside[0];
    for z in place.inside[2].0..place.inside[2].1 {
        for y in place.inside[1].0..place.inside[1].1 {
            let row = ((place.at[2] * BRICK + z) * codec::SPAN + place.at[1] * BRICK + y)
                * codec::SPAN
                + place.at[0] * BRICK;
            let brick_row = (z * BRICK + y) * BRICK;
            voxels[brick_row + x0..brick_row + x1].copy_from_slice(&sigma[row + x0..row + x1]);
        }
    }
}

/// The stream of chunk `cc`, or `None` when it holds no coded brick, and its bricks per mode;
/// its coded bricks as they decode go into `out` (one after another, in coding order). A chunk
/// of palette bricks is also compressed by zstd, and keeps whichever stream is smaller.
fn encode_chunk(
    grid: &SparseGrid,
    header: &Header,
    classes: &[Class],
    cc: [usize; 3],
    out: Option<&mut [f32]>,
) -> Option<(CodedChunk, [usize; 3])> {
    let members: Vec<usize> = file::chunk_bricks(header, cc).collect();
    if !members.iter().any(|&i| classes[i] == CODED) {
        return None;
    }
    let mut coder = ChunkCoder::new();
    let mut e = Encoder::new(header.adaptation());
    let params = &header.params;
    let mut counts = [0usize; 3];
    let mut coded = Vec::new();
    for (b, place) in chunk_places(header, cc, &members) {
        match grid.brick(b) {
            BrickContent::Empty => {}
            BrickContent::Constant(v) => coder.fill(&place, v, params),
            BrickContent::Voxels(values) => {
                let in_palette = !params.palette.is_empty()
                    && values.iter().all(|&v| {
                        v == 0.0 || params.palette.binary_search_by(|p| p.total_cmp(&v)).is_ok()
                    });
                let mode = if in_palette {
                    Mode::Palette
                } else if params.step > 0.0 && values.iter().all(|&v| params.quantisable(v)) {
                    Mode::Quantised
                } else {
                    Mode::Float
                };
                counts[mode.code() as usize] += 1;
                coder.encode_brick(&mut e, &place, values, mode, params);
                coded.push(place);
            }
        }
    }
    let predicted = e.finish();
    let chunk = |kind, bytes, sigma: &[f32]| {
        if let Some(out) = out {
            for (place, voxels) in coded.iter().zip(out.chunks_exact_mut(BRICK_VOXELS)) {
                copy_brick(sigma, place, voxels);
            }
        }
        Some(((kind, bytes), counts))
    };
    // A chunk of quantised bricks is also coded coarse to fine (`codec::interpolate`), and keeps
    // whichever stream is shorter.
    if file::interpolation_flags(header)
        && counts[2] > 0
        && counts[0] + counts[1] == 0
        && let Some((interpolated, coarse_to_fine)) =
            encode_interpolated_chunk(grid, header, cc, &members)
        && interpolated.len() < predicted.len()
    {
        return chunk(ChunkKind::Interpolated, interpolated, &coarse_to_fine.sigma);
    }
    // Exact bricks whose values recur are also compressed as raw f32 by zstd. zstd is slow
    // beside the range coder, so only chunks where it can find repeats are tried.
    if file::float_zstd_flags(header)
        && counts[1] > 0
        && counts[2] == 0
        && values_recur(&coder.sigma)
    {
        let raw: Vec<u8> = coder.sigma.iter().flat_map(|v| v.to_le_bytes()).collect();
        let packed = zstd::bulk::compress(&raw, FLOAT_ZSTD_LEVEL).expect("zstd compresses bytes");
        if packed.len() < predicted.len() {
            return chunk(ChunkKind::FloatZstd, packed, &coder.sigma);
        }
    }
    // One byte a voxel holds 0 (empty) and 255 palette values: a full palette of 256 keeps the
    // predicted stream.
    if counts[0] > 0 && counts[1] + counts[2] == 0 && params.palette.len() <= u8::MAX as usize {
        // The chunk in raster order, which keeps the rows a dictionary coder finds repeats in.
        let indices: Vec<u8> = coder
            .sigma
            .iter()
            .map(|&v| palette_byte(&params.palette, v))
            .collect();
        let packed = zstd::bulk::compress(&indices, ZSTD_LEVEL).expect("zstd compresses bytes");
        if packed.len() < predicted.len() {
            return chunk(ChunkKind::Zstd, packed, &coder.sigma);
        }
    }
    chunk(ChunkKind::Predicted, predicted, &coder.sigma)
}

/// The interpolated stream of chunk `cc` (bricks `members`, every coded one quantised), and the
/// coder holding the chunk as it decodes: the constant bricks into the buffer, the coded
/// bricks' occupancy, then their values coarse to fine. `None` where a residual is beyond what
/// the coder codes.
fn encode_interpolated_chunk(
    grid: &SparseGrid,
    header: &Header,
    cc: [usize; 3],
    members: &[usize],
) -> Option<(Vec<u8>, ChunkCoder)> {
    let mut coder = ChunkCoder::new();
    let mut e = Encoder::new(header.adaptation());
    let places = chunk_places(header, cc, members);
    for (b, place) in &places {
        if let BrickContent::Constant(v) = grid.brick(*b) {
            coder.fill(place, v, &header.params);
        }
    }
    let mut truth = vec![0.0f32; codec::CHUNK_VOXELS];
    for (b, place) in &places {
        if let BrickContent::Voxels(values) = grid.brick(*b) {
            coder.encode_occupancy(&mut e, place, values, &mut truth);
        }
    }
    coder
        .encode_interpolated(&mut e, &truth, header.params.step)
        .then(|| (e.finish(), coder))
}

/// The lattice coordinates and chunk places of bricks `members` of chunk `cc`.
fn chunk_places(header: &Header, cc: [usize; 3], members: &[usize]) -> Vec<([usize; 3], Place)> {
    members
        .iter()
        .map(|&i| {
            let b = brick_coords(header, i);
            let place = Place {
                at: std::array::from_fn(|a| b[a] - CHUNK * cc[a]),
                inside: inside(header, b),
            };
            (b, place)
        })
        .collect()
}

/// zstd's level for chunks of palette bricks (its slowest, strongest: they are small).
const ZSTD_LEVEL: i32 = 19;
/// zstd's level for chunks of f32 voxels (four times the bytes of a palette chunk).
const FLOAT_ZSTD_LEVEL: i32 = 17;

/// Whether a chunk's occupied voxels (σ_t, raster order) take at most half as many distinct
/// values as there are of them: below that a dictionary coder has repeats to find.
fn values_recur(sigma: &[f32]) -> bool {
    let mut bits: Vec<u32> = sigma
        .iter()
        .filter(|&&v| v > 0.0)
        .map(|v| v.to_bits())
        .collect();
    let occupied = bits.len();
    bits.sort_unstable();
    bits.dedup();
    2 * bits.len() <= occupied
}

/// A voxel of a palette grid as one byte: 0 empty, `k + 1` for palette value `k`.
fn palette_byte(palette: &[f32], v: f32) -> u8 {
    if v > 0.0 {
        1 + palette
            .binary_search_by(|p| p.total_cmp(&v))
            .expect("a palette grid's values are in its palette") as u8
    } else {
        0
    }
}

/// The constant bricks' distinct values, sorted.
fn constants_of(grid: &SparseGrid) -> Vec<f32> {
    let mut seen = HashSet::new();
    let [nx, ny, nz] = grid.bricks_per_axis();
    for bz in 0..nz {
        for by in 0..ny {
            for bx in 0..nx {
                if let BrickContent::Constant(v) = grid.brick([bx, by, bz]) {
                    seen.insert(v.to_bits());
                }
            }
        }
    }
    let mut values: Vec<f32> = seen.into_iter().map(f32::from_bits).collect();
    values.sort_by(f32::total_cmp);
    values
}

/// Probe lines the rate control measures τ on.
pub const PROBE_LINES: usize = 8192;

/// The probe lines of a grid's box: from a sphere around it (twice its half-diagonal) towards
/// uniform random points inside, seeded, so every encode of a grid measures the same lines.
pub fn probe_lines(bounds: voxel_grid::Bounds, count: usize) -> Vec<ground_truth::Ray> {
    let mut rng = voxel_grid::random::SplitMix64::new(0x7078_7072_6f62);
    let (lo, ext) = (bounds.min(), bounds.extent());
    let centre = bounds.centre();
    let radius = ext.length();
    let mut rays = Vec::with_capacity(count);
    while rays.len() < count {
        let u = ground_truth::DVec3::new(
            rng.next_f64() - 0.5,
            rng.next_f64() - 0.5,
            rng.next_f64() - 0.5,
        );
        if u.length() < 1e-3 {
            continue;
        }
        let origin = centre + u.normalize() * radius;
        let target =
            lo + ext * ground_truth::DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64());
        if let Ok(ray) = ground_truth::Ray::new(origin, target - origin) {
            rays.push(ray);
        }
    }
    rays
}

/// The wMAPE of τ of `got` against `want` over the rays either calls occluded.
pub fn tau_wmape(want: &[ground_truth::Throughput], got: &[ground_truth::Throughput]) -> f64 {
    let (mut error, mut total) = (0.0f64, 0.0f64);
    for (a, b) in want.iter().zip(got) {
        if a.occluded || b.occluded {
            error += (a.tau - b.tau).abs();
            total += a.tau;
        }
    }
    if total > 0.0 { error / total } else { 0.0 }
}

/// The exact τ of the probe lines through `grid`.
fn probe_truth(
    grid: &SparseGrid,
) -> Result<(Vec<ground_truth::Ray>, Vec<ground_truth::Throughput>), VtxError> {
    let rays = probe_lines(grid.bounds(), PROBE_LINES);
    let tracer = ground_truth::Tracer::build(grid, ground_truth::Skipping::Auto, None)?;
    let want = tracer.trace_rays(&rays);
    Ok((rays, want))
}

/// The wMAPE of τ over the probe lines, against `want`, of the file `bytes` as a reader traces
/// it: through `decoded`, its bricks as they decode, if the encoder kept them (they are the
/// reader's bricks voxel for voxel, and the reader's cache traces them bit for bit), else read
/// back through a cache.
fn probe_error(
    bytes: &[u8],
    decoded: Option<ResidentBricks>,
    rays: &[ground_truth::Ray],
    want: &[ground_truth::Throughput],
) -> Result<f64, VtxError> {
    let got = match decoded {
        Some(bricks) => Tracer::build(bricks, Skipping::Auto, None)?.trace_rays(rays),
        None => {
            let file = CompactFile::from_bytes(bytes.to_vec())?;
            let cache = decoded_bytes_kept().max(CompactGrid::minimum_cache_bytes(&file));
            CompactGrid::new(file, cache)?.trace(rays)?
        }
    };
    Ok(tau_wmape(want, &got))
}

/// The bytes of decoded bricks the rate control holds at most (the whole file's, or those of a
/// cache reading it back).
fn decoded_bytes_kept() -> u64 {
    voxel_grid::budget::limit() / 8
}

/// One encode's file, its step and its counts.
struct Attempt {
    bytes: Vec<u8>,
    step: f64,
    counts: [usize; 3],
}

/// Encodes `grid` at `rate` into the bytes of a `.vtx` file, with what was written.
///
/// The rate control: lossless bricks where the grid has few distinct values (a palette, exact
/// and cheap whatever the rate), the others quantised at one step Δ. For a byte budget, the
/// smallest Δ whose file fits (a lossless file if one does); for an error target, the largest Δ
/// whose wMAPE of τ over [`PROBE_LINES`] probe lines is within it. Both search Δ on a log scale,
/// doubling or halving to bracket the target and then bisecting, each try a whole encode,
/// measured on its bricks as the encoder reconstructs them (where they fit a fraction of the
/// memory budget; else read back from the try's file through a cache).
pub fn encode(grid: &SparseGrid, rate: Rate) -> Result<(Vec<u8>, EncodeReport), VtxError> {
    encode_keeping(grid, rate, decoded_bytes_kept())
}

/// [`encode`], keeping a try's decoded bricks if they take at most `kept_bytes`.
fn encode_keeping(
    grid: &SparseGrid,
    rate: Rate,
    kept_bytes: u64,
) -> Result<(Vec<u8>, EncodeReport), VtxError> {
    let palette = palette_of(grid).unwrap_or_default();
    let constants = constants_of(grid);
    // One encode, and (where kept) its bricks as a reader decodes them.
    let encode_at = |step: f64, kept_bytes: u64| -> (Attempt, Option<ResidentBricks>) {
        let params = Params {
            step,
            palette: palette.clone(),
        };
        let Encoded {
            bytes,
            counts,
            decoded,
        } = encode_once(grid, &params, &constants, kept_bytes);
        (
            Attempt {
                bytes,
                step,
                counts,
            },
            decoded,
        )
    };
    let attempt = |step: f64| encode_at(step, 0).0;
    if let Rate::Step(step) = rate {
        // One encode: exact where no brick was quantised.
        if !(step > 0.0 && step.is_finite()) {
            return Err(VtxError::InvalidStep { step });
        }
        let (chosen, decoded) = encode_at(step, kept_bytes);
        let error = measured_error(grid, &chosen, decoded)?;
        return Ok(finish(grid, chosen, error, 1));
    }
    let lossless = attempt(0.0);
    // A grid all of whose coded bricks are palette bricks is exact whatever the step.
    let quantisable = lossless.counts[1] > 0;
    let peak = match grid.summary().occupied_range {
        Some((_, hi)) => hi as f64,
        None => 1.0,
    };
    // Beyond this step every occupied voxel is quantised to one step: nothing smaller exists.
    let coarsest = 4.0 * peak;
    let mut attempts = 1;
    let mut probe = None;
    let chosen = match rate {
        Rate::Lossless | Rate::Step(_) => lossless,
        Rate::MaxBytes(budget) => {
            if lossless.bytes.len() as u64 <= budget || !quantisable {
                if lossless.bytes.len() as u64 > budget {
                    return Err(VtxError::BudgetTooSmall {
                        budget,
                        smallest: lossless.bytes.len() as u64,
                    });
                }
                lossless
            } else {
                let fits = |a: &Attempt| a.bytes.len() as u64 <= budget;
                let smallest = attempt(coarsest);
                attempts += 1;
                if !fits(&smallest) {
                    return Err(VtxError::BudgetTooSmall {
                        budget,
                        smallest: smallest.bytes.len() as u64,
                    });
                }
                // Bracket [fine (too big), coarse (fits)] on log Δ, then bisect.
                let (mut fine, mut coarse) = (peak * 1e-6, smallest);
                let mut tries = 0;
                while tries < 40 {
                    tries += 1;
                    let step = (fine * coarse.step).sqrt();
                    if coarse.step / fine < 1.02 {
                        break;
                    }
                    let a = attempt(step);
                    attempts += 1;
                    if fits(&a) {
                        coarse = a;
                    } else {
                        fine = step;
                    }
                }
                coarse
            }
        }
        Rate::MaxError(target) => {
            if !(target > 0.0 && target.is_finite()) {
                return Err(VtxError::InvalidErrorTarget { error: target });
            }
            if !quantisable {
                lossless
            } else {
                let (rays, want) = probe_truth(grid)?;
                // An encode and its error, measured on the bricks as they decode.
                let measured = |step: f64| -> Result<(Attempt, f64), VtxError> {
                    let (a, decoded) = encode_at(step, kept_bytes);
                    let e = probe_error(&a.bytes, decoded, &rays, &want)?;
                    Ok((a, e))
                };
                // Bracket [fine (within the target), coarse (beyond)], then bisect.
                let (mut fine, mut fine_error) = measured(target * peak)?;
                attempts += 1;
                let mut coarse_step = fine.step;
                if fine_error <= target {
                    loop {
                        coarse_step *= 2.0;
                        if coarse_step > coarsest {
                            break;
                        }
                        let (a, e) = measured(coarse_step)?;
                        attempts += 1;
                        if e > target {
                            break;
                        }
                        (fine, fine_error) = (a, e);
                    }
                } else {
                    loop {
                        let step = fine.step / 2.0;
                        coarse_step = fine.step;
                        if step < peak * 1e-9 {
                            return Ok(finish(grid, lossless, 0.0, attempts));
                        }
                        (fine, fine_error) = measured(step)?;
                        attempts += 1;
                        if fine_error <= target {
                            break;
                        }
                    }
                }
                while coarse_step / fine.step > 1.05 && attempts < 40 {
                    let step = (fine.step * coarse_step).sqrt();
                    let (a, e) = measured(step)?;
                    attempts += 1;
                    if e <= target {
                        (fine, fine_error) = (a, e);
                    } else {
                        coarse_step = step;
                    }
                }
                probe = Some(fine_error);
                // A lossless file no bigger is better still.
                if lossless.bytes.len() <= fine.bytes.len() {
                    probe = Some(0.0);
                    lossless
                } else {
                    fine
                }
            }
        }
    };
    let error = match probe {
        Some(e) => e,
        None => measured_error(grid, &chosen, None)?,
    };
    Ok(finish(grid, chosen, error, attempts))
}

/// The wMAPE of τ over the probe lines of `attempt`'s file: 0 without a quantised brick (every
/// voxel is then exact), else traced (through `decoded`, its bricks as they decode, if kept).
fn measured_error(
    grid: &SparseGrid,
    attempt: &Attempt,
    decoded: Option<ResidentBricks>,
) -> Result<f64, VtxError> {
    if attempt.counts[2] == 0 {
        return Ok(0.0);
    }
    let (rays, want) = probe_truth(grid)?;
    probe_error(&attempt.bytes, decoded, &rays, &want)
}

/// The file of `attempt` and its report.
fn finish(
    grid: &SparseGrid,
    attempt: Attempt,
    probe_wmape: f64,
    attempts: usize,
) -> (Vec<u8>, EncodeReport) {
    let report = EncodeReport {
        bytes: attempt.bytes.len() as u64,
        step: attempt.step,
        probe_wmape,
        probe_lines: PROBE_LINES,
        bricks: grid.table().len(),
        occupied_bricks: grid.occupied_bricks(),
        constant_bricks: grid.occupied_bricks() - grid.voxel_bricks(),
        palette_bricks: attempt.counts[0],
        float_bricks: attempt.counts[1],
        quantised_bricks: attempt.counts[2],
        attempts,
    };
    (attempt.bytes, report)
}

/// Where a compact file's bytes are: in memory, or in a file read chunk by chunk.
enum Source {
    Memory(Vec<u8>),
    File(std::fs::File, PathBuf),
}

/// How many of a file's chunks (those holding coded bricks) are coded each way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ChunkCounts {
    /// Chunks holding coded bricks.
    pub coded: usize,
    /// Of them, palette bricks compressed by zstd.
    pub zstd_palette: usize,
    /// Exact f32 voxels compressed by zstd.
    pub zstd_float: usize,
    /// Quantised values coded coarse to fine.
    pub interpolated: usize,
}

/// A compact file opened for reading: its header and index in memory, its chunks read and
/// decoded on demand.
pub struct CompactFile {
    header: Header,
    index: Index,
    source: Source,
    len: u64,
    /// The levels section's offset, length and CRC, when the file has one.
    levels: Option<(u64, u64, u32)>,
}

impl CompactFile {
    /// Opens the file at `path`: reads and checks the header and the index (not the chunks).
    pub fn open(path: &Path) -> Result<CompactFile, VtxError> {
        let read_err = |source| VtxError::Read {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::open(path).map_err(read_err)?;
        let len = file.metadata().map_err(read_err)?.len();
        Self::from_source(Source::File(file, path.to_owned()), len)
    }

    /// A compact file from its bytes.
    pub fn from_bytes(bytes: Vec<u8>) -> Result<CompactFile, VtxError> {
        let len = bytes.len() as u64;
        Self::from_source(Source::Memory(bytes), len)
    }

    fn from_source(source: Source, len: u64) -> Result<CompactFile, VtxError> {
        // The fixed header and its lists: at most this much is read before the lengths are known.
        let head = read_at(&source, 0, len.min(1 << 16) as usize)?;
        let file::HeaderRead {
            header,
            index_len,
            index_crc,
            header_len,
            levels,
        } = file::read_header(&head, len)?;
        let bricks: u128 = header.bricks().iter().map(|&n| n as u128).product();
        if bricks > voxel_grid::sparse::MAX_BRICKS as u128 {
            return Err(VtxError::Grid(SparseError::TooManyBricks {
                resolution: header.resolution,
                bricks: bricks.min(u64::MAX as u128) as u64,
            }));
        }
        voxel_grid::budget::check_items::<Class>("the brick index of a compact file", bricks)
            .map_err(SparseError::from)?;
        if header_len as u64 + index_len > len {
            return Err(VtxError::Truncated {
                expected: header_len as u64 + index_len,
                found: len,
            });
        }
        let index_bytes = read_at(&source, header_len as u64, index_len as usize)?;
        if crc32fast::hash(&index_bytes) != index_crc {
            return Err(VtxError::Corrupt {
                reason: "the index's checksum does not match".to_owned(),
            });
        }
        let data_start = header_len as u64 + index_len;
        let trailer = if levels && len >= file::LEVELS_TRAILER {
            read_at(
                &source,
                len - file::LEVELS_TRAILER,
                file::LEVELS_TRAILER as usize,
            )?
        } else {
            Vec::new()
        };
        let (end, levels_len, levels_crc) = file::chunks_end(levels, &trailer, data_start, len)?;
        let index = file::decode_index(&header, &index_bytes, data_start, end)?;
        Ok(CompactFile {
            header,
            index,
            source,
            len,
            levels: levels.then_some((end, levels_len, levels_crc)),
        })
    }

    /// Voxels along x, y, z.
    pub fn resolution(&self) -> [usize; 3] {
        self.header.resolution
    }

    /// The world box.
    pub fn bounds(&self) -> voxel_grid::Bounds {
        self.header.bounds
    }

    /// Bytes of the file.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Where the file was read from (`<memory>` for bytes).
    pub fn path(&self) -> &Path {
        match &self.source {
            Source::File(_, path) => path,
            Source::Memory(_) => Path::new("<memory>"),
        }
    }

    /// Bytes the coded bricks take decoded (f32): what a cache holding all of them needs.
    pub fn decoded_bytes(&self) -> u64 {
        self.coded_bricks() as u64 * (BRICK_VOXELS * 4) as u64
    }

    /// Bricks coded in chunks (neither empty nor constant).
    pub fn coded_bricks(&self) -> usize {
        self.index.classes.iter().filter(|&&c| c == CODED).count()
    }

    /// Bricks of the lattice that are constant.
    pub fn constant_bricks(&self) -> usize {
        self.index.classes.iter().filter(|&&c| c >= 2).count()
    }

    /// Bricks along x, y, z.
    pub fn bricks_per_axis(&self) -> [usize; 3] {
        self.header.bricks()
    }

    /// How the file's chunks holding coded bricks are coded.
    pub fn chunk_counts(&self) -> ChunkCounts {
        let mut counts = ChunkCounts::default();
        for &(_, len, kind) in &self.index.chunks {
            if len == 0 {
                continue;
            }
            counts.coded += 1;
            match kind {
                ChunkKind::Predicted => {}
                ChunkKind::Zstd => counts.zstd_palette += 1,
                ChunkKind::FloatZstd => counts.zstd_float += 1,
                ChunkKind::Interpolated => counts.interpolated += 1,
            }
        }
        counts
    }

    /// Bytes of the levels section (0 when the file has none), its length and CRC included.
    pub fn levels_bytes(&self) -> u64 {
        self.levels
            .map_or(0, |(_, len, _)| len + file::LEVELS_TRAILER)
    }

    /// The stored level-of-detail codes, read and checked (none when the file has no levels
    /// section). Only the section is read: not the chunks.
    pub fn stored_levels(&self) -> Result<Option<levels::StoredLevel>, VtxError> {
        let Some((offset, len, crc)) = self.levels else {
            return Ok(None);
        };
        voxel_grid::budget::check("the levels section of a .vtx file", len as u128)
            .map_err(SparseError::from)?;
        let payload = read_at(&self.source, offset, len as usize)?;
        if crc32fast::hash(&payload) != crc {
            return Err(VtxError::Corrupt {
                reason: "the levels section's checksum does not match".to_owned(),
            });
        }
        levels::decode_section(self.header.resolution, &payload).map(Some)
    }

    /// The format version the file was written in.
    pub fn version(&self) -> u16 {
        self.header.version
    }

    /// The palette of palette bricks (empty when there is none).
    pub fn palette(&self) -> &[f32] {
        &self.header.params.palette
    }

    /// What the voxels hold, decoding the chunks a few at a time (never the whole grid at once).
    pub fn summary(&self) -> Result<voxel_grid::GridSummary, VtxError> {
        let header = &self.header;
        let mut s = voxel_grid::GridSummary::start(header.resolution, header.bounds);
        let in_grid = |i: usize| -> usize {
            inside(header, brick_coords(header, i))
                .iter()
                .map(|(a, b)| b - a)
                .product()
        };
        let mut empty = 0usize;
        for (i, &class) in self.index.classes.iter().enumerate() {
            match class {
                EMPTY => empty += in_grid(i),
                CODED => {}
                k => s.add_repeated(header.constants[(k - 2) as usize], in_grid(i)),
            }
        }
        self.each_coded_brick(|i, voxels| {
            let r = inside(header, brick_coords(header, i));
            for z in r[2].0..r[2].1 {
                for y in r[1].0..r[1].1 {
                    let row = (z * BRICK + y) * BRICK;
                    s.add(&voxels[row + r[0].0..row + r[0].1]);
                }
            }
            Ok(())
        })?;
        s.add_repeated(0.0, empty);
        Ok(s)
    }

    /// Whether the file is empty (never: a valid file has a header).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The quantisation step Δ (0: every brick exact).
    pub fn step(&self) -> f64 {
        self.header.params.step
    }

    /// The lattice indices of chunk `c`'s coded bricks, in coding order.
    pub(crate) fn coded_bricks_of(&self, c: [usize; 3]) -> impl Iterator<Item = usize> + '_ {
        file::chunk_bricks(&self.header, c).filter(|&i| self.index.classes[i] == CODED)
    }

    /// Decodes chunk `c` (chunk coordinates) into `out`, one brick (BRICK_VOXELS, x fastest;
    /// 0 beyond the grid) for each of its [`CompactFile::coded_bricks_of`], in their order.
    /// Panics if `out` does not hold that many (the caller's count, not input).
    pub(crate) fn decode_chunk(
        &self,
        c: [usize; 3],
        out: &mut [&mut [f32]],
    ) -> Result<(), VtxError> {
        assert_eq!(
            out.len(),
            self.coded_bricks_of(c).count(),
            "one brick for each coded brick"
        );
        let dims = self.header.chunks();
        let (offset, len, kind) = self.index.chunks[(c[2] * dims[1] + c[1]) * dims[0] + c[0]];
        if len == 0 {
            // (The index gives no chunk coded bricks without bytes.)
            return Ok(());
        }
        let bytes = read_at(&self.source, offset, len as usize + 4)?;
        let (data, crc) = bytes.split_at(len as usize);
        if crc32fast::hash(data).to_le_bytes() != crc {
            return Err(VtxError::Corrupt {
                reason: format!("chunk {c:?}'s checksum does not match"),
            });
        }
        let invalid = |_| VtxError::Corrupt {
            reason: format!("chunk {c:?} does not decode"),
        };
        if matches!(kind, ChunkKind::Zstd | ChunkKind::FloatZstd) {
            return self.decode_zstd_chunk(c, data, kind == ChunkKind::FloatZstd, out);
        }
        let header = &self.header;
        let mut d = Decoder::new(data, header.adaptation()).map_err(invalid)?;
        ChunkCoder::with_thread_coder(|coder| {
            let mut coded = Vec::with_capacity(out.len());
            let members: Vec<usize> = file::chunk_bricks(header, c).collect();
            let places = chunk_places(header, c, &members);
            if kind == ChunkKind::Interpolated {
                if header.params.step <= 0.0 {
                    return Err(VtxError::Corrupt {
                        reason: format!("chunk {c:?} is interpolated in a file without a step"),
                    });
                }
                for (&i, (_, place)) in members.iter().zip(&places) {
                    if let k @ 2.. = self.index.classes[i] {
                        coder.fill(place, header.constants[(k - 2) as usize], &header.params);
                    }
                }
                for (&i, (_, place)) in members.iter().zip(&places) {
                    if self.index.classes[i] == CODED {
                        coder.decode_occupancy(&mut d, place).map_err(invalid)?;
                        coded.push(*place);
                    }
                }
                coder
                    .decode_interpolated(&mut d, header.params.step)
                    .map_err(invalid)?;
            } else {
                for (&i, (_, place)) in members.iter().zip(&places) {
                    match self.index.classes[i] {
                        EMPTY => {}
                        CODED => {
                            coder
                                .decode_brick(&mut d, place, &header.params)
                                .map_err(invalid)?;
                            coded.push(*place);
                        }
                        k => coder.fill(place, header.constants[(k - 2) as usize], &header.params),
                    }
                }
            }
            for (place, voxels) in coded.iter().zip(out.iter_mut()) {
                voxels.fill(0.0);
                copy_brick(&coder.sigma, place, voxels);
            }
            Ok(())
        })
    }

    /// A chunk compressed by zstd: palette bricks as one byte a voxel, or (`float`) exact bricks
    /// as f32 voxels.
    fn decode_zstd_chunk(
        &self,
        c: [usize; 3],
        data: &[u8],
        float: bool,
        out: &mut [&mut [f32]],
    ) -> Result<(), VtxError> {
        let header = &self.header;
        let corrupt = |what: &str| VtxError::Corrupt {
            reason: format!("chunk {c:?} {what}"),
        };
        let width = if float { 4 } else { 1 };
        let bytes = zstd::bulk::decompress(data, width * codec::CHUNK_VOXELS)
            .map_err(|_| corrupt("does not decompress"))?;
        if bytes.len() != width * codec::CHUNK_VOXELS {
            return Err(corrupt("decompresses to the wrong length"));
        }
        let palette = &header.params.palette;
        let voxel = |k: usize| -> Result<f32, VtxError> {
            if float {
                let v = f32::from_le_bytes(bytes[4 * k..4 * k + 4].try_into().expect("4 bytes"));
                // σ_t is finite and at least 0 (+0 where empty).
                if v.is_finite() && v.is_sign_positive() {
                    Ok(v)
                } else {
                    Err(corrupt(&format!("holds σ_t {v}")))
                }
            } else {
                match bytes[k] {
                    0 => Ok(0.0),
                    index => palette
                        .get(index as usize - 1)
                        .copied()
                        .ok_or_else(|| corrupt("names a value beyond the palette")),
                }
            }
        };
        for (i, voxels) in self.coded_bricks_of(c).zip(out.iter_mut()) {
            let b = brick_coords(header, i);
            let r = inside(header, b);
            let at: [usize; 3] = std::array::from_fn(|a| b[a] - CHUNK * c[a]);
            voxels.fill(0.0);
            for z in r[2].0..r[2].1 {
                for y in r[1].0..r[1].1 {
                    for x in r[0].0..r[0].1 {
                        let g = [x, y, z];
                        let cc: [usize; 3] = std::array::from_fn(|a| at[a] * BRICK + g[a]);
                        voxels[(z * BRICK + y) * BRICK + x] =
                            voxel((cc[2] * codec::SPAN + cc[1]) * codec::SPAN + cc[0])?;
                    }
                }
            }
        }
        Ok(())
    }

    /// Every brick decoded into a sparse grid (checked against the memory budget as it grows).
    pub fn to_sparse(&self) -> Result<SparseGrid, VtxError> {
        let header = &self.header;
        let mut builder = SparseBuilder::new(header.resolution, header.bounds, header.phase)?;
        for (i, &class) in self.index.classes.iter().enumerate() {
            if class >= 2 {
                let b = brick_coords(header, i);
                let v = header.constants[(class - 2) as usize];
                builder.insert(b, &[v; BRICK_VOXELS])?;
            }
        }
        self.each_coded_brick(|i, voxels| Ok(builder.insert(brick_coords(header, i), voxels)?))?;
        Ok(builder.finish())
    }

    /// Calls `each` with the lattice index and voxels of every coded brick, decoding a batch of
    /// chunks at a time in parallel (so memory holds one batch, not the file's bricks).
    fn each_coded_brick(
        &self,
        mut each: impl FnMut(usize, &[f32; BRICK_VOXELS]) -> Result<(), VtxError>,
    ) -> Result<(), VtxError> {
        let dims = self.header.chunks();
        let all: Vec<[usize; 3]> = (0..dims.iter().product::<usize>())
            .map(|c| voxel_grid::unflatten(c, dims))
            .collect();
        for batch in all.chunks(64) {
            let decoded: Vec<(Vec<usize>, Vec<f32>)> = batch
                .par_iter()
                .map(|&c| {
                    let indices: Vec<usize> = self.coded_bricks_of(c).collect();
                    let mut voxels = vec![0.0f32; indices.len() * BRICK_VOXELS];
                    let mut out: Vec<&mut [f32]> = voxels.chunks_exact_mut(BRICK_VOXELS).collect();
                    self.decode_chunk(c, &mut out)?;
                    Ok((indices, voxels))
                })
                .collect::<Result<_, VtxError>>()?;
            for (indices, voxels) in decoded {
                for (i, brick) in indices.into_iter().zip(voxels.chunks_exact(BRICK_VOXELS)) {
                    each(i, brick.try_into().expect("a brick's voxels"))?;
                }
            }
        }
        Ok(())
    }
}

/// `len` bytes at `offset` of the source (the caller has checked them against its length).
fn read_at(source: &Source, offset: u64, len: usize) -> Result<Vec<u8>, VtxError> {
    match source {
        Source::Memory(bytes) => Ok(bytes[offset as usize..offset as usize + len].to_vec()),
        Source::File(file, path) => {
            use std::os::unix::fs::FileExt;
            let mut buf = vec![0u8; len];
            file.read_exact_at(&mut buf, offset)
                .map_err(|source| VtxError::Read {
                    path: path.clone(),
                    source,
                })?;
            Ok(buf)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxel_grid::{Bounds, VoxelGrid};

    fn cloud(res: usize, seed: u64) -> SparseGrid {
        let g = voxel_grid::generate::octave_cloud(res, 3.0, seed).unwrap();
        SparseGrid::from_dense(&g).unwrap()
    }

    #[test]
    fn the_cache_traces_the_decoded_voxels_bit_for_bit_whatever_its_size() {
        let grid = cloud(128, 5);
        let (bytes, report) = encode(&grid, Rate::Step(0.05)).unwrap();
        assert!(report.quantised_bricks > 0);
        let decoded = CompactFile::from_bytes(bytes.clone())
            .unwrap()
            .to_sparse()
            .unwrap();
        let rays = probe_lines(grid.bounds(), 3000);
        let want = ground_truth::Tracer::build(&decoded, ground_truth::Skipping::Auto, None)
            .unwrap()
            .trace_rays(&rays);
        let file = CompactFile::from_bytes(bytes.clone()).unwrap();
        let minimum = CompactGrid::minimum_cache_bytes(&file);
        for cache in [minimum, 3 * minimum, 1 << 30] {
            let grid =
                CompactGrid::new(CompactFile::from_bytes(bytes.clone()).unwrap(), cache).unwrap();
            for round in 0..2 {
                let got = grid.trace(&rays).unwrap();
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(
                        (a.tau.to_bits(), a.optical_depth.to_bits(), a.occluded),
                        (b.tau.to_bits(), b.optical_depth.to_bits(), b.occluded),
                        "cache {cache}, round {round}, ray {i}"
                    );
                }
            }
            if cache == minimum {
                // A cache smaller than the file's bricks decodes chunks again as rays move on.
                assert!(grid.cache_bytes() < report.quantised_bricks as u64 * 2048);
                assert!(grid.chunks_decoded() > 64, "{}", grid.chunks_decoded());
            }
        }
        assert!(matches!(
            CompactGrid::new(file, minimum - 1),
            Err(VtxError::CacheTooSmall { .. })
        ));
    }

    #[test]
    fn the_rate_control_measures_the_bricks_a_reader_decodes() {
        use ground_truth::BrickTable;
        let sponge = SparseGrid::from_dense(&voxel_grid::generate::menger(54, 2.0).unwrap());
        let cases = [
            // Predicted and interpolated chunks at a step; exact floats; zstd chunks of f32
            // cut by the grid's edges; a palette.
            (cloud(64, 3), 0.05),
            (cloud(64, 3), 0.6),
            (cloud(48, 4), 0.0),
            (ramp([72, 40, 36]), 0.0),
            (sponge.unwrap(), 0.0),
        ];
        let mut kinds = ChunkCounts::default();
        for (n, (grid, step)) in cases.iter().enumerate() {
            let params = Params {
                step: *step,
                palette: palette_of(grid).unwrap_or_default(),
            };
            let encoded = encode_once(grid, &params, &constants_of(grid), u64::MAX);
            let store = encoded.decoded.expect("kept");
            let file = CompactFile::from_bytes(encoded.bytes.clone()).unwrap();
            let counts = file.chunk_counts();
            kinds.interpolated += counts.interpolated;
            kinds.zstd_float += counts.zstd_float;
            kinds.zstd_palette += counts.zstd_palette;
            kinds.coded += counts.coded - counts.interpolated - counts.zstd_float;
            // Every voxel, as the decoder reads it from the file.
            let decoded = file.to_sparse().unwrap().to_dense().unwrap();
            let [rx, ry, rz] = grid.resolution();
            let (phase, bricks) = (store.phase(), store.bricks_per_axis());
            for z in 0..rz {
                for y in 0..ry {
                    for x in 0..rx {
                        let v = [x + phase[0], y + phase[1], z + phase[2]];
                        let b =
                            (v[2] / BRICK * bricks[1] + v[1] / BRICK) * bricks[0] + v[0] / BRICK;
                        let local = ((v[2] % BRICK) * BRICK + v[1] % BRICK) * BRICK + v[0] % BRICK;
                        let kept = store.pool()[store.table()[b] as usize * BRICK_VOXELS + local];
                        let read = decoded.sigma_t()[(z * ry + y) * rx + x];
                        assert_eq!(
                            kept.to_bits(),
                            read.to_bits(),
                            "case {n}, voxel {x} {y} {z}"
                        );
                    }
                }
            }
            // And the probe lines traced through it, against the reader's cache.
            let rays = probe_lines(grid.bounds(), 2000);
            let kept = Tracer::build(store, Skipping::Auto, None)
                .unwrap()
                .trace_rays(&rays);
            let read = CompactGrid::new(file, 1 << 30)
                .unwrap()
                .trace(&rays)
                .unwrap();
            for (a, b) in kept.iter().zip(&read) {
                assert_eq!(
                    (a.tau.to_bits(), a.optical_depth.to_bits(), a.occluded),
                    (b.tau.to_bits(), b.optical_depth.to_bits(), b.occluded),
                    "case {n}"
                );
            }
        }
        // The rate control chooses the same files whether it keeps the bricks or reads them
        // back from each try's file.
        let grid = cloud(64, 3);
        for rate in [Rate::MaxError(0.003), Rate::Step(0.05)] {
            let (kept, kept_report) = encode_keeping(&grid, rate, u64::MAX).unwrap();
            let (read, read_report) = encode_keeping(&grid, rate, 0).unwrap();
            assert_eq!(kept, read, "{rate:?}");
            assert_eq!(kept_report, read_report);
            assert!(kept_report.attempts > 3 || matches!(rate, Rate::Step(_)));
        }
        // The cases hold every kind of chunk.
        assert!(
            kinds.interpolated > 0
                && kinds.zstd_float > 0
                && kinds.zstd_palette > 0
                && kinds.coded > 0,
            "{kinds:?}"
        );
    }

    #[test]
    fn the_rate_control_meets_its_targets() {
        let grid = cloud(48, 7);
        let (lossless, _) = encode(&grid, Rate::Lossless).unwrap();
        let budget = lossless.len() as u64 / 5;
        let (bytes, report) = encode(&grid, Rate::MaxBytes(budget)).unwrap();
        assert!(
            bytes.len() as u64 <= budget && report.step > 0.0,
            "{report:?}"
        );
        // Not much smaller than allowed: the search stops within 5 % of the budget's step.
        assert!(
            bytes.len() as u64 > budget * 8 / 10,
            "{} of {budget}",
            bytes.len()
        );
        let (_, report) = encode(&grid, Rate::MaxError(1e-3)).unwrap();
        assert!(
            report.probe_wmape <= 1e-3 && report.probe_wmape > 2e-4,
            "{report:?}"
        );
        assert!(matches!(
            encode(&grid, Rate::MaxBytes(100)),
            Err(VtxError::BudgetTooSmall { .. })
        ));
        assert!(matches!(
            encode(&grid, Rate::MaxError(f64::NAN)),
            Err(VtxError::InvalidErrorTarget { .. })
        ));
    }

    #[test]
    fn a_full_palette_of_256_values_gives_back_every_voxel() {
        // A palette byte holds 0 (empty) and 255 values: the 256th value must not wrap it.
        let grid = VoxelGrid::from_fn([16, 16, 4], Bounds::unit(), |[x, y, z]| {
            if z < 2 {
                (y * 16 + x + 1) as f32 * 0.01
            } else {
                0.0
            }
        })
        .unwrap();
        let sparse = SparseGrid::from_dense(&grid).unwrap();
        assert_eq!(palette_of(&sparse).map(|p| p.len()), Some(MAX_PALETTE));
        let (bytes, _) = encode(&sparse, Rate::Lossless).unwrap();
        let back = CompactFile::from_bytes(bytes).unwrap().to_sparse().unwrap();
        assert_eq!(back.to_dense().unwrap(), grid);
    }

    #[test]
    fn lossless_files_give_back_every_voxel() {
        let mesh = VoxelGrid::from_fn([37, 21, 16], Bounds::unit(), |[x, y, z]| {
            if (x as i64 - 18).pow(2) + (y as i64 - 10).pow(2) + (z as i64 - 8).pow(2) < 60 {
                30.0
            } else {
                0.0
            }
        })
        .unwrap();
        for grid in [cloud(40, 3), SparseGrid::from_dense(&mesh).unwrap()] {
            let (bytes, report) = encode(&grid, Rate::Lossless).unwrap();
            assert_eq!(report.quantised_bricks, 0);
            let file = CompactFile::from_bytes(bytes).unwrap();
            assert_eq!(
                file.to_sparse().unwrap().to_dense().unwrap(),
                grid.to_dense().unwrap()
            );
        }
    }

    /// Every occupied voxel of `back` within the step of a lossy file of `grid`: `Δ/2` (and a
    /// part in 10⁶ for rounding), or `(0, Δ]` where σ_t is below `Δ/2`; and the same voxels
    /// occupied.
    fn assert_within_the_step(grid: &SparseGrid, back: &SparseGrid, step: f64) {
        let (want, got) = (grid.to_dense().unwrap(), back.to_dense().unwrap());
        for (&w, &g) in want.sigma_t().iter().zip(got.sigma_t()) {
            assert_eq!(w > 0.0, g > 0.0, "occupancy: {w} against {g}");
            if w > 0.0 {
                let error = (g as f64 - w as f64).abs();
                assert!(
                    error <= step / 2.0 * (1.0 + 1e-6) + w as f64 * 1e-6
                        || ((w as f64) < step / 2.0 && g as f64 <= step * (1.0 + 1e-6)),
                    "{w} read back as {g} at step {step}"
                );
            }
        }
    }

    #[test]
    fn coarse_steps_code_smooth_media_coarse_to_fine_within_the_step() {
        // A smooth cloud whose grid ends inside a chunk, with a constant block among its bricks.
        let smooth = voxel_grid::generate::cloud(45, 6.0, 4).unwrap();
        let dense = VoxelGrid::from_fn([45, 40, 37], Bounds::unit(), |[x, y, z]| {
            if (8..16).contains(&x) && (8..16).contains(&y) && (16..24).contains(&z) {
                4.0
            } else {
                smooth.sigma_t()[(z * 45 + y) * 45 + x]
            }
        })
        .unwrap();
        let grid = SparseGrid::from_dense(&dense).unwrap();
        let mut interpolated_at_some_step = false;
        for step in [0.02, 0.2, 1.0, 3.0] {
            let (bytes, report) = encode(&grid, Rate::Step(step)).unwrap();
            assert!(report.quantised_bricks > 0);
            let file = CompactFile::from_bytes(bytes).unwrap();
            interpolated_at_some_step |= file.chunk_counts().interpolated > 0;
            let back = file.to_sparse().unwrap();
            assert_within_the_step(&grid, &back, step);
            // Through the cache, the same voxels.
            let cached = CompactGrid::new(file, 1 << 30).unwrap();
            let rays = probe_lines(grid.bounds(), 256);
            let want = ground_truth::Tracer::build(&back, ground_truth::Skipping::Auto, None)
                .unwrap()
                .trace_rays(&rays);
            let got = cached.trace(&rays).unwrap();
            assert!(
                want.iter()
                    .zip(&got)
                    .all(|(a, b)| a.tau.to_bits() == b.tau.to_bits())
            );
        }
        assert!(interpolated_at_some_step);
    }

    #[test]
    fn files_of_older_versions_are_read() {
        // The same lossy grid written in version 1 (no interpolated chunk, no index flags for
        // them) and in version 2, where coarse-to-fine chunks make it smaller.
        let grid = cloud(40, 3);
        let params = Params {
            step: 0.3,
            palette: Vec::new(),
        };
        let constants = constants_of(&grid);
        let old = encode_in_version(&grid, &params, &constants, 1, 0).bytes;
        let new = encode_in_version(&grid, &params, &constants, 2, 0).bytes;
        assert_eq!(&old[8..10], &1u16.to_le_bytes());
        let (old, new) = (
            CompactFile::from_bytes(old).unwrap(),
            CompactFile::from_bytes(new).unwrap(),
        );
        assert_eq!((old.version(), old.chunk_counts().interpolated), (1, 0));
        assert!(new.chunk_counts().interpolated > 0 && new.len() < old.len());
        let back = old.to_sparse().unwrap();
        assert_within_the_step(&grid, &back, params.step);
        assert_within_the_step(&grid, &new.to_sparse().unwrap(), params.step);
        // Version 3's models adapt by counting, in fewer bytes for the same step.
        let current = encode_in_version(&grid, &params, &constants, 3, 0).bytes;
        let current = CompactFile::from_bytes(current).unwrap();
        assert!(
            current.len() < new.len(),
            "{} against {}",
            current.len(),
            new.len()
        );
        assert_within_the_step(&grid, &current.to_sparse().unwrap(), params.step);
    }

    /// A diagonal ramp, whose rows recur shifted by a voxel, empty below `x = 5`.
    fn ramp(n: [usize; 3]) -> SparseGrid {
        let dense = VoxelGrid::from_fn(n, Bounds::unit(), |[x, y, z]| {
            if x < 5 {
                0.0
            } else {
                (1.0 + x as f32 + y as f32 / 2.0 + z as f32 / 4.0) / 10.0
            }
        })
        .unwrap();
        SparseGrid::from_dense(&dense).unwrap()
    }

    /// Every voxel of `b` has the bits of the voxel of `a`.
    fn assert_bit_identical(a: &SparseGrid, b: &SparseGrid) {
        let (a, b) = (a.to_dense().unwrap(), b.to_dense().unwrap());
        assert_eq!(a.resolution(), b.resolution());
        for (i, (x, y)) in a.sigma_t().iter().zip(b.sigma_t()).enumerate() {
            assert_eq!(x.to_bits(), y.to_bits(), "voxel {i}");
        }
    }

    #[test]
    fn recurring_exact_values_are_compressed_by_zstd_and_read_back_bit_for_bit() {
        // Chunks cut by the grid's edges too: 72 × 40 × 36 voxels.
        let grid = ramp([72, 40, 36]);
        let constants = constants_of(&grid);
        let lossless = Params {
            step: 0.0,
            palette: Vec::new(),
        };
        let new = encode_in_version(&grid, &lossless, &constants, 3, 0).bytes;
        let old = encode_in_version(&grid, &lossless, &constants, 2, 0).bytes;
        let (new, old) = (
            CompactFile::from_bytes(new).unwrap(),
            CompactFile::from_bytes(old).unwrap(),
        );
        assert!(
            new.chunk_counts().zstd_float > 0,
            "{:?}",
            new.chunk_counts()
        );
        assert_eq!(old.chunk_counts().zstd_float, 0);
        // Causal prediction leaves bits of residual per voxel; zstd finds the shifted rows.
        assert!(
            4 * new.len() < old.len(),
            "{} against {}",
            new.len(),
            old.len()
        );
        assert_bit_identical(&grid, &new.to_sparse().unwrap());
        assert_bit_identical(&grid, &old.to_sparse().unwrap());
        // And through the chunk cache, against the exact trace of the original grid.
        let rays = probe_lines(grid.bounds(), 500);
        let want = ground_truth::Tracer::build(&grid, ground_truth::Skipping::Auto, None)
            .unwrap()
            .trace_rays(&rays);
        let cache = CompactGrid::minimum_cache_bytes(&new);
        let got = CompactGrid::new(new, cache).unwrap().trace(&rays).unwrap();
        for (a, b) in got.iter().zip(&want) {
            assert_eq!(a.optical_depth.to_bits(), b.optical_depth.to_bits());
        }
    }

    #[test]
    fn a_zstd_chunk_of_f32_that_is_not_sigma_t_is_corrupt() {
        // One coded 8³ brick; its chunk replaced by zstd-compressed f32 voxels of our making.
        let grid = ramp([8, 8, 8]);
        let good = CompactFile::from_bytes(encode(&grid, Rate::Lossless).unwrap().0).unwrap();
        let with_voxel = |header: &Header, v: f32| {
            let mut sigma = vec![0.0f32; codec::CHUNK_VOXELS];
            sigma[(3 * codec::SPAN + 2) * codec::SPAN + 6] = 1.5;
            sigma[(4 * codec::SPAN + 4) * codec::SPAN + 4] = v;
            let raw: Vec<u8> = sigma.iter().flat_map(|v| v.to_le_bytes()).collect();
            let chunk = (ChunkKind::FloatZstd, zstd::bulk::compress(&raw, 3).unwrap());
            let file =
                CompactFile::from_bytes(file::assemble(header, &good.index.classes, &[chunk]));
            file.and_then(|f| f.to_sparse())
        };
        let back = with_voxel(&good.header, 0.25).unwrap().to_dense().unwrap();
        assert_eq!(back.sigma_t()[(3 * 8 + 2) * 8 + 6], 1.5);
        assert_eq!(back.sigma_t()[(4 * 8 + 4) * 8 + 4], 0.25);
        assert_eq!(back.sigma_t().iter().filter(|&&v| v > 0.0).count(), 2);
        for bad in [f32::NAN, f32::INFINITY, -1.0, -0.0] {
            let err = with_voxel(&good.header, bad).unwrap_err();
            assert!(
                matches!(&err, VtxError::Corrupt { reason } if reason.contains("holds σ_t")),
                "{bad}: {err}"
            );
            assert!(err.is_bad_input());
        }
        // A version 2 file has no such chunks: its zstd chunks are palette bytes.
        let old = Header {
            version: 2,
            ..good.header.clone()
        };
        let err = with_voxel(&old, 0.25).unwrap_err();
        assert!(
            matches!(&err, VtxError::Corrupt { reason } if reason.contains("decompress")),
            "{err}"
        );
    }

    #[test]
    fn a_huge_constant_beside_quantised_bricks_still_codes_within_the_step() {
        // A constant brick far beyond the quantised range predicts its neighbours' voxels: the
        // coarse-to-fine coder must give way, not hang or write what does not decode.
        let smooth = voxel_grid::generate::cloud(32, 6.0, 2).unwrap();
        let dense = VoxelGrid::from_fn([32, 32, 32], Bounds::unit(), |[x, y, z]| {
            if x < 8 && y < 8 && z < 8 {
                1e30
            } else {
                smooth.sigma_t()[(z * 32 + y) * 32 + x].max(0.5)
            }
        })
        .unwrap();
        let grid = SparseGrid::from_dense(&dense).unwrap();
        for step in [1e-3, 1.0] {
            let (bytes, _) = encode(&grid, Rate::Step(step)).unwrap();
            let back = CompactFile::from_bytes(bytes).unwrap().to_sparse().unwrap();
            assert_within_the_step(&grid, &back, step);
        }
    }
}
