//! Evaluation: ρ_c and wMAPE of τ, accuracy and F1 of M, per cube size and family, for a model
//! beside the non-learned methods with as many numbers per volume and the paper's figures.
//!
//! Side by side, per row:
//! - **the model** under test;
//! - **the linear code** ([`Model::linear_code`]): the non-learned 64-number chord code;
//! - **the block mean**: each volume read as its 4³ block mean (64 numbers) and traced exactly —
//!   a mip-map level (exact for `N ≤ 4`);
//! - two **references** for a `D`-number linear code at sizes with `D < N³ ≤ 512` (so size 8 for
//!   `D = 64`), each the best of its kind in mean square of optical depth, not a method one could
//!   ship: the *uncorrelated* one is the projection onto the top `D` eigenvectors of the test
//!   rays' own chord moment `E[ℓℓᵀ]` (the best code when voxels are uncorrelated, fitted on the test
//!   rays); the *data-aware* one also knows the second moment `E[σσᵀ]` of the data generator's
//!   volumes of that size under the training seed ([`REFERENCE_SEED`]; never the test volumes).
//!   A learned model with a `D`-number latent that is linear in σ cannot beat the data-aware one
//!   in optical depth; the gap to it says what is left to learn.

use crate::dataset::{self, Family, SizeBlock};
use crate::estimator::LocalQuery;
use crate::lattice;
use crate::model::Model;
use crate::train::TrainError;
use ground_truth::{DdaTracer, Skipping};
use metrics::Scores;
use metrics::table::{Table, number};
use rayon::prelude::*;
use serde::Serialize;
use voxel_grid::lod::Reduction;
use voxel_grid::{Bounds, VoxelGrid};

/// The paper's figures (CVMP 2023) where it gives them: `(size, ρ_c, wMAPE)`.
pub const PAPER: [(usize, f64, f64); 2] = [(4, 0.961, 0.049), (8, 0.920, 0.093)];

/// The row label of the paper's kind of data: both optically equivalent families together.
pub const PAPER_PROTOCOL: &str = "paper protocol (equivalent ± morphology)";

/// The generator seed of the volumes the data-aware reference's `E[σσᵀ]` is estimated from: the
/// shipped configs' training seed (evaluate on other seeds).
pub const REFERENCE_SEED: u64 = 1;

/// Volumes the data-aware reference's `E[σσᵀ]` is estimated from.
const REFERENCE_VOLUMES: usize = 4000;

/// ρ_c and wMAPE of a method that is scored on τ only.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Reference {
    /// Lin's concordance of τ.
    pub concordance: f64,
    /// wMAPE of τ.
    pub wmape: f64,
}

/// One row of the report: a size and a family (or all families).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    /// Cube size.
    pub size: usize,
    /// The family, or `all`, or the paper's protocol.
    pub family: String,
    /// The model's scores.
    pub model: Scores,
    /// The non-learned linear code's scores ([`Model::linear_code`]).
    pub linear_code: Scores,
    /// The 4³ block mean's scores.
    pub block_mean: Scores,
    /// The best linear code with the model's latent count for uncorrelated grids, fitted on the
    /// test rays, where defined.
    pub uncorrelated_reference: Option<Reference>,
    /// The best linear code with the model's latent count given the generator's `E[σσᵀ]`, where
    /// defined.
    pub data_aware_reference: Option<Reference>,
    /// The paper's figures at this size, where it gives them.
    pub paper: Option<Reference>,
}

/// The scores of τ and M estimates against the labels.
fn scores(truth: &[(f32, bool)], tau: &[f64], occluded: &[bool]) -> Result<Scores, TrainError> {
    let actual: Vec<f64> = truth.iter().map(|t| t.0 as f64).collect();
    let flags: Vec<bool> = truth.iter().map(|t| t.1).collect();
    Scores::of(&actual, tau)
        .and_then(|s| s.with_occlusion(&flags, occluded))
        .map_err(TrainError::Metric)
}

