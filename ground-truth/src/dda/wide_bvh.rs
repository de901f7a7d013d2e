//! An eight-wide BVH for one question: which boxes may a ray cross? (all of them, in no order).
//!
//! obvhs builds the tree (its binary PLOC BVH, one box per leaf); this module collapses it to
//! nodes of eight children stored as plain f32 arrays, so one node test is a few vector
//! operations over all eight slabs, with no decompression, no ordering and no early-out logic —
//! the empty-space query needs every hit anyway, and most rays of a sparse scene hit nothing. On
//! the sparse benchmark scene a whole trace took 975 instructions per ray with obvhs's compressed
//! wide BVH traversal and 749 with this one (`BENCHMARKS.md`).
//!
//! The test is conservative: its caller grows the boxes beyond f32 rounding, and axes the ray does
//! not move along get a huge finite reciprocal instead of ±∞ (no `0·∞` NaN), which can only make
//! a slab wider. The caller decides exactly with f64 what a candidate covers.

// The SSE node test is a SIMD kernel: `unsafe` for the intrinsics, each block stating its
// invariant.
#![allow(unsafe_code)]

use arrayvec::ArrayVec;
use obvhs::{BvhBuildParams, aabb::Aabb, bvh2::Bvh2};

const WIDTH: usize = 8;
/// Reciprocal used for direction components of (nearly) zero: finite, so `0 · it` is 0.
const HUGE_RECIPROCAL: f32 = 1e30;

/// Eight child boxes, structure of arrays.
#[repr(C, align(32))]
struct Node {
    lo: [[f32; WIDTH]; 3],
    hi: [[f32; WIDTH]; 3],
    /// An inner child's node index, or a leaf child's first entry in [`WideBvh::primitives`].
    child: [u32; WIDTH],
    /// Primitives of a leaf child; 0 for an inner child.
    count: [u32; WIDTH],
    /// Bit `i` is set when slot `i` holds a child.
    used: u32,
}

/// The collapsed tree; empty when built from no boxes.
pub(super) struct WideBvh {
    nodes: Vec<Node>,
    /// Input box indices, in leaf order.
    primitives: Vec<u32>,
}

/// A ray in the BVH's coordinates: origin, per-axis reciprocal of the direction (clamped, see
/// the module docs) and the largest parameter of interest.
pub(super) struct WideRay {
    origin: [f32; 3],
    inverse: [f32; 3],
    t_max: f32,
}

impl WideRay {
    /// From the direction's reciprocal (±∞ for zero components).
    pub(super) fn new(origin: [f32; 3], reciprocal: [f32; 3], t_max: f32) -> Self {
        let inverse = reciprocal.map(|r| {
            if r.abs() > HUGE_RECIPROCAL {
                HUGE_RECIPROCAL.copysign(r)
            } else {
                r
            }
        });
        Self {
            origin,
            inverse,
            t_max,
        }
    }
}

impl Node {
    /// No children.
    const EMPTY: Node = Node {
        lo: [[0.0; WIDTH]; 3],
        hi: [[0.0; WIDTH]; 3],
        child: [0; WIDTH],
        count: [0; WIDTH],
        used: 0,
    };

