//! Entropy coding for the compact file: constriction's range coder under adaptive binary
//! models, and the binarisations of integers built on them.
//!
//! Every symbol of the file is a bit coded under an adaptive probability ([`Bit`]: two
//! estimators, a fast and a slow one, averaged, as in context-mixing coders), chosen by a context
//! the coder computes from what was already decoded. How the estimators adapt is the file
//! version's [`Adaptation`]: from version 3 each starts as the running mean of the bits it has
//! seen (a chunk's stream starts its models afresh, and most contexts see few bits), then settles
//! to a fixed rate. Integers are binarised as a zero flag, a sign
//! and an exponent (unary, each position its own adaptive bit), then the mantissa (its top bits
//! adaptive, the rest at one half). The encoder compares ways of coding a chunk by the lengths
//! of the streams they give.
//!
//! Decoding garbage never panics: the range decoder reports invalid data as an error, and every
//! decoded integer is bounded by its binarisation.

use constriction::stream::model::{DecoderModel, EncoderModel, EntropyModel, UniformModel};
use constriction::stream::queue::{DefaultRangeDecoder, DefaultRangeEncoder};
use constriction::stream::{Decode, Encode};
use std::num::NonZeroU32;

/// Probabilities are 16-bit fixed point.
const PRECISION: usize = 16;
const ONE: u32 = 1 << PRECISION;
/// The probability of a one is kept within [2⁻¹², 1 − 2⁻¹²]: no symbol ever costs more than 12
/// bits, and none has probability 0 or 1.
const MIN_P: u32 = ONE >> 12;

/// The model constriction codes one bit with: `P(1) = one / 2¹⁶`.
#[derive(Clone, Copy)]
struct BitProbability {
    one: u32,
}

impl EntropyModel<PRECISION> for BitProbability {
    type Symbol = bool;
    type Probability = u32;
}

impl EncoderModel<PRECISION> for BitProbability {
    fn left_cumulative_and_probability(
        &self,
        symbol: impl std::borrow::Borrow<bool>,
    ) -> Option<(u32, NonZeroU32)> {
        let zero = ONE - self.one;
        Some(if *symbol.borrow() {
            (zero, NonZeroU32::new(self.one).expect("kept above 0"))
        } else {
            (0, NonZeroU32::new(zero).expect("kept below 1"))
        })
    }
}

impl DecoderModel<PRECISION> for BitProbability {
    fn quantile_function(&self, quantile: u32) -> (bool, u32, NonZeroU32) {
        let zero = ONE - self.one;
        if quantile < zero {
            (false, 0, NonZeroU32::new(zero).expect("kept below 1"))
        } else {
            (true, zero, NonZeroU32::new(self.one).expect("kept above 0"))
        }
    }
}

/// `bits` raw bits (1 ..= 16) as one symbol, each value equally likely.
fn raw_symbol(bits: u32) -> UniformModel<u32, PRECISION> {
    UniformModel::new(1 << bits)
}

/// How a [`Bit`]'s estimates move towards each bit coded under it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Adaptation {
    /// Format versions 1 and 2: by 1/16 (fast) and 1/128 (slow) of the way, from the first bit.
    FixedRates,
    /// From format version 3: by `1/(n + 2)` after the model's `n`-th bit (the running mean,
    /// with the start counting as one bit), until that rate is the fixed one, 1/16 (fast) or
    /// 1/128 (slow). Chosen on the validation clouds (64³ seed 21, 128³ octave seed 8): 3–14 %
    /// fewer bytes than the fixed rates, lossless and at steps from 0.05 to 0.8, within 1 % of
    /// the other limits tried.
    Counting,
}

impl Adaptation {
    /// The rule of format `version`.
    pub(crate) fn of_version(version: u16) -> Self {
        if version >= 3 {
            Adaptation::Counting
        } else {
            Adaptation::FixedRates
        }
    }
}

/// The bits after which a [`Adaptation::Counting`] estimate moves at its fixed rate: those of
/// [`Adaptation::FixedRates`], 1/16 and 1/128.
const FAST_LIMIT: usize = 14;
const SLOW_LIMIT: usize = 126;

/// `round(2¹⁶ / (n + 2))` for `n` = 0 ..= [`SLOW_LIMIT`]: the rate after a model's `n`-th bit.
const RATES: [u32; SLOW_LIMIT + 1] = {
    let mut rates = [0; SLOW_LIMIT + 1];
    let mut n = 0;
    while n <= SLOW_LIMIT {
        rates[n] = (65536.0 / (n as f64 + 2.0) + 0.5) as u32;
        n += 1;
    }
    rates
};
// At their limits the counting rates are the fixed ones, exactly: a step of
// `(Δ · 2¹⁶⁻ᵏ) >> 16` is the `Δ >> k` of the fixed rates.
const _: () = assert!(RATES[FAST_LIMIT] == 1 << 12 && RATES[SLOW_LIMIT] == 1 << 9);

