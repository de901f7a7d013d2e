//! The brick corpus: windows of 16³ voxels (2×2×2 bricks, so blocks read neighbours across brick
//! faces as they do in a scene) the brick model trains on, generated from a seed.
//!
//! Each pattern is σ over a window divided by its largest value (so it peaks at 1); the σ scale is
//! drawn separately at training time, which makes pattern and optical thickness independent.
//! The families, in equal shares:
//! - **surfaces**: voxelised analytic solids whose boundary crosses the brick — balls, shells
//!   (thin walls of 0.6–3 voxels), half-spaces, rotated boxes, cylinders and tori of random size
//!   and orientation, sometimes the union or difference of two, sometimes decided by 2³
//!   supersampling (fractional edges) rather than at the voxel centre, sometimes with a noisy
//!   interior;
//! - **clouds**: multi-octave value noise over a random base period (2–64 voxels), thresholded
//!   with an edge from soft to hard;
//! - **random**: independent occupancy of random fill, σ constant or uniform;
//! - **equivalent structures**: the 8³ volumes of [`crate::dataset::volume`] (the paper's
//!   families).
//!
//! No mesh is used: meshes (the bunny and the other test meshes) stay out of training, and the
//! analytic shapes of `voxtau generate` are only ever drawn with other parameters.

/// Voxels per window edge.
pub const WINDOW: usize = 16;
/// Voxels per window.
pub const WINDOW_VOXELS: usize = WINDOW * WINDOW * WINDOW;
use rayon::prelude::*;
use voxel_grid::generate::value_noise;
use voxel_grid::random::{SplitMix64, mix64};

/// Normalised windows (`count × 4096`, x fastest, each peaking at 1) for `seed`.
pub fn patterns(seed: u64, count: usize) -> Vec<f32> {
    (0..count)
        .into_par_iter()
        .flat_map_iter(|i| pattern(mix64(seed ^ mix64(i as u64 ^ 0xb41c))))
        .collect()
}

/// One pattern: retried with the next stream until it has an occupied voxel.
fn pattern(seed: u64) -> Vec<f32> {
    let mut r = SplitMix64::new(seed);
    loop {
        let sigma = match r.below(8) {
            0..=3 => surface(&mut r),
            4 | 5 => cloud(&mut r),
            6 => random(&mut r),
            _ => equivalent(&mut r),
        };
        let peak = sigma.iter().fold(0.0f32, |m, &v| m.max(v));
        if peak > 0.0 {
            return sigma.iter().map(|v| v / peak).collect();
        }
    }
}

fn uniform(r: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * r.next_f64()
}

fn log_uniform(r: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    (lo.ln() + (hi.ln() - lo.ln()) * r.next_f64()).exp()
}

