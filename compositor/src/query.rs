//! Answering rays: the walk through the brick lattice, the queries of every (ray, brick) piece
//! in one batch, and the product of the bricks' throughputs.

use crate::{BrickSegment, BrickSlot, Compositor, Stats};
use ground_truth::lattice::Lattice;
use ground_truth::{DVec3, Ray, Throughput};
use neural_model::estimator::LocalQuery;
use neural_model::model::ModelError;
use rayon::prelude::*;
use voxel_grid::VoxelGrid;

impl<'a> Compositor<'a> {
    /// What the compositor holds and how it was built.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// Brick edge, voxels.
    pub fn brick_size(&self) -> usize {
        self.brick_size
    }

    /// The bricks `ray` crosses over a positive length, in ray order (the padded lattice).
    pub fn walk(&self, ray: &Ray, out: &mut Vec<BrickSegment>) {
        Lattice::cubes(self.lo, self.edge, self.per_axis).segments(
            ray.origin(),
            ray.direction(),
            ray.t_max(),
            out,
        );
    }

    /// The world box of brick `index` (padded to a full cube).
    fn brick_lo(&self, index: usize) -> DVec3 {
        let n = self.per_axis;
        let b = [index % n[0], (index / n[0]) % n[1], index / (n[0] * n[1])];
        self.lo + DVec3::new(b[0] as f64, b[1] as f64, b[2] as f64) * self.edge
    }

    /// Throughput of each ray, in order, and the number of model queries made.
    pub fn trace_counted(&self, rays: &[Ray]) -> Result<(Vec<Throughput>, usize), ModelError> {
        // Per ray: the queries it makes (brick latents) and the optical depth traced exactly.
        let per_ray: Vec<(Vec<LocalQuery>, f64, bool)> = rays
            .par_iter()
            .with_min_len(64)
            .map_init(
                || (Vec::new(), Vec::new()),
                |(segments, inner), ray| {
                    self.walk(ray, segments);
                    let (mut queries, mut exact_od, mut occluded) = (Vec::new(), 0.0f64, false);
                    for s in segments.iter() {
                        match self.slots[s.cell] {
                            BrickSlot::Empty => {}
                            BrickSlot::Latent(id) => {
                                let entry = (ray.at(s.t0) - self.brick_lo(s.cell)) / self.edge;
                                queries.push(LocalQuery::from_travel(id, entry, ray.direction()));
                            }
                            BrickSlot::Split(t) => {
                                let (lo, half) = (self.brick_lo(s.cell), 0.5 * self.edge);
                                Lattice::cubes(lo, half, [2, 2, 2]).segments(
                                    ray.origin(),
                                    ray.direction(),
                                    ray.t_max(),
                                    inner,
                                );
                                for sub in inner.iter() {
                                    if let BrickSlot::Latent(id) = self.splits[t as usize][sub.cell]
                                    {
                                        let k = sub.cell;
                                        let sub_lo = lo
                                            + DVec3::new(
                                                (k & 1) as f64,
                                                ((k >> 1) & 1) as f64,
                                                (k >> 2) as f64,
                                            ) * half;
                                        let entry = (ray.at(sub.t0) - sub_lo) / half;
                                        queries.push(LocalQuery::from_travel(
                                            id,
                                            entry,
                                            ray.direction(),
                                        ));
                                    }
                                }
                            }
                            BrickSlot::Exact => {
                                let part =
                                    Ray::with_t_max(ray.at(s.t0), ray.direction(), s.t1 - s.t0)
                                        .expect("a valid ray's sub-segment is valid");
                                let t = self.exact.trace_ray(&part);
                                exact_od += t.optical_depth;
                                occluded |= t.occluded;
                            }
                        }
                    }
                    (queries, exact_od, occluded)
                },
            )
            .collect();
        let all: Vec<LocalQuery> = per_ray.iter().flat_map(|r| r.0.iter().copied()).collect();
        let answers = match &self.latents {
            Some(latents) if !all.is_empty() => self.model.query(latents, &all)?,
            _ => Vec::new(),
        };
        let mut next = 0;
        let results = per_ray
            .iter()
            .map(|(queries, exact_od, exact_occluded)| {
                let mine = &answers[next..next + queries.len()];
                next += queries.len();
                let od = exact_od + mine.iter().map(|a| a.0).sum::<f64>();
                Throughput {
                    tau: (-od).exp(),
                    optical_depth: od,
                    occluded: *exact_occluded || mine.iter().any(|a| a.1),
                    voxels_visited: 0,
                }
            })
            .collect();
        Ok((results, all.len()))
    }

    /// The grid this compositor reads.
    pub fn grid(&self) -> &VoxelGrid {
        self.grid
    }
}