    /// Bit `i` set when the ray's parameter range `[0, t_max]` overlaps child `i`'s box: the
    /// slab test, four children per SSE vector (baseline on x86-64; LLVM left the plain loop
    /// scalar, at three times the instructions).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn hits(&self, ray: &WideRay) -> u32 {
        use std::arch::x86_64::*;
        let mut mask = 0u32;
        for half in 0..2 {
            // SAFETY: SSE is part of x86-64; `Node` is 32-byte aligned and every row is a whole
            // number of 16-byte halves, so the aligned loads are in bounds and aligned.
            unsafe {
                let mut near = _mm_setzero_ps();
                let mut far = _mm_set1_ps(ray.t_max);
                for a in 0..3 {
                    let o = _mm_set1_ps(ray.origin[a]);
                    let inv = _mm_set1_ps(ray.inverse[a]);
                    let lo = _mm_load_ps(self.lo[a].as_ptr().add(4 * half));
                    let hi = _mm_load_ps(self.hi[a].as_ptr().add(4 * half));
                    let t0 = _mm_mul_ps(_mm_sub_ps(lo, o), inv);
                    let t1 = _mm_mul_ps(_mm_sub_ps(hi, o), inv);
                    near = _mm_max_ps(near, _mm_min_ps(t0, t1));
                    far = _mm_min_ps(far, _mm_max_ps(t0, t1));
                }
                mask |= (_mm_movemask_ps(_mm_cmple_ps(near, far)) as u32) << (4 * half);
            }
        }
        mask & self.used
    }

    /// The same test, one child at a time.
    #[cfg(not(target_arch = "x86_64"))]
    #[inline(always)]
    fn hits(&self, ray: &WideRay) -> u32 {
        let mut mask = 0u32;
        for i in 0..WIDTH {
            mask |= (slab_test(
                std::array::from_fn(|a| self.lo[a][i]),
                std::array::from_fn(|a| self.hi[a][i]),
                ray,
            ) as u32)
                << i;
        }
        mask & self.used
    }
}

/// Whether the ray's parameter range `[0, t_max]` overlaps the box `lo..hi`; `min`/`max` as
/// `a < b ? a : b` and `a > b ? a : b`, the SSE instructions' definition.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn slab_test(lo: [f32; 3], hi: [f32; 3], ray: &WideRay) -> bool {
    let min = |a: f32, b: f32| if a < b { a } else { b };
    let max = |a: f32, b: f32| if a > b { a } else { b };
    let (mut near, mut far) = (0.0f32, ray.t_max);
    for a in 0..3 {
        let t0 = (lo[a] - ray.origin[a]) * ray.inverse[a];
        let t1 = (hi[a] - ray.origin[a]) * ray.inverse[a];
        near = max(near, min(t0, t1));
        far = min(far, max(t0, t1));
    }
    near <= far
}

impl WideBvh {
    /// The tree over `boxes` (primitive `i` is `boxes[i]`).
    pub(super) fn build(boxes: &[Aabb]) -> Self {
        let mut bvh = WideBvh {
            nodes: Vec::new(),
            primitives: Vec::new(),
        };
        if boxes.is_empty() {
            return bvh;
        }
        let params = BvhBuildParams {
            max_prims_per_leaf: 1,
            ..BvhBuildParams::fast_build()
        };
        let binary = obvhs::bvh2::builder::build_bvh2(boxes, params, &mut Default::default());
        bvh.primitives = binary.primitive_indices.clone();
        bvh.collapse(&binary, 0);
        bvh
    }

    /// Appends the wide node standing for binary node `index` (and, depth first, those below
    /// it), returning its index. A node takes the binary node's children and keeps opening the
    /// inner child of largest surface area until it has eight or only leaves.
    fn collapse(&mut self, binary: &Bvh2, index: usize) -> u32 {
        let node = &binary.nodes[index];
        let mut slots: Vec<usize> = if node.is_leaf() {
            vec![index]
        } else {
            let left = node.first_index as usize;
            vec![left, left + 1]
        };
        while slots.len() < WIDTH {
            let widest = slots
                .iter()
                .enumerate()
                .filter(|&(_, &s)| !binary.nodes[s].is_leaf())
                .max_by(|a, b| {
                    let area = |s: usize| binary.nodes[s].aabb().half_area();
                    area(*a.1).total_cmp(&area(*b.1))
                })
                .map(|(k, _)| k);
            let Some(k) = widest else { break };
            let left = binary.nodes[slots[k]].first_index as usize;
            slots[k] = left;
            slots.push(left + 1);
        }
        // Reserve this node's index before its children take theirs (depth first).
        let me = self.nodes.len();
        self.nodes.push(Node::EMPTY);
        let mut filled = Node::EMPTY;
        for (k, &s) in slots.iter().enumerate() {
            let child = &binary.nodes[s];
            let aabb = child.aabb();
            for a in 0..3 {
                filled.lo[a][k] = aabb.min[a];
                filled.hi[a][k] = aabb.max[a];
            }
            if child.is_leaf() {
                filled.child[k] = child.first_index;
                filled.count[k] = child.prim_count;
            } else {
                filled.child[k] = self.collapse(binary, s);
            }
            filled.used |= 1 << k;
        }
        self.nodes[me] = filled;
        me as u32
    }

