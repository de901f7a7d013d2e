//! Spending a byte budget on the octants (4³ sub-bricks) the learned brick model decodes worst.
//!
//! Each octant of a decoded brick can be bought up a ladder: as decoded (free) → with its
//! occupancy mask (8 bytes, a bit per voxel: the decoder's σ mass on each 2×2×2 block goes to
//! the block's truly occupied voxels, evenly or in proportion to the decoder's density, whichever
//! the probes prefer) → stored voxel by voxel (64 bytes and an f32 scale at 8 bits; empty octants
//! free, identical ones shared). A brick with anything bought carries a table. Offers are ranked
//! by the error they remove per byte — Σ|τ − τ̂| over fixed lines through the octant, the error
//! that is measured, not that of σ — and bought best first while the budget lasts.
//!
//! Octants are independent under every rung (a block never straddles two), so each octant's
//! errors are computed once, in parallel, and the purchase loop only re-prices.

use crate::encode::Distinct;
use neural_model::brick::{BRICK, DecodedFields, VOXELS};
use rayon::prelude::*;
use std::collections::BinaryHeap;
use std::collections::HashMap;

/// Voxels per octant edge and per octant.
const HALF: usize = BRICK / 2;
const OCTANT: usize = HALF * HALF * HALF;
/// Probe lines per octant.
const LINES: usize = 32;
/// Of them, the lines that choose between two fields ([`prefer_second`]): every fourth.
const CHOICE_LINES: usize = 8;
/// Bytes of a refined brick's table: an id per octant (u32), two bytes of flags saying which
/// octants have an occupancy mask and how each spreads σ, and the u32 offset of its masks.
pub(crate) const TABLE_BYTES: usize = 8 * 4 + 2 + 4;
/// Bytes of an octant's occupancy mask: a bit per voxel.
pub(crate) const MASK_BYTES: usize = OCTANT / 8;
/// Bytes of an octant's residual: its mask, 4 bits per voxel and an f32 range.
pub(crate) const RESIDUAL_BYTES: usize = MASK_BYTES + OCTANT / 2 + 4;

/// Bytes of one 4³ sub-brick stored voxel by voxel at `bits` (with an f32 scale below 32).
pub(crate) fn sub_brick_bytes(bits: u8) -> usize {
    OCTANT * bits as usize / 8 + if bits < 32 { 4 } else { 0 }
}

/// How a masked block shares the decoder's σ mass among its occupied voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Spread {
    /// The same σ on each (a medium of one σ: a voxelised surface).
    Even,
    /// In proportion to the decoder's density (a continuous medium).
    Density,
}

/// The rungs of an octant's ladder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Rung {
    Decoded,
    Masked(Spread),
    /// The mask and each occupied voxel's difference from the decoder's density-spread σ at
    /// 4 bits (signed, of the octant's largest difference): the decoder predicts, the bytes
    /// correct (only when the representation stores 8).
    Residual,
    /// Voxel by voxel at 4 bits (only when the representation stores 8).
    Coarse,
    /// Voxel by voxel at the representation's bits.
    Stored,
}

/// An octant's probe error (Σ|τ − τ̂| over its lines) on each rung.
#[derive(Debug, Clone, Copy, Default)]
struct Errors {
    decoded: f64,
    even: f64,
    density: f64,
    residual: f64,
    coarse: f64,
    stored: f64,
}

impl Errors {
    fn at(&self, rung: Rung) -> f64 {
        match rung {
            Rung::Decoded => self.decoded,
            Rung::Masked(Spread::Even) => self.even,
            Rung::Masked(Spread::Density) => self.density,
            Rung::Residual => self.residual,
            Rung::Coarse => self.coarse,
            Rung::Stored => self.stored,
        }
    }

    /// The better mask.
    fn mask(&self) -> Rung {
        Rung::Masked(if self.even <= self.density {
            Spread::Even
        } else {
            Spread::Density
        })
    }
}

/// An offer: the error it removes per byte (ordered bits of a non-negative f64) and what it is
/// (see [`Rung::pack`]): the brick, the octant, the rung it was priced from and the rung it climbs
/// to. An offer whose octant has left the rung it was priced from is stale.
type Offer = (u64, u64);

