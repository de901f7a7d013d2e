//! `neural_model::eval` against numbers computed here, independently: the exact τ by the
//! plane-crossing reference tracer (not the DDA), the 4³ block mean averaged by hand, and ρ_c
//! and wMAPE from their definitions (not the metrics crate), per size and family row.

use neural_model::dataset::{DatasetSpec, Family, SizeBlock, generate_shard};
use neural_model::estimator::LocalQuery;
use neural_model::eval::{PAPER_PROTOCOL, evaluate};
use neural_model::model::Model;
use voxel_grid::{Bounds, VoxelGrid};
use voxtau_tests::plane_crossing_optical_depth;

/// wMAPE = Σ|A − F| / Σ|A|.
fn wmape(a: &[f64], f: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(f).map(|(a, f)| (a - f).abs()).sum();
    num / a.iter().map(|a| a.abs()).sum::<f64>()
}

/// Lin's ρ_c = 2 cov(A, F) / (var A + var F + (mean A − mean F)²), population moments.
fn lin(a: &[f64], f: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mf) = (a.iter().sum::<f64>() / n, f.iter().sum::<f64>() / n);
    let cov = a
        .iter()
        .zip(f)
        .map(|(a, f)| (a - ma) * (f - mf))
        .sum::<f64>()
        / n;
    let va = a.iter().map(|a| (a - ma).powi(2)).sum::<f64>() / n;
    let vf = f.iter().map(|f| (f - mf).powi(2)).sum::<f64>() / n;
    2.0 * cov / (va + vf + (ma - mf).powi(2))
}

/// The `n³` grid averaged in 2³ blocks down to 4³ (unchanged at `n ≤ 4`), by index arithmetic.
fn block_mean(sigma: &[f32], n: usize) -> (Vec<f32>, usize) {
    if n <= 4 {
        return (sigma.to_vec(), n);
    }
    let f = n / 4;
    let mut out = vec![0.0f64; 64];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                out[x / f + 4 * (y / f + 4 * (z / f))] += sigma[x + n * (y + n * z)] as f64;
            }
        }
    }
    let cells = (f * f * f) as f64;
    (out.into_iter().map(|s| (s / cells) as f32).collect(), 4)
}

fn reference_tau(sigma: Vec<f32>, n: usize, q: &neural_model::dataset::Query) -> f64 {
    let grid = VoxelGrid::new([n; 3], Bounds::unit(), sigma).unwrap();
    let ray = q.ray();
    let (od, _, _) =
        plane_crossing_optical_depth(&grid, ray.origin(), ray.direction(), f64::INFINITY);
    (-od).exp()
}

#[test]
fn eval_rows_match_scores_computed_independently() {
    let spec = DatasetSpec {
        sizes: vec![2, 4, 8],
        volumes: 24,
        queries_per_volume: 12,
        seed: 31,
    };
    let blocks: Vec<SizeBlock> = generate_shard(&spec, (0, 1), &|_| {}).unwrap();
    // A model that is wrong at size 8 in a way worth scoring: the linear code.
    let model = Model::linear_code().unwrap();
    let rows = evaluate(&model, &blocks).unwrap();
    for block in &blocks {
        let n = block.size;
        let cells = n * n * n;
        let q_per = block.queries.len() / block.meta.len();
        let (mut exact, mut mean, mut estimate) = (Vec::new(), Vec::new(), Vec::new());
        for v in 0..block.meta.len() {
            let sigma = &block.volumes[v * cells..(v + 1) * cells];
            let latents = model.encode(sigma, n).unwrap();
            let queries = &block.queries[v * q_per..(v + 1) * q_per];
            let local: Vec<LocalQuery> = queries
                .iter()
                .map(|q| LocalQuery::from_query(0, q))
                .collect();
            let answers = model.query(&latents, &local).unwrap();
            let (coarse, m) = block_mean(sigma, n);
            for (i, q) in queries.iter().enumerate() {
                let tau = reference_tau(sigma.to_vec(), n, q);
                // The labels eval scores against are the exact answers.
                assert!((tau - block.labels[v * q_per + i].0 as f64).abs() < 1e-5);
                exact.push(tau);
                mean.push(reference_tau(coarse.clone(), m, q));
                estimate.push((-answers[i].0).exp());
            }
        }
        type Keep = Box<dyn Fn(Family) -> bool>;
        let mut families: Vec<(String, Keep)> = vec![
            ("all".to_owned(), Box::new(|_| true)),
            (
                PAPER_PROTOCOL.to_owned(),
                Box::new(|f| matches!(f, Family::Equivalent | Family::EquivalentMorph)),
            ),
        ];
        for f in Family::ALL {
            families.push((f.name().to_owned(), Box::new(move |g| g == f)));
        }
        for (label, keep) in &families {
            let picked: Vec<usize> = (0..exact.len())
                .filter(|&i| keep(block.meta[i / q_per].1))
                .collect();
            if picked.is_empty() {
                continue;
            }
            let take = |v: &[f64]| picked.iter().map(|&i| v[i]).collect::<Vec<_>>();
            let (a, mean, est) = (take(&exact), take(&mean), take(&estimate));
            let row = rows
                .iter()
                .find(|r| r.size == n && &r.family == label)
                .unwrap_or_else(|| panic!("no row for size {n}, {label}"));
            assert_eq!(row.model.count, picked.len());
            let close = |got: Option<f64>, want: f64, what: &str| {
                let got = got.unwrap_or_else(|| panic!("size {n} {label} {what}: none"));
                assert!(
                    (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                    "size {n} {label} {what}: eval {got}, independent {want}"
                );
            };
            close(row.model.wmape, wmape(&a, &est), "model wMAPE");
            close(row.linear_code.wmape, wmape(&a, &est), "linear code wMAPE");
            close(row.block_mean.wmape, wmape(&a, &mean), "block-mean wMAPE");
            if n == 8 {
                close(row.model.concordance, lin(&a, &est), "model ρ_c");
                close(row.block_mean.concordance, lin(&a, &mean), "block-mean ρ_c");
                // Not exact here: the comparison has something to compare.
                assert!(wmape(&a, &mean) > 1e-3, "size 8 {label}");
            }
        }
    }
}