/// Volume `v` of a block as a grid over the unit cube.
fn block_grid(block: &SizeBlock, v: usize) -> Result<VoxelGrid, TrainError> {
    let cells = block.size.pow(3);
    let sigma = block.volumes[v * cells..(v + 1) * cells].to_vec();
    Ok(VoxelGrid::new([block.size; 3], Bounds::unit(), sigma)?)
}

/// The block mean's τ and occlusion for every query of a block.
fn block_mean(block: &SizeBlock) -> Result<(Vec<f64>, Vec<bool>), TrainError> {
    let q_per = block.queries.len() / block.meta.len();
    let per_volume: Vec<Vec<(f64, bool)>> = (0..block.meta.len())
        .into_par_iter()
        .map(|v| -> Result<Vec<(f64, bool)>, TrainError> {
            let mut grid = block_grid(block, v)?;
            while grid.resolution()[0] > 4 {
                grid = grid.downsample2(Reduction::Mean);
            }
            let tracer =
                DdaTracer::with_options(&grid, Skipping::None, None).expect("valid options");
            Ok(block.queries[v * q_per..(v + 1) * q_per]
                .iter()
                .map(|q| {
                    let t = tracer.trace_ray(&q.ray());
                    (t.tau, t.occluded)
                })
                .collect())
        })
        .collect::<Result<_, _>>()?;
    Ok(per_volume.into_iter().flatten().unzip())
}

/// The τ and occlusion of `model` for every query of a block.
pub fn predictions(model: &Model, block: &SizeBlock) -> Result<(Vec<f64>, Vec<bool>), TrainError> {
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
    Ok((tau, occ))
}

/// `a · b` for row-major `n × n` matrices.
fn matmul(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    let mut out = vec![0.0; n * n];
    out.par_chunks_mut(n).enumerate().for_each(|(i, row)| {
        for k in 0..n {
            let aik = a[i * n + k];
            if aik != 0.0 {
                for (o, bkj) in row.iter_mut().zip(&b[k * n..(k + 1) * n]) {
                    *o += aik * bkj;
                }
            }
        }
    });
    out
}

/// `Σₖ s(λₖ) vₖ vₖᵀ` for the eigenpairs of a symmetric matrix.
fn spectral(values: &[f64], vectors: &[f64], n: usize, s: impl Fn(f64) -> f64) -> Vec<f64> {
    let mut out = vec![0.0; n * n];
    for (k, &lambda) in values.iter().enumerate() {
        let f = s(lambda);
        let v = &vectors[k * n..(k + 1) * n];
        for i in 0..n {
            for j in 0..n {
                out[i * n + j] += f * v[i] * v[j];
            }
        }
    }
    out
}

/// `U Uᵀ` for the top `d` rows of `vectors`.
fn top_projector(vectors: &[f64], n: usize, d: usize) -> Vec<f64> {
    let ones = vec![1.0; d];
    spectral(&ones, &vectors[..d * n], n, |x| x)
}

/// The second moment `E[σσᵀ]` of the generator's `n³` volumes under [`REFERENCE_SEED`].
fn generator_moment(n: usize) -> Vec<f64> {
    let cells = n * n * n;
    let moment = (0..REFERENCE_VOLUMES)
        .into_par_iter()
        .fold(
            || vec![0.0f64; cells * cells],
            |mut m, index| {
                let (grid, _, _) = dataset::volume(REFERENCE_SEED, n, index);
                let sigma = grid.sigma_t();
                for (i, &si) in sigma.iter().enumerate().filter(|(_, s)| **s != 0.0) {
                    for (j, &sj) in sigma.iter().enumerate() {
                        m[i * cells + j] += si as f64 * sj as f64;
                    }
                }
                m
            },
        )
        .reduce(
            || vec![0.0f64; cells * cells],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        );
    moment
        .into_iter()
        .map(|x| x / REFERENCE_VOLUMES as f64)
        .collect()
}