    /// Calls `hit(i)` for every box `i` whose (f32) slab test the ray passes.
    #[inline(always)]
    pub(super) fn for_each_hit(&self, ray: &WideRay, mut hit: impl FnMut(usize)) {
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = Stack::new();
        stack.push(0);
        while let Some(n) = stack.pop() {
            let node = &self.nodes[n as usize];
            let mut mask = node.hits(ray);
            while mask != 0 {
                let i = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let (child, count) = (node.child[i], node.count[i]);
                if count == 0 {
                    stack.push(child);
                } else {
                    for p in child..child + count {
                        hit(self.primitives[p as usize] as usize);
                    }
                }
            }
        }
    }
}

/// The traversal stack: on the stack up to 128 entries (an `ArrayVec`, not zeroed), spilling to
/// the heap beyond.
struct Stack {
    fixed: ArrayVec<u32, 128>,
    spill: Vec<u32>,
}

impl Stack {
    #[inline(always)]
    fn new() -> Self {
        Self {
            fixed: ArrayVec::new(),
            spill: Vec::new(),
        }
    }

    #[inline(always)]
    fn push(&mut self, v: u32) {
        if let Err(full) = self.fixed.try_push(v) {
            self.spill.push(full.element());
        }
    }

    #[inline(always)]
    fn pop(&mut self) -> Option<u32> {
        self.spill.pop().or_else(|| self.fixed.pop())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3A;
    use voxel_grid::random::SplitMix64;

    /// Brute force over every box, with the plain one-box slab test.
    fn brute_force(boxes: &[Aabb], ray: &WideRay) -> Vec<usize> {
        (0..boxes.len())
            .filter(|&i| slab_test(boxes[i].min.to_array(), boxes[i].max.to_array(), ray))
            .collect()
    }

    #[test]
    fn finds_exactly_the_boxes_a_brute_force_test_finds() {
        let mut rng = SplitMix64::new(11);
        let mut f = || rng.next_f64() as f32;
        for count in [0usize, 1, 2, 7, 8, 9, 64, 1000] {
            let boxes: Vec<Aabb> = (0..count)
                .map(|_| {
                    let lo = Vec3A::new(f(), f(), f());
                    let size = Vec3A::new(f(), f(), f()) * 0.1;
                    Aabb::new(lo, lo + size)
                })
                .collect();
            let bvh = WideBvh::build(&boxes);
            for r in 0..500 {
                let origin = [f() * 3.0 - 1.0, f() * 3.0 - 1.0, f() * 3.0 - 1.0];
                let mut direction = [f() - 0.5, f() - 0.5, f() - 0.5];
                // Some axis-parallel rays, with zero and negative-zero components.
                if r % 5 == 0 {
                    direction[r % 3] = if r % 2 == 0 { 0.0 } else { -0.0 };
                }
                let ray = WideRay::new(origin, direction.map(|d| 1.0 / d), f() * 4.0);
                let mut got = Vec::new();
                bvh.for_each_hit(&ray, |i| got.push(i));
                got.sort_unstable();
                assert_eq!(got, brute_force(&boxes, &ray), "{count} boxes, ray {r}");
            }
        }
    }

    #[test]
    fn a_ray_in_a_box_face_hits_the_box() {
        let boxes = [Aabb::new(Vec3A::ZERO, Vec3A::ONE)];
        let bvh = WideBvh::build(&boxes);
        // Lies in the face x = 0, moving along y.
        let ray = WideRay::new([0.0, -1.0, 0.5], [f32::INFINITY, 1.0, f32::INFINITY], 10.0);
        let mut got = Vec::new();
        bvh.for_each_hit(&ray, |i| got.push(i));
        assert_eq!(got, [0]);
    }
}