impl Rung {
    const ALL: [Rung; 6] = [
        Rung::Decoded,
        Rung::Masked(Spread::Even),
        Rung::Masked(Spread::Density),
        Rung::Residual,
        Rung::Coarse,
        Rung::Stored,
    ];

    fn code(self) -> u64 {
        Self::ALL
            .iter()
            .position(|&r| r == self)
            .expect("every rung is listed") as u64
    }

    /// An offer's identity: brick `i`, octant `k`, from rung `self` to `to`.
    fn pack(self, i: usize, k: usize, to: Rung) -> u64 {
        ((i as u64) << 9) | ((k as u64) << 6) | (self.code() << 3) | to.code()
    }

    fn unpack(offer: u64) -> (usize, usize, Rung, Rung) {
        let rung = |c: u64| Self::ALL[(c & 7) as usize];
        (
            (offer >> 9) as usize,
            ((offer >> 6) & 7) as usize,
            rung(offer >> 3),
            rung(offer),
        )
    }
}

/// Fixed random lines through an octant (isotropic directions, uniform over its shadow): their
/// chords through its 4³ voxels, in octant edges.
fn probe_lines() -> Vec<Vec<(u32, f64)>> {
    let mut r = voxel_grid::random::SplitMix64::new(0x9e0b);
    (0..LINES)
        .map(|_| neural_model::lattice::random_line(&mut r, HALF))
        .collect()
}

/// [`probe_lines`] as the pricing reads them: voxel indices, and chords in brick edges (half an
/// octant edge), so a chord times σ_local (per brick edge) is optical depth.
fn probe_chords() -> Vec<Vec<(usize, f32)>> {
    probe_lines()
        .into_iter()
        .map(|line| {
            line.into_iter()
                .map(|(c, l)| (c as usize, 0.5 * l as f32))
                .collect()
        })
        .collect()
}

/// Brick voxel (x fastest) of voxel `j` of octant `k`.
pub(crate) fn voxel_of(k: usize, j: usize) -> usize {
    let (ox, oy, oz) = ((k & 1) * HALF, ((k >> 1) & 1) * HALF, (k >> 2) * HALF);
    ox + j % HALF + BRICK * (oy + (j / HALF) % HALF + BRICK * (oz + j / (HALF * HALF)))
}

/// An octant (`HALF³`, x fastest) stored voxel by voxel at `bits`, as read back: 8 bits are
/// `k/255` of its largest value, with every positive voxel at least one step.
pub(crate) fn stored_octant(sigma: &[f32], bits: u8) -> Vec<f32> {
    if bits > 8 {
        return sigma.to_vec();
    }
    let peak = sigma.iter().fold(0.0f32, |m, &v| m.max(v));
    let steps = ((1u32 << bits) - 1) as f32;
    sigma
        .iter()
        .map(|&v| {
            if v > 0.0 {
                (v / peak * steps).round().max(1.0) * (peak / steps)
            } else {
                0.0
            }
        })
        .collect()
}

/// Per octant of each brick, whether field `b` answers its probe lines better than field `a`
/// against `truth` (all `n × 512`, σ_local; a field is its density where occupied): a smaller
/// Σ|τ − τ̂| — the measure every rung is priced by — without flipping M on more lines. Every
/// fourth probe line decides: the choice is made on every octant of the grid, and 8 lines cost a
/// quarter of the time for the same choice on nearly all of them (BENCHMARKS.md).
pub(crate) fn prefer_second(truth: &[f32], a: &DecodedFields, b: &DecodedFields) -> Vec<[bool; 8]> {
    let lines = probe_chords();
    truth
        .par_chunks(VOXELS)
        .enumerate()
        .map(|(i, truth)| {
            let gated = |f: &DecodedFields, k: usize| -> [f32; OCTANT] {
                std::array::from_fn(|j| {
                    let v = i * VOXELS + voxel_of(k, j);
                    if f.occupied[v] { f.density[v] } else { 0.0 }
                })
            };
            std::array::from_fn(|k| {
                let (t, fa, fb) = (octant(truth, k), gated(a, k), gated(b, k));
                if fa == fb {
                    return false;
                }
                let (mut error, mut flips) = ([0.0f64; 2], [0usize; 2]);
                for line in lines.iter().step_by(LINES / CHOICE_LINES) {
                    let depth = |f: &[f32]| -> f32 { line.iter().map(|&(c, l)| l * f[c]).sum() };
                    let hit = |f: &[f32]| line.iter().any(|&(c, _)| f[c] > 0.0);
                    let (tau, m) = ((-depth(&t)).exp(), hit(&t));
                    for (s, f) in [&fa, &fb].into_iter().enumerate() {
                        error[s] += (tau - (-depth(f)).exp()).abs() as f64;
                        flips[s] += usize::from(hit(f) != m);
                    }
                }
                error[1] < error[0] && flips[1] <= flips[0]
            })
        })
        .collect()
}

