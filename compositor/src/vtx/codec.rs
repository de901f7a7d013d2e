//! How the voxels of a chunk of bricks are coded: what each brick's mode stores, under which
//! contexts, in which order.
//!
//! A chunk is 4×4×4 bricks (32³ voxels), coded as one range-coder stream with fresh models, so a
//! reader decodes any chunk on its own. Its coded bricks go in raster order (x fastest), each
//! voxel in raster order inside its brick; every context looks only at voxels before it in that
//! order (the neighbours at −x, −y, −z and the diagonals between), inside the chunk, as they were
//! *decoded* — so the encoder, which updates its buffer with what the decoder will reconstruct,
//! and the decoder always agree. Empty and constant bricks (known from the index) fill the buffer
//! before coding starts, so the coded ones see them.
//!
//! The modes (per brick, chosen by the encoder):
//! - [`Mode::Palette`]: exact, for grids with few distinct values (a voxelised mesh has one): the
//!   occupancy, then each occupied voxel's index in the file's palette.
//! - [`Mode::Float`]: exact: the occupancy, then each occupied voxel's f32 bits, predicted from
//!   the neighbours' bits (3-D Lorenzo where they are all occupied, their mean otherwise).
//! - [`Mode::Quantised`]: the occupancy exactly (zeros stay zero, so no ray's occlusion flips),
//!   then each occupied voxel as `q = max(1, round(σ/Δ))`, predicted from the neighbours' `q`
//!   the same way, and read back as `q·Δ`: an error of at most `Δ/2` per voxel (`Δ` where
//!   `σ < Δ/2`).
//!
//! Occupancy is one bit per voxel under a context of ten causal neighbours (after a flag for
//! bricks whose voxels are all occupied); residuals are integers ([`IntegerModel`]) under the
//! magnitude of the neighbours' residuals.
//!
//! A chunk whose coded bricks are all quantised may instead be coded coarse to fine
//! ([`interpolate`]): the same occupancy, brick by brick, then every value as a residual against
//! an interpolation of decoded voxels on both sides of it.

use super::entropy::{Bit, Decoder, Encoder, IntegerModel, InvalidData, magnitude_context};
use voxel_grid::sparse::{BRICK, BRICK_VOXELS};

mod interpolate;

/// Bricks per chunk edge.
pub(crate) const CHUNK: usize = 4;
/// Voxels per chunk edge.
pub(crate) const SPAN: usize = CHUNK * BRICK;
/// Voxels per chunk.
pub(crate) const CHUNK_VOXELS: usize = SPAN * SPAN * SPAN;

/// How a coded brick's voxels are stored (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    Palette,
    Float,
    Quantised,
}

impl Mode {
    /// The mode's number, for counting.
    pub(crate) fn code(self) -> u8 {
        self as u8
    }
}

/// What a file's chunks need besides their bytes: the quantisation step and the palette.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Params {
    /// `Δ` of [`Mode::Quantised`], 1/world units (0 when no brick is quantised).
    pub(crate) step: f64,
    /// The values of [`Mode::Palette`] (nonzero, distinct).
    pub(crate) palette: Vec<f32>,
}

/// The largest quantised value: residuals of the Lorenzo predictor (seven terms) then stay below
/// the `2³⁹` an [`IntegerModel`] codes. A brick with a value above it is coded as exact floats.
pub(crate) const MAX_QUANTISED: i64 = 1 << 35;

impl Params {
    /// The quantised value of σ_t at the step: `max(1, round(σ/Δ))` for σ > 0, 0 for σ = 0,
    /// at most [`MAX_QUANTISED`].
    pub(crate) fn quantise(&self, sigma: f32) -> i64 {
        if sigma <= 0.0 {
            0
        } else {
            ((sigma as f64 / self.step).round().min(MAX_QUANTISED as f64) as i64).max(1)
        }
    }

