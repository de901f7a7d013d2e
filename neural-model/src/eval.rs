//! Evaluation: ρ_c and wMAPE of τ, accuracy and F1 of M, per cube size and family, beside the
//! paper's figures and a non-learned baseline with as many numbers as the latent.
//!
//! The baseline reads each volume as its 4³ block mean (64 numbers; `N ≤ 4` grids are exactly
//! representable, so there it is exact) and traces the queries through it exactly. It measures
//! what the learning adds over simply storing a coarse grid.

use crate::dataset::{Family, SizeBlock};
use crate::estimator::LocalQuery;
use crate::lattice;
use crate::model::Model;
use crate::train::TrainError;
use ground_truth::{DdaTracer, Skipping};
use metrics::Scores;
use metrics::table::{Table, number};
use serde::Serialize;
use voxel_grid::lod::Reduction;
use voxel_grid::{Bounds, VoxelGrid};

/// The paper's figures (CVMP 2023) where it gives them: `(size, ρ_c, wMAPE)`.
pub const PAPER: [(usize, f64, f64); 2] = [(4, 0.961, 0.049), (8, 0.920, 0.093)];

/// The row label of the paper's kind of data: both optically equivalent families together.
pub const PAPER_PROTOCOL: &str = "paper protocol (equivalent ± morphology)";

/// One row of the report: a size and a family (or all families).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    /// Cube size.
    pub size: usize,
    /// The family, or `all`, or the paper's protocol.
    pub family: String,
    /// The model's scores.
    pub model: Scores,
    /// The block-mean baseline's scores.
    pub baseline: Scores,
    /// ρ_c and wMAPE of the information floor of a linear code with as many numbers as the
    /// model's latent ([`linear_code_floor`]), where it is defined.
    pub floor_concordance: Option<f64>,
    /// wMAPE of the same floor.
    pub floor_wmape: Option<f64>,
    /// The paper's ρ_c at this size, where it gives one.
    pub paper_concordance: Option<f64>,
    /// The paper's wMAPE at this size.
    pub paper_wmape: Option<f64>,
}

/// The scores of τ and M estimates against the labels.
fn scores(truth: &[(f32, bool)], tau: &[f64], occluded: &[bool]) -> Result<Scores, TrainError> {
    let actual: Vec<f64> = truth.iter().map(|t| t.0 as f64).collect();
    let flags: Vec<bool> = truth.iter().map(|t| t.1).collect();
    Scores::of(&actual, tau)
        .and_then(|s| s.with_occlusion(&flags, occluded))
        .map_err(TrainError::Metric)
}

/// The baseline's τ and occlusion for every query of a block.
fn baseline(block: &SizeBlock) -> (Vec<f64>, Vec<bool>) {
    let n = block.size;
    let q_per = block.queries.len() / block.meta.len();
    let mut tau = Vec::with_capacity(block.queries.len());
    let mut occ = Vec::with_capacity(block.queries.len());
    for v in 0..block.meta.len() {
        let sigma = block.volumes[v * n * n * n..(v + 1) * n * n * n].to_vec();
        let mut grid =
            VoxelGrid::new([n; 3], Bounds::unit(), sigma).expect("dataset volumes are valid");
        while grid.resolution()[0] > 4 {
            grid = grid.downsample2(Reduction::Mean);
        }
        let tracer = DdaTracer::with_options(&grid, Skipping::None, None).expect("valid options");
        for q in &block.queries[v * q_per..(v + 1) * q_per] {
            let t = tracer.trace_ray(&q.ray());
            tau.push(t.tau);
            occ.push(t.occluded);
        }
    }
    (tau, occ)
}