/// The two reference codes' τ for every query of a block (see the module docs): `None` when the
/// grid has at most `d` cells (a `d`-number code can be exact) or more than 512 (the
/// eigensolver is `O(n³)`).
pub fn linear_references(block: &SizeBlock, d: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    let n = block.size;
    let cells = n * n * n;
    if cells <= d || cells > 512 {
        return None;
    }
    let all_chords: Vec<Vec<(u32, f64)>> = block
        .queries
        .par_iter()
        .map(|q| {
            let ray = q.ray();
            let mut ell = Vec::new();
            lattice::chords(ray.origin(), ray.direction(), n, &mut ell);
            ell
        })
        .collect();
    let mut rays = vec![0.0f64; cells * cells];
    for c in &all_chords {
        for &(i, li) in c {
            for &(j, lj) in c {
                rays[i as usize * cells + j as usize] += li * lj;
            }
        }
    }
    let (values, vectors) = lattice::symmetric_eigen(&rays, cells);
    let uncorrelated = top_projector(&vectors, cells, d);
    // P = M^−½ U Uᵀ M^½, U the top d eigenvectors of M^½ Σ M^½: minimises
    // E (ℓᵀ(I − P)σ)² = ‖M^½ (I − P) Σ^½‖²_F over rank-d P.
    let largest = values[0].max(f64::MIN_POSITIVE);
    let root = spectral(&values, &vectors, cells, |x| x.max(0.0).sqrt());
    let inverse_root = spectral(&values, &vectors, cells, |x| {
        if x > 1e-12 * largest {
            1.0 / x.sqrt()
        } else {
            0.0
        }
    });
    let sigma = generator_moment(n);
    let whitened = matmul(&matmul(&root, &sigma, cells), &root, cells);
    let (_, u) = lattice::symmetric_eigen(&whitened, cells);
    let aware = matmul(
        &matmul(&inverse_root, &top_projector(&u, cells, d), cells),
        &root,
        cells,
    );
    let q_per = block.queries.len() / block.meta.len();
    let read = |projector: &[f64]| -> Vec<f64> {
        (0..block.meta.len())
            .into_par_iter()
            .flat_map_iter(|v| {
                let sigma = &block.volumes[v * cells..(v + 1) * cells];
                let projected: Vec<f64> = (0..cells)
                    .map(|i| {
                        let row = &projector[i * cells..(i + 1) * cells];
                        row.iter().zip(sigma).map(|(p, s)| p * *s as f64).sum()
                    })
                    .collect();
                all_chords[v * q_per..(v + 1) * q_per]
                    .iter()
                    .map(move |chords| {
                        let od: f64 = chords
                            .iter()
                            .map(|&(c, len)| projected[c as usize] * len)
                            .sum();
                        (-od.max(0.0)).exp()
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    Some((read(&uncorrelated), read(&aware)))
}

/// Evaluates `model` on every query of `blocks`, per size and per family, beside the
/// non-learned methods and references (see the module docs).
pub fn evaluate(model: &Model, blocks: &[SizeBlock]) -> Result<Vec<Row>, TrainError> {
    let linear = Model::linear_code()?;
    let mut rows = Vec::new();
    for block in blocks {
        let n = block.size;
        let q_per = block.queries.len() / block.meta.len();
        let (tau, occ) = predictions(model, block)?;
        let (linear_tau, linear_occ) = predictions(&linear, block)?;
        let (mean_tau, mean_occ) = block_mean(block)?;
        let references = linear_references(block, model.config.latent);
        let paper = PAPER.iter().find(|p| p.0 == n).map(|p| Reference {
            concordance: p.1,
            wmape: p.2,
        });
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
            let reference = |tau: &[f64]| -> Option<Reference> {
                let tau = take(tau);
                Some(Reference {
                    concordance: metrics::concordance(&actual, &tau).ok()?,
                    wmape: metrics::wmape(&actual, &tau).ok()?,
                })
            };
            rows.push(Row {
                size: n,
                family: label.clone(),
                model: scores(&truth, &take(&tau), &take_b(&occ))?,
                linear_code: scores(&truth, &take(&linear_tau), &take_b(&linear_occ))?,
                block_mean: scores(&truth, &take(&mean_tau), &take_b(&mean_occ))?,
                uncorrelated_reference: references.as_ref().and_then(|r| reference(&r.0)),
                data_aware_reference: references.as_ref().and_then(|r| reference(&r.1)),
                paper: paper.filter(|_| label == PAPER_PROTOCOL),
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

/// wMAPE of `model` per cube size over the queries of `families` — the learning curve's
/// held-out measure.
pub fn wmape_by_size(
    model: &Model,
    blocks: &[SizeBlock],
    keep: impl Fn(Family) -> bool,
) -> Result<Vec<(usize, f64)>, TrainError> {
    let mut out = Vec::new();
    for block in blocks {
        let q_per = block.queries.len() / block.meta.len();
        let (tau, _) = predictions(model, block)?;
        let (actual, estimate): (Vec<f64>, Vec<f64>) = (0..block.queries.len())
            .filter(|&i| keep(block.meta[i / q_per].1))
            .map(|i| (block.labels[i].0 as f64, tau[i]))
            .unzip();
        if let Ok(w) = metrics::wmape(&actual, &estimate) {
            out.push((block.size, w));
        }
    }
    Ok(out)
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
        "linear code ρ_c",
        "linear code wMAPE",
        "linear code M agreement",
        "block mean ρ_c",
        "block mean wMAPE",
        "uncorrelated ref. ρ_c",
        "uncorrelated ref. wMAPE",
        "data-aware ref. ρ_c",
        "data-aware ref. wMAPE",
        "paper ρ_c",
        "paper wMAPE",
    ]);
    let pair = |r: Option<Reference>| {
        [
            number(r.map(|r| r.concordance), 3),
            number(r.map(|r| r.wmape), 3),
        ]
    };
    let tau = |s: &Scores| [number(s.concordance, 3), number(s.wmape, 3)];
    for r in rows {
        let mut cells = vec![
            r.size.to_string(),
            r.family.clone(),
            r.model.count.to_string(),
        ];
        cells.extend(tau(&r.model));
        cells.extend([r.model.occlusion_agreement, r.model.occlusion_f1].map(|m| number(m, 3)));
        cells.extend(tau(&r.linear_code));
        cells.push(number(r.linear_code.occlusion_agreement, 3));
        cells.extend(tau(&r.block_mean));
        cells.extend(pair(r.uncorrelated_reference));
        cells.extend(pair(r.data_aware_reference));
        cells.extend(pair(r.paper));
        t.row(cells);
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
            lattice: None,
        };
        let rows = evaluate(&Model::new(config, 1)?, &blocks)?;
        assert_eq!(rows.len(), 3 * 6);
        for r in rows.iter().filter(|r| r.size <= 4) {
            // Both non-learned methods hold a grid of up to 4³ cells exactly.
            assert!(r.block_mean.wmape.is_some_and(|w| w < 1e-6), "{r:?}");
            assert!(r.linear_code.wmape.is_some_and(|w| w < 1e-5), "{r:?}");
            assert_eq!(r.block_mean.occlusion_agreement, Some(1.0));
            assert_eq!(r.linear_code.occlusion_agreement, Some(1.0));
        }
        for r in &rows {
            // The references exist where an 8-number code cannot be exact (and the solver's
            // O(n³) is affordable).
            let defined = r.size.pow(3) > 8 && r.size.pow(3) <= 512;
            assert_eq!(r.uncorrelated_reference.is_some(), defined, "{r:?}");
            assert_eq!(r.data_aware_reference.is_some(), defined, "{r:?}");
        }
        for r in rows.iter().filter(|r| r.size == 8) {
            assert!(r.block_mean.wmape.unwrap() > 0.0);
        }
        // The paper's figures sit on its protocol's rows only.
        assert!(
            rows.iter()
                .all(|r| r.paper.is_none() || r.family == PAPER_PROTOCOL)
        );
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