    /// Whether `sigma` quantises without reaching the cap [`MAX_QUANTISED`].
    pub(crate) fn quantisable(&self, sigma: f32) -> bool {
        (sigma as f64 / self.step).round() < MAX_QUANTISED as f64
    }

    /// σ_t of a quantised value.
    pub(crate) fn dequantise(&self, q: i64) -> f32 {
        (q as f64 * self.step) as f32
    }
}

/// Offsets (dz, dy, dx) of the ten causal neighbours of the occupancy context.
const OCCUPANCY_NEIGHBOURS: [(usize, usize, usize); 10] = [
    (0, 0, 1),
    (0, 1, 0),
    (1, 0, 0),
    (0, 1, 1),
    (1, 0, 1),
    (1, 1, 0),
    (0, 0, 2),
    (0, 2, 0),
    (2, 0, 0),
    (1, 1, 1),
];

/// The occupancy models' starting probabilities: a voxel is as likely occupied as its
/// neighbours in the context are (the six nearest counting double), so a chunk's stream does not
/// pay to learn what every chunk knows.
static OCCUPANCY_PRIORS: std::sync::LazyLock<Vec<Bit>> = std::sync::LazyLock::new(occupancy_priors);

fn occupancy_priors() -> Vec<Bit> {
    (0..1usize << OCCUPANCY_NEIGHBOURS.len())
        .map(|ctx| {
            let (mut weight, mut total) = (0.0, 0.0);
            for bit in 0..OCCUPANCY_NEIGHBOURS.len() {
                let w = if bit < 6 { 2.0 } else { 1.0 };
                total += w;
                if ctx >> bit & 1 == 1 {
                    weight += w;
                }
            }
            Bit::with_probability((weight + 0.3) / (total + 0.6))
        })
        .collect()
}

/// Contexts of residuals: the neighbours' magnitude class, times whether all seven Lorenzo
/// neighbours were occupied.
const RESIDUAL_CONTEXTS: usize = 2 * 16;

/// The models and the decoded voxels of one chunk.
pub(crate) struct ChunkCoder {
    /// Per chunk voxel (x fastest): σ_t as decoded (0 where empty or unknown).
    pub(crate) sigma: Vec<f32>,
    /// The integer each occupied voxel was coded as (its `q`, or its f32 bits), for prediction.
    value: Vec<i64>,
    /// The magnitude class of each coded voxel's residual, for contexts.
    magnitude: Vec<u8>,
    occupancy: Vec<Bit>,
    full: [Bit; 2],
    mode: [Bit; 3],
    residuals: IntegerModel,
    palette_index: IntegerModel,
    /// Whether the last coded brick was full.
    last_full: bool,
    residuals_interpolated: IntegerModel,
}

/// What the buffer holds for an occupied voxel of an interpolated chunk between its occupancy
/// and its value: "pending" (below 0), and occupied to the occupancy contexts (not 0).
const PENDING: f32 = -1.0;

/// A brick of the chunk: its place (brick coordinates inside the chunk) and which of its voxels
/// lie in the grid.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Place {
    pub(crate) at: [usize; 3],
    /// The in-grid voxel range of the brick along each axis, brick-local.
    pub(crate) inside: [(usize, usize); 3],
}

impl Place {
    /// Calls `visit(brick voxel index, chunk voxel index, chunk coordinates)` for each of the
    /// brick's voxels inside the grid, in raster order; stops at the first error.
    #[inline(always)]
    fn for_each<E>(
        &self,
        mut visit: impl FnMut(usize, usize, [usize; 3]) -> Result<(), E>,
    ) -> Result<(), E> {
        let [(x0, x1), (y0, y1), (z0, z1)] = self.inside;
        let origin = self.at.map(|b| b * BRICK);
        for z in z0..z1 {
            for y in y0..y1 {
                let (cz, cy) = (origin[2] + z, origin[1] + y);
                let row = (cz * SPAN + cy) * SPAN;
                for x in x0..x1 {
                    let cx = origin[0] + x;
                    visit((z * BRICK + y) * BRICK + x, row + cx, [cx, cy, cz])?;
                }
            }
        }
        Ok(())
    }

