//! The voxel walk four rays at a time (x86-64 with AVX2), each ray over its spans: the whole box,
//! or the stretches where it crosses boxes of occupied bricks (BVH).
//!
//! One ray's walk is a chain of dependent steps (next plane time → smallest → step that axis), so a
//! scalar core spends most of each step waiting on that chain and on σ_t loads that miss the cache.
//! Four independent rays in the lanes of one vector do four steps for the price of one chain and
//! keep four loads in flight. A lane that finishes a span goes on with its ray's next span, or is
//! refilled with the next ray at once, so lanes never idle while rays remain, and the results go
//! to each ray's own slot (input order).
//!
//! Every lane computes exactly what the scalar walk computes — the same plane times `b + n·g`
//! (a multiply and an add, not fused), the same comparisons, minima and order of sums — so the two
//! paths agree bit for bit (tested), and the index bound of the scalar walk holds here too: a lane
//! stops at the first plane that leaves the grid, so its voxel index never leaves it.

use super::{DdaTracer, RayFrame, Spans, VoxelWalk, start_voxel_walk};
use crate::{Ray, Throughput};
use std::arch::x86_64::*;

/// Whether this CPU can run [`trace_spans`].
pub(super) fn available() -> bool {
    is_x86_feature_detected!("avx2")
}

const LANES: usize = 4;
/// Marks a lane without a ray.
const NO_RAY: usize = usize::MAX;

/// The lanes' state while it is being changed in memory (between vector runs).
#[repr(C, align(32))]
struct Spill {
    base: [[f64; LANES]; 3],
    gap: [[f64; LANES]; 3],
    n: [[f64; LANES]; 3],
    t: [f64; LANES],
    t_end: [f64; LANES],
    od: [f64; LANES],
    voxel: [i64; LANES],
    stride: [[i64; LANES]; 3],
    ray: [usize; LANES],
    /// Voxels visited in the lane's finished spans of its ray.
    visited: [u32; LANES],
}

impl Spill {
    /// An inert lane: no plane is ever crossed (+∞), its end time is NaN so it never reports done
    /// (`∞ ≥ NaN` is false), its steps have length 0 and its index stays at voxel 0.
    fn clear_lane(&mut self, l: usize) {
        for a in 0..3 {
            self.base[a][l] = f64::INFINITY;
            self.gap[a][l] = 0.0;
            self.n[a][l] = 0.0;
            self.stride[a][l] = 0;
        }
        self.t[l] = 0.0;
        self.t_end[l] = f64::NAN;
        self.od[l] = 0.0;
        self.voxel[l] = 0;
        self.ray[l] = NO_RAY;
    }

    /// Starts lane `l` on span `[t0, t1]` of the ray with frame `f`, keeping its optical depth.
    fn start_span(&mut self, tracer: &DdaTracer<'_>, l: usize, f: &RayFrame, (t0, t1): (f64, f64)) {
        let res = tracer.res;
        let full = [(0, res[0] - 1), (0, res[1] - 1), (0, res[2] - 1)];
        let axis_stride = [1, res[0], res[0] * res[1]];
        let VoxelWalk {
            base,
            gap,
            voxel,
            t_end,
        } = start_voxel_walk(tracer, f, t0, t1, full);
        for a in 0..3 {
            self.base[a][l] = base[a];
            self.gap[a][l] = gap[a];
            self.n[a][l] = 0.0;
            self.stride[a][l] = f.step[a] * axis_stride[a];
        }
        self.t[l] = t0;
        self.t_end[l] = t_end;
        self.voxel[l] = voxel[0] + voxel[1] * axis_stride[1] + voxel[2] * axis_stride[2];
    }
}