/// An adaptive probability of a one: the mean of a fast and a slow running estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Bit {
    fast: u16,
    slow: u16,
    /// Bits coded under the model so far, up to [`SLOW_LIMIT`].
    seen: u16,
}

impl Default for Bit {
    fn default() -> Self {
        Bit::with_probability(0.5)
    }
}

impl Bit {
    /// A model starting at probability `p` of a one (clamped to the coder's range).
    pub(crate) fn with_probability(p: f64) -> Bit {
        let v = (p.clamp(0.0, 1.0) * 65535.0).round() as u16;
        Bit {
            fast: v,
            slow: v,
            seen: 0,
        }
    }

    fn probability(self) -> BitProbability {
        let one = (self.fast as u32 + self.slow as u32) >> 1;
        BitProbability {
            one: one.clamp(MIN_P, ONE - MIN_P),
        }
    }

    #[inline]
    fn update(&mut self, bit: bool, adaptation: Adaptation) {
        let (fast_rate, slow_rate) = match adaptation {
            Adaptation::FixedRates => (RATES[FAST_LIMIT], RATES[SLOW_LIMIT]),
            Adaptation::Counting => {
                let n = self.seen as usize;
                if n < SLOW_LIMIT {
                    self.seen += 1;
                }
                (RATES[n.min(FAST_LIMIT)], RATES[n])
            }
        };
        let target: i64 = if bit { 65535 } else { 0 };
        // |target − p| < 2¹⁶ and rate ≤ 2¹⁵: the step stays within [0, 65535].
        let toward = |p: u16, rate: u32| -> u16 {
            let p = p as i64;
            (p + (((target - p) * rate as i64) >> 16)) as u16
        };
        self.fast = toward(self.fast, fast_rate);
        self.slow = toward(self.slow, slow_rate);
    }
}

/// Why a stream could not be decoded: it is not what the encoder wrote.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("the coded data is invalid")]
pub(crate) struct InvalidData;

/// A range encoder writing bits under [`Bit`] models.
pub(crate) struct Encoder {
    coder: DefaultRangeEncoder,
    adaptation: Adaptation,
}

impl Encoder {
    /// An encoder whose models adapt by `adaptation`.
    pub(crate) fn new(adaptation: Adaptation) -> Self {
        Encoder {
            coder: DefaultRangeEncoder::new(),
            adaptation,
        }
    }

    /// Codes `bit` under `model`, then adapts the model.
    #[inline]
    pub(crate) fn bit(&mut self, model: &mut Bit, bit: bool) {
        self.coder
            .encode_symbol(bit, model.probability())
            .expect("a bit model gives every symbol a probability");
        model.update(bit, self.adaptation);
    }

    /// Codes the low `count` bits of `value` (up to 64), each at probability one half, sixteen
    /// to a symbol.
    #[inline]
    pub(crate) fn raw_bits(&mut self, value: u64, count: u32) {
        let mut left = count;
        while left > 0 {
            let bits = left.min(16);
            left -= bits;
            let symbol = ((value >> left) & ((1 << bits) - 1)) as usize;
            self.coder
                .encode_symbol(symbol, raw_symbol(bits))
                .expect("a uniform model gives every symbol a probability");
        }
    }

    /// The coded bytes (little-endian words).
    pub(crate) fn finish(self) -> Vec<u8> {
        let words = self
            .coder
            .into_compressed()
            .expect("a vector never fails to grow");
        words.iter().flat_map(|w| w.to_le_bytes()).collect()
    }
}

/// A range decoder reading bits under [`Bit`] models.
pub(crate) struct Decoder {
    coder: DefaultRangeDecoder,
    adaptation: Adaptation,
}

impl Decoder {
    /// A decoder of `bytes` (whole words; a stream whose length is not a multiple of four is
    /// invalid) whose models adapt by `adaptation`, as the encoder's did.
    pub(crate) fn new(bytes: &[u8], adaptation: Adaptation) -> Result<Self, InvalidData> {
        if !bytes.len().is_multiple_of(4) {
            return Err(InvalidData);
        }
        let words: Vec<u32> = bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok(Decoder {
            coder: DefaultRangeDecoder::from_compressed(words).map_err(|_| InvalidData)?,
            adaptation,
        })
    }

