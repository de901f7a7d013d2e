//! The voxel walk several rays at a time (x86-64: four per AVX2 vector, eight per AVX-512 vector),
//! each ray over its spans: the whole box, or the stretches where it crosses boxes of occupied
//! bricks (BVH).
//!
//! One ray's walk is a chain of dependent steps (next plane time → smallest → step that axis), so a
//! scalar core spends most of each step waiting on that chain and on σ_t loads that miss the cache.
//! Independent rays in the lanes of one vector do several steps for the price of one chain and
//! keep several loads in flight. A lane that finishes a span goes on with its ray's next span, or
//! is refilled with the next ray at once, so lanes never idle while rays remain, and the results go
//! to each ray's own slot (input order). The driver (refills, results) is shared; only the vector
//! loop differs between the two widths.
//!
//! Every lane computes exactly what the scalar walk computes — the same plane times `b + n·g`
//! (a multiply and an add, not fused), the same comparisons, minima, runs of equal σ_t and order
//! of sums — so the paths agree bit for bit (tested), and the index bound of the scalar walk
//! holds here too: a lane stops at the first plane that leaves the grid, so its voxel index never
//! leaves it (the argument is at `walk::start_voxel_walk`; debug builds, which the tests use,
//! check every gather's index).

// The SIMD kernel: the one place (with the BVH's node test) where voxtau uses `unsafe`, each
// block stating its invariant.
#![allow(unsafe_code)]

use super::skip::Spans;
use super::store::BrickTable;
use super::walk::{RayFrame, VoxelWalk, start_voxel_walk};
use super::{Dense, Tracer, VoxelStore};
use crate::{Ray, Throughput};
use std::arch::x86_64::*;

/// Whether this CPU can run [`trace_spans`] (AVX2 at least).
pub(super) fn available() -> bool {
    is_x86_feature_detected!("avx2")
}

/// Marks a lane without a ray.
const NO_RAY: usize = usize::MAX;

/// The state of `L` lanes while it is being changed in memory (between vector runs): rows of `L`
/// values, 64-byte aligned so both vector widths load them aligned.
#[repr(C, align(64))]
struct Spill<const L: usize> {
    base: [[f64; L]; 3],
    gap: [[f64; L]; 3],
    n: [[f64; L]; 3],
    t: [f64; L],
    t_end: [f64; L],
    od: [f64; L],
    /// The run in progress: its σ_t and where it began.
    run_sigma: [f64; L],
    run_start: [f64; L],
    /// Dense grids: the flat index and its stride per axis (signed by the step).
    voxel: [i64; L],
    stride: [[i64; L]; 3],
    /// Brick tables: the voxel's coordinates plus the phase (`stride` holds the steps).
    at: [[i64; L]; 3],
    ray: [usize; L],
    /// Voxels visited in the lane's finished spans of its ray.
    visited: [u32; L],
    /// Planes crossed when the current span began (the visits are the steps since).
    n_start: [f64; L],
}

impl<const L: usize> Spill<L> {
    fn new() -> Self {
        Self {
            base: [[0.0; L]; 3],
            gap: [[0.0; L]; 3],
            n: [[0.0; L]; 3],
            t: [0.0; L],
            t_end: [0.0; L],
            od: [0.0; L],
            run_sigma: [0.0; L],
            run_start: [0.0; L],
            voxel: [0; L],
            stride: [[0; L]; 3],
            at: [[0; L]; 3],
            ray: [NO_RAY; L],
            visited: [0; L],
            n_start: [0.0; L],
        }
    }

    /// An inert lane: no plane is ever crossed (+∞), its end time is NaN so it never reports done
    /// (`∞ ≥ NaN` is false), its steps have length 0, its run never changes (σ 0, and a piece of
    /// length 0 is no longer than a sliver) and its index stays at voxel 0.
    fn clear_lane(&mut self, l: usize) {
        for a in 0..3 {
            self.base[a][l] = f64::INFINITY;
            self.gap[a][l] = 0.0;
            self.n[a][l] = 0.0;
            self.stride[a][l] = 0;
            self.at[a][l] = 0;
        }
        self.t[l] = 0.0;
        self.t_end[l] = f64::NAN;
        self.od[l] = 0.0;
        self.run_sigma[l] = 0.0;
        self.run_start[l] = 0.0;
        self.voxel[l] = 0;
        self.ray[l] = NO_RAY;
        self.n_start[l] = 0.0;
    }

