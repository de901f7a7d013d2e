//! The voxel walk and the brick walk: where a ray crosses the planes of a lattice, and what it
//! collects in between.
//!
//! Every plane time is derived from one expression, `(lo + k·h − o) / u` — the plane's coordinate
//! minus the origin's, divided by the direction component — so it is correctly rounded, never NaN,
//! and two axes that a ray crosses at the same point (an edge or a corner) get the same time
//! wherever the division does. The voxel walk then steps on with `b + n·g` (first crossing `b`,
//! spacing `g`, a multiply and an add per step, no error build-up).
//!
//! Robustness comes from three rules, each tested:
//! - **No NaN, no infinity where it would poison a sum.** The first crossing is clamped to the start
//!   of the walk, `b ∈ [t0, +∞]`; the spacing `h / |u|` is clamped to `f64::MAX`, so a direction
//!   component too small to cross a second plane (a subnormal, say) gives `b + n·g ∈ [t0, +∞]` for
//!   every `n`, with no `0·∞` or `∞ − ∞`.
//! - **Slivers count nothing.** A piece of a walk shorter than [`SLIVER`] times the walk's end is
//!   a rounding artefact — two crossings of one edge or corner computed a few ulps apart, or a
//!   span cut a few ulps from a voxel plane — and adds no optical depth. Without the rule a ray
//!   through an edge spends ~1e-17 in a neighbouring voxel, which at σ_t = 3e38 blocks all light,
//!   and where a walk starts (the box, a BVH span, a brick run) would change the answer. For the
//!   same reason the start cell is the cell the ray is in just after `t0·(1 + SLIVER)`, found from
//!   the same plane times as the rest of the walk.
//! - **The index never leaves its range.** A walk ends at the first plane that leaves its cell
//!   range, evaluated by the walk's own expression, so the voxel index can never step outside it
//!   (the argument is spelt out at [`start_voxel_walk`]).

use super::DdaTracer;
use crate::Ray;
use glam::DVec3;

/// Pieces of a walk shorter than this fraction of its end time count nothing: 2⁻⁴⁹, sixteen
/// units in the last place — above the few roundings that separate two computations of one
/// crossing, far below any length a ray spends in a voxel it really crosses (a voxel of 1 seen
/// from 1e6 away is a relative 1e-6).
pub(super) const SLIVER: f64 = 1.0 / (1u64 << 49) as f64;

/// Per-ray constants of the walks.
pub(super) struct RayFrame {
    /// `+1`, `−1` or `0` per axis.
    pub(super) step: [i64; 3],
    /// Parameter distance between consecutive voxel planes, `h_a / |u_a|`, at most `f64::MAX`
    /// (0 for axes the ray does not cross).
    pub(super) gap: [f64; 3],
    pub(super) origin: [f64; 3],
    pub(super) dir: [f64; 3],
    /// `1 / dir`, where that is finite (0 elsewhere: see [`RayFrame::plane_time`]).
    inv: [f64; 3],
}

impl RayFrame {
    /// The frame of `ray`, whose direction's reciprocal (±∞ for zero and subnormal components)
    /// is `inv`.
    #[inline(always)]
    pub(super) fn new(tracer: &DdaTracer<'_>, ray: &Ray, inv: DVec3) -> Self {
        let o = ray.origin();
        let u = ray.direction();
        // Finite reciprocals, or 0 where a component is too small to have one.
        let inv = inv.to_array().map(|r| if r.is_finite() { r } else { 0.0 });
        Self {
            step: std::array::from_fn(|a| {
                if u[a] > 0.0 {
                    1
                } else if u[a] < 0.0 {
                    -1
                } else {
                    0
                }
            }),
            gap: std::array::from_fn(|a| {
                if u[a] == 0.0 {
                    0.0
                } else if inv[a] != 0.0 {
                    (tracer.h[a] * inv[a].abs()).min(f64::MAX)
                } else {
                    (tracer.h[a] / u[a].abs()).min(f64::MAX)
                }
            }),
            origin: o.to_array(),
            dir: u.to_array(),
            inv,
        }
    }

    /// When the ray meets voxel plane `k` (0 ..= resolution) of axis `a`, which it must cross
    /// (`step[a] ≠ 0`): the coordinate difference times the reciprocal of the direction, or
    /// divided by a component so small (subnormal) that its reciprocal overflows; ±∞ when the
    /// time overflows, never NaN.
    #[inline(always)]
    pub(super) fn plane_time(&self, tracer: &DdaTracer<'_>, a: usize, k: i64) -> f64 {
        let distance = tracer.lo[a] + k as f64 * tracer.h[a] - self.origin[a];
        if self.inv[a] != 0.0 {
            distance * self.inv[a]
        } else {
            distance / self.dir[a]
        }
    }

