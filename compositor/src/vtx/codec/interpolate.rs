//! The values of a quantised chunk coded coarse to fine: each occupied voxel predicted by
//! interpolating voxels already decoded on both sides of it, and its residual quantised.
//!
//! Used by chunks of [`ChunkKind::Interpolated`](crate::vtx::file::ChunkKind) (whose bricks are
//! all quantised). The chunk's occupancy is coded first, brick by brick, exactly as the
//! predicted chunks code it; then the values, level by level: the voxels at multiples of 16 in
//! raster order, then for `h` = 8, 4, 2, 1 the voxels half way between those at multiples of
//! `2h`, along x, then y, then z. A voxel is predicted from its neighbours at `±h` along the
//! axis of its pass (cubic through `±h` and `±3h` where all four are known, their mean where
//! only the two are), and read back as `prediction + k·Δ` with `k` the rounded residual: an
//! error of at most `Δ/2`, or of at most `Δ` for σ_t below `Δ/2` where the rounded residual
//! would leave the voxel at σ_t ≤ 0 (the next one up is coded: occupied voxels stay occupied).
//!
//! Why a second coding of the same quantised chunk: quantising σ_t itself (`q·Δ`) and
//! predicting `q` causally is the better coder at fine steps, but at coarse ones it leaves
//! staircases whose errors are correlated over whole regions, so they add up along a ray; a
//! residual against an interpolation leaves errors that average out, and most residuals of a
//! smooth medium at a coarse step are zero. The encoder codes a quantised chunk both ways and
//! keeps the shorter stream; the rate control measures the file it keeps.

use super::{ChunkCoder, SPAN, magnitude_context};
use crate::vtx::entropy::{Decoder, Encoder, InvalidData};

/// Stride of the coarsest level, voxels.
const COARSEST: usize = 16;
/// Levels: the coarsest, then `h` = 8, 4, 2, 1.
pub(super) const LEVELS: usize = 5;
/// Magnitude classes of the neighbours' residuals in a context.
const MAGNITUDES: usize = 8;
/// Contexts of the interpolated residuals: level × whether both neighbours were known ×
/// magnitude class.
pub(super) const CONTEXTS: usize = LEVELS * 2 * MAGNITUDES;

/// The chunk voxels of each level's passes, in coding order, with the axis and distance of the
/// neighbours each is interpolated from (`h = 0` for the coarsest level, which is predicted from
/// the voxel coded before it).
fn for_each_in_order(mut visit: impl FnMut(usize, [usize; 3], usize, usize, usize)) {
    let index = |c: [usize; 3]| (c[2] * SPAN + c[1]) * SPAN + c[0];
    for z in (0..SPAN).step_by(COARSEST) {
        for y in (0..SPAN).step_by(COARSEST) {
            for x in (0..SPAN).step_by(COARSEST) {
                visit(index([x, y, z]), [x, y, z], 0, 0, 0);
            }
        }
    }
    let mut h = COARSEST / 2;
    let mut level = 1;
    while h >= 1 {
        let s = 2 * h;
        for axis in 0..3 {
            // Along `axis`: odd multiples of h; axes before it at multiples of h, after at 2h.
            let start = |a: usize| if a == axis { h } else { 0 };
            let step = |a: usize| if a >= axis { s } else { h };
            for z in (start(2)..SPAN).step_by(step(2)) {
                for y in (start(1)..SPAN).step_by(step(1)) {
                    for x in (start(0)..SPAN).step_by(step(0)) {
                        visit(index([x, y, z]), [x, y, z], level, axis, h);
                    }
                }
            }
        }
        h /= 2;
        level += 1;
    }
}

/// Residuals at least this large are not coded (an
/// [`IntegerModel`](crate::vtx::entropy::IntegerModel) codes magnitudes below 2³⁹).
const MAX_RESIDUAL: f64 = (1u64 << 37) as f64;

/// Strides of the chunk buffer along x, y, z.
const STRIDES: [usize; 3] = [1, SPAN, SPAN * SPAN];

impl ChunkCoder {
    /// σ_t of chunk voxel `i` if it is known (occupied and decoded, or in a constant brick).
    #[inline(always)]
    fn known(&self, i: usize) -> Option<f64> {
        let sigma = self.sigma[i];
        (sigma > 0.0).then_some(sigma as f64)
    }

    /// The neighbour of `c` at `offset` voxels along `axis`, if inside the chunk and known.
    #[inline(always)]
    fn known_at(&self, i: usize, c: [usize; 3], axis: usize, offset: isize) -> Option<f64> {
        let to = c[axis] as isize + offset;
        if to < 0 || to >= SPAN as isize {
            return None;
        }
        self.known((i as isize + offset * STRIDES[axis] as isize) as usize)
    }

