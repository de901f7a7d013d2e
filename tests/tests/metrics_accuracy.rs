//! The metrics against an independent two-pass formula on random data, and independence of order.

use metrics::{concordance, mae, max_abs_error, rmse, wmape};
use voxel_grid::random::SplitMix64;

/// Textbook two-pass ρ_c with plain f64 sums, written independently of the crate.
fn two_pass_concordance(a: &[f64], f: &[f64]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mf = f.iter().sum::<f64>() / n;
    let va = a.iter().map(|x| (x - ma).powi(2)).sum::<f64>() / n;
    let vf = f.iter().map(|x| (x - mf).powi(2)).sum::<f64>() / n;
    let c = a
        .iter()
        .zip(f)
        .map(|(x, y)| (x - ma) * (y - mf))
        .sum::<f64>()
        / n;
    2.0 * c / (va + vf + (ma - mf).powi(2))
}

fn data(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = SplitMix64::new(seed);
    let a: Vec<f64> = (0..n).map(|_| rng.next_f64()).collect();
    let f = a
        .iter()
        .map(|x| (x + 0.05 * (rng.next_f64() - 0.5)).clamp(0.0, 1.0))
        .collect();
    (a, f)
}

#[test]
fn agree_with_an_independent_two_pass_formula() {
    for seed in 0..5 {
        let (a, f) = data(10_000, seed);
        let rc = concordance(&a, &f).unwrap();
        assert!((rc - two_pass_concordance(&a, &f)).abs() < 1e-12, "{rc}");
        let w = a.iter().zip(&f).map(|(x, y)| (x - y).abs()).sum::<f64>()
            / a.iter().map(|x| x.abs()).sum::<f64>();
        assert!((wmape(&a, &f).unwrap() - w).abs() < 1e-12);
        let m = a.iter().zip(&f).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len() as f64;
        assert!((mae(&a, &f).unwrap() - m).abs() < 1e-12);
        let r =
            (a.iter().zip(&f).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
        assert!((rmse(&a, &f).unwrap() - r).abs() < 1e-12);
        let mx = a
            .iter()
            .zip(&f)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert_eq!(max_abs_error(&a, &f).unwrap(), mx);
    }
}

#[test]
fn a_million_values_give_the_same_answer_in_any_order() {
    // Values near 1 with tiny differences: where naive accumulation loses digits.
    let (mut a, mut f) = data(1_000_000, 9);
    for (x, y) in a.iter_mut().zip(f.iter_mut()) {
        *x += 1e6;
        *y += 1e6;
    }
    let forward = (concordance(&a, &f).unwrap(), wmape(&a, &f).unwrap());
    let mut rng = SplitMix64::new(1);
    let mut order: Vec<usize> = (0..a.len()).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i as u64 + 1) as usize);
    }
    let a2: Vec<f64> = order.iter().map(|&i| a[i]).collect();
    let f2: Vec<f64> = order.iter().map(|&i| f[i]).collect();
    let shuffled = (concordance(&a2, &f2).unwrap(), wmape(&a2, &f2).unwrap());
    assert!(
        (forward.0 - shuffled.0).abs() <= 1e-12,
        "{forward:?} {shuffled:?}"
    );
    assert!(
        (forward.1 - shuffled.1).abs() <= 1e-15 * forward.1.max(1.0),
        "{forward:?} {shuffled:?}"
    );
}
