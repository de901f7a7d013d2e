//! Tracing from a compact file: its bricks decoded on demand into a bounded cache and walked by
//! the exact tracer, so the dense grid is never built.
//!
//! The cache is a brick table ([`ground_truth::BrickTable`]) whose pool has a fixed number of
//! slots: slot 0 is the empty brick, slot 1 is *poison* (every voxel NaN), then one slot per
//! constant value, then the decoded bricks. A coded brick that is not resident points at the
//! poison. Rays are traced in batches; before a batch, every chunk its rays cross (found from
//! the tracer's own plane times, [`ground_truth::Tracer::cells_crossed`]) is made resident,
//! evicting the least recently used chunks the batch does not need, and a batch that needs more
//! than the cache holds is split. A walk reads a brick over a positive length only where the
//! planner saw its chunk, so the poison is never summed; if it were (a bug), the ray's optical
//! depth would be NaN, and the batch is refused as an internal failure rather than answered.
//!
//! The answers are the exact tracer's on the decoded voxels, bit for bit whatever the cache's
//! size or eviction order (tested against the decoded sparse grid).

use super::file::{CODED, Header};
use super::{CompactFile, VtxError};
use ground_truth::{BrickTable, Ray, Skipping, Throughput, TraceError, Tracer};
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::Mutex;
use voxel_grid::Bounds;
use voxel_grid::sparse::{BRICK, BRICK_VOXELS};

use super::codec::{CHUNK, SPAN};

/// The slot every coded brick that is not resident points at: NaN voxels.
const POISON: u32 = 1;

/// The bricks a cache holds, as the tracer reads them.
pub(crate) struct ResidentBricks {
    /// The file's header: the lattice the bricks sit on.
    header: Header,
    /// Bricks along x, y, z (from the header, kept for the walk).
    bricks: [usize; 3],
    /// Per lattice brick, its slot: 0 empty, [`POISON`] not resident.
    table: Vec<u32>,
    pool: Vec<f32>,
    /// Per lattice brick, whether it is not empty (from the index).
    occupied: Vec<bool>,
}

impl BrickTable for ResidentBricks {
    fn resolution(&self) -> [usize; 3] {
        self.header.resolution
    }
    fn bounds(&self) -> Bounds {
        self.header.bounds
    }
    fn phase(&self) -> [usize; 3] {
        self.header.phase
    }
    fn bricks_per_axis(&self) -> [usize; 3] {
        self.bricks
    }
    fn table(&self) -> &[u32] {
        &self.table
    }
    fn pool(&self) -> &[f32] {
        &self.pool
    }

    /// From the index: every cell overlapping a brick that is not empty may be occupied.
    fn occupied_bricks(&self, size: usize) -> Vec<bool> {
        let (resolution, phase) = (self.header.resolution, self.header.phase);
        let per_axis = resolution.map(|n| n.div_ceil(size));
        let mut out = vec![false; per_axis.iter().product()];
        let [nx, ny, nz] = self.bricks;
        for bz in 0..nz {
            for by in 0..ny {
                for bx in 0..nx {
                    if !self.occupied[(bz * ny + by) * nx + bx] {
                        continue;
                    }
                    let b = [bx, by, bz];
                    let cells: [std::ops::Range<usize>; 3] = std::array::from_fn(|a| {
                        let first = (b[a] * BRICK).saturating_sub(phase[a]);
                        let last = ((b[a] + 1) * BRICK - phase[a]).min(resolution[a]) - 1;
                        first / size..last / size + 1
                    });
                    for z in cells[2].clone() {
                        for y in cells[1].clone() {
                            for x in cells[0].clone() {
                                out[(z * per_axis[1] + y) * per_axis[0] + x] = true;
                            }
                        }
                    }
                }
            }
        }
        out
    }
}

/// What the cache knows besides the bricks: which chunks are resident, in which slots, and
/// when they were last used.
struct CacheState {
    /// Per resident chunk: its bricks' slots and the batch that last used it.
    resident: HashMap<usize, (Vec<(usize, u32)>, u64)>,
    free: Vec<u32>,
    batch: u64,
    /// Chunks decoded so far (a chunk evicted and needed again counts twice).
    decoded: usize,
}

/// A compact file traced exactly through a bounded cache of decoded bricks.
pub struct CompactGrid {
    file: CompactFile,
    inner: Mutex<(Tracer<ResidentBricks>, CacheState)>,
    slots: usize,
    /// Chunks of the file with coded bricks.
    coded_chunks: usize,
}

/// Rays traced between two looks at the cache.
const BATCH: usize = 8192;