    /// The cell (of `cell` voxels per axis, within the inclusive `range`) the ray is in along axis
    /// `a` just after time `t0·(1 + SLIVER)`, and the time it leaves that cell (≥ `t0`, +∞ for an
    /// axis it does not cross). Starts from the position at `t0`, then corrects by one cell either
    /// way where the plane times disagree with the rounded position.
    #[inline(always)]
    fn start_cell(
        &self,
        tracer: &DdaTracer<'_>,
        a: usize,
        t0: f64,
        cell: i64,
        (first, last): (i64, i64),
    ) -> (i64, f64) {
        let res = tracer.res[a];
        let x = (self.origin[a] + self.dir[a] * t0 - tracer.lo[a]) * tracer.inv_h[a];
        let x = if cell == 1 { x } else { x / cell as f64 };
        let s = self.step[a];
        let mut i = cell_index(x, s, first, last);
        if s == 0 {
            return (i, f64::INFINITY);
        }
        // Cell i lies between voxel planes `i·cell` and `(i+1)·cell` (capped at the far face); it
        // is entered through the one behind and left through the one ahead.
        let plane = |j: i64| (j * cell).min(res);
        let ahead = |i: i64| plane(if s > 0 { i + 1 } else { i });
        let behind = |i: i64| plane(if s > 0 { i } else { i + 1 });
        let left = self.plane_time(tracer, a, ahead(i));
        // Well inside its cell (not within a millionth of a cell of a plane, where rounding of
        // the position and of plane times could disagree, nor clamped into the range), the
        // rounded position is the cell: no correction to look for.
        let fraction = x - i as f64;
        if fraction > 1e-6 && fraction < 1.0 - 1e-6 {
            return (i, left.max(t0));
        }
        let snap = t0 * (1.0 + SLIVER);
        let in_range = |j: i64| j >= first && j <= last;
        let entered = self.plane_time(tracer, a, behind(i));
        let left = if in_range(i - s) && entered > snap {
            i -= s;
            entered
        } else if in_range(i + s) && left <= snap {
            i += s;
            self.plane_time(tracer, a, ahead(i))
        } else {
            left
        };
        (i, left.max(t0))
    }
}

/// The cell holding coordinate `x` (in cells along one axis) for a ray moving with `step` along
/// it — `⌊x⌋`, or `⌈x⌉ − 1` moving backwards, so a point exactly on a plane belongs to the cell
/// the ray moves into — clamped to `lo..=hi` (NaN gives `lo`).
///
/// Rounded with a truncating cast rather than `floor`/`ceil`, which are library calls on baseline
/// x86-64 and showed up at ~10% of sparse traces; `x` is clamped to `[lo − 1, hi + 1]` first, so
/// the cast is exact and the result equals rounding then clamping.
#[inline(always)]
pub(super) fn cell_index(x: f64, step: i64, lo: i64, hi: i64) -> i64 {
    let x = x.max(lo as f64 - 1.0).min(hi as f64 + 1.0);
    let truncated = x as i64;
    let i = if step < 0 {
        truncated + ((truncated as f64) < x) as i64 - 1
    } else {
        truncated - ((truncated as f64) > x) as i64
    };
    i.clamp(lo, hi)
}

/// Where a voxel walk starts: along axis `a` the ray meets its `n`-th plane (n = 0, 1, …) at
/// `base[a] + n·gap[a]` (`base ∈ [t0, +∞]`, `gap ∈ (0, f64::MAX]`; +∞ and 0 for axes it does not
/// cross), it starts in voxel `voxel` and stops at `t_end`, the first plane leaving the range or
/// `t1`; pieces no longer than `sliver` (`SLIVER · t_end`) count nothing.
#[derive(Debug, Clone, Copy)]
pub(super) struct VoxelWalk {
    pub(super) base: [f64; 3],
    pub(super) gap: [f64; 3],
    pub(super) voxel: [i64; 3],
    pub(super) t_end: f64,
    pub(super) sliver: f64,
}