    #[cfg(test)]
    fn voxels(&self) -> impl Iterator<Item = (usize, [usize; 3])> + '_ {
        let [(x0, x1), (y0, y1), (z0, z1)] = self.inside;
        (z0..z1).flat_map(move |z| {
            (y0..y1)
                .flat_map(move |y| (x0..x1).map(move |x| ((z * BRICK + y) * BRICK + x, [x, y, z])))
        })
    }

    /// The chunk index of brick-local voxel `v`.
    #[cfg(test)]
    fn chunk_index(&self, v: [usize; 3]) -> usize {
        let c: [usize; 3] = std::array::from_fn(|a| self.at[a] * BRICK + v[a]);
        (c[2] * SPAN + c[1]) * SPAN + c[0]
    }
}

impl ChunkCoder {
    pub(crate) fn new() -> Self {
        ChunkCoder {
            sigma: vec![0.0; CHUNK_VOXELS],
            value: vec![0; CHUNK_VOXELS],
            magnitude: vec![0; CHUNK_VOXELS],
            occupancy: OCCUPANCY_PRIORS.clone(),
            full: [Bit::default(); 2],
            mode: [Bit::default(); 3],
            residuals: IntegerModel::new(RESIDUAL_CONTEXTS),
            palette_index: IntegerModel::new(4),
            last_full: false,
            residuals_interpolated: IntegerModel::new(interpolate::CONTEXTS),
        }
    }

    /// Back to the state of [`ChunkCoder::new`], keeping the buffers' memory.
    pub(crate) fn reset(&mut self) {
        self.sigma.fill(0.0);
        self.value.fill(0);
        self.magnitude.fill(0);
        self.occupancy.copy_from_slice(&OCCUPANCY_PRIORS);
        self.full = [Bit::default(); 2];
        self.mode = [Bit::default(); 3];
        self.residuals = IntegerModel::new(RESIDUAL_CONTEXTS);
        self.palette_index = IntegerModel::new(4);
        self.last_full = false;
        self.residuals_interpolated = IntegerModel::new(interpolate::CONTEXTS);
    }

    /// Runs `f` with this thread's coder, reset: chunks are decoded many at a time, and a fresh
    /// coder's buffers would be allocated (and their pages faulted in) for each.
    pub(crate) fn with_thread_coder<T>(f: impl FnOnce(&mut ChunkCoder) -> T) -> T {
        thread_local! {
            static CODER: std::cell::RefCell<Option<ChunkCoder>> = const { std::cell::RefCell::new(None) };
        }
        CODER.with(|cell| {
            let mut slot = cell.borrow_mut();
            let coder = slot.get_or_insert_with(ChunkCoder::new);
            coder.reset();
            f(coder)
        })
    }

    /// Puts a brick the index already describes (constant) into the buffer, with the value
    /// a neighbour predicts from: its palette index, else its quantised value, else its bits.
    pub(crate) fn fill(&mut self, place: &Place, sigma: f32, params: &Params) {
        let q = match params.palette.iter().position(|&p| p == sigma) {
            Some(index) => index as i64,
            None if params.step > 0.0 => params.quantise(sigma),
            None => sigma.to_bits() as i64,
        };
        let _ = place.for_each(|_, i, _| {
            self.sigma[i] = sigma;
            self.value[i] = q;
            Ok::<(), ()>(())
        });
    }