impl CompactGrid {
    /// The grid of `file`, tracing through a cache of at most `cache_bytes` of decoded bricks
    /// (at least what one ray can cross: see [`CompactGrid::minimum_cache_bytes`]).
    pub fn new(file: CompactFile, cache_bytes: u64) -> Result<CompactGrid, VtxError> {
        let header = &file.header;
        let minimum = Self::minimum_cache_bytes(&file);
        if cache_bytes < minimum {
            return Err(VtxError::CacheTooSmall {
                cache_bytes,
                minimum,
            });
        }
        let coded = file.index.classes.iter().filter(|&&c| c == CODED).count();
        // Never more slots than the file has coded bricks.
        let slots = ((cache_bytes / (BRICK_VOXELS as u64 * 4)) as usize).min(coded);
        let fixed = 2 + header.constants.len();
        voxel_grid::budget::check_items::<f32>(
            "the brick cache (--cache-bytes)",
            ((fixed + slots) * BRICK_VOXELS) as u128,
        )
        .map_err(voxel_grid::sparse::SparseError::from)?;
        let mut pool = vec![0.0f32; (fixed + slots) * BRICK_VOXELS];
        pool[BRICK_VOXELS..2 * BRICK_VOXELS].fill(f32::NAN);
        for (k, &v) in header.constants.iter().enumerate() {
            pool[(2 + k) * BRICK_VOXELS..(3 + k) * BRICK_VOXELS].fill(v);
        }
        let table: Vec<u32> = file
            .index
            .classes
            .iter()
            .map(|&c| match c {
                0 => 0,
                CODED => POISON,
                k => k,
            })
            .collect();
        let occupied = file.index.classes.iter().map(|&c| c != 0).collect();
        let store = ResidentBricks {
            header: header.clone(),
            bricks: header.bricks(),
            table,
            pool,
            occupied,
        };
        let tracer = Tracer::build(store, Skipping::Auto, None)?;
        let state = CacheState {
            resident: HashMap::new(),
            free: (fixed as u32..(fixed + slots) as u32).rev().collect(),
            batch: 0,
            decoded: 0,
        };
        let coded_chunks = file.index.chunks.iter().filter(|c| c.1 > 0).count();
        Ok(CompactGrid {
            file,
            inner: Mutex::new((tracer, state)),
            slots,
            coded_chunks,
        })
    }

    /// The smallest cache any ray fits in: the chunks a ray crosses at most (three times the
    /// longest chunk side of the lattice), whole.
    pub fn minimum_cache_bytes(file: &CompactFile) -> u64 {
        let chunks = file.header.chunks();
        let crossed = 3 * chunks.iter().max().copied().unwrap_or(1) as u64 + 1;
        crossed * (CHUNK * CHUNK * CHUNK * BRICK_VOXELS * 4) as u64
    }

    /// The file traced.
    pub fn file(&self) -> &CompactFile {
        &self.file
    }

    /// Traces with `skipping` and early exit below τ `early_exit` from now on (the default is
    /// automatic skipping and no early exit). Skipping structures other than 8³ bricks see the
    /// index's occupancy, brick by brick: they skip less, and answer the same.
    pub fn set_tracing(&self, skipping: Skipping, early_exit: Option<f64>) -> Result<(), VtxError> {
        Ok(self.lock().0.set_options(skipping, early_exit)?)
    }

    /// Chunks decoded so far.
    pub fn chunks_decoded(&self) -> usize {
        self.lock().1.decoded
    }