/// Sets up the walk over the voxels of `range` between `t0` and `t1`: the starting voxel and the
/// plane times of each axis.
///
/// Why the voxel index stays in `range` (the AVX gathers rely on it): let axis `a` start in cell
/// `i₀` with its exit plane `steps_a` crossings ahead, met at `E_a = base_a + steps_a·gap_a`, and
/// `t_end ≤ min(t1, E_a)` over all axes. Each step moves the one axis with the least next time
/// `τ`, and only while `τ < t_end` (the walk ends at the first `τ ≥ t_end`); so `base_a +
/// n_a·gap_a < E_a`, and since `b + n·g` rounds monotonically in `n`, `n_a < steps_a`: the cell
/// entered, `i₀ + (n_a + 1)·step`, is at most the last cell of the range. No value is NaN (see
/// the module docs), so every comparison means what it says.
#[inline(always)]
pub(super) fn start_voxel_walk(
    tracer: &DdaTracer<'_>,
    f: &RayFrame,
    t0: f64,
    t1: f64,
    range: [(i64, i64); 3],
) -> VoxelWalk {
    let mut voxel = [0i64; 3];
    let mut base = [f64::INFINITY; 3];
    let mut t_end = t1;
    for a in 0..3 {
        let (i, b) = f.start_cell(tracer, a, t0, 1, range[a]);
        voxel[a] = i;
        base[a] = b;
        let exit_steps = match f.step[a] {
            1 => range[a].1 - i,
            -1 => i - range[a].0,
            _ => continue,
        };
        let t_exit = b + exit_steps as f64 * f.gap[a];
        t_end = if t_exit < t_end { t_exit } else { t_end };
    }
    VoxelWalk {
        base,
        gap: f.gap,
        voxel,
        t_end,
        sliver: t_end * SLIVER,
    }
}

/// Running sums along a ray.
#[derive(Default)]
pub(super) struct Accumulator {
    pub(super) optical_depth: f64,
    pub(super) visited: u32,
}

/// Walks the voxels of `range` between `t0` and `t1`, adding to `acc`. Returns false once the
/// optical depth has passed the tracer's early-exit depth.
///
/// The hot loop of every one-ray trace: the three axes' next plane times come from `b + n·g`, the
/// axis to step is chosen without branches, and the voxel's flat index moves by one stride per
/// step. It computes exactly what each lane of the SIMD walk (`lanes.rs`) computes, step for
/// step, so the two agree bit for bit.
pub(super) fn walk_voxels(
    tracer: &DdaTracer<'_>,
    f: &RayFrame,
    t0: f64,
    t1: f64,
    range: [(i64, i64); 3],
    acc: &mut Accumulator,
) -> bool {
    let stop = tracer.stop_optical_depth;
    let VoxelWalk {
        base,
        gap,
        voxel,
        t_end,
        sliver,
    } = start_voxel_walk(tracer, f, t0, t1, range);
    let [bx, by, bz] = base;
    let [gx, gy, gz] = gap;
    let (mut nx, mut ny, mut nz) = (0.0f64, 0.0f64, 0.0f64);
    let strides = tracer.strides();
    let [sx, sy, sz] = std::array::from_fn(|a| (f.step[a] * strides[a]) as usize);
    let mut index =
        (voxel[0] * strides[0] + voxel[1] * strides[1] + voxel[2] * strides[2]) as usize;
    let sigma = tracer.grid.sigma_t();
    let mut t = t0;
    let mut od = acc.optical_depth;
    let mut visited = acc.visited;
    // `a < b ? a : b` (one minsd each; no NaN reaches here), as `_mm256_min_pd`.
    let min = |a: f64, b: f64| if a < b { a } else { b };
    let max = |a: f64, b: f64| if a > b { a } else { b };
    loop {
        let tx = bx + nx * gx;
        let ty = by + ny * gy;
        let tz = bz + nz * gz;
        let (le_xy, le_xz, le_yz) = (tx <= ty, tx <= tz, ty <= tz);
        let mx = le_xy & le_xz;
        let my = !le_xy & le_yz;
        let mz = !(mx | my);
        let tmin = min(min(tx, ty), tz);
        let end = max(min(tmin, t_end), t);
        let length = end - t;
        if length > sliver {
            od += sigma[index] as f64 * length;
        }
        visited += 1;
        if tmin >= t_end || od > stop {
            break;
        }
        t = end;
        nx += (mx as u8) as f64;
        ny += (my as u8) as f64;
        nz += (mz as u8) as f64;
        index = index.wrapping_add(if mx {
            sx
        } else if my {
            sy
        } else {
            sz
        });
    }
    acc.optical_depth = od;
    acc.visited = visited;
    od <= stop
}

/// Walks the cells of size `cell` voxels (bricks and coarse cells) that the ray crosses between
/// `t0` and `t1`, within the inclusive cell `range`, calling `visit(cell index, t_in, t_out)` in
/// ray order with `t0 ≤ t_in ≤ t_out ≤ t1`; the pieces tile `[t0, t1]`. Stops early when `visit`
/// returns false, and returns false then.
///
/// A plane time is computed afresh (one division) at each step: bricks are few per ray.
pub(super) fn walk_cells(
    tracer: &DdaTracer<'_>,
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
        t_next[axis] = f
            .plane_time(tracer, axis, leave_plane(axis, idx[axis]))
            .max(t);
    }
}