/// Octant `k` (`HALF³`, x fastest) of a brick's 8³ values.
fn octant(brick: &[f32], k: usize) -> [f32; OCTANT] {
    std::array::from_fn(|j| brick[voxel_of(k, j)])
}

/// Octant `k` of a brick whose true σ is `truth` and whose decoder fields are `density` and
/// `occupied` (each 8³), under its occupancy mask with each spread (`Even`, `Density`): the
/// decoder's σ mass on each 2×2×2 block (over the voxels it calls occupied) shared among the
/// block's truly occupied voxels; a block the decoder left empty takes the decoder's density.
fn masked_octants(
    truth: &[f32],
    density: &[f32],
    occupied: &[bool],
    block_mass: Option<&[f32]>,
    k: usize,
) -> [[f32; OCTANT]; 2] {
    let mut out = [[0.0f32; OCTANT]; 2];
    for block in 0..8 {
        // The block's first voxel within the octant, and its eight voxels there.
        let first =
            2 * (block & 1) + HALF * 2 * ((block >> 1) & 1) + HALF * HALF * 2 * (block >> 2);
        let voxels: [usize; 8] = std::array::from_fn(|s| {
            first + (s & 1) + HALF * ((s >> 1) & 1) + HALF * HALF * (s >> 2)
        });
        let (mut mass, mut count, mut weight) = (0.0f32, 0.0f32, 0.0f32);
        for &j in &voxels {
            let c = voxel_of(k, j);
            if occupied[c] {
                mass += density[c];
            }
            if truth[c] > 0.0 {
                count += 1.0;
                weight += density[c];
            }
        }
        if let Some(m) = block_mass {
            let c = voxel_of(k, first);
            mass = m[(c % 8) / 2 + 4 * ((c / 8) % 8 / 2 + 4 * (c / 64 / 2))];
        }
        for &j in &voxels {
            let c = voxel_of(k, j);
            if truth[c] > 0.0 {
                (out[0][j], out[1][j]) = if mass > 0.0 {
                    (mass / count, density[c] * mass / weight)
                } else {
                    (density[c], density[c])
                };
            }
        }
    }
    out
}

/// An octant (`HALF³`) whose true σ is `truth`, stored as its occupancy and each occupied
/// voxel's difference from `prediction` at 4 bits (−7..7 steps of the largest difference / 7),
/// as read back; an occupied voxel stays positive (at least half a step).
fn residual_octant(truth: &[f32], prediction: &[f32]) -> [f32; OCTANT] {
    let range = truth
        .iter()
        .zip(prediction)
        .filter(|(t, _)| **t > 0.0)
        .fold(0.0f32, |m, (t, p)| m.max((t - p).abs()));
    std::array::from_fn(|j| {
        if truth[j] <= 0.0 {
            0.0
        } else if range == 0.0 {
            prediction[j]
        } else {
            let step = range / 7.0;
            let q = ((truth[j] - prediction[j]) / step).round().clamp(-7.0, 7.0);
            (prediction[j] + q * step).max(0.5 * step)
        }
    })
}

/// What a refinement bought (each distinct stored octant counted once).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Bought {
    pub masks: usize,
    pub residuals: usize,
    pub coarse: usize,
    pub stored: usize,
}

