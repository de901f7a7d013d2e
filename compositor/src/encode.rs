//! Encoding a grid's bricks: the distinct occupied bricks in the model's unit cube, split where
//! they carry the most detail within the byte budget, their latents stored at 32 or 8 bits.

use crate::{BrickSlot, Compositor, CompositorError, Options, OutOfDomain, Stats};
use ground_truth::{DdaTracer, Skipping};
use neural_model::model::{Model, ModelError};
use std::collections::HashMap;
use voxel_grid::VoxelGrid;

/// Each latent stored as 8-bit signed integers with one f32 scale (its largest |value| / 127),
/// returned dequantised: the values queries will see.
fn quantise(latents: &candle_core::Tensor) -> Result<candle_core::Tensor, ModelError> {
    let (b, d) = latents.dims2()?;
    let values = latents.flatten_all()?.to_vec1::<f32>()?;
    let mut out = Vec::with_capacity(values.len());
    for row in values.chunks(d) {
        let scale = row.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0;
        out.extend(row.iter().map(|&v| {
            if scale > 0.0 {
                (v / scale).round().clamp(-127.0, 127.0) * scale
            } else {
                0.0
            }
        }));
    }
    Ok(candle_core::Tensor::from_vec(
        out,
        (b, d),
        latents.device(),
    )?)
}

/// Sub-brick `k` (x fastest) of a brick of `s³` voxels (x fastest), `(s/2)³` voxels.
pub(crate) fn sub_brick(sigma: &[f32], s: usize, k: usize) -> Vec<f32> {
    let h = s / 2;
    let (ox, oy, oz) = ((k & 1) * h, ((k >> 1) & 1) * h, (k >> 2) * h);
    let mut out = Vec::with_capacity(h * h * h);
    for z in 0..h {
        for y in 0..h {
            let row = ox + s * (oy + y + s * (oz + z));
            out.extend_from_slice(&sigma[row..row + h]);
        }
    }
    out
}

/// Σ|σ − its 2×2×2 block mean| over a brick of `s³` voxels: zero exactly when the brick is
/// uniform over 2×2×2 blocks.
fn detail(sigma: &[f32], s: usize) -> f64 {
    if s < 2 {
        return 0.0;
    }
    let mut total = 0.0f64;
    for z in (0..s).step_by(2) {
        for y in (0..s).step_by(2) {
            for x in (0..s).step_by(2) {
                let at = |dx: usize, dy: usize, dz: usize| {
                    sigma[x + dx + s * (y + dy + s * (z + dz))] as f64
                };
                let cells: Vec<f64> = (0..8).map(|k| at(k & 1, (k >> 1) & 1, k >> 2)).collect();
                let mean = cells.iter().sum::<f64>() / 8.0;
                total += cells.iter().map(|c| (c - mean).abs()).sum::<f64>();
            }
        }
    }
    total
}

/// Distinct contents: hash → ids, with a content check on every hash match.
#[derive(Default)]
pub(crate) struct Distinct {
    by_hash: HashMap<u64, Vec<u32>>,
    pub(crate) contents: Vec<Vec<f32>>,
}

impl Distinct {
    pub(crate) fn hash(content: &[f32]) -> u64 {
        voxel_grid::bricks::content_hash([content.len(), 1, 1], content)
    }

    /// The id of `content` if it is already known.
    pub(crate) fn find(&self, content: &[f32]) -> Option<u32> {
        self.by_hash
            .get(&Self::hash(content))?
            .iter()
            .copied()
            .find(|&id| self.contents[id as usize] == content)
    }

    /// The id of `content`, adding it when new; `true` when it was new.
    pub(crate) fn id(&mut self, content: &[f32]) -> (u32, bool) {
        if let Some(id) = self.find(content) {
            return (id, false);
        }
        let id = self.contents.len() as u32;
        self.by_hash
            .entry(Self::hash(content))
            .or_default()
            .push(id);
        self.contents.push(content.to_vec());
        (id, true)
    }
}

impl<'a> Compositor<'a> {
    /// Splits `grid` into bricks of `brick_size` voxels per axis and encodes the distinct
    /// occupied ones (f32 latents, no splitting).
    pub fn new(
        model: &'a Model,
        grid: &'a VoxelGrid,
        brick_size: usize,
    ) -> Result<Self, CompositorError> {
        Self::with_options(model, grid, Options::new(brick_size))
    }

