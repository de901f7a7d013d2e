//! Latent analysis (the paper's figure 4): the angle-conditioned latent z_τ of optically equivalent
//! structures under a set of illumination angles, a t-SNE embedding of it, and a number that says
//! whether it clusters by angle — the leave-one-out k-nearest-neighbour accuracy of the angle label.
//!
//! z_τ is what the model conditions on the angle: for the MLP readout the output of g_τ; for the
//! chord readout, where the direction enters through the ray's chords, the latent weighted by the
//! mean chord vector of the direction, `z_τ = w_n ⊙ E_x[ℓ(x, ω)]` — the code as light from ω sees it.
//!
//! The t-SNE is the exact O(n²) algorithm (van der Maaten and Hinton, 2008: perplexity-calibrated
//! Gaussian affinities, Student-t embedding, early exaggeration, momentum and adaptive gains),
//! written here for a few thousand points, seeded and deterministic.

use crate::dataset::{Family, GROUP, entry_point, volume};
use crate::model::{Model, ModelError};
use voxel_grid::random::SplitMix64;

/// The angle-conditioned latents of `volumes` (σ_t, `n³` each) for every angle `(φ, θ)` (radians):
/// row `v·A + a` is volume `v` under angle `a`.
pub fn tau_latents(
    model: &Model,
    sigma: &[f32],
    n: usize,
    angles: &[(f64, f64)],
) -> Result<(Vec<f64>, usize), ModelError> {
    let latents = model.encode(sigma, n)?;
    let b = latents.dim(0)?;
    match model.config.lattice().filter(|_| model.is_chord()) {
        Some(l) => {
            let codes = latents.flatten_all()?.to_vec1::<f32>()?;
            let cells = l * l * l;
            // Mean chord vector per direction over entry points spread as the dataset spreads them.
            let mut rng = SplitMix64::new(0x7a5e);
            let mut ell = Vec::new();
            let means: Vec<Vec<f64>> = angles
                .iter()
                .map(|&(phi, theta)| {
                    let dir = ground_truth::light_travel_direction(phi, theta);
                    let mut mean = vec![0.0f64; cells];
                    let samples = 512;
                    for _ in 0..samples {
                        let entry = entry_point(dir, &mut rng);
                        crate::lattice::chords(entry, dir, l, &mut ell);
                        for &(c, len) in &ell {
                            mean[c as usize] += len / samples as f64;
                        }
                    }
                    mean
                })
                .collect();
            let mut out = Vec::with_capacity(b * angles.len() * cells);
            for v in 0..b {
                for m in &means {
                    out.extend((0..cells).map(|c| codes[v * cells + c] as f64 * m[c]));
                }
            }
            Ok((out, cells))
        }
        None => {
            let z = model.angle_conditioned(&latents, angles)?;
            let width = z.len() / (b * angles.len());
            Ok((z, width))
        }
    }
}

/// σ_t of `count` optically equivalent volumes of size `n` (whole groups of [`GROUP`] members
/// sharing an axis and per-column optical depths), from the dataset's generator.
pub fn equivalent_volumes(seed: u64, n: usize, count: usize) -> Vec<f32> {
    let mut sigma = Vec::with_capacity(count * n * n * n);
    let mut index = 0;
    let mut made = 0;
    while made < count {
        let (grid, family, _) = volume(seed, n, index);
        if family == Family::Equivalent {
            sigma.extend_from_slice(grid.sigma_t());
            made += 1;
            index += 1;
        } else {
            index += GROUP;
        }
    }
    sigma
}

/// Leave-one-out k-nearest-neighbour accuracy of `labels` for the `rows` points of `dim` values
/// each (Euclidean; ties in the vote go to the nearest neighbour's label).
pub fn knn_accuracy(points: &[f64], dim: usize, labels: &[usize], k: usize) -> f64 {
    let n = labels.len();
    assert_eq!(points.len(), n * dim);
    if n < 2 {
        return f64::NAN;
    }
    let classes = labels.iter().max().map_or(0, |m| m + 1);
    let mut right = 0;
    for i in 0..n {
        let mut d: Vec<(f64, usize)> = (0..n)
            .filter(|&j| j != i)
            .map(|j| {
                let s: f64 = (0..dim)
                    .map(|c| (points[i * dim + c] - points[j * dim + c]).powi(2))
                    .sum();
                (s, labels[j])
            })
            .collect();
        d.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut votes = vec![0usize; classes];
        for &(_, l) in d.iter().take(k) {
            votes[l] += 1;
        }
        let best = *votes.iter().max().unwrap_or(&0);
        let winner = d
            .iter()
            .take(k)
            .map(|x| x.1)
            .find(|&l| votes[l] == best)
            .unwrap_or(0);
        right += (winner == labels[i]) as usize;
    }
    right as f64 / n as f64
}