    /// Starts lane `l` on span `[t0, t1]` of the ray with frame `f`, keeping its optical depth.
    #[inline(always)]
    fn start_span<S: LaneStore>(
        &mut self,
        tracer: &Tracer<S>,
        l: usize,
        f: &RayFrame,
        (t0, t1): (f64, f64),
    ) {
        let VoxelWalk { n, voxel, t_end } = start_voxel_walk(tracer, f, t0, t1);
        for (a, &crossed) in n.iter().enumerate() {
            self.base[a][l] = f.base[a];
            self.gap[a][l] = f.gap[a];
            self.n[a][l] = crossed;
        }
        tracer.store.place(self, l, voxel, f.step);
        self.n_start[l] = n[0] + n[1] + n[2];
        self.t[l] = t0;
        self.t_end[l] = t_end;
        self.run_sigma[l] = 0.0;
        self.run_start[l] = t0;
    }
}

/// How a store's walk keeps its place in the lanes.
trait LaneStore: VoxelStore {
    /// Puts lane `l` at `voxel`, moving by `step` along each axis.
    fn place<const L: usize>(
        &self,
        spill: &mut Spill<L>,
        l: usize,
        voxel: [i64; 3],
        step: [i64; 3],
    );
}

impl LaneStore for Dense<'_> {
    fn place<const L: usize>(
        &self,
        spill: &mut Spill<L>,
        l: usize,
        voxel: [i64; 3],
        step: [i64; 3],
    ) {
        let [nx, ny, _] = self.0.resolution().map(|n| n as i64);
        let axis_stride = [1, nx, nx * ny];
        for a in 0..3 {
            spill.stride[a][l] = step[a] * axis_stride[a];
        }
        spill.voxel[l] = voxel[0] + voxel[1] * axis_stride[1] + voxel[2] * axis_stride[2];
    }
}

impl<T: BrickTable> LaneStore for T {
    fn place<const L: usize>(
        &self,
        spill: &mut Spill<L>,
        l: usize,
        voxel: [i64; 3],
        step: [i64; 3],
    ) {
        let phase = self.phase();
        for a in 0..3 {
            spill.stride[a][l] = step[a];
            spill.at[a][l] = voxel[a] + phase[a] as i64;
        }
    }
}

/// Traces `rays` into `out` in the lanes, if this CPU has AVX2; `false` (and `out` untouched)
/// otherwise. The safe face of [`trace_spans`].
pub(super) fn trace(tracer: &Tracer<Dense<'_>>, rays: &[Ray], out: &mut [Throughput]) -> bool {
    if !available() {
        return false;
    }
    // SAFETY: AVX2 checked just above.
    unsafe {
        if tracer.stop_optical_depth.is_finite() {
            trace_spans::<true>(tracer, rays, out)
        } else {
            trace_spans::<false>(tracer, rays, out)
        }
    }
    true
}

/// [`trace`] on four lanes whatever the CPU, so tests cover both widths; `false` without AVX2.
#[cfg(test)]
pub(super) fn trace_four(tracer: &Tracer<Dense<'_>>, rays: &[Ray], out: &mut [Throughput]) -> bool {
    if !available() {
        return false;
    }
    // SAFETY: AVX2 checked just above.
    unsafe {
        if tracer.stop_optical_depth.is_finite() {
            trace_4::<true>(tracer, rays, out)
        } else {
            trace_4::<false>(tracer, rays, out)
        }
    }
    true
}

/// Traces `rays` through `tracer`'s grid, walking every voxel of each ray's spans
/// ([`DdaTracer::spans`]), and writes each result to the same index of `out`: eight lanes with
/// AVX-512 (measured ~10–20% faster than four), else four with AVX2. `EARLY_EXIT` says whether the
/// tracer stops rays at an optical depth: without it a lane's finish does not wait on its σ_t
/// loads, which the core then overlaps freely (measured ~20% faster).
///
/// # Safety
/// The CPU must have AVX2 ([`available`]).
unsafe fn trace_spans<const EARLY_EXIT: bool>(
    tracer: &Tracer<Dense<'_>>,
    rays: &[Ray],
    out: &mut [Throughput],
) {
    debug_assert_eq!(rays.len(), out.len());
    // SAFETY: the features are checked here, AVX2 by the caller.
    unsafe {
        if is_x86_feature_detected!("avx512f") {
            trace_8::<EARLY_EXIT>(tracer, rays, out)
        } else {
            trace_4::<EARLY_EXIT>(tracer, rays, out)
        }
    }
}