    /// The prediction of voxel `i` (coordinates `c`) in its pass, and its residual context.
    #[inline(always)]
    fn interpolation(
        &self,
        i: usize,
        c: [usize; 3],
        (level, axis, h): (usize, usize, usize),
        previous: Option<f64>,
        (sum, count): (f64, u64),
    ) -> (f64, usize) {
        // The chunk's mean so far (1 before any voxel), for voxels with no known neighbour.
        let mean = || if count > 0 { sum / count as f64 } else { 1.0 };
        let context = |both: bool, magnitude: u64| {
            (level * 2 + both as usize) * MAGNITUDES + magnitude_context(magnitude, MAGNITUDES)
        };
        if h == 0 {
            return (previous.unwrap_or_else(mean), context(false, 0));
        }
        let h = h as isize;
        let magnitude = |offset: isize| -> u64 {
            let to = c[axis] as isize + offset;
            if to < 0 || to >= SPAN as isize {
                0
            } else {
                self.magnitude[(i as isize + offset * STRIDES[axis] as isize) as usize] as u64
            }
        };
        let below = self.known_at(i, c, axis, -h);
        let above = self.known_at(i, c, axis, h);
        let m = magnitude(-h) + magnitude(h);
        match (below, above) {
            (Some(a), Some(b)) => {
                let prediction = match (
                    self.known_at(i, c, axis, -3 * h),
                    self.known_at(i, c, axis, 3 * h),
                ) {
                    (Some(a3), Some(b3)) => (9.0 * (a + b) - a3 - b3) / 16.0,
                    _ => 0.5 * (a + b),
                };
                (prediction, context(true, m))
            }
            (Some(v), None) | (None, Some(v)) => (v, context(false, m)),
            (None, None) => {
                // The known voxels nearest across the other axes, else the chunk's mean so far.
                let (mut near, mut known) = (0.0, 0u32);
                for a in 0..3 {
                    for offset in [-h, h, -2 * h, 2 * h] {
                        if let Some(v) = self.known_at(i, c, a, offset) {
                            near += v;
                            known += 1;
                        }
                    }
                }
                let prediction = if known > 0 {
                    near / known as f64
                } else {
                    mean()
                };
                (prediction, context(false, 0))
            }
        }
    }

    /// Codes the values of the chunk voxels marked pending (occupied voxels of coded bricks,
    /// whose occupancy is already coded), `truth[i]` each, coarse to fine at step `step`.
    /// `false` when a residual is too large to code (a constant brick's σ_t far beyond the
    /// quantised range predicts a voxel): the chunk is then coded the other way.
    pub(crate) fn encode_interpolated(
        &mut self,
        e: &mut Encoder,
        truth: &[f32],
        step: f64,
    ) -> bool {
        let (mut sum, mut count, mut previous) = (0.0f64, 0u64, None);
        let mut coded = true;
        for_each_in_order(|i, c, level, axis, h| {
            if !coded || self.sigma[i] >= 0.0 {
                return;
            }
            let (prediction, ctx) =
                self.interpolation(i, c, (level, axis, h), previous, (sum, count));
            let want = truth[i] as f64;
            let mut k = ((want - prediction) / step).round();
            let mut sigma = (prediction + k * step) as f32;
            if sigma <= 0.0 {
                // An occupied voxel stays occupied: the smallest residual that reads back > 0.
                k = (-prediction / step).floor() + 1.0;
                sigma = (prediction + k * step) as f32;
                // (Rounding can leave it at 0 once; a prediction so large that it does so
                // again is not coded this way.)
                for _ in 0..4 {
                    if sigma > 0.0 {
                        break;
                    }
                    k += 1.0;
                    sigma = (prediction + k * step) as f32;
                }
            }
            if k.is_nan() || k.abs() >= MAX_RESIDUAL || sigma <= 0.0 || !sigma.is_finite() {
                coded = false;
                return;
            }
            let k = k as i64;
            self.residuals_interpolated.encode(e, ctx, k);
            self.finish_voxel(i, sigma, k);
            (sum, count, previous) = (sum + sigma as f64, count + 1, Some(sigma as f64));
        });
        coded
    }

    /// Decodes what [`ChunkCoder::encode_interpolated`] coded. Errors: a residual that reads
    /// back as σ_t ≤ 0 or not finite (no encoder writes one).
    pub(crate) fn decode_interpolated(
        &mut self,
        d: &mut Decoder,
        step: f64,
    ) -> Result<(), InvalidData> {
        let (mut sum, mut count, mut previous) = (0.0f64, 0u64, None);
        let mut failed = false;
        for_each_in_order(|i, c, level, axis, h| {
            if failed || self.sigma[i] >= 0.0 {
                return;
            }
            let (prediction, ctx) =
                self.interpolation(i, c, (level, axis, h), previous, (sum, count));
            let Ok(k) = self.residuals_interpolated.decode(d, ctx) else {
                failed = true;
                return;
            };
            let sigma = (prediction + k as f64 * step) as f32;
            if !(sigma > 0.0 && sigma.is_finite()) {
                failed = true;
                return;
            }
            self.finish_voxel(i, sigma, k);
            (sum, count, previous) = (sum + sigma as f64, count + 1, Some(sigma as f64));
        });
        if failed { Err(InvalidData) } else { Ok(()) }
    }