/// A 2-D t-SNE embedding of `n` points of `dim` values (row-major), `[n, 2]` row-major.
pub fn tsne(points: &[f64], dim: usize, perplexity: f64, iterations: usize, seed: u64) -> Vec<f64> {
    let n = points.len() / dim.max(1);
    if n == 0 {
        return Vec::new();
    }
    // Squared distances, scaled so the calibration below starts in a sane range.
    let mut dist = vec![0.0f64; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let s: f64 = (0..dim)
                .map(|c| (points[i * dim + c] - points[j * dim + c]).powi(2))
                .sum();
            dist[i * n + j] = s;
            dist[j * n + i] = s;
        }
    }
    let max = dist
        .iter()
        .copied()
        .fold(0.0f64, f64::max)
        .max(f64::MIN_POSITIVE);
    dist.iter_mut().for_each(|d| *d /= max);
    // Conditional affinities with the entropy of each row matched to ln(perplexity).
    let target = perplexity.min((n - 1) as f64).max(1.0).ln();
    let mut p = vec![0.0f64; n * n];
    for i in 0..n {
        let (mut lo, mut hi, mut beta) = (0.0f64, f64::INFINITY, 1.0f64);
        for _ in 0..64 {
            let mut sum = 0.0;
            let mut weighted = 0.0;
            for j in 0..n {
                if j != i {
                    let e = (-beta * dist[i * n + j]).exp();
                    p[i * n + j] = e;
                    sum += e;
                    weighted += e * dist[i * n + j];
                }
            }
            let sum = sum.max(f64::MIN_POSITIVE);
            let entropy = sum.ln() + beta * weighted / sum;
            for j in 0..n {
                p[i * n + j] /= sum;
            }
            if (entropy - target).abs() < 1e-6 {
                break;
            }
            if entropy > target {
                lo = beta;
                beta = if hi.is_finite() {
                    0.5 * (beta + hi)
                } else {
                    beta * 2.0
                };
            } else {
                hi = beta;
                beta = 0.5 * (beta + lo);
            }
        }
    }
    let mut sym = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..n {
            sym[i * n + j] = ((p[i * n + j] + p[j * n + i]) / (2.0 * n as f64)).max(1e-12);
        }
    }
    let mut rng = SplitMix64::new(seed);
    let mut y: Vec<f64> = (0..2 * n).map(|_| 1e-4 * (rng.next_f64() - 0.5)).collect();
    let mut velocity = vec![0.0f64; 2 * n];
    let mut gains = vec![1.0f64; 2 * n];
    let rate = (n as f64 / 12.0).max(50.0);
    let mut num = vec![0.0f64; n * n];
    let mut grad = vec![0.0f64; 2 * n];
    for it in 0..iterations {
        let exaggeration = if it < 250 { 12.0 } else { 1.0 };
        let momentum = if it < 250 { 0.5 } else { 0.8 };
        let mut total = 0.0;
        for i in 0..n {
            for j in i + 1..n {
                let dx = y[2 * i] - y[2 * j];
                let dy = y[2 * i + 1] - y[2 * j + 1];
                let q = 1.0 / (1.0 + dx * dx + dy * dy);
                num[i * n + j] = q;
                num[j * n + i] = q;
                total += 2.0 * q;
            }
        }
        let total = total.max(f64::MIN_POSITIVE);
        grad.iter_mut().for_each(|g| *g = 0.0);
        for i in 0..n {
            for j in 0..n {
                if i == j {
                    continue;
                }
                let q = num[i * n + j];
                let f = 4.0 * (exaggeration * sym[i * n + j] - q / total) * q;
                grad[2 * i] += f * (y[2 * i] - y[2 * j]);
                grad[2 * i + 1] += f * (y[2 * i + 1] - y[2 * j + 1]);
            }
        }
        for k in 0..2 * n {
            gains[k] = if (grad[k] > 0.0) != (velocity[k] > 0.0) {
                gains[k] + 0.2
            } else {
                (gains[k] * 0.8).max(0.01)
            };
            velocity[k] = momentum * velocity[k] - rate * gains[k] * grad[k];
            y[k] += velocity[k];
        }
        let (mx, my) = (0..n).fold((0.0, 0.0), |(a, b), i| (a + y[2 * i], b + y[2 * i + 1]));
        for i in 0..n {
            y[2 * i] -= mx / n as f64;
            y[2 * i + 1] -= my / n as f64;
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_accuracy_matches_a_hand_count() {
        // Two tight pairs far apart, labelled 0,0 and 1,1, and a fifth point labelled 1 beside
        // the 0s. k = 1: points 0–3 find their partner (0.1 away; the fifth is 0.112 from 0 and
        // 1); the fifth point's nearest are 0 and 1 (both 0.112, label 0): wrong. 4/5.
        let points = [0.0, 0.0, 0.1, 0.0, 10.0, 10.0, 10.1, 10.0, 0.05, 0.1];
        let labels = [0, 0, 1, 1, 1];
        assert!((knn_accuracy(&points, 2, &labels, 1) - 0.8).abs() < 1e-12);
    }

    #[test]
    fn tsne_keeps_well_separated_clusters_apart() {
        // Three clusters in 10-D.
        let mut rng = SplitMix64::new(3);
        let (mut points, mut labels) = (Vec::new(), Vec::new());
        for c in 0..3 {
            for _ in 0..30 {
                for d in 0..10 {
                    let centre = if d == c { 20.0 } else { 0.0 };
                    points.push(centre + rng.next_f64());
                }
                labels.push(c);
            }
        }
        let y = tsne(&points, 10, 10.0, 500, 1);
        assert_eq!(y.len(), 180);
        assert!(y.iter().all(|v| v.is_finite()));
        assert_eq!(knn_accuracy(&y, 2, &labels, 5), 1.0);
        // Deterministic for a seed.
        assert_eq!(y, tsne(&points, 10, 10.0, 500, 1));
    }
}