#[target_feature(enable = "avx2")]
fn trace_4<const EARLY_EXIT: bool>(
    tracer: &Tracer<Dense<'_>>,
    rays: &[Ray],
    out: &mut [Throughput],
) {
    let sigma = tracer.store.0.sigma_t();
    let stop = tracer.stop_optical_depth;
    let sliver = tracer.sliver;
    // The closure inherits this function's target features.
    drive::<4, _>(tracer, rays, out, |spill| {
        walk_4::<EARLY_EXIT>(spill, sigma, stop, sliver)
    });
}

#[target_feature(enable = "avx512f")]
fn trace_8<const EARLY_EXIT: bool>(
    tracer: &Tracer<Dense<'_>>,
    rays: &[Ray],
    out: &mut [Throughput],
) {
    let sigma = tracer.store.0.sigma_t();
    let stop = tracer.stop_optical_depth;
    let sliver = tracer.sliver;
    // The closure inherits this function's target features.
    drive::<8, _>(tracer, rays, out, |spill| {
        walk_8::<EARLY_EXIT>(spill, sigma, stop, sliver)
    });
}

/// Feeds `L` lanes with rays and spans, runs `walk` (the vector loop: it returns the mask of lanes
/// that finished their span) and writes results, until every ray is done. Inlined, with its
/// helpers, into each width's entry point, so all of it is compiled for that width's features.
#[inline(always)]
fn drive<const L: usize, S: LaneStore>(
    tracer: &Tracer<S>,
    rays: &[Ray],
    out: &mut [Throughput],
    mut walk: impl FnMut(&mut Spill<L>) -> u32,
) {
    let mut lanes = Lanes::<L> {
        spill: Spill::new(),
        frames: std::array::from_fn(|_| None),
        spans: [Spans::new(); L],
        next_span: [0; L],
        next_ray: 0,
        live: 0,
    };
    for l in 0..L {
        lanes.refill(tracer, rays, out, l);
    }
    let stop = tracer.stop_optical_depth;
    while lanes.live > 0 {
        let done = walk(&mut lanes.spill);
        for l in 0..L {
            if done & (1 << l) == 0 {
                continue;
            }
            let spill = &mut lanes.spill;
            // Every step but the last advanced exactly one axis, and the last one too (its
            // advance is discarded), so the voxels visited are the steps since the span began.
            spill.visited[l] +=
                (spill.n[0][l] + spill.n[1][l] + spill.n[2][l] - spill.n_start[l]) as u32;
            // The run in progress ends with the span, as in the one-ray walk.
            let od = spill.od[l] + spill.run_sigma[l] * (spill.t[l] - spill.run_start[l]);
            spill.od[l] = od;
            let next = lanes.next_span[l];
            if od <= stop
                && next < lanes.spans[l].len
                && let Some(f) = &lanes.frames[l]
            {
                spill.start_span(tracer, l, f, lanes.spans[l].list[next]);
                lanes.next_span[l] += 1;
                continue;
            }
            out[spill.ray[l]] = Throughput {
                tau: (-od).exp(),
                optical_depth: od,
                occluded: od > 0.0,
                voxels_visited: spill.visited[l],
            };
            lanes.live -= 1;
            lanes.refill(tracer, rays, out, l);
        }
    }
}

/// The lanes and, per lane, its ray's frame, spans and next span to walk.
struct Lanes<const L: usize> {
    spill: Spill<L>,
    frames: [Option<RayFrame>; L],
    spans: [Spans; L],
    next_span: [usize; L],
    /// The next ray of the batch to load.
    next_ray: usize,
    /// Lanes holding a ray.
    live: usize,
}

impl<const L: usize> Lanes<L> {
    /// Loads the next ray with something to walk into lane `l` (the others are answered on the
    /// spot), or clears the lane when none is left.
    #[inline(always)]
    fn refill<S: LaneStore>(
        &mut self,
        tracer: &Tracer<S>,
        rays: &[Ray],
        out: &mut [Throughput],
        l: usize,
    ) {
        while self.next_ray < rays.len() {
            let id = self.next_ray;
            self.next_ray += 1;
            let Some(frame) = tracer.spans(&rays[id], &mut self.spans[l]) else {
                out[id] = Throughput::CLEAR;
                continue;
            };
            let f = self.frames[l].insert(frame);
            self.spill.start_span(tracer, l, f, self.spans[l].list[0]);
            self.next_span[l] = 1;
            self.spill.od[l] = 0.0;
            self.spill.visited[l] = 0;
            self.spill.ray[l] = id;
            self.live += 1;
            return;
        }
        self.spill.clear_lane(l);
    }
}