    /// The occupancy context of chunk voxel `i` (coordinates `c`): its ten causal neighbours'
    /// occupancy. A neighbour outside the chunk (unknown to a reader of this chunk alone) reads
    /// as the nearest face neighbour that is inside it, which at a chunk's faces guesses far
    /// better than "empty".
    #[inline(always)]
    fn occupancy_context(&self, i: usize, c: [usize; 3]) -> usize {
        if c[0] >= 2 && c[1] >= 2 && c[2] >= 2 {
            // Every neighbour inside the chunk: no checks.
            let mut ctx = 0;
            for (bit, &(dz, dy, dx)) in OCCUPANCY_NEIGHBOURS.iter().enumerate() {
                ctx |= ((self.sigma[i - (dz * SPAN + dy) * SPAN - dx] != 0.0) as usize) << bit;
            }
            return ctx;
        }
        let occupied = |dz: usize, dy: usize, dx: usize| -> Option<bool> {
            (c[0] >= dx && c[1] >= dy && c[2] >= dz)
                .then(|| self.sigma[i - (dz * SPAN + dy) * SPAN - dx] != 0.0)
        };
        let stand_in = occupied(0, 0, 1)
            .or(occupied(0, 1, 0))
            .or(occupied(1, 0, 0))
            .unwrap_or(false);
        let mut ctx = 0;
        for (bit, &(dz, dy, dx)) in OCCUPANCY_NEIGHBOURS.iter().enumerate() {
            let o = occupied(dz, dy, dx).unwrap_or(stand_in);
            ctx |= (o as usize) << bit;
        }
        ctx
    }

    /// The prediction of the value at chunk voxel `i` (coordinates `c`) from its neighbours'
    /// values, and whether it was the full Lorenzo one.
    #[inline(always)]
    fn predict(&self, i: usize, c: [usize; 3], fallback: i64) -> (i64, bool) {
        if c[0] >= 1 && c[1] >= 1 && c[2] >= 1 {
            // Every neighbour inside the chunk: the Lorenzo seven, read once.
            const X: usize = 1;
            const Y: usize = SPAN;
            const Z: usize = SPAN * SPAN;
            // `i` is at least one row, column and slab in: every neighbour below it exists.
            let sigma = &self.sigma[i - X - Y - Z..=i];
            let value = &self.value[i - X - Y - Z..=i];
            let at = |offset: usize| (sigma[X + Y + Z - offset] > 0.0, value[X + Y + Z - offset]);
            let (ox, vx) = at(X);
            let (oy, vy) = at(Y);
            let (oz, vz) = at(Z);
            let (oxy, vxy) = at(X + Y);
            let (oxz, vxz) = at(X + Z);
            let (oyz, vyz) = at(Y + Z);
            let (oxyz, vxyz) = at(X + Y + Z);
            if ox && oy && oz && oxy && oxz && oyz && oxyz {
                return (vx + vy + vz - vxy - vxz - vyz + vxyz, true);
            }
            let count = ox as i64 + oy as i64 + oz as i64;
            let sum = if ox { vx } else { 0 } + if oy { vy } else { 0 } + if oz { vz } else { 0 };
            return if count > 0 {
                (sum.div_euclid(count), false)
            } else {
                (fallback, false)
            };
        }
        let at = |dz: usize, dy: usize, dx: usize| -> Option<i64> {
            if c[0] >= dx && c[1] >= dy && c[2] >= dz {
                let j = i - (dz * SPAN + dy) * SPAN - dx;
                (self.sigma[j] > 0.0).then_some(self.value[j])
            } else {
                None
            }
        };
        let faces = [at(0, 0, 1), at(0, 1, 0), at(1, 0, 0)];
        if let ([Some(a), Some(b), Some(c3)], Some(ab), Some(ac), Some(bc), Some(abc)) =
            (faces, at(0, 1, 1), at(1, 0, 1), at(1, 1, 0), at(1, 1, 1))
        {
            return (a + b + c3 - ab - ac - bc + abc, true);
        }
        let (sum, count) = faces
            .iter()
            .flatten()
            .fold((0i64, 0i64), |(s, n), &v| (s + v, n + 1));
        if count > 0 {
            (sum.div_euclid(count), false)
        } else {
            (fallback, false)
        }
    }