    /// [`Compositor::new`] with latent storage and a byte budget for splitting.
    pub fn with_options(
        model: &'a Model,
        grid: &'a VoxelGrid,
        options: Options,
    ) -> Result<Self, CompositorError> {
        let brick_size = options.brick_size;
        if !brick_size.is_power_of_two() || brick_size > 256 {
            return Err(CompositorError::InvalidBrickSize { brick_size });
        }
        if options.latent_bits != 32 && options.latent_bits != 8 {
            return Err(CompositorError::InvalidLatentBits {
                bits: options.latent_bits,
            });
        }
        let (lo, _) = ground_truth::grid_box(grid);
        let res = grid.resolution();
        let edge = crate::cubic_voxel(grid)? * brick_size as f64;
        let split = grid
            .split_into_bricks(brick_size)
            .expect("brick size checked above");
        let s3 = brick_size.pow(3);
        let domain = neural_model::dataset::SIGMA_MAX as f64;
        // Every occupied in-domain brick padded to S³ and rescaled into the unit cube.
        let local = |b: &voxel_grid::bricks::Brick| {
            let mut sigma = vec![0.0f32; s3];
            let [rx, ry, _] = b.resolution;
            for (j, &v) in b.sigma_t.iter().enumerate() {
                let (x, y, z) = (j % rx, (j / rx) % ry, j / (rx * ry));
                sigma[x + brick_size * (y + brick_size * z)] = (v as f64 * edge) as f32;
            }
            sigma
        };
        let mut slots = Vec::with_capacity(split.bricks.len());
        let mut bricks = Distinct::default();
        let (mut occupied, mut exact, mut outside) = (0, 0, 0);
        // Distinct bricks that must be split to come into the domain.
        let mut forced: Vec<u32> = Vec::new();
        for brick in &split.bricks {
            if brick.is_empty {
                slots.push(BrickSlot::Empty);
                continue;
            }
            occupied += 1;
            let local_max = brick.max_sigma_t as f64 * edge;
            if local_max > domain {
                outside += 1;
                let splittable = brick_size >= 2 && local_max / 2.0 <= domain;
                let exact_here = match options.out_of_domain {
                    OutOfDomain::TraceExactly => true,
                    OutOfDomain::Extrapolate => false,
                    OutOfDomain::Split => !splittable,
                };
                if exact_here {
                    exact += 1;
                    slots.push(BrickSlot::Exact);
                    continue;
                }
                if options.out_of_domain == OutOfDomain::Split {
                    let (id, new) = bricks.id(&local(brick));
                    if new {
                        forced.push(id);
                    }
                    slots.push(BrickSlot::Latent(id));
                    continue;
                }
            }
            slots.push(BrickSlot::Latent(bricks.id(&local(brick)).0));
        }
        let latent_bytes = model.config.latent * options.latent_bits as usize / 8
            + if options.latent_bits == 8 { 4 } else { 0 };
        let index_bytes = split.bricks.len() * 4 + exact * s3 * 4;
        // Splitting, most detailed distinct brick first, while the budget allows.
        let mut subs = Distinct::default();
        let mut splits: Vec<[BrickSlot; 8]> = Vec::new();
        let mut split_of: HashMap<u32, u32> = HashMap::new();
        let mut bytes = index_bytes + bricks.contents.len() * latent_bytes;
        let budget = options.max_bytes.filter(|_| brick_size >= 2);
        if budget.is_some() || !forced.is_empty() {
            let mut order: Vec<(f64, u32)> = bricks
                .contents
                .iter()
                .enumerate()
                .map(|(id, c)| (detail(c, brick_size), id as u32))
                .filter(|(d, id)| *d > 0.0 && budget.is_some() && !forced.contains(id))
                .collect();
            order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            // Bricks that must split come first, outside the budget.
            let order: Vec<(bool, u32)> = forced
                .iter()
                .map(|&id| (true, id))
                .chain(order.into_iter().map(|(_, id)| (false, id)))
                .collect();
            for (must, id) in order {
                let parts: Vec<Vec<f32>> = (0..8)
                    .map(|k| sub_brick(&bricks.contents[id as usize], brick_size, k))
                    .collect();
                let new = parts
                    .iter()
                    .filter(|p| p.iter().any(|&v| v != 0.0) && subs.find(p).is_none())
                    .count();
                let cost = new * latent_bytes + 8 * 4;
                if !must && bytes + cost > budget.unwrap_or(0) + latent_bytes {
                    continue;
                }
                bytes = bytes + cost - latent_bytes;
                let table: [BrickSlot; 8] = std::array::from_fn(|k| {
                    if parts[k].iter().all(|&v| v == 0.0) {
                        BrickSlot::Empty
                    } else {
                        BrickSlot::Latent(subs.id(&parts[k]).0)
                    }
                });
                split_of.insert(id, splits.len() as u32);
                splits.push(table);
            }
        }
        // Bricks that were split point at their table; the others keep their latent.
        for slot in &mut slots {
            if let BrickSlot::Latent(id) = *slot
                && let Some(&t) = split_of.get(&id)
            {
                *slot = BrickSlot::Split(t);
            }
        }
        // Encode: whole bricks first (only those still used), then the sub-bricks.
        let mut used = vec![u32::MAX; bricks.contents.len()];
        let mut whole: Vec<usize> = Vec::new();
        for slot in &mut slots {
            if let BrickSlot::Latent(id) = slot {
                if used[*id as usize] == u32::MAX {
                    used[*id as usize] = whole.len() as u32;
                    whole.push(*id as usize);
                }
                *id = used[*id as usize];
            }
        }
        let offset = whole.len() as u32;
        for table in &mut splits {
            for sub in table.iter_mut() {
                if let BrickSlot::Latent(id) = sub {
                    *id += offset;
                }
            }
        }
        let mut parts = Vec::new();
        for chunk in whole.chunks(256) {
            let sigma: Vec<f32> = chunk
                .iter()
                .flat_map(|&i| bricks.contents[i].iter().copied())
                .collect();
            parts.push(model.encode(&sigma, brick_size)?);
        }
        for chunk in subs.contents.chunks(256) {
            // Sub-bricks hold σ scaled by the parent's edge; their own edge is half of it.
            let sigma: Vec<f32> = chunk.iter().flatten().map(|v| 0.5 * v).collect();
            parts.push(model.encode(&sigma, brick_size / 2)?);
        }
        let mut latents = if parts.is_empty() {
            None
        } else {
            Some(candle_core::Tensor::cat(&parts, 0).map_err(ModelError::from)?)
        };
        if options.latent_bits == 8 {
            latents = latents.map(|l| quantise(&l)).transpose()?;
        }
        let unique = whole.len() + subs.contents.len();
        let stats = Stats {
            bricks: split.bricks.len(),
            occupied_bricks: occupied,
            unique_latents: unique,
            out_of_domain_bricks: outside,
            exact_bricks: exact,
            split_bricks: splits.len(),
            raw_bricks: 0,
            masked_octants: 0,
            residual_octants: 0,
            coarse_octants: 0,
            stored_octants: 0,
            interpolated_octants: 0,
            representation_bytes: unique * latent_bytes + index_bytes + splits.len() * 8 * 4,
            dense_bytes: res.iter().product::<usize>() * 4,
        };
        Ok(Self {
            model,
            grid,
            exact: DdaTracer::with_options(grid, Skipping::None, None)
                .expect("default options are valid"),
            brick_size,
            per_axis: split.bricks_per_axis,
            lo,
            edge,
            slots,
            splits,
            latents,
            stats,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantised_latents_are_within_half_a_step_of_their_scale() -> Result<(), ModelError> {
        let values = vec![0.5f32, -1.27, 0.0, 0.003, 0.0, 0.0, 0.0, 0.0];
        let t = candle_core::Tensor::from_vec(values.clone(), (2, 4), &candle_core::Device::Cpu)?;
        let q = quantise(&t)?.flatten_all()?.to_vec1::<f32>()?;
        // Row 0: scale 1.27/127 = 0.01; every value within half of it, the largest exact.
        for (a, b) in values[..4].iter().zip(&q[..4]) {
            assert!((a - b).abs() <= 0.005 + 1e-7, "{a} vs {b}");
        }
        assert_eq!(q[1], -1.27);
        // An all-zero row stays zero (no division by a zero scale).
        assert_eq!(&q[4..], &[0.0; 4]);
        Ok(())
    }

    #[test]
    fn sub_bricks_are_the_octants_and_detail_is_zero_for_block_uniform_bricks() {
        // A 4³ brick whose voxel (x, y, z) holds x + 10y + 100z.
        let s = 4;
        let sigma: Vec<f32> = (0..64)
            .map(|i| ((i % 4) + 10 * ((i / 4) % 4) + 100 * (i / 16)) as f32)
            .collect();
        // Octant 5 = x high, y low, z high: its first voxel is (2, 0, 2).
        let octant = sub_brick(&sigma, s, 5);
        assert_eq!(octant.len(), 8);
        assert_eq!(octant[0], 2.0 + 200.0);
        assert_eq!(octant[7], 3.0 + 10.0 + 300.0);
        // Uniform over 2×2×2 blocks: no detail. Add 8 to one voxel: its block's mean rises by 1,
        // so Σ|σ − mean| over the block is 7 (that voxel) + 7 × 1 (the other seven) = 14.
        let mut blocks: Vec<f32> = (0..64)
            .map(|i| (((i % 4) / 2) + 2 * (((i / 4) % 4) / 2) + 4 * ((i / 16) / 2)) as f32)
            .collect();
        assert_eq!(detail(&blocks, s), 0.0);
        blocks[0] += 8.0;
        assert!((detail(&blocks, s) - 14.0).abs() < 1e-12);
        assert_eq!(detail(&[3.0], 1), 0.0);
    }

    #[test]
    fn distinct_contents_get_one_id_each() {
        let mut d = Distinct::default();
        assert_eq!(d.id(&[1.0, 2.0]), (0, true));
        assert_eq!(d.id(&[2.0, 1.0]), (1, true));
        assert_eq!(d.id(&[1.0, 2.0]), (0, false));
        assert_eq!(d.find(&[2.0, 1.0]), Some(1));
        assert_eq!(d.find(&[3.0]), None);
    }
}