/// The vector loop, four lanes: steps every lane until one finishes its span (or passes `stop`
/// with `EARLY_EXIT`), stores the state back and returns the finished lanes' mask.
#[target_feature(enable = "avx2")]
fn walk_4<const EARLY_EXIT: bool>(
    spill: &mut Spill<4>,
    sigma: &[f32],
    stop: f64,
    sliver: f64,
) -> u32 {
    let one = _mm256_set1_pd(1.0);
    let all = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    let stop_v = _mm256_set1_pd(stop);
    let sliver = _mm256_set1_pd(sliver);
    // SAFETY: every row of `Spill` is 32 bytes at a 32-byte boundary (the struct is 64-byte
    // aligned, rows are whole multiples of 32 bytes), so aligned 256-bit loads are in bounds.
    let load = |p: &[f64; 4]| unsafe { _mm256_load_pd(p.as_ptr()) };
    // SAFETY: as for `load`.
    let load_i = |p: &[i64; 4]| unsafe { _mm256_load_si256(p.as_ptr().cast()) };
    let [bx, by, bz] = spill.base.each_ref().map(load);
    let [gx, gy, gz] = spill.gap.each_ref().map(load);
    let [mut nx, mut ny, mut nz] = spill.n.each_ref().map(load);
    let [sx, sy, sz] = spill.stride.each_ref().map(load_i);
    let mut t = load(&spill.t);
    let t_end = load(&spill.t_end);
    let mut od = load(&spill.od);
    let mut run_sigma = load(&spill.run_sigma);
    let mut run_start = load(&spill.run_start);
    let mut voxel = load_i(&spill.voxel);
    let done = loop {
        let tx = _mm256_add_pd(_mm256_mul_pd(nx, gx), bx);
        let ty = _mm256_add_pd(_mm256_mul_pd(ny, gy), by);
        let tz = _mm256_add_pd(_mm256_mul_pd(nz, gz), bz);
        let le_xy = _mm256_cmp_pd::<_CMP_LE_OQ>(tx, ty);
        let le_xz = _mm256_cmp_pd::<_CMP_LE_OQ>(tx, tz);
        let le_yz = _mm256_cmp_pd::<_CMP_LE_OQ>(ty, tz);
        let mx = _mm256_and_pd(le_xy, le_xz);
        let my = _mm256_andnot_pd(le_xy, le_yz);
        let mz = _mm256_andnot_pd(_mm256_or_pd(mx, my), all);
        // `_mm256_min_pd(a, b)` is `a < b ? a : b`, as the scalar walk's select.
        let tmin = _mm256_min_pd(_mm256_min_pd(tx, ty), tz);
        let end = _mm256_max_pd(_mm256_min_pd(tmin, t_end), t);
        if cfg!(debug_assertions) {
            check_gather_index(voxel_lanes_4(voxel), sigma.len());
        }
        // SAFETY: every live lane's index lies in the grid (`start_voxel_walk` spells out why);
        // an inert lane's is 0.
        let s = _mm256_cvtps_pd(f32_lanes(unsafe { load_4(sigma, voxel_lanes_4(voxel)) }));
        // A piece longer than a sliver in a voxel of another σ_t ends the run (see `walk.rs`);
        // elsewhere `od + 0`, which is `od`. The comparison is unordered, as the scalar walk's
        // `!=`: a NaN voxel (a cache's poison) is another σ_t, and reaches the optical depth.
        let length = _mm256_sub_pd(end, t);
        let change = _mm256_and_pd(
            _mm256_cmp_pd::<_CMP_GT_OQ>(length, sliver),
            _mm256_cmp_pd::<_CMP_NEQ_UQ>(s, run_sigma),
        );
        let term = _mm256_mul_pd(run_sigma, _mm256_sub_pd(t, run_start));
        od = _mm256_add_pd(od, _mm256_and_pd(term, change));
        run_sigma = _mm256_blendv_pd(run_sigma, s, change);
        run_start = _mm256_blendv_pd(run_start, t, change);
        let mut done = _mm256_cmp_pd::<_CMP_GE_OQ>(tmin, t_end);
        if EARLY_EXIT {
            let pending = _mm256_mul_pd(run_sigma, _mm256_sub_pd(end, run_start));
            done = _mm256_or_pd(
                done,
                _mm256_cmp_pd::<_CMP_GT_OQ>(_mm256_add_pd(od, pending), stop_v),
            );
        }
        t = end;
        nx = _mm256_add_pd(nx, _mm256_and_pd(mx, one));
        ny = _mm256_add_pd(ny, _mm256_and_pd(my, one));
        nz = _mm256_add_pd(nz, _mm256_and_pd(mz, one));
        let step = _mm256_or_si256(
            _mm256_or_si256(
                _mm256_and_si256(_mm256_castpd_si256(mx), sx),
                _mm256_and_si256(_mm256_castpd_si256(my), sy),
            ),
            _mm256_and_si256(_mm256_castpd_si256(mz), sz),
        );
        voxel = _mm256_add_epi64(voxel, step);
        let done = _mm256_movemask_pd(done);
        if done != 0 {
            break done as u32;
        }
    };
    // SAFETY: as for the loads.
    unsafe {
        for (dst, v) in spill.n.iter_mut().zip([nx, ny, nz]) {
            _mm256_store_pd(dst.as_mut_ptr(), v);
        }
        _mm256_store_pd(spill.t.as_mut_ptr(), t);
        _mm256_store_pd(spill.od.as_mut_ptr(), od);
        _mm256_store_pd(spill.run_sigma.as_mut_ptr(), run_sigma);
        _mm256_store_pd(spill.run_start.as_mut_ptr(), run_start);
        _mm256_store_si256(spill.voxel.as_mut_ptr().cast(), voxel);
    }
    done
}