    /// The palette index of the first occupied face neighbour (−x, −y, −z), and whether there
    /// was one (else 0).
    fn neighbour_index(&self, i: usize, c: [usize; 3]) -> (i64, bool) {
        for (dz, dy, dx) in [(0, 0, 1), (0, 1, 0), (1, 0, 0)] {
            if c[0] >= dx && c[1] >= dy && c[2] >= dz {
                let j = i - (dz * SPAN + dy) * SPAN - dx;
                if self.sigma[j] > 0.0 {
                    return (self.value[j], true);
                }
            }
        }
        (0, false)
    }

    #[inline(always)]
    fn residual_context(&self, i: usize, c: [usize; 3], lorenzo: bool) -> usize {
        let mut m = 0u64;
        for (a, stride) in [(0, 1), (1, SPAN), (2, SPAN * SPAN)] {
            if c[a] >= 1 {
                m += self.magnitude[i - stride] as u64;
            }
        }
        // The neighbours' classes summed: about three times a class.
        let class = (m as usize).div_ceil(3).min(15);
        class * 2 + lorenzo as usize
    }

    fn mode_bits(mode: Mode) -> [bool; 2] {
        match mode {
            Mode::Palette => [false, false],
            Mode::Float => [false, true],
            Mode::Quantised => [true, false],
        }
    }

    /// Codes which of a brick's voxels are occupied, as [`ChunkCoder::encode_brick`] does (a flag
    /// for a full brick, else a bit per voxel under its neighbours' context), and marks the
    /// occupied ones [`PENDING`], their values to be coded by the interpolated coder; `truth`
    /// gets their σ_t (chunk-indexed).
    pub(crate) fn encode_occupancy(
        &mut self,
        e: &mut Encoder,
        place: &Place,
        values: &[f32; BRICK_VOXELS],
        truth: &mut [f32],
    ) {
        let full = self.encode_full(e, place, values);
        let _ = place.for_each(|v, i, c| {
            let occupied = values[v] > 0.0;
            self.encode_occupied(e, full, i, c, occupied);
            self.mark(i, occupied);
            truth[i] = values[v];
            Ok::<(), ()>(())
        });
    }

    /// Decodes what [`ChunkCoder::encode_occupancy`] coded.
    pub(crate) fn decode_occupancy(
        &mut self,
        d: &mut Decoder,
        place: &Place,
    ) -> Result<(), InvalidData> {
        let full = self.decode_full(d)?;
        place.for_each(|_, i, c| {
            let occupied = self.decode_occupied(d, full, i, c)?;
            self.mark(i, occupied);
            Ok(())
        })
    }

    /// Codes whether every voxel of the brick inside the grid is occupied, and returns it.
    fn encode_full(
        &mut self,
        e: &mut Encoder,
        place: &Place,
        values: &[f32; BRICK_VOXELS],
    ) -> bool {
        let mut full = true;
        let _ = place.for_each(|v, _, _| {
            full &= values[v] > 0.0;
            Ok::<(), ()>(())
        });
        e.bit(&mut self.full[self.last_full as usize], full);
        self.last_full = full;
        full
    }

    fn decode_full(&mut self, d: &mut Decoder) -> Result<bool, InvalidData> {
        let full = d.bit(&mut self.full[self.last_full as usize])?;
        self.last_full = full;
        Ok(full)
    }

    /// Codes whether chunk voxel `i` (coordinates `c`) is occupied: nothing in a full brick.
    #[inline(always)]
    fn encode_occupied(
        &mut self,
        e: &mut Encoder,
        full: bool,
        i: usize,
        c: [usize; 3],
        occupied: bool,
    ) {
        if !full {
            let ctx = self.occupancy_context(i, c);
            e.bit(&mut self.occupancy[ctx], occupied);
        }
    }

    #[inline(always)]
    fn decode_occupied(
        &mut self,
        d: &mut Decoder,
        full: bool,
        i: usize,
        c: [usize; 3],
    ) -> Result<bool, InvalidData> {
        Ok(full || {
            let ctx = self.occupancy_context(i, c);
            d.bit(&mut self.occupancy[ctx])?
        })
    }