    #[inline]
    pub(crate) fn bit(&mut self, model: &mut Bit) -> Result<bool, InvalidData> {
        let bit = self
            .coder
            .decode_symbol(model.probability())
            .map_err(|_| InvalidData)?;
        model.update(bit, self.adaptation);
        Ok(bit)
    }

    /// Decodes `count` raw bits coded by [`Encoder::raw_bits`].
    #[inline]
    pub(crate) fn raw_bits(&mut self, count: u32) -> Result<u64, InvalidData> {
        let mut value = 0u64;
        let mut left = count;
        while left > 0 {
            let bits = left.min(16);
            left -= bits;
            let symbol = self
                .coder
                .decode_symbol(raw_symbol(bits))
                .map_err(|_| InvalidData)?;
            value = (value << bits) | symbol as u64;
        }
        Ok(value)
    }
}

/// Exponents an integer's magnitude may have: `|v| < 2³⁹`.
const MAX_EXPONENT: usize = 40;
/// Mantissa bits below the leading one that are coded adaptively; the rest are raw.
const MODELLED_MANTISSA: usize = 2;

/// The models of one signed integer stream under `contexts` contexts: per context a zero flag,
/// a sign and the unary exponent; per exponent the top mantissa bits.
#[derive(Clone)]
pub(crate) struct IntegerModel {
    contexts: usize,
    zero: Vec<Bit>,
    sign: Vec<Bit>,
    exponent: Vec<Bit>,
    mantissa: Vec<Bit>,
}

impl IntegerModel {
    pub(crate) fn new(contexts: usize) -> Self {
        IntegerModel {
            contexts,
            zero: vec![Bit::default(); contexts],
            sign: vec![Bit::default(); contexts],
            exponent: vec![Bit::default(); contexts * MAX_EXPONENT],
            mantissa: vec![Bit::default(); (MAX_EXPONENT + 1) * (1 << MODELLED_MANTISSA)],
        }
    }

    /// Codes `v` (`|v| < 2³⁹`) in context `ctx`.
    pub(crate) fn encode(&mut self, e: &mut Encoder, ctx: usize, v: i64) {
        debug_assert!(ctx < self.contexts && v.unsigned_abs() < 1 << (MAX_EXPONENT - 1));
        e.bit(&mut self.zero[ctx], v == 0);
        if v == 0 {
            return;
        }
        e.bit(&mut self.sign[ctx], v < 0);
        let m = v.unsigned_abs();
        let k = 63 - m.leading_zeros() as usize;
        // The exponent in unary, capped (the cap needs no terminating zero).
        for i in 0..k {
            e.bit(&mut self.exponent[ctx * MAX_EXPONENT + i], true);
        }
        if k < MAX_EXPONENT - 1 {
            e.bit(&mut self.exponent[ctx * MAX_EXPONENT + k], false);
        }
        self.encode_mantissa(e, k, m);
    }

    fn encode_mantissa(&mut self, e: &mut Encoder, k: usize, m: u64) {
        let modelled = k.min(MODELLED_MANTISSA);
        let mut node = 1usize;
        for depth in 0..modelled {
            let b = (m >> (k - 1 - depth)) & 1 == 1;
            e.bit(&mut self.mantissa[k * (1 << MODELLED_MANTISSA) + node], b);
            node = 2 * node + b as usize;
        }
        let raw = (k - modelled) as u32;
        if raw > 0 {
            e.raw_bits(m & ((1u64 << raw) - 1), raw);
        }
    }

    pub(crate) fn decode(&mut self, d: &mut Decoder, ctx: usize) -> Result<i64, InvalidData> {
        if d.bit(&mut self.zero[ctx])? {
            return Ok(0);
        }
        let negative = d.bit(&mut self.sign[ctx])?;
        let mut k = 0;
        while k < MAX_EXPONENT - 1 && d.bit(&mut self.exponent[ctx * MAX_EXPONENT + k])? {
            k += 1;
        }
        let mut m: u64 = 1;
        let mut node = 1usize;
        let modelled = k.min(MODELLED_MANTISSA);
        for _ in 0..modelled {
            let b = d.bit(&mut self.mantissa[k * (1 << MODELLED_MANTISSA) + node])?;
            node = 2 * node + b as usize;
            m = (m << 1) | b as u64;
        }
        let raw = (k - modelled) as u32;
        if raw > 0 {
            m = (m << raw) | d.raw_bits(raw)?;
        }
        let v = m as i64;
        Ok(if negative { -v } else { v })
    }
}