/// [`walk_4`] with eight lanes, the axis choice in mask registers.
#[target_feature(enable = "avx512f")]
fn walk_8<const EARLY_EXIT: bool>(
    spill: &mut Spill<8>,
    sigma: &[f32],
    stop: f64,
    sliver: f64,
) -> u32 {
    let one = _mm512_set1_pd(1.0);
    let stop_v = _mm512_set1_pd(stop);
    let sliver = _mm512_set1_pd(sliver);
    // SAFETY: every row of `Spill` is 64 bytes at a 64-byte boundary (the struct is 64-byte
    // aligned), so aligned 512-bit loads are in bounds.
    let load = |p: &[f64; 8]| unsafe { _mm512_load_pd(p.as_ptr()) };
    // SAFETY: as for `load`.
    let load_i = |p: &[i64; 8]| unsafe { _mm512_load_epi64(p.as_ptr()) };
    let [bx, by, bz] = spill.base.each_ref().map(load);
    let [gx, gy, gz] = spill.gap.each_ref().map(load);
    let [mut nx, mut ny, mut nz] = spill.n.each_ref().map(load);
    let [sx, sy, sz] = spill.stride.each_ref().map(load_i);
    let mut t = load(&spill.t);
    let t_end = load(&spill.t_end);
    let mut od = load(&spill.od);
    let mut run_sigma = load(&spill.run_sigma);
    let mut run_start = load(&spill.run_start);
    let mut voxel = load_i(&spill.voxel);
    let done = loop {
        let tx = _mm512_add_pd(_mm512_mul_pd(nx, gx), bx);
        let ty = _mm512_add_pd(_mm512_mul_pd(ny, gy), by);
        let tz = _mm512_add_pd(_mm512_mul_pd(nz, gz), bz);
        let le_xy = _mm512_cmp_pd_mask::<_CMP_LE_OQ>(tx, ty);
        let le_xz = _mm512_cmp_pd_mask::<_CMP_LE_OQ>(tx, tz);
        let le_yz = _mm512_cmp_pd_mask::<_CMP_LE_OQ>(ty, tz);
        let mx = le_xy & le_xz;
        let my = !le_xy & le_yz;
        let mz = !(mx | my);
        // `_mm512_min_pd(a, b)` is `a < b ? a : b`, as the scalar walk's select.
        let tmin = _mm512_min_pd(_mm512_min_pd(tx, ty), tz);
        let end = _mm512_max_pd(_mm512_min_pd(tmin, t_end), t);
        if cfg!(debug_assertions) {
            check_gather_index(voxel_lanes_8(voxel), sigma.len());
        }
        // SAFETY: every live lane's index lies in the grid (`start_voxel_walk` spells out why);
        // an inert lane's is 0.
        let s = _mm512_cvtps_pd(unsafe { _mm512_i64gather_ps::<4>(voxel, sigma.as_ptr()) });
        // A piece longer than a sliver in a voxel of another σ_t ends the run (see `walk.rs`);
        // unordered, so a NaN voxel does too.
        let length = _mm512_sub_pd(end, t);
        let change = _mm512_cmp_pd_mask::<_CMP_GT_OQ>(length, sliver)
            & _mm512_cmp_pd_mask::<_CMP_NEQ_UQ>(s, run_sigma);
        let term = _mm512_mul_pd(run_sigma, _mm512_sub_pd(t, run_start));
        od = _mm512_mask_add_pd(od, change, od, term);
        run_sigma = _mm512_mask_mov_pd(run_sigma, change, s);
        run_start = _mm512_mask_mov_pd(run_start, change, t);
        let mut done = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(tmin, t_end);
        if EARLY_EXIT {
            let pending = _mm512_mul_pd(run_sigma, _mm512_sub_pd(end, run_start));
            done |= _mm512_cmp_pd_mask::<_CMP_GT_OQ>(_mm512_add_pd(od, pending), stop_v);
        }
        t = end;
        nx = _mm512_mask_add_pd(nx, mx, nx, one);
        ny = _mm512_mask_add_pd(ny, my, ny, one);
        nz = _mm512_mask_add_pd(nz, mz, nz, one);
        voxel = _mm512_mask_add_epi64(voxel, mx, voxel, sx);
        voxel = _mm512_mask_add_epi64(voxel, my, voxel, sy);
        voxel = _mm512_mask_add_epi64(voxel, mz, voxel, sz);
        if done != 0 {
            break done as u32;
        }
    };
    // SAFETY: as for the loads.
    unsafe {
        for (dst, v) in spill.n.iter_mut().zip([nx, ny, nz]) {
            _mm512_store_pd(dst.as_mut_ptr(), v);
        }
        _mm512_store_pd(spill.t.as_mut_ptr(), t);
        _mm512_store_pd(spill.od.as_mut_ptr(), od);
        _mm512_store_pd(spill.run_sigma.as_mut_ptr(), run_sigma);
        _mm512_store_pd(spill.run_start.as_mut_ptr(), run_start);
        _mm512_store_epi64(spill.voxel.as_mut_ptr(), voxel);
    }
    done
}