/// Traces `rays` through `tracer`'s grid, walking every voxel of each ray's spans
/// ([`DdaTracer::spans`]), and writes each result to the same index of `out`. `EARLY_EXIT` says
/// whether the tracer stops rays at an optical depth: without it a lane's finish does not wait on
/// its σ_t loads, which the core then overlaps freely (measured ~20% faster).
#[target_feature(enable = "avx2")]
pub(super) fn trace_spans<const EARLY_EXIT: bool>(
    tracer: &DdaTracer<'_>,
    rays: &[Ray],
    out: &mut [Throughput],
) {
    debug_assert_eq!(rays.len(), out.len());
    let sigma = tracer.grid.sigma_t();
    let stop = tracer.stop_optical_depth;

    let mut spill = Spill {
        base: [[0.0; LANES]; 3],
        gap: [[0.0; LANES]; 3],
        n: [[0.0; LANES]; 3],
        t: [0.0; LANES],
        t_end: [0.0; LANES],
        od: [0.0; LANES],
        voxel: [0; LANES],
        stride: [[0; LANES]; 3],
        ray: [NO_RAY; LANES],
        visited: [0; LANES],
    };
    // Each lane's ray: its frame, its spans and the next span to walk.
    let mut frames: [Option<RayFrame>; LANES] = [None, None, None, None];
    let mut spans = [Spans::new(); LANES];
    let mut next_span = [0usize; LANES];
    let mut next = 0usize;
    let mut live = 0usize;
    // Loads the next ray with something to walk into lane `l` (the others are answered on the
    // spot), or clears the lane when none is left.
    let mut refill = |spill: &mut Spill,
                      frames: &mut [Option<RayFrame>; LANES],
                      spans: &mut [Spans; LANES],
                      next_span: &mut [usize; LANES],
                      l: usize,
                      live: &mut usize,
                      out: &mut [Throughput]| {
        while next < rays.len() {
            let id = next;
            next += 1;
            let ray = &rays[id];
            if !tracer.spans(ray, &mut spans[l]) {
                out[id] = Throughput::CLEAR;
                continue;
            }
            let f = frames[l].insert(tracer.frame(ray));
            spill.start_span(tracer, l, f, spans[l].list[0]);
            next_span[l] = 1;
            spill.od[l] = 0.0;
            spill.visited[l] = 0;
            spill.ray[l] = id;
            *live += 1;
            return;
        }
        spill.clear_lane(l);
    };
    for l in 0..LANES {
        refill(
            &mut spill,
            &mut frames,
            &mut spans,
            &mut next_span,
            l,
            &mut live,
            out,
        );
    }
    if live == 0 {
        return;
    }

    let one = _mm256_set1_pd(1.0);
    let all = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    let stop_v = _mm256_set1_pd(stop);
    // SAFETY (all loads and stores below): `Spill` is 32-byte aligned and each field is a whole
    // number of 32-byte rows.
    let load = |p: &[f64; LANES]| unsafe { _mm256_load_pd(p.as_ptr()) };
    let load_i = |p: &[i64; LANES]| unsafe { _mm256_load_si256(p.as_ptr().cast()) };
    'walk: loop {
        let [bx, by, bz] = spill.base.each_ref().map(load);
        let [gx, gy, gz] = spill.gap.each_ref().map(load);
        let [mut nx, mut ny, mut nz] = spill.n.each_ref().map(load);
        let [sx, sy, sz] = spill.stride.each_ref().map(load_i);
        let mut t = load(&spill.t);
        let t_end = load(&spill.t_end);
        let mut od = load(&spill.od);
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
            // SAFETY: every live lane's index lies in the grid (see the module docs); an inert
            // lane's is 0.
            let s = unsafe { _mm256_i64gather_ps::<4>(sigma.as_ptr(), voxel) };
            od = _mm256_add_pd(od, _mm256_mul_pd(_mm256_cvtps_pd(s), _mm256_sub_pd(end, t)));
            let mut done = _mm256_cmp_pd::<_CMP_GE_OQ>(tmin, t_end);
            if EARLY_EXIT {
                done = _mm256_or_pd(done, _mm256_cmp_pd::<_CMP_GT_OQ>(od, stop_v));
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
                break done;
            }
        };
        // SAFETY: as for the loads.
        unsafe {
            for (dst, v) in spill.n.iter_mut().zip([nx, ny, nz]) {
                _mm256_store_pd(dst.as_mut_ptr(), v);
            }
            _mm256_store_pd(spill.t.as_mut_ptr(), t);
            _mm256_store_pd(spill.od.as_mut_ptr(), od);
            _mm256_store_si256(spill.voxel.as_mut_ptr().cast(), voxel);
        }
        for l in 0..LANES {
            if done & (1 << l) == 0 {
                continue;
            }
            // Every step but the last advanced exactly one axis, and the last one too (its
            // advance is discarded), so the voxels visited are the sum of the counts.
            spill.visited[l] += (spill.n[0][l] + spill.n[1][l] + spill.n[2][l]) as u32;
            let od = spill.od[l];
            if od <= stop
                && next_span[l] < spans[l].len
                && let Some(f) = &frames[l]
            {
                spill.start_span(tracer, l, f, spans[l].list[next_span[l]]);
                next_span[l] += 1;
                continue;
            }
            out[spill.ray[l]] = Throughput {
                tau: (-od).exp(),
                optical_depth: od,
                occluded: od > 0.0,
                voxels_visited: spill.visited[l],
            };
            live -= 1;
            refill(
                &mut spill,
                &mut frames,
                &mut spans,
                &mut next_span,
                l,
                &mut live,
                out,
            );
        }
        if live == 0 {
            break 'walk;
        }
    }
}