    #[inline(always)]
    fn mark(&mut self, i: usize, occupied: bool) {
        self.sigma[i] = if occupied { PENDING } else { 0.0 };
    }

    /// Codes one brick's voxels (`values`, 512, brick-local, x fastest; only those inside the
    /// grid are read) in `mode`, and puts what the decoder will read back into the buffer.
    pub(crate) fn encode_brick(
        &mut self,
        e: &mut Encoder,
        place: &Place,
        values: &[f32; BRICK_VOXELS],
        mode: Mode,
        params: &Params,
    ) {
        let [m0, m1] = Self::mode_bits(mode);
        e.bit(&mut self.mode[0], m0);
        if !m0 {
            e.bit(&mut self.mode[1], m1);
        }
        let full = self.encode_full(e, place, values);
        let _ = place.for_each(|v, i, c| {
            let occupied = values[v] > 0.0;
            self.encode_occupied(e, full, i, c, occupied);
            if !occupied {
                self.sigma[i] = 0.0;
                return Ok::<(), ()>(());
            }
            match mode {
                Mode::Palette => {
                    let index = params
                        .palette
                        .iter()
                        .position(|&p| p == values[v])
                        .expect("a palette brick's values are in the palette")
                        as i64;
                    if params.palette.len() > 1 {
                        let (pred, known) = self.neighbour_index(i, c);
                        self.palette_index.encode(e, known as usize, index - pred);
                    }
                    self.sigma[i] = values[v];
                    self.value[i] = index;
                }
                Mode::Float | Mode::Quantised => {
                    let value = match mode {
                        Mode::Float => values[v].to_bits() as i64,
                        _ => params.quantise(values[v]),
                    };
                    let (pred, lorenzo) = self.predict(i, c, value_fallback(mode, params));
                    let residual = value - pred;
                    let ctx = self.residual_context(i, c, lorenzo);
                    self.residuals.encode(e, ctx, residual);
                    self.magnitude[i] = magnitude_context(residual.unsigned_abs(), 16) as u8;
                    self.value[i] = value;
                    self.sigma[i] = match mode {
                        Mode::Float => values[v],
                        _ => params.dequantise(value),
                    };
                }
            }
            Ok(())
        });
    }

    /// Decodes one brick coded by [`ChunkCoder::encode_brick`] into the buffer, returning its
    /// mode. Errors: data that is not a brick (a mode or value the encoder never writes).
    pub(crate) fn decode_brick(
        &mut self,
        d: &mut Decoder,
        place: &Place,
        params: &Params,
    ) -> Result<Mode, InvalidData> {
        let mode = if d.bit(&mut self.mode[0])? {
            Mode::Quantised
        } else if d.bit(&mut self.mode[1])? {
            Mode::Float
        } else {
            Mode::Palette
        };
        if (mode == Mode::Quantised && params.step <= 0.0)
            || (mode == Mode::Palette && params.palette.is_empty())
        {
            return Err(InvalidData);
        }
        let full = self.decode_full(d)?;
        place.for_each(|_, i, c| {
            let occupied = self.decode_occupied(d, full, i, c)?;
            if !occupied {
                self.sigma[i] = 0.0;
                return Ok(());
            }
            match mode {
                Mode::Palette => {
                    let index = if params.palette.len() > 1 {
                        let (pred, known) = self.neighbour_index(i, c);
                        self.palette_index.decode(d, known as usize)? + pred
                    } else {
                        0
                    };
                    let value = *params
                        .palette
                        .get(usize::try_from(index).map_err(|_| InvalidData)?)
                        .ok_or(InvalidData)?;
                    self.sigma[i] = value;
                    self.value[i] = index;
                }
                Mode::Float | Mode::Quantised => {
                    let (pred, lorenzo) = self.predict(i, c, value_fallback(mode, params));
                    let ctx = self.residual_context(i, c, lorenzo);
                    let residual = self.residuals.decode(d, ctx)?;
                    let value = pred.checked_add(residual).ok_or(InvalidData)?;
                    self.magnitude[i] = magnitude_context(residual.unsigned_abs(), 16) as u8;
                    let sigma = match mode {
                        Mode::Float => {
                            let bits = u32::try_from(value).map_err(|_| InvalidData)?;
                            f32::from_bits(bits)
                        }
                        _ => {
                            if !(1..MAX_QUANTISED).contains(&value) {
                                return Err(InvalidData);
                            }
                            params.dequantise(value)
                        }
                    };
                    // Only valid σ_t (finite, > 0: the voxel is occupied) leave a chunk.
                    if !(sigma > 0.0 && sigma.is_finite()) {
                        return Err(InvalidData);
                    }
                    self.value[i] = value;
                    self.sigma[i] = sigma;
                }
            }
            Ok(())
        })?;
        Ok(mode)
    }
}

