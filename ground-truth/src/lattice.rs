//! The cells of a regular lattice that a ray crosses, in ray order: the walk the compositor takes
//! through its bricks and the chord readout through its code lattice.
//!
//! Plane `k` of axis `a` lies at `lo_a + k·edge_a` and is met at `(lo_a + k·edge_a − o_a) / u_a`,
//! computed afresh (no drift); every axis whose next plane is the nearest steps together, and a
//! piece between two crossings belongs to the cell holding its midpoint — so a ray through an
//! edge or a corner never lands in a neighbouring cell, and a piece split in two by rounding is
//! joined again (a ray crosses a convex cell once). The exact tracer has its own, faster walk
//! (`dda`), with SIMD lanes and empty-space skipping; this one serves lattices of a few to a few
//! thousand cells per axis.

use crate::DVec3;

/// A box of `cells[0] × cells[1] × cells[2]` cells of edge `edge` (per axis, world units) from
/// `lo`; cells are numbered x fastest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lattice {
    /// The lower corner, world units.
    pub lo: DVec3,
    /// A cell's edge along each axis, world units.
    pub edge: DVec3,
    /// Cells along each axis (each at least 1).
    pub cells: [usize; 3],
}

/// A piece of a ray inside one cell: the cell's index (x fastest) and the ray parameters (world
/// units along the unit direction) where it enters and leaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// The cell, `x + nx·(y + ny·z)`.
    pub cell: usize,
    /// Where the ray enters the cell.
    pub t0: f64,
    /// Where it leaves.
    pub t1: f64,
}

impl Lattice {
    /// `cells` cubes of edge `edge` from `lo`.
    pub fn cubes(lo: DVec3, edge: f64, cells: [usize; 3]) -> Self {
        Self {
            lo,
            edge: DVec3::splat(edge),
            cells,
        }
    }

    /// The unit cube `[0, 1]³` cut into `l³` cells.
    pub fn unit(l: usize) -> Self {
        Self::cubes(DVec3::ZERO, 1.0 / l as f64, [l; 3])
    }

    /// The lattice's upper corner.
    pub fn hi(&self) -> DVec3 {
        self.lo
            + self.edge
                * DVec3::new(
                    self.cells[0] as f64,
                    self.cells[1] as f64,
                    self.cells[2] as f64,
                )
    }

    /// The pieces of the ray `origin + t·dir` (`dir` non-zero, `0 ≤ t ≤ t_max`) inside cells,
    /// in ray order, each of positive length, into `out` (cleared first). A ray that misses, or
    /// only grazes, gives none.
    pub fn segments(&self, origin: DVec3, dir: DVec3, t_max: f64, out: &mut Vec<Segment>) {
        out.clear();
        let hi = self.hi();
        let (mut t0, mut t1) = (0.0f64, t_max);
        for a in 0..3 {
            if dir[a] == 0.0 {
                if !(self.lo[a]..=hi[a]).contains(&origin[a]) {
                    return;
                }
                continue;
            }
            let (ta, tb) = (
                (self.lo[a] - origin[a]) / dir[a],
                (hi[a] - origin[a]) / dir[a],
            );
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        // Also catches NaN (a degenerate direction).
        if t1.partial_cmp(&t0) != Some(std::cmp::Ordering::Greater) {
            return;
        }
        let crossing =
            |a: usize, k: i64| (self.lo[a] + k as f64 * self.edge[a] - origin[a]) / dir[a];
        let mut next = [0i64; 3];
        let mut step = [0i64; 3];
        for a in 0..3 {
            if dir[a] == 0.0 {
                continue;
            }
            let s = if dir[a] > 0.0 { 1 } else { -1 };
            step[a] = s;
            let p = ((origin[a] + t0 * dir[a] - self.lo[a]) / self.edge[a]).floor();
            let p = p.clamp(-1.0, self.cells[a] as f64 + 1.0) as i64;
            // The first plane strictly after t0 in the ray's direction.
            let mut k = if s > 0 { p + 1 } else { p };
            while crossing(a, k - s) > t0 {
                k -= s;
            }
            while crossing(a, k) <= t0 {
                k += s;
            }
            next[a] = k;
        }
        let mut t = t0;
        while t < t1 {
            let mut t_next = t1;
            for a in 0..3 {
                if step[a] != 0 {
                    t_next = t_next.min(crossing(a, next[a]));
                }
            }
            if t_next > t {
                let mid = origin + (0.5 * (t + t_next)) * dir;
                let cell = |a: usize| {
                    let i = ((mid[a] - self.lo[a]) / self.edge[a]).floor();
                    (i.max(0.0) as usize).min(self.cells[a] - 1)
                };
                let index = cell(0) + self.cells[0] * (cell(1) + self.cells[1] * cell(2));
                match out.last_mut() {
                    Some(last) if last.cell == index => last.t1 = t_next,
                    _ => out.push(Segment {
                        cell: index,
                        t0: t,
                        t1: t_next,
                    }),
                }
            }
            // Every axis whose plane lies at t_next steps, so edges and corners are one step.
            for a in 0..3 {
                if step[a] != 0 && crossing(a, next[a]) <= t_next {
                    next[a] += step[a];
                }
            }
            t = t_next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_tile_the_chord_in_order_through_edges_and_corners() {
        let l = Lattice::cubes(DVec3::new(-1.0, 0.0, 2.0), 0.5, [4, 2, 3]);
        let mut out = Vec::new();
        // The main diagonal of the first 2×2×2 block: through a corner, one cell per step.
        let d = DVec3::ONE.normalize();
        l.segments(DVec3::new(-2.0, -1.0, 1.0), d, f64::INFINITY, &mut out);
        let cells: Vec<usize> = out.iter().map(|s| s.cell).collect();
        assert_eq!(cells, [0, 4 * 2 + 4 + 1]);
        let length: f64 = out.iter().map(|s| s.t1 - s.t0).sum();
        assert!((length - 3f64.sqrt()).abs() < 1e-12);
        for w in out.windows(2) {
            assert_eq!(w[0].t1, w[1].t0);
        }
        // Along x in a plane between cells: the cells above it, the whole width.
        l.segments(
            DVec3::new(-3.0, 0.5, 2.25),
            DVec3::X,
            f64::INFINITY,
            &mut out,
        );
        assert_eq!(out.iter().map(|s| s.cell).collect::<Vec<_>>(), [4, 5, 6, 7]);
        // t_max cuts, a miss gives nothing.
        l.segments(DVec3::new(-3.0, 0.25, 2.25), DVec3::X, 2.75, &mut out);
        assert_eq!(out.len(), 2);
        assert!((out[1].t1 - 2.75).abs() < 1e-15);
        l.segments(
            DVec3::new(-3.0, 5.0, 2.25),
            DVec3::X,
            f64::INFINITY,
            &mut out,
        );
        assert!(out.is_empty());
    }
}