/// Traces `rays` through a brick table into `out` in four AVX2 lanes, if this CPU has AVX2;
/// `false` (and `out` untouched) otherwise.
pub(super) fn trace_bricks<T: BrickTable>(
    tracer: &Tracer<T>,
    rays: &[Ray],
    out: &mut [Throughput],
) -> bool {
    if !available() {
        return false;
    }
    // SAFETY: AVX2 checked just above.
    unsafe {
        if tracer.stop_optical_depth.is_finite() {
            trace_bricks_4::<true, T>(tracer, rays, out)
        } else {
            trace_bricks_4::<false, T>(tracer, rays, out)
        }
    }
    true
}

/// The brick table as the lanes read it.
struct TableView<'a> {
    table: &'a [u32],
    pool: &'a [f32],
    /// Bricks along x, and along x times along y.
    row: i64,
    slab: i64,
}

#[target_feature(enable = "avx2")]
fn trace_bricks_4<const EARLY_EXIT: bool, T: BrickTable>(
    tracer: &Tracer<T>,
    rays: &[Ray],
    out: &mut [Throughput],
) {
    let [nx, ny, _] = tracer.store.bricks_per_axis().map(|n| n as i64);
    let view = TableView {
        table: tracer.store.table(),
        pool: tracer.store.pool(),
        row: nx,
        slab: nx * ny,
    };
    let stop = tracer.stop_optical_depth;
    let sliver = tracer.sliver;
    // The closure inherits this function's target features.
    drive::<4, T>(tracer, rays, out, |spill| {
        walk_bricks_4::<EARLY_EXIT>(spill, &view, stop, sliver)
    });
}