/// The decoded bricks and what the budget has bought them.
pub(crate) struct Refinement<'a> {
    /// Per slot, the brick's σ_local padded to 8³ (`n × 512`).
    truth: &'a [f32],
    fields: &'a DecodedFields,
    /// Per brick and block (`n × 64`), the σ_local mass the code stores, when it stores one.
    block_mass: Option<&'a [f32]>,
    bits: u8,
    /// The bricks as they decode now (`n × 512`).
    decoded: Vec<f32>,
    rungs: Vec<[Rung; 8]>,
    errors: Vec<[Errors; 8]>,
    /// Per octant, the id of its true content among the distinct occupied octants
    /// (`u32::MAX`: empty).
    part: Vec<[u32; 8]>,
    /// Per distinct octant, whether it is stored at 4 bits, and at the representation's bits.
    stored: [Vec<bool>; 2],
    stored_count: [usize; 2],
    /// Occupancy masks bought.
    masks: usize,
    /// Residuals bought.
    residuals: usize,
}

impl<'a> Refinement<'a> {
    /// The bricks as the decoder writes them, with every octant's probe errors priced and the
    /// distinct octants of the truth numbered.
    pub(crate) fn new(
        truth: &'a [f32],
        fields: &'a DecodedFields,
        block_mass: Option<&'a [f32]>,
        bits: u8,
    ) -> Self {
        let n = truth.len() / VOXELS;
        let decoded = fields.gated();
        let lines = probe_chords();
        let priced: Vec<([Errors; 8], [Option<u64>; 8])> = (0..n)
            .into_par_iter()
            .map(|i| {
                let at = i * VOXELS..(i + 1) * VOXELS;
                let (truth, density, occupied) = (
                    &truth[at.clone()],
                    &fields.density[at.clone()],
                    &fields.occupied[at.clone()],
                );
                let decoded = &decoded[at];
                let mut hashes = [None; 8];
                let errors = std::array::from_fn(|k| {
                    let part = octant(truth, k);
                    if part.iter().any(|&v| v != 0.0) {
                        hashes[k] = Some(Distinct::hash(&part));
                    }
                    let now = octant(decoded, k);
                    if part.iter().chain(&now).all(|&v| v == 0.0) {
                        return Errors::default();
                    }
                    let optical_depth = |field: &[f32], line: &[(usize, f32)]| -> f32 {
                        line.iter().map(|&(c, l)| l * field[c]).sum()
                    };
                    let tau: [f32; LINES] =
                        std::array::from_fn(|l| (-optical_depth(&part, &lines[l])).exp());
                    let error = |field: &[f32]| -> f64 {
                        lines
                            .iter()
                            .zip(&tau)
                            .map(|(line, t)| (t - (-optical_depth(field, line)).exp()).abs() as f64)
                            .sum()
                    };
                    let mass = block_mass.map(|m| &m[i * 64..(i + 1) * 64]);
                    let [even, by_density] = masked_octants(truth, density, occupied, mass, k);
                    Errors {
                        decoded: error(&now),
                        even: error(&even),
                        density: error(&by_density),
                        residual: if bits == 8 {
                            error(&residual_octant(&part, &by_density))
                        } else {
                            f64::INFINITY
                        },
                        coarse: if bits == 8 {
                            error(&stored_octant(&part, 4))
                        } else {
                            f64::INFINITY
                        },
                        stored: error(&stored_octant(&part, bits)),
                    }
                });
                (errors, hashes)
            })
            .collect();
        // Distinct occupied octants by content (a hash match is checked voxel by voxel).
        // An octant's place: (brick, octant within it).
        type Place = (usize, usize);
        let same = |(i, k): Place, (j, l): Place| {
            (0..OCTANT)
                .all(|v| truth[i * VOXELS + voxel_of(k, v)] == truth[j * VOXELS + voxel_of(l, v)])
        };
        let mut by_hash: HashMap<u64, Vec<(u32, Place)>> = HashMap::new();
        let mut parts = 0u32;
        let part: Vec<[u32; 8]> = priced
            .iter()
            .enumerate()
            .map(|(i, (_, hashes))| {
                std::array::from_fn(|k| {
                    let Some(h) = hashes[k] else {
                        return u32::MAX;
                    };
                    let known = by_hash.entry(h).or_default();
                    if let Some(&(id, _)) = known.iter().find(|(_, at)| same(*at, (i, k))) {
                        return id;
                    }
                    known.push((parts, (i, k)));
                    parts += 1;
                    parts - 1
                })
            })
            .collect();
        Self {
            truth,
            fields,
            block_mass,
            bits,
            decoded,
            rungs: vec![[Rung::Decoded; 8]; n],
            errors: priced.into_iter().map(|(e, _)| e).collect(),
            part,
            stored: std::array::from_fn(|_| vec![false; parts as usize]),
            stored_count: [0; 2],
            masks: 0,
            residuals: 0,
        }
    }