fn unit_vector(r: &mut SplitMix64) -> [f64; 3] {
    let z = uniform(r, -1.0, 1.0);
    let a = uniform(r, 0.0, std::f64::consts::TAU);
    let s = (1.0 - z * z).max(0.0).sqrt();
    [s * a.cos(), s * a.sin(), z]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// A random orthonormal frame.
fn frame(r: &mut SplitMix64) -> [[f64; 3]; 3] {
    let u = unit_vector(r);
    let helper = if u[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let k = dot(helper, u);
    let v = sub(helper, [k * u[0], k * u[1], k * u[2]]);
    let n = dot(v, v).sqrt();
    let v = [v[0] / n, v[1] / n, v[2] / n];
    let w = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    [u, v, w]
}

/// A signed distance (voxels; negative inside) of a random solid whose boundary passes near a
/// random point of the brick.
fn solid(r: &mut SplitMix64) -> Box<dyn Fn([f64; 3]) -> f64> {
    let s = WINDOW as f64;
    let anchor = [uniform(r, 0.0, s), uniform(r, 0.0, s), uniform(r, 0.0, s)];
    let axes = frame(r);
    let local = move |p: [f64; 3], c: [f64; 3]| {
        let d = sub(p, c);
        [dot(d, axes[0]), dot(d, axes[1]), dot(d, axes[2])]
    };
    match r.below(6) {
        0 => {
            let radius = log_uniform(r, 1.5, 80.0);
            let n = unit_vector(r);
            let c = [
                anchor[0] + radius * n[0],
                anchor[1] + radius * n[1],
                anchor[2] + radius * n[2],
            ];
            Box::new(move |p| dot(sub(p, c), sub(p, c)).sqrt() - radius)
        }
        1 => {
            let radius = log_uniform(r, 2.0, 80.0);
            let half = 0.5 * uniform(r, 0.6, 3.0);
            let n = unit_vector(r);
            let c = [
                anchor[0] + radius * n[0],
                anchor[1] + radius * n[1],
                anchor[2] + radius * n[2],
            ];
            Box::new(move |p| (dot(sub(p, c), sub(p, c)).sqrt() - radius).abs() - half)
        }
        2 => {
            let n = unit_vector(r);
            Box::new(move |p| dot(sub(p, anchor), n))
        }
        3 => {
            let h = [
                log_uniform(r, 0.7, 20.0),
                log_uniform(r, 0.7, 20.0),
                log_uniform(r, 0.7, 20.0),
            ];
            let c = anchor;
            Box::new(move |p| {
                let q = local(p, c);
                let d = [q[0].abs() - h[0], q[1].abs() - h[1], q[2].abs() - h[2]];
                let outside = d.map(|v| v.max(0.0));
                dot(outside, outside).sqrt() + d[0].max(d[1]).max(d[2]).min(0.0)
            })
        }
        4 => {
            let radius = log_uniform(r, 0.8, 30.0);
            let c = anchor;
            Box::new(move |p| {
                let q = local(p, c);
                (q[1] * q[1] + q[2] * q[2]).sqrt() - radius
            })
        }
        _ => {
            let major = log_uniform(r, 3.0, 40.0);
            let minor = log_uniform(r, 0.8, 10.0).min(0.8 * major);
            let c = anchor;
            Box::new(move |p| {
                let q = local(p, c);
                let ring = (q[0] * q[0] + q[1] * q[1]).sqrt() - major;
                (ring * ring + q[2] * q[2]).sqrt() - minor
            })
        }
    }
}

/// Voxelised solids: one, or the union or difference of two.
fn surface(r: &mut SplitMix64) -> Vec<f32> {
    let a = solid(r);
    let shape: Box<dyn Fn([f64; 3]) -> f64> = match r.below(4) {
        0 => {
            let b = solid(r);
            Box::new(move |p| a(p).min(b(p)))
        }
        1 => {
            let b = solid(r);
            Box::new(move |p| a(p).max(-b(p)))
        }
        _ => a,
    };
    let supersample = r.below(4) == 0;
    let noisy = r.below(3) == 0;
    let (period, noise_seed) = (log_uniform(r, 2.0, 32.0), r.next_u64());
    let mut out = vec![0.0f32; WINDOW_VOXELS];
    for (i, v) in out.iter_mut().enumerate() {
        let c = [
            (i % WINDOW) as f64,
            ((i / WINDOW) % WINDOW) as f64,
            (i / (WINDOW * WINDOW)) as f64,
        ];
        let coverage = if supersample {
            (0..8)
                .filter(|k| {
                    let o = [k & 1, (k >> 1) & 1, k >> 2].map(|b| 0.25 + 0.5 * b as f64);
                    shape([c[0] + o[0], c[1] + o[1], c[2] + o[2]]) < 0.0
                })
                .count() as f64
                / 8.0
        } else if shape([c[0] + 0.5, c[1] + 0.5, c[2] + 0.5]) < 0.0 {
            1.0
        } else {
            0.0
        };
        let density = if noisy && coverage > 0.0 {
            let p = [c[0] + 0.5, c[1] + 0.5, c[2] + 0.5].map(|x| x / period);
            0.3 + 0.7 * value_noise(p, 1.0, noise_seed)
        } else {
            1.0
        };
        *v = (coverage * density) as f32;
    }
    out
}

/// Thresholded multi-octave value noise.
fn cloud(r: &mut SplitMix64) -> Vec<f32> {
    let period = log_uniform(r, 2.0, 64.0);
    let octaves = 1 + r.below(5) as i32;
    let threshold = uniform(r, 0.25, 0.7);
    let sharpness = log_uniform(r, 1.0, 200.0);
    let seed = r.next_u64();
    let offset = [
        uniform(r, 0.0, 100.0),
        uniform(r, 0.0, 100.0),
        uniform(r, 0.0, 100.0),
    ];
    let mut out = vec![0.0f32; WINDOW_VOXELS];
    for (i, v) in out.iter_mut().enumerate() {
        let p = [
            (i % WINDOW) as f64 + 0.5,
            ((i / WINDOW) % WINDOW) as f64 + 0.5,
            (i / (WINDOW * WINDOW)) as f64 + 0.5,
        ];
        let (mut sum, mut norm) = (0.0, 0.0);
        for o in 0..octaves {
            let amplitude = 0.5f64.powi(o);
            let q = std::array::from_fn(|a| (p[a] + offset[a]) / period);
            sum += amplitude * value_noise(q, 2f64.powi(o), seed.wrapping_add(o as u64));
            norm += amplitude;
        }
        *v = ((sum / norm - threshold) * sharpness).clamp(0.0, 1.0) as f32;
    }
    out
}

/// Independent occupancy.
fn random(r: &mut SplitMix64) -> Vec<f32> {
    let fill = uniform(r, 0.02, 1.0);
    let constant = r.below(2) == 0;
    (0..WINDOW_VOXELS)
        .map(|_| {
            if r.next_f64() < fill {
                if constant {
                    1.0
                } else {
                    r.next_f64().max(1e-3) as f32
                }
            } else {
                0.0
            }
        })
        .collect()
}

/// A 16³ volume of the paper's families.
fn equivalent(r: &mut SplitMix64) -> Vec<f32> {
    let seed = r.next_u64() | 1 << 40;
    let (grid, _, _) = crate::dataset::volume(seed, WINDOW, r.below(1 << 20) as usize);
    grid.sigma_t().to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_are_seeded_occupied_and_peak_at_one() {
        let a = patterns(7, 64);
        assert_eq!(a, patterns(7, 64));
        assert_ne!(a, patterns(8, 64));
        for p in a.chunks(WINDOW_VOXELS) {
            let peak = p.iter().fold(0.0f32, |m, &v| m.max(v));
            assert_eq!(peak, 1.0);
            assert!(p.iter().all(|&v| (0.0..=1.0).contains(&v)));
        }
        // Edges: most patterns are neither empty nor full (they carry a boundary).
        let partial = a.chunks(WINDOW_VOXELS).filter(|p| p.contains(&0.0)).count();
        assert!(partial > 32, "{partial} of 64 have an empty voxel");
    }
}