/// [`walk_4`] over a brick table: the same times, runs and steps, with each voxel read through
/// its brick's slot (two gathers) from the lane's coordinates.
#[target_feature(enable = "avx2")]
fn walk_bricks_4<const EARLY_EXIT: bool>(
    spill: &mut Spill<4>,
    view: &TableView<'_>,
    stop: f64,
    sliver: f64,
) -> u32 {
    let one = _mm256_set1_pd(1.0);
    let all = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    let stop_v = _mm256_set1_pd(stop);
    let sliver = _mm256_set1_pd(sliver);
    let seven = _mm256_set1_epi64x(7);
    let row = _mm256_set1_epi64x(view.row);
    let slab = _mm256_set1_epi64x(view.slab);
    // SAFETY: every row of `Spill` is 32 bytes at a 32-byte boundary (the struct is 64-byte
    // aligned, rows are whole multiples of 32 bytes), so aligned 256-bit loads are in bounds.
    let load = |p: &[f64; 4]| unsafe { _mm256_load_pd(p.as_ptr()) };
    // SAFETY: as for `load`.
    let load_i = |p: &[i64; 4]| unsafe { _mm256_load_si256(p.as_ptr().cast()) };
    let [bx, by, bz] = spill.base.each_ref().map(load);
    let [gx, gy, gz] = spill.gap.each_ref().map(load);
    let [mut nx, mut ny, mut nz] = spill.n.each_ref().map(load);
    let [sx, sy, sz] = spill.stride.each_ref().map(load_i);
    let [mut ax, mut ay, mut az] = spill.at.each_ref().map(load_i);
    let mut t = load(&spill.t);
    let t_end = load(&spill.t_end);
    let mut od = load(&spill.od);
    let mut run_sigma = load(&spill.run_sigma);
    let mut run_start = load(&spill.run_start);
    let done = loop {
        let tx = _mm256_add_pd(_mm256_mul_pd(nx, gx), bx);
        let ty = _mm256_add_pd(_mm256_mul_pd(ny, gy), by);
        let tz = _mm256_add_pd(_mm256_mul_pd(nz, gz), bz);
        let le_xy = _mm256_cmp_pd::<_CMP_LE_OQ>(tx, ty);
        let le_xz = _mm256_cmp_pd::<_CMP_LE_OQ>(tx, tz);
        let le_yz = _mm256_cmp_pd::<_CMP_LE_OQ>(ty, tz);
        let mx = _mm256_and_pd(le_xy, le_xz);
        let my = _mm256_andnot_pd(le_xy, le_yz);
        let mz = _mm256_andnot_pd(_mm256_or_pd(mx, my), all);
        let tmin = _mm256_min_pd(_mm256_min_pd(tx, ty), tz);
        let end = _mm256_max_pd(_mm256_min_pd(tmin, t_end), t);
        // The brick (z/8·slab + y/8·row + x/8; coordinates are ≥ 0 and below 2³², so the
        // 32-bit multiplies are exact) and the voxel in it.
        let brick = _mm256_add_epi64(
            _mm256_add_epi64(
                _mm256_mul_epu32(_mm256_srli_epi64::<3>(az), slab),
                _mm256_mul_epu32(_mm256_srli_epi64::<3>(ay), row),
            ),
            _mm256_srli_epi64::<3>(ax),
        );
        let local = _mm256_or_si256(
            _mm256_or_si256(
                _mm256_slli_epi64::<6>(_mm256_and_si256(az, seven)),
                _mm256_slli_epi64::<3>(_mm256_and_si256(ay, seven)),
            ),
            _mm256_and_si256(ax, seven),
        );
        if cfg!(debug_assertions) {
            check_gather_index(voxel_lanes_4(brick), view.table.len());
        }
        let slot = {
            // SAFETY: every live lane's voxel lies in the grid (`start_voxel_walk` spells out
            // why), so its brick lies in the lattice the table covers; an inert lane's is brick 0.
            let [a, b, c, d] = unsafe { load_4(view.table, voxel_lanes_4(brick)) };
            _mm_set_epi32(d as i32, c as i32, b as i32, a as i32)
        };
        let index = _mm256_or_si256(_mm256_slli_epi64::<9>(_mm256_cvtepu32_epi64(slot)), local);
        if cfg!(debug_assertions) {
            check_gather_index(voxel_lanes_4(index), view.pool.len());
        }
        // SAFETY: a slot in the table is a whole brick of the pool (`BrickTable::table`), and
        // `local` is below 512.
        let s = _mm256_cvtps_pd(f32_lanes(unsafe {
            load_4(view.pool, voxel_lanes_4(index))
        }));
        // As in the dense walk: the unordered `!=` makes a NaN voxel (the poison of a brick
        // the cache has not loaded) end the run, so it reaches the optical depth.
        let length = _mm256_sub_pd(end, t);
        let change = _mm256_and_pd(
            _mm256_cmp_pd::<_CMP_GT_OQ>(length, sliver),
            _mm256_cmp_pd::<_CMP_NEQ_UQ>(s, run_sigma),
        );
        let term = _mm256_mul_pd(run_sigma, _mm256_sub_pd(t, run_start));
        od = _mm256_add_pd(od, _mm256_and_pd(term, change));
        run_sigma = _mm256_blendv_pd(run_sigma, s, change);
        run_start = _mm256_blendv_pd(run_start, t, change);
        let mut done = _mm256_cmp_pd::<_CMP_GE_OQ>(tmin, t_end);
        if EARLY_EXIT {
            let pending = _mm256_mul_pd(run_sigma, _mm256_sub_pd(end, run_start));
            done = _mm256_or_pd(
                done,
                _mm256_cmp_pd::<_CMP_GT_OQ>(_mm256_add_pd(od, pending), stop_v),
            );
        }
        t = end;
        nx = _mm256_add_pd(nx, _mm256_and_pd(mx, one));
        ny = _mm256_add_pd(ny, _mm256_and_pd(my, one));
        nz = _mm256_add_pd(nz, _mm256_and_pd(mz, one));
        ax = _mm256_add_epi64(ax, _mm256_and_si256(_mm256_castpd_si256(mx), sx));
        ay = _mm256_add_epi64(ay, _mm256_and_si256(_mm256_castpd_si256(my), sy));
        az = _mm256_add_epi64(az, _mm256_and_si256(_mm256_castpd_si256(mz), sz));
        let done = _mm256_movemask_pd(done);
        if done != 0 {
            break done as u32;
        }
    };
    // SAFETY: as for the loads.
    unsafe {
        for (dst, v) in spill.n.iter_mut().zip([nx, ny, nz]) {
            _mm256_store_pd(dst.as_mut_ptr(), v);
        }
        for (dst, v) in spill.at.iter_mut().zip([ax, ay, az]) {
            _mm256_store_si256(dst.as_mut_ptr().cast(), v);
        }
        _mm256_store_pd(spill.t.as_mut_ptr(), t);
        _mm256_store_pd(spill.od.as_mut_ptr(), od);
        _mm256_store_pd(spill.run_sigma.as_mut_ptr(), run_sigma);
        _mm256_store_pd(spill.run_start.as_mut_ptr(), run_start);
    }
    done
}

