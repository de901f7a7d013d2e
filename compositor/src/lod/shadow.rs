//! The shadow-map walk: a beam read through the maps of the cells it crosses
//! ([`ground_truth::shadow`]), whatever makes the maps.
//!
//! A beam is read at `LINES × LINES` lines across its square. Each line crosses, per cell whose
//! shadow holds it, its exact chord `ℓ` through the cell, and transmits `exp(−depth·ℓ·f)` there:
//! `depth` the cell's mean optical depth per cell edge, `f` the decoded factor of the texel the
//! line falls in (1 for a uniform cell, so a uniform medium is exact line by line). It is clear
//! of the cell with the texel's clear fraction. A cell the beam's start or end cuts counts with
//! the share of its chord the line crosses. Beams are grouped by level and direction, and each
//! group's cells are decoded once, so a render decodes every cell once.

use super::Pyramid;
use super::levels::Level;
use ground_truth::beam::{Beam, BeamEstimator, BeamThroughput};
use ground_truth::shadow::{Frame, MAP, unit_chord};
use ground_truth::{DVec3, Ray, ThroughputEstimator, TraceError};
use neural_model::lod::CELL_VALUES;
use rayon::prelude::*;

/// A beam's lines as a level's walk names them: where each meets `x_a = 0` (lattice units) and
/// the range of `x_a` it covers over `[0, t_max]`, and the slabs along `a` the beam crosses.
struct BeamLines {
    frame: Frame,
    at_zero: Vec<[f64; 2]>,
    span: Vec<[f64; 2]>,
    /// The first and last slab crossed (none when the beam misses the lattice).
    slabs: Option<(i64, i64)>,
}

impl BeamLines {
    /// `lines × lines` lines across `beam` through a lattice of `cells` of edge `cell` world
    /// units from `lo`.
    fn new(beam: &Beam, lo: DVec3, cell: f64, cells: [usize; 3], lines: usize) -> Self {
        let ray = beam.ray();
        let d = ray.direction();
        let frame = Frame::of(d);
        let (a, [b, e]) = (frame.axis, frame.across);
        let [sb, se] = frame.shear;
        let (right, up) = beam.axes();
        let n = lines * lines;
        let mut at_zero = vec![[0.0f64; 2]; n];
        let mut span = vec![[0.0f64; 2]; n];
        let t_max = ray.t_max();
        let (mut slab_lo, mut slab_hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for j in 0..lines {
            for i in 0..lines {
                let k = i + lines * j;
                let off = (i as f64 + 0.5) / lines as f64 - 0.5;
                let offv = (j as f64 + 0.5) / lines as f64 - 0.5;
                let p = (ray.origin() + (right * off + up * offv) * beam.width() - lo) / cell;
                at_zero[k] = [p[b] - p[a] * sb, p[e] - p[a] * se];
                let x0 = p[a];
                let x1 = if t_max.is_finite() {
                    p[a] + d[a] * t_max / cell
                } else if d[a] > 0.0 {
                    f64::INFINITY
                } else {
                    f64::NEG_INFINITY
                };
                span[k] = [x0.min(x1), x0.max(x1)];
                slab_lo = slab_lo.min(span[k][0]);
                slab_hi = slab_hi.max(span[k][1]);
            }
        }
        let first = slab_lo.floor().max(0.0);
        let last = (slab_hi.ceil() - 1.0).min(cells[a] as f64 - 1.0);
        let slabs = (first <= last).then_some((first as i64, last as i64));
        Self {
            frame,
            at_zero,
            span,
            slabs,
        }
    }

    /// Calls `visit(slab, across cells, slot)` for every occupied cell of `level` whose shadow
    /// may hold one of the lines, slab by slab.
    fn cells(&self, level: &Level, mut visit: impl FnMut(i64, [i64; 2], usize)) {
        let Some((first, last)) = self.slabs else {
            return;
        };
        let (a, [b, e]) = (self.frame.axis, self.frame.across);
        let [sb, se] = self.frame.shear;
        let (u_lo, u_hi) = (sb.min(0.0), sb.max(0.0));
        let (v_lo, v_hi) = (se.min(0.0), se.max(0.0));
        let mut at = [0i64; 3];
        for k in first..=last {
            let kf = k as f64;
            let (mut bmin, mut bmax, mut emin, mut emax) = (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            );
            for z in &self.at_zero {
                let (bb, ee) = (z[0] + kf * sb, z[1] + kf * se);
                bmin = bmin.min(bb + u_lo);
                bmax = bmax.max(bb + u_hi);
                emin = emin.min(ee + v_lo);
                emax = emax.max(ee + v_hi);
            }
            for ie in emin.floor() as i64..=emax.floor() as i64 {
                for ib in bmin.floor() as i64..=bmax.floor() as i64 {
                    at[a] = k;
                    at[b] = ib;
                    at[e] = ie;
                    if let Some(slot) = level.slot_at(at) {
                        visit(k, [ib, ie], slot);
                    }
                }
            }
        }
    }

    /// The beam's answer through `level`, each occupied cell decoded as `map(slot)`
    /// ([`CELL_VALUES`] numbers).
    fn walk<'m>(&self, level: &Level, map: impl Fn(usize) -> &'m [f32]) -> BeamThroughput {
        let n = self.at_zero.len();
        let mut tau = vec![1.0f64; n];
        let mut clear = vec![1.0f64; n];
        let [sb, se] = self.frame.shear;
        self.cells(level, |k, [ib, ie], slot| {
            let kf = k as f64;
            let m = map(slot);
            let depth = m[0] as f64;
            for line in 0..n {
                let u = self.at_zero[line][0] + kf * sb - ib as f64;
                let v = self.at_zero[line][1] + kf * se - ie as f64;
                let Some(t) = self.frame.texel(u, v) else {
                    continue;
                };
                let chord = unit_chord(u, v, self.frame.shear);
                if chord <= 0.0 {
                    continue;
                }
                // The share of the cell's chord within the line's [0, t_max].
                let [s0, s1] = self.span[line];
                let share = (s1.min(kf + 1.0) - s0.max(kf)).clamp(0.0, 1.0);
                if share <= 0.0 {
                    continue;
                }
                let optical_depth = depth * chord * m[1 + t] as f64;
                let c = m[1 + MAP * MAP + t] as f64;
                if share >= 1.0 {
                    tau[line] *= (-optical_depth).exp();
                    clear[line] *= c;
                } else {
                    tau[line] *= (-optical_depth * share).exp();
                    clear[line] *= c.powf(share);
                }
            }
        });
        let nf = n as f64;
        BeamThroughput {
            tau: (tau.iter().sum::<f64>() / nf).clamp(0.0, 1.0),
            occluded: (1.0 - clear.iter().sum::<f64>() / nf).clamp(0.0, 1.0),
        }
    }
}

