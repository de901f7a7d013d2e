//! Tracing from a compact file: its bricks decoded on demand into a bounded cache and walked by
//! the exact tracer, so the dense grid is never built.
//!
//! The cache is a brick table ([`ground_truth::BrickTable`]) whose pool has a fixed number of
//! slots: slot 0 is the empty brick, slot 1 is *poison* (every voxel NaN), then one slot per
//! constant value, then the decoded bricks. A coded brick that is not resident points at the
//! poison. Rays are traced in batches; before a batch, every chunk its rays cross (found from the
//! tracer's own plane times, [`ground_truth::Tracer::cells_crossed`]) is made resident, evicting
//! the least recently used chunks the batch does not need, and a batch that needs more than the
//! cache holds is split. Missing chunks are decoded in parallel, each straight into the slots it
//! is given. A cache that holds every brick of the file makes a whole call one batch. Otherwise
//! batches follow the rays' order (a view's rows) until a call starts decoding again chunks it
//! had evicted; its remaining rays then go in batches of rays that enter the grid near each
//! other, along a Hilbert curve, so a small cache decodes each chunk a few times rather than once
//! per row. A walk reads a brick over a positive length only where the planner saw
//! its chunk, so the poison is never summed; if it were (a bug), the ray's optical depth would be
//! NaN, and the batch is refused as an internal failure rather than answered. Debug builds (the
//! tests) check after every batch that every brick of a chunk not resident points at the poison.
//!
//! The answers are the exact tracer's on the decoded voxels, bit for bit whatever the cache's
//! size or eviction order (tested against the decoded sparse grid).

use super::file::{CODED, Class, Header};
use super::{CompactFile, VtxError};
use ground_truth::{BrickTable, Ray, Skipping, Throughput, TraceError, Tracer};
use rayon::prelude::*;
use std::collections::{HashMap, HashSet};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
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

/// Slots at the start of every pool: the empty brick, the poison, one per constant value.
pub(crate) fn fixed_slots(header: &Header) -> usize {
    2 + header.constants.len()
}

/// A pool of the fixed slots of `header` (see [`fixed_slots`]) filled, then `slots` more,
/// checked against the memory budget as `what`.
pub(crate) fn new_pool(header: &Header, slots: usize, what: &str) -> Result<Vec<f32>, VtxError> {
    let fixed = fixed_slots(header);
    voxel_grid::budget::check_items::<f32>(what, ((fixed + slots) * BRICK_VOXELS) as u128)
        .map_err(voxel_grid::sparse::SparseError::from)?;
    let mut pool = vec![0.0f32; (fixed + slots) * BRICK_VOXELS];
    pool[BRICK_VOXELS..2 * BRICK_VOXELS].fill(f32::NAN);
    for (k, &v) in header.constants.iter().enumerate() {
        pool[(2 + k) * BRICK_VOXELS..(3 + k) * BRICK_VOXELS].fill(v);
    }
    Ok(pool)
}