/// The four values at the indices `lanes` of `values`, read one by one: on the AVX2 CPUs this
/// runs on (AMD Zen 2), four loads beat a four-lane gather, which is microcoded there
/// (`BENCHMARKS.md`, the exact tracer).
///
/// # Safety
/// Every lane must be an index into `values`.
#[inline(always)]
unsafe fn load_4<T: Copy>(values: &[T], lanes: [i64; 4]) -> [T; 4] {
    // SAFETY: the caller's contract: each index is in bounds.
    lanes.map(|i| unsafe { *values.get_unchecked(i as usize) })
}

/// Four floats as a vector, lane `i` from `values[i]`.
#[target_feature(enable = "avx2")]
fn f32_lanes([a, b, c, d]: [f32; 4]) -> __m128 {
    _mm_set_ps(d, c, b, a)
}

/// The four lanes of an index vector.
#[target_feature(enable = "avx2")]
fn voxel_lanes_4(v: __m256i) -> [i64; 4] {
    let mut lanes = [0i64; 4];
    // SAFETY: an unaligned store of 32 bytes into a 32-byte array.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr().cast(), v) };
    lanes
}

/// The eight lanes of an index vector.
#[target_feature(enable = "avx512f")]
fn voxel_lanes_8(v: __m512i) -> [i64; 8] {
    let mut lanes = [0i64; 8];
    // SAFETY: an unaligned store of 64 bytes into a 64-byte array.
    unsafe { _mm512_storeu_epi64(lanes.as_mut_ptr(), v) };
    lanes
}

/// The gathers' invariant, checked in debug builds (the tests): every lane's index lies in the
/// grid.
fn check_gather_index<const L: usize>(lanes: [i64; L], len: usize) {
    for (l, &i) in lanes.iter().enumerate() {
        assert!(
            i >= 0 && (i as u64) < len as u64,
            "lane {l} would gather voxel {i} of {len}"
        );
    }
}
