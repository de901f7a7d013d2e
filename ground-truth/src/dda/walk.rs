//! The voxel walk and the brick walk: where a ray crosses the planes of a lattice, and what it
//! collects in between.
//!
//! A ray is walked from where it enters the grid, in the grid's own coordinates (the entry point
//! minus the box's lower corner), so the precision of every time is relative to the box, not to
//! where the box sits in the world or where the ray started.
//!
//! **Plane times are a function of the ray alone.** Along axis `a` the ray meets the `n`-th plane
//! ahead of its entry point (n = 0, 1, …) at `base[a] + n·gap[a]` — the first crossing `base`
//! and the spacing `gap`, each rounded once per ray, a multiply and an add per step, no error
//! build-up. A walk that starts later (a span of the BVH, a run of bricks) counts how many
//! planes lie behind its start and goes on with the same times, so every walk of a ray, whatever
//! skipping structure cut it into pieces, computes the same crossings bit for bit.
//!
//! **Optical depth accumulates per run of equal σ_t**: consecutive voxels of one σ_t add
//! `σ·(t_out − t_in)` once, when the run ends. A constant region (an OpenVDB tile, a solid
//! interior) is then one exact product whatever its size, and since skipping structures start
//! and end their walks only in empty space (where a run of σ_t = 0 adds exactly nothing), the
//! answers of every skipping mode and every voxel store are bit-identical.
//!
//! Robustness comes from three rules, each tested:
//! - **No NaN, no infinity where it would poison a sum.** The first crossing is clamped to the
//!   entry, `base ∈ [0, +∞]`; the spacing `h / |u|` is clamped to `f64::MAX`, so a direction
//!   component too small to cross a second plane (a subnormal, say) gives `base + n·gap ∈
//!   [0, +∞]` for every `n`, with no `0·∞` or `∞ − ∞`.
//! - **Slivers count nothing.** A piece shorter than [`SLIVER`] of the box's diagonal is a
//!   rounding artefact — two crossings of one edge or corner computed a few ulps apart — and
//!   neither starts nor ends a run. Without the rule a ray through an edge spends ~1e-17 in a
//!   neighbouring voxel, which at σ_t = 3e38 blocks all light.
//! - **The index never leaves the lattice.** A walk ends at the first plane that leaves the grid,
//!   evaluated by the walk's own expression, so the voxel index can never step outside it (the
//!   argument is spelt out at [`start_voxel_walk`]).

use super::{Tracer, VoxelStore};

/// Pieces of a walk shorter than this fraction of the grid's diagonal count nothing: 2⁻⁴⁹,
/// sixteen units in the last place of any time inside the box — above the few roundings that
/// separate two computations of one crossing, far below any length a ray spends in a voxel it
/// really crosses (a voxel of a grid a million voxels across is 1e-6 of the diagonal).
pub(super) const SLIVER: f64 = 1.0 / (1u64 << 49) as f64;

/// Per-ray constants of the walks, from the ray's entry into the grid.
pub(super) struct RayFrame {
    /// `+1`, `−1` or `0` per axis.
    pub(super) step: [i64; 3],
    /// Parameter distance between consecutive voxel planes, `h_a / |u_a|`, at most `f64::MAX`
    /// (0 for axes the ray does not cross).
    pub(super) gap: [f64; 3],
    /// When the ray meets the first voxel plane ahead of its entry point, ≥ 0 (+∞ for axes it
    /// does not cross).
    pub(super) base: [f64; 3],
    /// The voxel the ray enters (decided exactly, see `exact::exact_cell`).
    pub(super) cell: [i64; 3],
}