impl ResidentBricks {
    /// The bricks of a file whose index gives `classes`, over `pool` (from [`new_pool`]): each
    /// coded brick (by lattice index) in slot `coded_slot(index)`.
    pub(crate) fn new(
        header: &Header,
        classes: &[Class],
        pool: Vec<f32>,
        mut coded_slot: impl FnMut(usize) -> u32,
    ) -> ResidentBricks {
        let table = classes
            .iter()
            .enumerate()
            .map(|(i, &c)| match c {
                0 => 0,
                CODED => coded_slot(i),
                k => k,
            })
            .collect();
        ResidentBricks {
            header: header.clone(),
            bricks: header.bricks(),
            table,
            pool,
            occupied: classes.iter().map(|&c| c != 0).collect(),
        }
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
    /// The chunks the current call to [`CompactGrid::trace`] has decoded, and how many times it
    /// decoded one of them again.
    decoded_in_call: HashSet<usize>,
    decoded_again: usize,
}

/// A compact file traced exactly through a bounded cache of decoded bricks.
pub struct CompactGrid {
    file: CompactFile,
    inner: Mutex<(Tracer<ResidentBricks>, CacheState)>,
    slots: usize,
    /// Coded bricks of the file.
    coded_bricks: usize,
    /// Chunks of the file with coded bricks.
    coded_chunks: usize,
    /// A planner bug seeded by tests: this chunk is never made resident.
    #[cfg(test)]
    forgotten_chunk: Option<usize>,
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
        let coded = file.coded_bricks();
        // Never more slots than the file has coded bricks.
        let slots = ((cache_bytes / (BRICK_VOXELS as u64 * 4)) as usize).min(coded);
        let fixed = fixed_slots(header);
        let pool = new_pool(header, slots, "the brick cache (--cache-bytes)")?;
        let store = ResidentBricks::new(header, &file.index.classes, pool, |_| POISON);
        let tracer = Tracer::build(store, Skipping::Auto, None)?;
        let state = CacheState {
            resident: HashMap::new(),
            free: (fixed as u32..(fixed + slots) as u32).rev().collect(),
            batch: 0,
            decoded: 0,
            decoded_in_call: HashSet::new(),
            decoded_again: 0,
        };
        let coded_chunks = file.index.chunks.iter().filter(|c| c.1 > 0).count();
        Ok(CompactGrid {
            file,
            inner: Mutex::new((tracer, state)),
            slots,
            coded_bricks: coded,
            coded_chunks,
            #[cfg(test)]
            forgotten_chunk: None,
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
    ///
    /// Batches follow the rays' order while that decodes each chunk about once. Consecutive rays
    /// of a view are a band of its rows, each row a sheet through the grid; when one band crosses
    /// more chunks than the cache holds, its halves (fewer rows) need nearly the same chunks and
    /// each decodes them again, which can cost several times the tracing itself. So once the call
    /// has decoded again more than one in eight of the chunks it decoded, the rest go in batches
    /// of rays that enter the grid near each other ([`CompactGrid::coherent_order`]): a batch
    /// crosses few chunks, and the next one finds most of them still resident.
    pub fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, VtxError> {
        let mut guard = self.lock();
        let (tracer, state) = &mut *guard;
        state.decoded_in_call.clear();
        state.decoded_again = 0;
        let mut out = Vec::with_capacity(rays.len());
        if self.slots == self.coded_bricks && state.resident.len() < self.coded_chunks {
            // The cache holds every brick: the chunks the call's rays cross are decoded in one
            // parallel pass, then the rays traced in one, rather than batch by batch.
            self.trace_batch(tracer, state, rays, &mut out)?;
            return Ok(out);
        }
        let mut rest = rays;
        while !rest.is_empty() && state.decoded_again * 8 <= state.decoded_in_call.len() {
            if state.resident.len() == self.coded_chunks {
                // Every brick is resident: the rest go to the tracer at once, so its threads
                // balance over all of them rather than wait at the end of each batch (and a call
                // that needed no decoding returns the tracer's answers as they are).
                let answers = tracer.trace_rays(rest);
                if out.is_empty() {
                    return Ok(answers);
                }
                out.extend(answers);
                return Ok(out);
            }
            let (batch, later) = rest.split_at(rest.len().min(BATCH));
            self.trace_batch(tracer, state, batch, &mut out)?;
            rest = later;
        }
        let start = out.len();
        out.resize(rays.len(), Throughput::CLEAR);
        let (mut batch, mut answers) = (Vec::with_capacity(BATCH), Vec::with_capacity(BATCH));
        // The order packs each ray's index in 32 bits.
        for (part, part_rays) in rest.chunks(u32::MAX as usize).enumerate() {
            let offset = start + part * u32::MAX as usize;
            let index = |packed: u64| (packed & u64::from(u32::MAX)) as usize;
            for keyed in Self::coherent_order(tracer, part_rays).chunks(BATCH) {
                batch.clear();
                batch.extend(keyed.iter().map(|&p| part_rays[index(p)]));
                answers.clear();
                self.trace_batch(tracer, state, &batch, &mut answers)?;
                for (&p, answer) in keyed.iter().zip(&answers) {
                    out[offset + index(p)] = *answer;
                }
            }
        }
        Ok(out)
    }

    /// The rays (at most `u32::MAX` of them) ordered by where each enters the grid: along a
    /// Hilbert curve over cells of one chunk's edge (32 voxels, coarser beyond 1024 cells along
    /// an axis), by the cell it enters; rays that miss the grid first, ties in input order. Rays
    /// entering near each other along similar directions cross mostly the same chunks. Each is
    /// its sort key (below 2³¹) above its index (32 bits), 8 bytes a ray.
    fn coherent_order(tracer: &Tracer<ResidentBricks>, rays: &[Ray]) -> Vec<u64> {
        let header = &tracer.store().header;
        let (lo, hi) = (header.bounds.min(), header.bounds.max());
        let cells = header.resolution.map(|n| n.div_ceil(SPAN));
        let bits = cells
            .iter()
            .map(|&n| usize::BITS - (n.max(2) - 1).leading_zeros())
            .max()
            .unwrap_or(1);
        // At most 10 bits an axis, so a key (one more than a 30-bit index) fits in 31 bits.
        let coarser = bits.saturating_sub(10);
        let bits = bits - coarser;
        // Cells per world unit along each axis.
        let scale = ground_truth::DVec3::from_array(cells.map(|n| n as f64)) / (hi - lo);
        let mut order: Vec<u64> = rays
            .par_iter()
            .enumerate()
            .map(|(i, ray)| {
                let key = ground_truth::clip_to_box(ray, lo, hi).map_or(0, |(t0, _)| {
                    let at = ((ray.origin() + ray.direction() * t0 - lo) * scale).to_array();
                    let cell = std::array::from_fn(|a| {
                        (at[a].max(0.0) as usize).min(cells[a] - 1) >> coarser
                    });
                    1 + hilbert_index(cell, bits)
                });
                (key << 32) | i as u64
            })
            .collect();
        order.par_sort_unstable();
        order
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
        if cfg!(debug_assertions) {
            self.check_poison(tracer, state);
        }
        if results.iter().any(|t| t.optical_depth.is_nan()) {
            return Err(VtxError::Trace(TraceError::estimator(
                false,
                Internal("a ray read a brick the cache had not loaded"),
            )));
        }
        out.extend(results);
        Ok(())
    }

    /// The invariant the poison guard rests on, checked after every batch in debug builds (the
    /// tests): every coded brick of a chunk that is not resident points at the poison, and every
    /// brick of a resident one at its own slot.
    fn check_poison(&self, tracer: &Tracer<ResidentBricks>, state: &CacheState) {
        let table = &tracer.store().table;
        let dims = self.file.header.chunks();
        for (c, &(_, coded, _)) in self.file.index.chunks.iter().enumerate() {
            if coded == 0 {
                continue;
            }
            match state.resident.get(&c) {
                Some((bricks, _)) => {
                    for &(i, slot) in bricks {
                        assert_eq!(table[i], slot, "resident chunk {c}: brick {i}'s slot");
                    }
                }
                None => {
                    for i in self.file.coded_bricks_of(voxel_grid::unflatten(c, dims)) {
                        assert_eq!(
                            table[i], POISON,
                            "chunk {c} is not resident, yet brick {i} has slot {}",
                            table[i]
                        );
                    }
                }
            }
        }
    }

    fn coded_in_chunk(&self, c: usize) -> usize {
        let cc = voxel_grid::unflatten(c, self.file.header.chunks());
        self.file.coded_bricks_of(cc).count()
    }

    /// The chunks with coded bricks that `rays` cross, sorted.
    fn chunks_needed(&self, tracer: &Tracer<ResidentBricks>, rays: &[Ray]) -> Vec<usize> {
        let header = &self.file.header;
        let dims = header.chunks();
        let phase = header.phase;
        let coded = &self.file.index.chunks;
        // One flag a chunk, set by whichever ray crosses it first: memory in chunks, not rays.
        let crossed: Vec<AtomicBool> = (0..coded.len()).map(|_| AtomicBool::new(false)).collect();
        rays.par_iter().for_each(|ray| {
            tracer.cells_crossed(ray, SPAN, |cell| {
                // A cell of 32 voxels from voxel 0 overlaps the chunks holding its first and
                // last voxel (the lattice starts `phase` voxels before voxel 0).
                let first: [usize; 3] = std::array::from_fn(|a| (cell[a] * SPAN + phase[a]) / SPAN);
                let last: [usize; 3] = std::array::from_fn(|a| {
                    ((cell[a] * SPAN + SPAN - 1 + phase[a]) / SPAN).min(dims[a] - 1)
                });
                for z in first[2]..=last[2] {
                    for y in first[1]..=last[1] {
                        for x in first[0]..=last[0] {
                            let c = (z * dims[1] + y) * dims[0] + x;
                            if coded[c].1 > 0 && !crossed[c].load(Ordering::Relaxed) {
                                crossed[c].store(true, Ordering::Relaxed);
                            }
                        }
                    }
                }
            });
        });
        #[cfg(test)]
        if let Some(c) = self.forgotten_chunk {
            crossed[c].store(false, Ordering::Relaxed);
        }
        crossed
            .iter()
            .enumerate()
            .filter(|(_, flag)| flag.load(Ordering::Relaxed))
            .map(|(c, _)| c)
            .collect()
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
        // Every missing chunk decoded in parallel straight into its slots, taken from the free
        // list: no decoded brick waits outside the cache. Each chunk's coded bricks (lattice
        // index) with their slots, in coding order.
        let assigned: Vec<(usize, Vec<(usize, u32)>)> = missing
            .iter()
            .map(|&c| {
                let bricks = self
                    .file
                    .coded_bricks_of(voxel_grid::unflatten(c, dims))
                    .map(|i| {
                        let slot = state.free.pop();
                        (i, slot.expect("slots were freed for every missing brick"))
                    })
                    .collect();
                (c, bricks)
            })
            .collect();
        let store = tracer.store_mut();
        let decoded = {
            let mut slot_voxels: Vec<Option<&mut [f32]>> = store
                .pool
                .chunks_exact_mut(BRICK_VOXELS)
                .map(Some)
                .collect();
            let work: Vec<(usize, Vec<&mut [f32]>)> = assigned
                .iter()
                .map(|(c, bricks)| {
                    let out = bricks
                        .iter()
                        .map(|&(_, slot)| {
                            slot_voxels[slot as usize].take().expect("one owner a slot")
                        })
                        .collect();
                    (*c, out)
                })
                .collect();
            work.into_par_iter()
                .map(|(c, mut out)| {
                    self.file
                        .decode_chunk(voxel_grid::unflatten(c, dims), &mut out)
                })
                .collect::<Result<Vec<()>, _>>()
        };
        if let Err(e) = decoded {
            // The slots go back to the free list; the table still points at the poison.
            for (_, bricks) in assigned {
                state.free.extend(bricks.into_iter().map(|(_, slot)| slot));
            }
            return Err(e);
        }
        for (c, bricks) in assigned {
            for &(i, slot) in &bricks {
                store.table[i] = slot;
            }
            state.decoded += 1;
            if !state.decoded_in_call.insert(c) {
                state.decoded_again += 1;
            }
            state.resident.insert(c, (bricks, state.batch));
        }
        Ok(())
    }
}

/// The index of `cell` along a 3D Hilbert curve over a lattice of `2^bits` cells per axis
/// (`bits` from 1 to 21; coordinates beyond are cut to their low bits, which only changes the
/// order). Cells one step apart on the curve are neighbours in space, so a walk along it never
/// jumps, unlike raster or Morton order. Skilling's construction ("Programming the Hilbert
/// curve", 2004): undo the curve's rotations and reflections level by level, Gray-code the
/// result, then interleave the axes' bits.
fn hilbert_index(cell: [usize; 3], bits: u32) -> u64 {
    let mask = (1u64 << bits) - 1;
    let mut x = cell.map(|c| c as u64 & mask);
    let mut q = 1u64 << (bits - 1);
    while q > 1 {
        let low = q - 1;
        for i in 0..3 {
            if x[i] & q != 0 {
                x[0] ^= low;
            } else {
                let swap = (x[0] ^ x[i]) & low;
                x[0] ^= swap;
                x[i] ^= swap;
            }
        }
        q >>= 1;
    }
    x[1] ^= x[0];
    x[2] ^= x[1];
    let mut flip = 0;
    let mut q = 1u64 << (bits - 1);
    while q > 1 {
        if x[2] & q != 0 {
            flip ^= q - 1;
        }
        q >>= 1;
    }
    let x = x.map(|v| v ^ flip);
    (0..bits).rev().fold(0u64, |index, b| {
        (0..3).fold(index, |index, a| (index << 1) | ((x[a] >> b) & 1))
    })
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

#[cfg(test)]
mod tests {
    use super::hilbert_index;
    use crate::vtx::{CompactFile, CompactGrid, Rate, encode};
    use ground_truth::render::{OrthoView, view_rays};
    use voxel_grid::sparse::SparseGrid;

    #[test]
    fn a_view_through_a_cache_smaller_than_one_row_decodes_under_half_what_its_rows_do() {
        let dense = voxel_grid::generate::octave_cloud(128, 3.0, 43).unwrap();
        let grid = SparseGrid::from_dense(&dense).unwrap();
        let (bytes, _) = encode(&grid, Rate::Step(0.05)).unwrap();
        let decoded = CompactFile::from_bytes(bytes.clone())
            .unwrap()
            .to_sparse()
            .unwrap();
        let file = CompactFile::from_bytes(bytes.clone()).unwrap();
        let cache = CompactGrid::minimum_cache_bytes(&file);
        let by_rows = CompactGrid::new(CompactFile::from_bytes(bytes).unwrap(), cache).unwrap();
        let cached = CompactGrid::new(file, cache).unwrap();
        let view = OrthoView::new(
            grid.bounds(),
            30f64.to_radians(),
            60f64.to_radians(),
            192,
            192,
        );
        let rays = view_rays(&view, 1);
        let got = cached.trace(&rays).unwrap();
        let want = ground_truth::Tracer::build(&decoded, ground_truth::Skipping::Auto, None)
            .unwrap()
            .trace_rays(&rays);
        for (i, (a, b)) in got.iter().zip(&want).enumerate() {
            assert_eq!(
                (a.tau.to_bits(), a.optical_depth.to_bits(), a.occluded),
                (b.tau.to_bits(), b.optical_depth.to_bits(), b.occluded),
                "ray {i}"
            );
        }
        // The cache cannot hold the chunks one row of the view crosses (else the rows in order
        // would decode each chunk about once anyway)...
        let row = &rays[96 * 192..97 * 192];
        let guard = cached.lock();
        let row_slots: usize = cached
            .chunks_needed(&guard.0, row)
            .iter()
            .map(|&c| cached.coded_in_chunk(c))
            .sum();
        drop(guard);
        assert!(
            row_slots > cached.slots,
            "{row_slots} slots for a row, {}",
            cached.slots
        );
        // Traced a row at a time, the rows' pieces evict each other's chunks; traced as one
        // call, the view's rays go in an order that keeps a few chunks busy at a time.
        for row in rays.chunks(192) {
            by_rows.trace(row).unwrap();
        }
        let (decodes, row_decodes) = (cached.chunks_decoded(), by_rows.chunks_decoded());
        assert!(
            2 * decodes < row_decodes,
            "{decodes} decodes for the view, {row_decodes} row by row, {} chunks",
            cached.coded_chunks
        );
    }

    #[test]
    fn a_ray_that_reads_a_brick_the_planner_missed_is_refused_on_both_walks() {
        let dense = voxel_grid::generate::octave_cloud(64, 3.0, 7).unwrap();
        let grid = SparseGrid::from_dense(&dense).unwrap();
        let (bytes, _) = encode(&grid, Rate::Step(0.05)).unwrap();
        let view = OrthoView::new(grid.bounds(), 0.5, 1.0, 48, 48);
        let rays = view_rays(&view, 1);
        for skipping in [
            ground_truth::Skipping::None,
            ground_truth::Skipping::BrickBvh { brick_size: 8 },
            // The brick walk is the scalar path.
            ground_truth::Skipping::BrickDda { brick_size: 8 },
        ] {
            let file = CompactFile::from_bytes(bytes.clone()).unwrap();
            let cache = CompactGrid::minimum_cache_bytes(&file);
            let mut cached = CompactGrid::new(file, cache).unwrap();
            cached.set_tracing(skipping, None).unwrap();
            // The planner's bug: the coded chunk the most rays cross is never loaded.
            let guard = cached.lock();
            let needed = cached.chunks_needed(&guard.0, &rays);
            drop(guard);
            let busiest = *needed
                .iter()
                .max_by_key(|&&c| {
                    let guard = cached.lock();
                    let n = rays
                        .iter()
                        .filter(|r| {
                            cached
                                .chunks_needed(&guard.0, std::slice::from_ref(r))
                                .contains(&c)
                        })
                        .count();
                    drop(guard);
                    n
                })
                .unwrap();
            cached.forgotten_chunk = Some(busiest);
            let err = cached.trace(&rays).unwrap_err().to_string();
            assert!(
                err.contains("a brick the cache had not loaded"),
                "{skipping:?}: {err}"
            );
        }
    }

    #[test]
    fn the_hilbert_order_visits_every_cell_once_each_next_to_the_last() {
        for bits in 1..=4u32 {
            let n = 1usize << bits;
            let mut cells: Vec<(u64, [usize; 3])> = (0..n * n * n)
                .map(|i| {
                    let c = [i % n, (i / n) % n, i / (n * n)];
                    (hilbert_index(c, bits), c)
                })
                .collect();
            cells.sort_unstable();
            for (k, (index, _)) in cells.iter().enumerate() {
                assert_eq!(
                    *index, k as u64,
                    "bits {bits}: the indices are 0..n³ once each"
                );
            }
            for pair in cells.windows(2) {
                let (a, b) = (pair[0].1, pair[1].1);
                let steps: usize = (0..3).map(|i| a[i].abs_diff(b[i])).sum();
                assert_eq!(steps, 1, "bits {bits}: {a:?} then {b:?}");
            }
        }
        // The top bits: a coordinate past the lattice is cut to it.
        assert_eq!(hilbert_index([9, 1, 2], 3), hilbert_index([1, 1, 2], 3));
    }
}