/// The information floor of a `d`-number linear code at this block's size: the τ of each query
/// when every grid is replaced by its projection onto the top `d` eigenvectors of the chord
/// second moment `E[ℓ ℓᵀ]` of the block's own queries (optical depth clamped at 0) — the best
/// `d`-number linear code in mean square for uncorrelated grids. `None` when the grid has at most
/// `d` cells (a `d`-number code can then be exact) or more than 512 (the eigensolver is `O(n³)`).
pub fn linear_code_floor(block: &SizeBlock, d: usize) -> Option<Vec<f64>> {
    let n = block.size;
    let cells = n * n * n;
    if cells <= d || cells > 512 {
        return None;
    }
    let mut ell = Vec::new();
    let mut moment = vec![0.0f64; cells * cells];
    let all_chords: Vec<Vec<(u32, f64)>> = block
        .queries
        .iter()
        .map(|q| {
            let ray = q.ray();
            lattice::chords(ray.origin(), ray.direction(), n, &mut ell);
            ell.clone()
        })
        .collect();
    for c in &all_chords {
        for &(i, li) in c {
            for &(j, lj) in c {
                moment[i as usize * cells + j as usize] += li * lj;
            }
        }
    }
    let (_, vectors) = lattice::symmetric_eigen(&moment, cells);
    let top = &vectors[..d * cells];
    let q_per = block.queries.len() / block.meta.len();
    let mut tau = Vec::with_capacity(block.queries.len());
    for v in 0..block.meta.len() {
        let sigma = &block.volumes[v * cells..(v + 1) * cells];
        let code: Vec<f64> = (0..d)
            .map(|k| {
                (0..cells)
                    .map(|c| top[k * cells + c] * sigma[c] as f64)
                    .sum()
            })
            .collect();
        // The projected grid Uᵀ-code back in cell space, read by each query's chords.
        let projected: Vec<f64> = (0..cells)
            .map(|c| (0..d).map(|k| top[k * cells + c] * code[k]).sum())
            .collect();
        for chords in &all_chords[v * q_per..(v + 1) * q_per] {
            let od: f64 = chords
                .iter()
                .map(|&(c, len)| projected[c as usize] * len)
                .sum();
            tau.push((-od.max(0.0)).exp());
        }
    }
    Some(tau)
}

/// Evaluates `model` on every query of `blocks`, per size and per family.
pub fn evaluate(model: &Model, blocks: &[SizeBlock]) -> Result<Vec<Row>, TrainError> {
    let mut rows = Vec::new();
    for block in blocks {
        let n = block.size;
        let q_per = block.queries.len() / block.meta.len();
        let mut tau = Vec::with_capacity(block.queries.len());
        let mut occ = Vec::with_capacity(block.queries.len());
        for chunk in (0..block.meta.len()).collect::<Vec<_>>().chunks(64) {
            let sigma: Vec<f32> = chunk
                .iter()
                .flat_map(|&v| {
                    block.volumes[v * n * n * n..(v + 1) * n * n * n]
                        .iter()
                        .copied()
                })
                .collect();
            let latents = model.encode(&sigma, n)?;
            let queries: Vec<LocalQuery> = block.queries
                [chunk[0] * q_per..(chunk[chunk.len() - 1] + 1) * q_per]
                .iter()
                .enumerate()
                .map(|(i, q)| LocalQuery::from_query((i / q_per) as u32, q))
                .collect();
            for (od, occluded) in model.query(&latents, &queries)? {
                tau.push((-od).exp());
                occ.push(occluded);
            }
        }
        let (base_tau, base_occ) = baseline(block);
        let floor = linear_code_floor(block, model.config.latent);
        let paper = PAPER.iter().find(|p| p.0 == n);
        let mut slice = |label: String, keep: &dyn Fn(Family) -> bool| -> Result<(), TrainError> {
            let picked: Vec<usize> = (0..block.queries.len())
                .filter(|&i| keep(block.meta[i / q_per].1))
                .collect();
            if picked.is_empty() {
                return Ok(());
            }
            let truth: Vec<(f32, bool)> = picked.iter().map(|&i| block.labels[i]).collect();
            let take = |v: &[f64]| picked.iter().map(|&i| v[i]).collect::<Vec<_>>();
            let take_b = |v: &[bool]| picked.iter().map(|&i| v[i]).collect::<Vec<_>>();
            let actual: Vec<f64> = truth.iter().map(|t| t.0 as f64).collect();
            let floor_tau = floor.as_ref().map(|f| take(f));
            rows.push(Row {
                floor_concordance: floor_tau
                    .as_ref()
                    .and_then(|f| metrics::concordance(&actual, f).ok()),
                floor_wmape: floor_tau
                    .as_ref()
                    .and_then(|f| metrics::wmape(&actual, f).ok()),
                size: n,
                family: label,
                model: scores(&truth, &take(&tau), &take_b(&occ))?,
                baseline: scores(&truth, &take(&base_tau), &take_b(&base_occ))?,
                paper_concordance: paper.map(|p| p.1),
                paper_wmape: paper.map(|p| p.2),
            });
            Ok(())
        };
        slice("all".to_owned(), &|_| true)?;
        slice(PAPER_PROTOCOL.to_owned(), &|f| {
            matches!(f, Family::Equivalent | Family::EquivalentMorph)
        })?;
        for family in Family::ALL {
            slice(family.name().to_owned(), &|f| f == family)?;
        }
    }
    Ok(rows)
}