impl RayFrame {
    /// The frame of a ray entering the grid at `origin` (grid coordinates) in voxel `cell`,
    /// moving along the unit `dir` (whose reciprocal is `inv`, ±∞ for zero and subnormal
    /// components). `ahead[a]`, where given, is the distance from the entry point to the first
    /// plane ahead along axis `a`, computed exactly (the entry point is within rounding of a
    /// plane, where the rounded coordinate could put the plane behind it).
    #[inline(always)]
    pub(super) fn new<S: VoxelStore>(
        tracer: &Tracer<S>,
        origin: [f64; 3],
        cell: [i64; 3],
        dir: [f64; 3],
        inv: [f64; 3],
        ahead: [Option<f64>; 3],
    ) -> Self {
        let step: [i64; 3] = std::array::from_fn(|a| {
            if dir[a] > 0.0 {
                1
            } else if dir[a] < 0.0 {
                -1
            } else {
                0
            }
        });
        let mut gap = [0.0; 3];
        let mut base = [f64::INFINITY; 3];
        for a in 0..3 {
            if step[a] == 0 {
                continue;
            }
            // Finite reciprocals where there are; divisions by components so small (subnormal)
            // that theirs overflow.
            let finite = inv[a].is_finite();
            gap[a] = if finite {
                (tracer.h[a] * inv[a].abs()).min(f64::MAX)
            } else {
                (tracer.h[a] / dir[a].abs()).min(f64::MAX)
            };
            let distance = ahead[a].unwrap_or_else(|| {
                let k = if step[a] > 0 { cell[a] + 1 } else { cell[a] };
                (k as f64 * tracer.h[a] - origin[a]).abs()
            });
            let t = if finite {
                distance * inv[a].abs()
            } else {
                distance / dir[a].abs()
            };
            // `max` also turns a NaN (never expected) into 0.
            base[a] = t.max(0.0);
        }
        Self {
            step,
            gap,
            base,
            cell,
        }
    }

    /// The number of planes of axis `a` (which the ray crosses) at or before time `t0`, at most
    /// `limit`: the count a walk starting at `t0` goes on from.
    #[inline(always)]
    fn planes_before(&self, a: usize, t0: f64, limit: i64) -> i64 {
        let (b, g) = (self.base[a], self.gap[a]);
        if t0 < b || limit == 0 {
            return 0;
        }
        // (t0 − b)/g ≥ 0 here: the cast truncates, which is the floor (or saturates, for huge
        // or infinite quotients, and the clamp below takes over). The quotient is within an ulp
        // or two of the count, which is below 2³¹: one correction either way settles it
        // against the plane times themselves.
        let estimate = ((t0 - b) / g) as i64;
        let m = estimate.saturating_add(1).clamp(0, limit);
        if m > 0 && b + (m - 1) as f64 * g > t0 {
            m - 1
        } else if m < limit && b + m as f64 * g <= t0 {
            m + 1
        } else {
            m
        }
    }

    /// When the ray meets voxel plane `k` (0 ..= resolution) of axis `a`, which it crosses
    /// (`step[a] ≠ 0`) at or after its entry: `base + n·gap` for the `n`-th plane ahead, the
    /// voxel walk's own expression, so the brick walk and the voxel walk agree on every crossing.
    #[inline(always)]
    fn plane_time(&self, a: usize, k: i64) -> f64 {
        let first = if self.step[a] > 0 {
            self.cell[a] + 1
        } else {
            self.cell[a]
        };
        let n = (k - first) * self.step[a];
        self.base[a] + n.max(0) as f64 * self.gap[a]
    }

    /// The cell (of `cell` voxels per axis, within `range`) the ray is in along axis `a` at time
    /// `t0` (after the planes crossed by then), and when it leaves that cell (+∞ for an axis it
    /// does not cross).
    #[inline(always)]
    fn start_cell<S: VoxelStore>(
        &self,
        tracer: &Tracer<S>,
        a: usize,
        t0: f64,
        cell: i64,
        (first, last): (i64, i64),
    ) -> (i64, f64) {
        let s = self.step[a];
        let limit = match s {
            1 => tracer.res[a] - 1 - self.cell[a],
            -1 => self.cell[a],
            _ => return ((self.cell[a] / cell).clamp(first, last), f64::INFINITY),
        };
        let crossed = if t0 > 0.0 {
            self.planes_before(a, t0, limit)
        } else {
            0
        };
        let voxel = self.cell[a] + s * crossed;
        let i = (voxel / cell).clamp(first, last);
        let ahead = if s > 0 { (i + 1) * cell } else { i * cell };
        (i, self.plane_time(a, ahead.min(tracer.res[a])).max(t0))
    }
}