/// The context of a magnitude for [`IntegerModel`]s: 0 for 0, then one per doubling, capped.
pub(crate) fn magnitude_context(m: u64, contexts: usize) -> usize {
    ((64 - m.leading_zeros()) as usize).min(contexts - 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bits_and_integers_round_trip() {
        let mut rng = voxel_grid::random::SplitMix64::new(3);
        let values: Vec<i64> = (0..20_000)
            .map(|i| match i % 4 {
                0 => 0,
                1 => (rng.below(9) as i64) - 4,
                2 => (rng.next_f64() * 1e6) as i64 - 500_000,
                _ => ((rng.next_f64() - 0.5) * 1e12) as i64,
            })
            .collect();
        let bits: Vec<bool> = (0..20_000)
            .map(|i| rng.next_f64() < 0.05 + (i % 3) as f64 * 0.4)
            .collect();
        for adaptation in [Adaptation::FixedRates, Adaptation::Counting] {
            let mut e = Encoder::new(adaptation);
            let (mut ints, mut flags) = (IntegerModel::new(8), vec![Bit::default(); 3]);
            for (i, (&v, &b)) in values.iter().zip(&bits).enumerate() {
                ints.encode(&mut e, i % 8, v);
                e.bit(&mut flags[i % 3], b);
                e.raw_bits(i as u64, 1 + (i % 40) as u32);
            }
            let bytes = e.finish();
            let mut d = Decoder::new(&bytes, adaptation).unwrap();
            let (mut ints, mut flags) = (IntegerModel::new(8), vec![Bit::default(); 3]);
            for (i, (&v, &b)) in values.iter().zip(&bits).enumerate() {
                assert_eq!(ints.decode(&mut d, i % 8).unwrap(), v, "value {i}");
                assert_eq!(d.bit(&mut flags[i % 3]).unwrap(), b, "bit {i}");
                let count = 1 + (i % 40) as u32;
                assert_eq!(d.raw_bits(count).unwrap(), i as u64 & ((1u64 << count) - 1));
            }
        }
    }

    #[test]
    fn counting_estimates_are_the_running_mean_until_their_limit_then_a_fixed_rate() {
        // With the start p₀ counting as one bit, after n bits of which k are ones the estimate
        // is (p₀ + k)/(n + 1); past its limit it moves by 1/16 (fast) or 1/128 (slow).
        let mut rng = voxel_grid::random::SplitMix64::new(9);
        let p0 = 0.3;
        let mut model = Bit::with_probability(p0);
        let (mut fast, mut slow) = (p0, p0);
        let mut ones = 0;
        for n in 1..=400usize {
            let bit = rng.next_f64() < 0.8;
            ones += bit as usize;
            model.update(bit, Adaptation::Counting);
            let target = if bit { 1.0 } else { 0.0 };
            let mean = (p0 + ones as f64) / (n as f64 + 1.0);
            fast = if n <= FAST_LIMIT {
                mean
            } else {
                fast + (target - fast) / 16.0
            };
            slow = if n <= SLOW_LIMIT {
                mean
            } else {
                slow + (target - slow) / 128.0
            };
            // Each update rounds down by less than one unit in 2¹⁶.
            let tolerance = (n as f64 + 1.0) / 65535.0;
            assert!(
                (model.fast as f64 / 65535.0 - fast).abs() < tolerance,
                "fast, bit {n}"
            );
            assert!(
                (model.slow as f64 / 65535.0 - slow).abs() < tolerance,
                "slow, bit {n}"
            );
        }
    }

    #[test]
    fn skewed_bits_cost_little_and_garbage_never_panics() {
        let mut e = Encoder::new(Adaptation::FixedRates);
        let mut m = Bit::default();
        for i in 0..100_000 {
            e.bit(&mut m, i % 100 == 0);
        }
        // ~0.08 bits each (the entropy of p = 0.01), plus adaptation.
        assert!(e.finish().len() < 1300);
        let mut rng = voxel_grid::random::SplitMix64::new(1);
        for len in [0usize, 4, 8, 64, 1000] {
            let garbage: Vec<u8> = (0..len).map(|_| rng.below(256) as u8).collect();
            if let Ok(mut d) = Decoder::new(&garbage, Adaptation::Counting) {
                let mut ints = IntegerModel::new(4);
                for i in 0..2000 {
                    if ints.decode(&mut d, i % 4).is_err() {
                        break;
                    }
                }
            }
        }
        assert!(Decoder::new(&[1, 2, 3], Adaptation::Counting).is_err());
    }
}