    #[inline(always)]
    fn finish_voxel(&mut self, i: usize, sigma: f32, k: i64) {
        self.sigma[i] = sigma;
        self.magnitude[i] = magnitude_context(k.unsigned_abs(), 16) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vtx::entropy::Adaptation;

    #[test]
    fn the_levels_visit_every_chunk_voxel_once_after_its_neighbours() {
        let mut seen = vec![false; SPAN * SPAN * SPAN];
        for_each_in_order(|i, c, _, axis, h| {
            assert_eq!(i, (c[2] * SPAN + c[1]) * SPAN + c[0]);
            assert!(!seen[i], "{c:?} twice");
            if h > 0 {
                // Both interpolation neighbours (where inside) come before it.
                for offset in [-(h as isize), h as isize] {
                    let to = c[axis] as isize + offset;
                    if (0..SPAN as isize).contains(&to) {
                        let j = (i as isize + offset * STRIDES[axis] as isize) as usize;
                        assert!(
                            seen[j],
                            "{c:?}: neighbour {offset} along {axis} not yet seen"
                        );
                    }
                }
            }
            seen[i] = true;
        });
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn a_chunk_reads_back_within_half_a_step_with_its_occupancy() {
        use super::super::{Params, Place};
        use voxel_grid::sparse::{BRICK, BRICK_VOXELS};
        let step = 0.05;
        let params = Params {
            step,
            palette: Vec::new(),
        };
        let mut rng = voxel_grid::random::SplitMix64::new(11);
        // Smooth bricks with holes, one cut by the grid's edge, and a constant brick between.
        let places = [
            Place {
                at: [0, 0, 0],
                inside: [(0, BRICK); 3],
            },
            Place {
                at: [1, 0, 0],
                inside: [(0, BRICK); 3],
            },
            Place {
                at: [1, 1, 2],
                inside: [(0, BRICK); 3],
            },
            Place {
                at: [3, 3, 3],
                inside: [(0, 5), (0, 8), (0, 2)],
            },
        ];
        let bricks: Vec<[f32; BRICK_VOXELS]> = places
            .iter()
            .map(|p| {
                std::array::from_fn(|v| {
                    let x = (p.at[0] * BRICK + v % BRICK) as f32;
                    if rng.next_f64() < 0.2 {
                        0.0
                    } else {
                        // Down to 0.01, below half the step.
                        0.01 + 0.5 * (1.0 + (0.3 * x).sin()) + 0.02 * rng.next_f64() as f32
                    }
                })
            })
            .collect();
        let constant = Place {
            at: [2, 0, 0],
            inside: [(0, BRICK); 3],
        };
        let mut coder = ChunkCoder::new();
        coder.fill(&constant, 0.75, &params);
        let mut e = Encoder::new(Adaptation::Counting);
        let mut truth = vec![0.0f32; SPAN * SPAN * SPAN];
        for (p, values) in places.iter().zip(&bricks) {
            coder.encode_occupancy(&mut e, p, values, &mut truth);
        }
        assert!(coder.encode_interpolated(&mut e, &truth, step));
        let bytes = e.finish();
        let mut decoder = ChunkCoder::new();
        decoder.fill(&constant, 0.75, &params);
        let mut d = Decoder::new(&bytes, Adaptation::Counting).unwrap();
        for p in &places {
            decoder.decode_occupancy(&mut d, p).unwrap();
        }
        decoder.decode_interpolated(&mut d, step).unwrap();
        for (p, values) in places.iter().zip(&bricks) {
            for (v, local) in p.voxels() {
                let (want, got) = (values[v] as f64, decoder.sigma[p.chunk_index(local)] as f64);
                if want == 0.0 {
                    assert_eq!(got, 0.0);
                } else {
                    assert!(
                        (got - want).abs() <= step / 2.0 + 1e-6
                            || (want < step / 2.0 && got > 0.0 && got <= step + 1e-6),
                        "{want} read back as {got}"
                    );
                }
            }
        }
        assert_eq!(decoder.sigma, coder.sigma);
        // A stream cut short does not decode into σ_t.
        let mut cut = ChunkCoder::new();
        cut.fill(&constant, 0.75, &params);
        let short = &bytes[..bytes.len() / 2 / 4 * 4];
        if let Ok(mut d) = Decoder::new(short, Adaptation::Counting) {
            let occupancy: Result<Vec<()>, _> = places
                .iter()
                .map(|p| cut.decode_occupancy(&mut d, p))
                .collect();
            if occupancy.is_ok() {
                let _ = cut.decode_interpolated(&mut d, step);
            }
        }
    }
}