/// Where a voxel walk starts: along axis `a` the ray has crossed `n[a]` planes since its entry
/// and meets the next at `base[a] + n[a]·gap[a]` (`base ∈ [0, +∞]`, `gap ∈ (0, f64::MAX]`; +∞
/// and 0 for axes it does not cross), it starts in voxel `voxel` and stops at `t_end`, the first
/// plane leaving the grid or `t1`.
#[derive(Debug, Clone, Copy)]
pub(super) struct VoxelWalk {
    pub(super) n: [f64; 3],
    pub(super) voxel: [i64; 3],
    pub(super) t_end: f64,
}

/// Sets up the walk over the grid's voxels between `t0` and `t1`: the starting voxel and the
/// planes already crossed on each axis.
///
/// Why the voxel index stays in the grid (the AVX gathers rely on it): axis `a` entered the grid
/// in cell `c₀` with its exit plane `N_a` crossings ahead, met at `E_a = base_a + N_a·gap_a`, and
/// `t_end ≤ min(t1, E_a)` over all axes; the walk starts with `n_a ≤ N_a` planes crossed. Each
/// step moves the one axis with the least next time `τ`, and only while `τ < t_end` (the walk
/// ends at the first `τ ≥ t_end`); so `base_a + n_a·gap_a < E_a`, and since `b + n·g` rounds
/// monotonically in `n`, `n_a < N_a`: the cell entered, `c₀ + (n_a + 1)·step`, is at most the last
/// cell of the grid. No value is NaN (see the module docs), so every comparison means what it
/// says.
#[inline(always)]
pub(super) fn start_voxel_walk<S: VoxelStore>(
    tracer: &Tracer<S>,
    f: &RayFrame,
    t0: f64,
    t1: f64,
) -> VoxelWalk {
    let mut voxel = f.cell;
    let mut n = [0.0f64; 3];
    let mut t_end = t1;
    for a in 0..3 {
        let exit_steps = match f.step[a] {
            1 => tracer.res[a] - 1 - f.cell[a],
            -1 => f.cell[a],
            _ => continue,
        };
        let crossed = if t0 > 0.0 {
            f.planes_before(a, t0, exit_steps)
        } else {
            0
        };
        voxel[a] = f.cell[a] + f.step[a] * crossed;
        n[a] = crossed as f64;
        let t_exit = f.base[a] + exit_steps as f64 * f.gap[a];
        t_end = if t_exit < t_end { t_exit } else { t_end };
    }
    VoxelWalk { n, voxel, t_end }
}

/// Running sums along a ray: the optical depth of finished runs, and the run in progress (its
/// σ_t and where it began).
pub(super) struct Accumulator {
    pub(super) optical_depth: f64,
    pub(super) sigma: f32,
    pub(super) run_start: f64,
    pub(super) visited: u32,
}

impl Default for Accumulator {
    fn default() -> Self {
        Self {
            optical_depth: 0.0,
            sigma: 0.0,
            run_start: 0.0,
            visited: 0,
        }
    }
}