    /// Bytes of decoded bricks the cache can hold.
    pub fn cache_bytes(&self) -> u64 {
        (self.slots * BRICK_VOXELS * 4) as u64
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, (Tracer<ResidentBricks>, CacheState)> {
        // A panic while the cache was being changed leaves it unusable; no caller catches one.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Throughput of each ray, in input order.
    pub fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, VtxError> {
        let mut guard = self.lock();
        let (tracer, state) = &mut *guard;
        let mut out = Vec::new();
        let mut rest = rays;
        while !rest.is_empty() {
            if state.resident.len() == self.coded_chunks {
                // Every brick is resident: the rest go to the tracer at once, so its threads
                // balance over all of them rather than wait at the end of each batch (and a call
                // that needed no decoding returns the tracer's answers as they are).
                let answers = tracer.trace_rays(rest);
                if out.is_empty() {
                    return Ok(answers);
                }
                out.extend(answers);
                break;
            }
            let (batch, later) = rest.split_at(rest.len().min(BATCH));
            self.trace_batch(tracer, state, batch, &mut out)?;
            rest = later;
        }
        Ok(out)
    }

    /// Traces `rays` after making the chunks they cross resident, splitting them when those do
    /// not fit the cache.
    fn trace_batch(
        &self,
        tracer: &mut Tracer<ResidentBricks>,
        state: &mut CacheState,
        rays: &[Ray],
        out: &mut Vec<Throughput>,
    ) -> Result<(), VtxError> {
        let needed = self.chunks_needed(tracer, rays);
        let slots_needed: usize = needed.iter().map(|&c| self.coded_in_chunk(c)).sum();
        if slots_needed > self.slots {
            if rays.len() == 1 {
                return Err(VtxError::CacheTooSmall {
                    cache_bytes: self.cache_bytes(),
                    minimum: (slots_needed * BRICK_VOXELS * 4) as u64,
                });
            }
            let (a, b) = rays.split_at(rays.len() / 2);
            self.trace_batch(tracer, state, a, out)?;
            return self.trace_batch(tracer, state, b, out);
        }
        state.batch += 1;
        self.make_resident(tracer, state, &needed)?;
        let results = tracer.trace_rays(rays);
        if results.iter().any(|t| t.optical_depth.is_nan()) {
            return Err(VtxError::Trace(TraceError::estimator(
                false,
                Internal("a ray read a brick the cache had not loaded"),
            )));
        }
        out.extend(results);
        Ok(())
    }

    fn coded_in_chunk(&self, c: usize) -> usize {
        let header = &self.file.header;
        let dims = header.chunks();
        let cc = voxel_grid::unflatten(c, dims);
        super::file::chunk_bricks(header, cc)
            .filter(|&i| self.file.index.classes[i] == CODED)
            .count()
    }

    /// The chunks with coded bricks that `rays` cross, sorted.
    fn chunks_needed(&self, tracer: &Tracer<ResidentBricks>, rays: &[Ray]) -> Vec<usize> {
        let header = &self.file.header;
        let dims = header.chunks();
        let phase = header.phase;
        let coded = &self.file.index.chunks;
        let mut needed: Vec<usize> = rays
            .par_iter()
            .fold(Vec::new, |mut list, ray| {
                tracer.cells_crossed(ray, SPAN, |cell| {
                    // A cell of 32 voxels from voxel 0 overlaps the chunks holding its first and
                    // last voxel (the lattice starts `phase` voxels before voxel 0).
                    let first: [usize; 3] =
                        std::array::from_fn(|a| (cell[a] * SPAN + phase[a]) / SPAN);
                    let last: [usize; 3] = std::array::from_fn(|a| {
                        ((cell[a] * SPAN + SPAN - 1 + phase[a]) / SPAN).min(dims[a] - 1)
                    });
                    for z in first[2]..=last[2] {
                        for y in first[1]..=last[1] {
                            for x in first[0]..=last[0] {
                                let c = (z * dims[1] + y) * dims[0] + x;
                                if coded[c].1 > 0 {
                                    list.push(c);
                                }
                            }
                        }
                    }
                });
                list
            })
            .flatten_iter()
            .collect();
        needed.sort_unstable();
        needed.dedup();
        needed
    }

    /// Decodes the chunks of `needed` that are not resident into free slots, evicting the
    /// least recently used chunks not in `needed` as slots run out.
    fn make_resident(
        &self,
        tracer: &mut Tracer<ResidentBricks>,
        state: &mut CacheState,
        needed: &[usize],
    ) -> Result<(), VtxError> {
        let header = &self.file.header;
        let dims = header.chunks();
        let missing: Vec<usize> = needed
            .iter()
            .copied()
            .filter(|c| match state.resident.get_mut(c) {
                Some(entry) => {
                    entry.1 = state.batch;
                    false
                }
                None => true,
            })
            .collect();
        if missing.is_empty() {
            return Ok(());
        }
        let want: usize = missing.iter().map(|&c| self.coded_in_chunk(c)).sum();
        if state.free.len() < want {
            let mut by_age: Vec<(u64, usize)> = state
                .resident
                .iter()
                .filter(|(_, (_, used))| *used != state.batch)
                .map(|(&c, (_, used))| (*used, c))
                .collect();
            by_age.sort_unstable();
            let store = tracer.store_mut();
            for (_, c) in by_age {
                if state.free.len() >= want {
                    break;
                }
                let (bricks, _) = state.resident.remove(&c).expect("listed as resident");
                for (i, slot) in bricks {
                    store.table[i] = POISON;
                    state.free.push(slot);
                }
            }
        }
        let decoded: Vec<_> = missing
            .par_iter()
            .map(|&c| {
                let cc = voxel_grid::unflatten(c, dims);
                self.file.decode_chunk(cc).map(|bricks| (c, bricks))
            })
            .collect::<Result<_, _>>()?;
        let store = tracer.store_mut();
        for (c, bricks) in decoded {
            let mut slots = Vec::with_capacity(bricks.len());
            for (i, voxels) in bricks {
                let slot = state
                    .free
                    .pop()
                    .expect("slots were freed for every missing brick");
                store.pool[slot as usize * BRICK_VOXELS..][..BRICK_VOXELS]
                    .copy_from_slice(&voxels[..]);
                store.table[i] = slot;
                slots.push((i, slot));
            }
            state.decoded += 1;
            state.resident.insert(c, (slots, state.batch));
        }
        Ok(())
    }
}

/// An internal failure, as a source for [`TraceError::estimator`].
#[derive(Debug)]
struct Internal(&'static str);

impl std::fmt::Display for Internal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for Internal {}

impl ground_truth::ThroughputEstimator for CompactGrid {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        CompactGrid::trace(self, rays).map_err(|e| match e {
            VtxError::Trace(t) => t,
            other => TraceError::estimator(
                other.is_bad_input(),
                crate::volume::VolumeError::Vtx {
                    path: self.file().path().to_owned(),
                    source: other,
                },
            ),
        })
    }
}