    fn tabled(&self, i: usize) -> bool {
        self.rungs[i].iter().any(|&r| r != Rung::Decoded)
    }

    /// What climbing octant `k` of brick `i` to `rung` adds, in bytes.
    fn cost(&self, i: usize, k: usize, rung: Rung) -> usize {
        let table = if self.tabled(i) { 0 } else { TABLE_BYTES };
        table + self.content_cost(i, k, rung)
    }

    /// [`Refinement::cost`] without the brick's table.
    fn content_cost(&self, i: usize, k: usize, rung: Rung) -> usize {
        match rung {
            Rung::Decoded => 0,
            Rung::Masked(_) => MASK_BYTES,
            Rung::Residual => RESIDUAL_BYTES,
            Rung::Coarse | Rung::Stored => {
                let (set, bits) = self.precision(rung);
                let id = self.part[i][k];
                let new = id != u32::MAX && !self.stored[set][id as usize];
                usize::from(new) * sub_brick_bytes(bits)
            }
        }
    }

    /// The offers on octant `k` of brick `i` as it stands (replacing any made before), priced
    /// by their content's bytes: a brick's table is paid once, whichever octant buys first.
    fn offers(&self, i: usize, k: usize, into: &mut impl Extend<Offer>) {
        let (rung, errors) = (self.rungs[i][k], self.errors[i][k]);
        let now = errors.at(rung);
        let ladder = [errors.mask(), Rung::Residual, Rung::Coarse, Rung::Stored];
        for to in ladder.into_iter().filter(|&to| to > rung) {
            let gain = now - errors.at(to);
            if gain > 0.0 {
                let per_byte = gain / self.content_cost(i, k, to).max(1) as f64;
                into.extend([(per_byte.to_bits(), rung.pack(i, k, to))]);
            }
        }
    }

    /// The set of stored octants and their bits for a stored rung.
    fn precision(&self, rung: Rung) -> (usize, u8) {
        if rung == Rung::Coarse {
            (0, 4)
        } else {
            (1, self.bits)
        }
    }

    /// Writes octant `k` of brick `i` as `rung` decodes it.
    fn climb(&mut self, i: usize, k: usize, rung: Rung) {
        let at = i * VOXELS..(i + 1) * VOXELS;
        let values = match rung {
            Rung::Decoded => return,
            Rung::Masked(spread) => {
                let [even, by_density] = masked_octants(
                    &self.truth[at.clone()],
                    &self.fields.density[at.clone()],
                    &self.fields.occupied[at],
                    self.block_mass.map(|m| &m[i * 64..(i + 1) * 64]),
                    k,
                );
                match spread {
                    Spread::Even => even.to_vec(),
                    Spread::Density => by_density.to_vec(),
                }
            }
            Rung::Residual => {
                let [_, by_density] = masked_octants(
                    &self.truth[at.clone()],
                    &self.fields.density[at.clone()],
                    &self.fields.occupied[at.clone()],
                    self.block_mass.map(|m| &m[i * 64..(i + 1) * 64]),
                    k,
                );
                residual_octant(&octant(&self.truth[at], k), &by_density).to_vec()
            }
            Rung::Coarse | Rung::Stored => {
                let (set, bits) = self.precision(rung);
                let id = self.part[i][k];
                if id != u32::MAX && !self.stored[set][id as usize] {
                    self.stored[set][id as usize] = true;
                    self.stored_count[set] += 1;
                }
                stored_octant(&octant(&self.truth[at], k), bits)
            }
        };
        for (j, v) in values.into_iter().enumerate() {
            self.decoded[i * VOXELS + voxel_of(k, j)] = v;
        }
        self.masks += usize::from(matches!(rung, Rung::Masked(_)));
        self.residuals += usize::from(rung == Rung::Residual);
        self.rungs[i][k] = rung;
    }