/// Walks the voxels between `t0` and `t1`, adding to `acc`, and ends the run in progress where
/// the walk ends. Returns false once the optical depth has passed the tracer's early-exit depth
/// (counting the run in progress).
///
/// The hot loop of every one-ray trace: the three axes' next plane times come from `b + n·g`, the
/// axis to step is chosen without branches, and the store's cursor moves one voxel per step. It
/// computes exactly what each lane of the SIMD walks computes, step for step, so they agree bit
/// for bit.
pub(super) fn walk_voxels<S: VoxelStore>(
    tracer: &Tracer<S>,
    f: &RayFrame,
    t0: f64,
    t1: f64,
    acc: &mut Accumulator,
) -> bool {
    let stop = tracer.stop_optical_depth;
    let sliver = tracer.sliver;
    let VoxelWalk { n, voxel, t_end } = start_voxel_walk(tracer, f, t0, t1);
    let [bx, by, bz] = f.base;
    let [gx, gy, gz] = f.gap;
    let [mut nx, mut ny, mut nz] = n;
    let store = &tracer.store;
    let mut cursor = store.cursor(voxel, f.step);
    let mut t = t0;
    let mut od = acc.optical_depth;
    let mut run_sigma = acc.sigma;
    let mut run_start = acc.run_start;
    let mut visited = acc.visited;
    // `a < b ? a : b` (one minsd each; no NaN reaches here), as `_mm256_min_pd`.
    let min = |a: f64, b: f64| if a < b { a } else { b };
    let max = |a: f64, b: f64| if a > b { a } else { b };
    let mut going = true;
    let end = loop {
        let tx = bx + nx * gx;
        let ty = by + ny * gy;
        let tz = bz + nz * gz;
        let (le_xy, le_xz, le_yz) = (tx <= ty, tx <= tz, ty <= tz);
        let mx = le_xy & le_xz;
        let my = !le_xy & le_yz;
        let tmin = min(min(tx, ty), tz);
        let end = max(min(tmin, t_end), t);
        let s = store.sigma(&cursor);
        if end - t > sliver && s != run_sigma {
            od += run_sigma as f64 * (t - run_start);
            run_sigma = s;
            run_start = t;
        }
        visited += 1;
        if tmin >= t_end {
            break end;
        }
        if od + run_sigma as f64 * (end - run_start) > stop {
            going = false;
            break end;
        }
        t = end;
        let axis = if mx {
            nx += 1.0;
            0
        } else if my {
            ny += 1.0;
            1
        } else {
            nz += 1.0;
            2
        };
        store.advance(&mut cursor, axis);
    };
    // The run in progress ends with the walk: skipping structures end walks only in empty space
    // or where the ray leaves the grid.
    acc.optical_depth = od + run_sigma as f64 * (end - run_start);
    acc.sigma = 0.0;
    acc.run_start = end;
    acc.visited = visited;
    going && acc.optical_depth <= stop
}

/// Walks the cells of size `cell` voxels (bricks and coarse cells) that the ray crosses between
/// `t0` and `t1`, within the inclusive cell `range`, calling `visit(cell index, t_in, t_out)` in
/// ray order with `t0 ≤ t_in ≤ t_out ≤ t1`; the pieces tile `[t0, t1]`. Stops early when `visit`
/// returns false, and returns false then.
///
/// Its plane times are the voxel walk's ([`RayFrame::plane_time`]), so both walks see each
/// crossing at the same time.
pub(super) fn walk_cells<S: VoxelStore>(
    tracer: &Tracer<S>,
    f: &RayFrame,
    cell: i64,
    range: [(i64, i64); 3],
    t0: f64,
    t1: f64,
    mut visit: impl FnMut([i64; 3], f64, f64) -> bool,
) -> bool {
    let res = tracer.res;
    let mut idx = [0i64; 3];
    let mut t_next = [f64::INFINITY; 3];
    for a in 0..3 {
        (idx[a], t_next[a]) = f.start_cell(tracer, a, t0, cell, range[a]);
    }
    let leave_plane = |a: usize, i: i64| {
        let j = if f.step[a] > 0 { i + 1 } else { i };
        (j * cell).min(res[a])
    };
    let mut t = t0;
    loop {
        let axis = if t_next[0] < t_next[1] {
            if t_next[0] < t_next[2] { 0 } else { 2 }
        } else if t_next[1] < t_next[2] {
            1
        } else {
            2
        };
        let tn = t_next[axis];
        let end = tn.min(t1).max(t);
        if !visit(idx, t, end) {
            return false;
        }
        if tn >= t1 {
            return true;
        }
        t = end;
        idx[axis] += f.step[axis];
        if idx[axis] < range[axis].0 || idx[axis] > range[axis].1 {
            return true;
        }
        t_next[axis] = f.plane_time(axis, leave_plane(axis, idx[axis])).max(t);
    }
}