/// The report as a Markdown table.
pub fn markdown(rows: &[Row]) -> String {
    let mut t = Table::new(&[
        "size",
        "family",
        "queries",
        "model ρ_c",
        "model wMAPE",
        "M agreement",
        "M F1",
        "baseline ρ_c",
        "baseline wMAPE",
        "floor ρ_c",
        "floor wMAPE",
        "paper ρ_c",
        "paper wMAPE",
    ]);
    for r in rows {
        t.row(vec![
            r.size.to_string(),
            r.family.clone(),
            r.model.count.to_string(),
            number(r.model.concordance, 3),
            number(r.model.wmape, 3),
            number(r.model.occlusion_agreement, 3),
            number(r.model.occlusion_f1, 3),
            number(r.baseline.concordance, 3),
            number(r.baseline.wmape, 3),
            number(r.floor_concordance, 3),
            number(r.floor_wmape, 3),
            number(r.paper_concordance, 3),
            number(r.paper_wmape, 3),
        ]);
    }
    t.markdown()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetSpec, generate_shard};
    use crate::model::{Encoder, InputEncoding, ModelConfig, Readout};

    #[test]
    fn the_baseline_is_exact_up_to_size_four_and_rows_cover_every_family() -> Result<(), TrainError>
    {
        let spec = DatasetSpec {
            sizes: vec![2, 4, 8],
            volumes: 16,
            queries_per_volume: 8,
            seed: 4,
        };
        let blocks = generate_shard(&spec, (0, 1), &|_| {})?;
        let config = ModelConfig {
            latent: 8,
            hidden: 16,
            encoder: Encoder::Linear,
            angle_encoding: InputEncoding::Fourier,
            position_encoding: InputEncoding::Fourier,
            frequencies: 2,
            readout: Readout::Mlp,
        };
        let rows = evaluate(&Model::new(config, 1)?, &blocks)?;
        assert_eq!(rows.len(), 3 * 6);
        for r in rows.iter().filter(|r| r.size <= 4) {
            assert!(r.baseline.wmape.is_none_or(|w| w < 1e-6), "{r:?}");
            assert_eq!(r.baseline.occlusion_agreement, Some(1.0));
        }
        let eight = rows
            .iter()
            .find(|r| r.size == 8 && r.family == "all")
            .unwrap();
        assert_eq!(eight.paper_wmape, Some(0.093));
        assert!(eight.baseline.wmape.unwrap() > 0.0);
        assert!(markdown(&rows).contains("| 8 | all |"));
        Ok(())
    }

    #[test]
    fn scores_match_hand_counts() {
        let truth = [(0.5f32, true), (1.0, false), (0.25, true), (1.0, false)];
        let s = scores(&truth, &[0.5, 1.0, 0.25, 1.0], &[true, true, false, false]).unwrap();
        assert_eq!(s.occlusion_agreement, Some(0.5));
        // tp 1, fp 1, fn 1 → F1 = 2/4.
        assert_eq!(s.occlusion_f1, Some(0.5));
        assert_eq!(s.wmape, Some(0.0));
        assert!((s.concordance.unwrap() - 1.0).abs() < 1e-12);
    }
}