    /// Spends up to `budget` bytes in all (`bytes` so far) on the offers that remove the most
    /// probe error per byte, best first, re-pricing a brick's offers after each purchase.
    pub(crate) fn spend(&mut self, budget: usize, bytes: &mut usize) {
        // The first offers sorted best first; the later ones (each after a purchase, from the
        // rung bought) in a heap; the better of the two heads is taken each time.
        let mut first: Vec<Offer> = (0..self.rungs.len())
            .into_par_iter()
            .flat_map_iter(|i| {
                let mut offers = Vec::new();
                for k in 0..8 {
                    self.offers(i, k, &mut offers);
                }
                offers
            })
            .collect();
        first.par_sort_unstable_by(|a, b| b.cmp(a));
        let mut first = first.into_iter().peekable();
        let mut later = BinaryHeap::new();
        loop {
            let take_first = match (first.peek(), later.peek()) {
                (None, None) => break,
                (Some(a), Some(b)) => a >= b,
                (a, _) => a.is_some(),
            };
            let (_, offer) = if take_first {
                first.next()
            } else {
                later.pop()
            }
            .expect("a head was seen");
            // Nothing costs less than a mask.
            if *bytes + MASK_BYTES > budget {
                break;
            }
            let (i, k, from, to) = Rung::unpack(offer);
            if self.rungs[i][k] != from {
                continue;
            }
            let cost = self.cost(i, k, to);
            if *bytes + cost > budget {
                continue;
            }
            *bytes += cost;
            self.climb(i, k, to);
            self.offers(i, k, &mut later);
        }
    }

    /// Bricks with anything bought (each carries a table).
    pub(crate) fn refined_bricks(&self) -> usize {
        (0..self.rungs.len()).filter(|&i| self.tabled(i)).count()
    }

    /// What was bought: occupancy masks, distinct octants at 4 bits, distinct octants at the
    /// representation's bits (including any a higher rung later replaced: their bytes stay
    /// counted).
    pub(crate) fn bought(&self) -> Bought {
        Bought {
            masks: self.masks,
            residuals: self.residuals,
            coarse: self.stored_count[0],
            stored: self.stored_count[1],
        }
    }