/// Where a cell's maps come from: a learned decoder, or the exact maps of its voxels.
pub trait MapSource: Sync {
    /// The coarsest level it has maps of: wider beams walk it.
    fn top_level(&self) -> u32;

    /// The decoded cells `slots` of level `level` for `frame`, [`CELL_VALUES`] numbers each, in
    /// the order given.
    fn maps(&self, level: u32, frame: &Frame, slots: &[usize]) -> Result<Vec<f32>, TraceError>;
}

/// Lines per beam axis a shadow-map walk reads.
pub const LINES: usize = 8;

/// A level-of-detail method over shadow maps: beams grouped by level and direction, each
/// group's maps made once (one decode per cell and direction), each beam walked through them.
pub struct ShadowLod<'a, M> {
    pyramid: &'a Pyramid,
    exact: &'a dyn ThroughputEstimator,
    source: M,
}

impl<'a, M: MapSource> ShadowLod<'a, M> {
    /// Maps from `source` over `pyramid`, beams under two voxels wide traced by `exact`.
    pub fn new(pyramid: &'a Pyramid, exact: &'a dyn ThroughputEstimator, source: M) -> Self {
        Self {
            pyramid,
            exact,
            source,
        }
    }
}

impl<M: MapSource> BeamEstimator for ShadowLod<'_, M> {
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError> {
        let mut out = vec![BeamThroughput::CLEAR; beams.len()];
        // Group by level, then by the direction's bits.
        let mut groups: std::collections::HashMap<(u32, [u64; 3]), Vec<usize>> =
            std::collections::HashMap::new();
        let mut exact = Vec::new();
        for (i, b) in beams.iter().enumerate() {
            let l = self
                .pyramid
                .level_for(b.width())
                .min(self.source.top_level());
            if l == 0 || self.pyramid.level(l).occupied() == 0 {
                exact.push(i);
                continue;
            }
            let d = b.ray().direction();
            groups
                .entry((l, [d.x.to_bits(), d.y.to_bits(), d.z.to_bits()]))
                .or_default()
                .push(i);
        }
        if !exact.is_empty() {
            let rays: Vec<Ray> = exact.iter().map(|&i| *beams[i].ray()).collect();
            for (&i, t) in exact.iter().zip(self.exact.trace(&rays)?) {
                out[i] = BeamThroughput {
                    tau: t.tau,
                    occluded: t.occluded as u8 as f64,
                };
            }
        }
        for ((l, _), members) in groups {
            let level = self.pyramid.level(l);
            let frame = Frame::of(beams[members[0]].ray().direction());
            let cell = self.pyramid.voxel() * level.edge_voxels() as f64;
            let walks: Vec<BeamLines> = members
                .par_iter()
                .with_min_len(64)
                .map(|&i| BeamLines::new(&beams[i], self.pyramid.lo(), cell, level.cells, LINES))
                .collect();
            // Decode the cells the group's beams meet, once each.
            const ABSENT: u32 = u32::MAX;
            let mut position = vec![ABSENT; level.occupied()];
            let mut slots = Vec::new();
            for w in &walks {
                w.cells(level, |_, _, slot| {
                    if position[slot] == ABSENT {
                        position[slot] = slots.len() as u32;
                        slots.push(slot);
                    }
                });
            }
            let maps = self.source.maps(l, &frame, &slots)?;
            let map = |slot: usize| &maps[position[slot] as usize * CELL_VALUES..][..CELL_VALUES];
            let answers: Vec<BeamThroughput> = walks
                .par_iter()
                .with_min_len(16)
                .map(|w| w.walk(level, map))
                .collect();
            for (&i, t) in members.iter().zip(answers) {
                out[i] = t;
            }
        }
        Ok(out)
    }
}