/// What a voxel with no occupied neighbour is predicted as: the middle of the range it is
/// likely to take (a quantised 1, or the bits of 1.0).
fn value_fallback(mode: Mode, params: &Params) -> i64 {
    match mode {
        Mode::Float => 1.0f32.to_bits() as i64,
        Mode::Quantised => params.quantise(1.0),
        Mode::Palette => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vtx::entropy::Adaptation;

    fn place(at: [usize; 3]) -> Place {
        Place {
            at,
            inside: [(0, BRICK); 3],
        }
    }

    fn brick(seed: u64, smooth: bool) -> [f32; BRICK_VOXELS] {
        let mut rng = voxel_grid::random::SplitMix64::new(seed);
        std::array::from_fn(|v| {
            let x = (v % 8) as f32;
            if rng.next_f64() < 0.3 {
                0.0
            } else if smooth {
                1.0 + 0.1 * x + 0.01 * rng.next_f64() as f32
            } else {
                rng.next_f64() as f32 * 5.0
            }
        })
    }

    #[test]
    fn every_mode_reads_back_what_it_promises() {
        let params = Params {
            step: 0.05,
            palette: vec![2.5, 0.75],
        };
        let bricks: Vec<(Place, [f32; BRICK_VOXELS], Mode)> = vec![
            (place([0, 0, 0]), brick(1, true), Mode::Float),
            (place([1, 0, 0]), brick(2, false), Mode::Quantised),
            (
                Place {
                    at: [2, 0, 0],
                    inside: [(0, 5), (1, 8), (0, 3)],
                },
                brick(3, true),
                Mode::Quantised,
            ),
            (
                place([0, 1, 0]),
                std::array::from_fn(|v| [0.0, 2.5, 0.75][v % 3]),
                Mode::Palette,
            ),
        ];
        let mut coder = ChunkCoder::new();
        let mut e = Encoder::new(Adaptation::Counting);
        for (p, values, mode) in &bricks {
            coder.encode_brick(&mut e, p, values, *mode, &params);
        }
        let bytes = e.finish();
        let mut decoder = ChunkCoder::new();
        let mut d = Decoder::new(&bytes, Adaptation::Counting).unwrap();
        for (p, values, mode) in &bricks {
            assert_eq!(decoder.decode_brick(&mut d, p, &params).unwrap(), *mode);
            for (v, local) in p.voxels() {
                let got = decoder.sigma[p.chunk_index(local)];
                let want = values[v];
                match mode {
                    Mode::Quantised if want > 0.0 => {
                        let error = (got - want).abs() as f64;
                        assert!(error <= params.step / 2.0 + 1e-6 || (want < 0.025 && got == 0.05));
                        assert!(got > 0.0);
                    }
                    _ => assert_eq!(got.to_bits(), want.to_bits(), "{mode:?} voxel {v}"),
                }
            }
        }
        assert_eq!(decoder.sigma, coder.sigma);
    }
}