    /// The bricks as they decode with what was bought (`n × 512`, σ_local).
    pub(crate) fn into_decoded(self) -> Vec<f32> {
        self.decoded
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode::sub_brick;

    #[test]
    fn stored_octants_keep_occupancy_and_stay_within_half_a_step() {
        let sigma: Vec<f32> = (0..OCTANT)
            .map(|i| {
                if i % 3 == 0 {
                    0.0
                } else {
                    1e-4 + i as f32 * 0.01
                }
            })
            .collect();
        let stored = stored_octant(&sigma, 8);
        let peak = sigma.iter().fold(0.0f32, |m, &v| m.max(v));
        for (a, b) in sigma.iter().zip(&stored) {
            assert_eq!(*a > 0.0, *b > 0.0);
            assert!((a - b).abs() <= peak / 255.0 + 1e-6, "{a} vs {b}");
        }
        assert_eq!(stored_octant(&sigma, 32), sigma);
        assert_eq!(sub_brick_bytes(8), 68);
        assert_eq!(MASK_BYTES, 8);
    }

    #[test]
    fn octant_voxels_are_the_sub_brick() {
        let brick: Vec<f32> = (0..VOXELS).map(|v| v as f32).collect();
        for k in 0..8 {
            let part = sub_brick(&brick, BRICK, k);
            assert_eq!(part, octant(&brick, k));
            for (j, &v) in part.iter().enumerate() {
                assert_eq!(voxel_of(k, j) as f32, v);
            }
        }
    }

    #[test]
    fn masks_put_each_blocks_mass_on_its_true_voxels() {
        // Truth: one σ on two voxels of the first block; the decoder wrote a mass of 1.5 on
        // three other voxels of it (0.5 each) and nothing elsewhere.
        let mut truth = vec![0.0f32; VOXELS];
        truth[0] = 2.0;
        truth[1 + 8] = 2.0;
        let mut density = vec![0.25f32; VOXELS];
        let mut occupied = vec![false; VOXELS];
        for v in [1, 8, 64] {
            density[v] = 0.5;
            occupied[v] = true;
        }
        density[0] = 1.0;
        density[1 + 8] = 2.0;
        let [even, by_density] = masked_octants(&truth, &density, &occupied, None, 0);
        assert_eq!(even[0], 0.75);
        assert_eq!(even[1 + HALF], 0.75);
        assert_eq!(by_density[0], 0.5);
        assert_eq!(by_density[1 + HALF], 1.0);
        // Every other voxel is empty in the truth, so empty under the mask.
        let total: f32 = even.iter().sum();
        assert_eq!(total, 1.5);
    }

    /// Three bricks of random σ (40% of voxels occupied) and random decoder fields.
    fn random_bricks() -> (Vec<f32>, DecodedFields) {
        let mut r = voxel_grid::random::SplitMix64::new(77);
        let truth: Vec<f32> = (0..3 * VOXELS)
            .map(|_| {
                if r.next_f64() < 0.4 {
                    (0.1 + 5.0 * r.next_f64()) as f32
                } else {
                    0.0
                }
            })
            .collect();
        let density = (0..3 * VOXELS)
            .map(|_| (0.1 + 5.0 * r.next_f64()) as f32)
            .collect();
        let occupied = (0..3 * VOXELS).map(|_| r.next_f64() < 0.5).collect();
        (truth, DecodedFields { density, occupied })
    }

    #[test]
    fn no_budget_keeps_the_decoder_and_an_unlimited_one_stores_every_octant() {
        let (truth, fields) = random_bricks();
        let mut none = Refinement::new(&truth, &fields, None, 8);
        let mut bytes = 0;
        none.spend(0, &mut bytes);
        assert_eq!(bytes, 0);
        assert_eq!(none.into_decoded(), fields.gated());
        let mut all = Refinement::new(&truth, &fields, None, 8);
        let mut bytes = 0;
        all.spend(1 << 30, &mut bytes);
        let b = all.bought();
        assert_eq!(
            bytes,
            all.refined_bricks() * TABLE_BYTES
                + b.masks * MASK_BYTES
                + b.residuals * RESIDUAL_BYTES
                + b.coarse * 36
                + b.stored * 68
        );
        assert_eq!(all.refined_bricks(), 3);
        let decoded = all.into_decoded();
        for i in 0..3 {
            for k in 0..8 {
                let brick = &truth[i * VOXELS..][..VOXELS];
                let expected = stored_octant(&octant(brick, k), 8);
                let got = octant(&decoded[i * VOXELS..][..VOXELS], k);
                assert_eq!(got.to_vec(), expected, "brick {i} octant {k}");
            }
        }
    }

    #[test]
    fn a_budget_is_never_exceeded_and_more_bytes_remove_more_probe_error() {
        let (truth, fields) = random_bricks();
        let error_of = |decoded: &[f32]| -> f64 {
            // The probe error summed over every octant, computed apart from the refinement.
            let lines = probe_lines();
            let mut total = 0.0;
            for i in 0..3 {
                for k in 0..8 {
                    let t = octant(&truth[i * VOXELS..][..VOXELS], k);
                    let d = octant(&decoded[i * VOXELS..][..VOXELS], k);
                    for line in &lines {
                        let od = |f: &[f32]| -> f64 {
                            line.iter()
                                .map(|&(c, l)| 0.5 * l * f[c as usize] as f64)
                                .sum()
                        };
                        total += ((-od(&t)).exp() - (-od(&d)).exp()).abs();
                    }
                }
            }
            total
        };
        let mut previous = error_of(&fields.gated());
        for budget in [100, 400, 1600] {
            let mut r = Refinement::new(&truth, &fields, None, 8);
            let mut bytes = 0;
            r.spend(budget, &mut bytes);
            assert!(bytes <= budget && bytes > 0, "{bytes} of {budget}");
            let error = error_of(&r.into_decoded());
            assert!(error < previous, "budget {budget}: {error} vs {previous}");
            previous = error;
        }
    }
}
