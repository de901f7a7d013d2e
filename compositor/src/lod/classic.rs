//! The non-learned level-of-detail methods: one walk of the beam's centre ray through the cells
//! of its level, each cell answering from its statistics ([`super::levels::CellStats`]).
//!
//! - [`Classic::Mip`] traces the level's mip-map (mean σ_t per cell) with the exact tracer, its
//!   skipping and its SIMD lanes; a beam is occluded or not as its centre ray is.
//! - [`Classic::Table`] gives each cell the σ_t of its three axis tables blended by the direction
//!   (weights `|d_a|^p / Σ |d_b|^p`), and [`Classic::Gamma`] a non-exponential transmittance
//!   `(1 + v/μ)^(−μ²/v)`: the mean of `exp(−X)` for an optical depth `X` Gamma-distributed over
//!   the beam with mean `μ = σ̄ ℓ` and variance `v = V ℓ²`, `V` the cell's column variance per
//!   unit length² blended the same way. Both take the occluded fraction from the cells' empty
//!   columns: the beam's unoccluded fraction is the product over its cells of the blended fraction
//!   of columns that cross nothing, raised to the share of a mean chord the centre ray crosses.
//!
//! The blend's power and the variance's scale were chosen on validation volumes
//! (`BENCHMARKS.md`, "Transmittance at a level of detail").

use super::Pyramid;
use ground_truth::beam::{Beam, BeamEstimator, BeamThroughput};
use ground_truth::lattice::Segment;
use ground_truth::{DVec3, DdaTracer, Ray, Skipping, ThroughputEstimator, TraceError};
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

/// Which non-learned method answers each cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Classic {
    /// Mean σ_t per cell.
    Mip,
    /// Equivalent σ_t per cell along each axis, blended by direction.
    Table,
    /// A Gamma-distributed optical depth per cell.
    Gamma,
}

/// The power of `|d_a|` in the direction blend of the axis tables.
pub const BLEND_POWER: f64 = 2.0;
/// The factor on the blended column variance of [`Classic::Gamma`].
pub const VARIANCE_SCALE: f64 = 1.0;

/// A non-learned level-of-detail method over a pyramid, with the exact tracer for level 0.
pub struct ClassicLod<'a> {
    pyramid: &'a Pyramid,
    exact: &'a dyn ThroughputEstimator,
    method: Classic,
    /// The mip-map tracers of the levels asked for so far, by level.
    mips: Mutex<Vec<Option<Arc<DdaTracer<'static>>>>>,
}

impl<'a> ClassicLod<'a> {
    /// `method` over `pyramid`, beams under two voxels wide traced by `exact`.
    pub fn new(pyramid: &'a Pyramid, exact: &'a dyn ThroughputEstimator, method: Classic) -> Self {
        Self {
            pyramid,
            exact,
            method,
            mips: Mutex::new(vec![None; pyramid.top() as usize + 1]),
        }
    }

    /// The exact tracer of level `l`'s mip-map, built on first use.
    fn mip(&self, l: u32) -> Result<Arc<DdaTracer<'static>>, TraceError> {
        let mut mips = self.mips.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(t) = &mips[l as usize] {
            return Ok(t.clone());
        }
        let grid = self
            .pyramid
            .level(l)
            .mip_grid(self.pyramid.lo(), self.pyramid.voxel())
            .map_err(|e| TraceError::estimator(false, e))?;
        let tracer = Arc::new(DdaTracer::owning(grid, Skipping::Auto, None)?);
        mips[l as usize] = Some(tracer.clone());
        Ok(tracer)
    }

    /// One beam's walk through level `l` with the axis tables or the Gamma cells.
    fn walk(&self, l: u32, ray: &Ray, segments: &mut Vec<Segment>) -> BeamThroughput {
        let level = self.pyramid.level(l);
        self.pyramid
            .lattice(l)
            .segments(ray.origin(), ray.direction(), ray.t_max(), segments);
        let d = ray.direction();
        let w = blend_weights(d);
        let edge = self.pyramid.voxel() * level.edge_voxels() as f64;
        // A cell's mean chord along d: its volume over its projected area.
        let mean_chord = edge / (d.x.abs() + d.y.abs() + d.z.abs());
        let (mut depth, mut log_tau, mut log_clear) = (0.0f64, 0.0f64, 0.0f64);
        for s in segments.iter() {
            let Some(slot) = level.slot(s.cell) else {
                continue;
            };
            let c = &level.stats[slot];
            let length = s.t1 - s.t0;
            let blend = |v: [f32; 3]| (0..3).map(|a| w[a] * v[a] as f64).sum::<f64>();
            match self.method {
                Classic::Table => depth += blend(c.sigma_eq) * length,
                Classic::Gamma => {
                    let mu = c.mean as f64 * length;
                    let v = VARIANCE_SCALE * blend(c.variance) * length * length;
                    log_tau += gamma_log_transmittance(mu, v);
                }
                Classic::Mip => unreachable!("the mip-map is traced, not walked"),
            }
            let clear = blend(c.empty).clamp(0.0, 1.0);
            log_clear += clear.ln() * (length / mean_chord).min(1.0);
        }
        BeamThroughput {
            tau: (-depth + log_tau).exp().clamp(0.0, 1.0),
            occluded: (1.0 - log_clear.exp()).clamp(0.0, 1.0),
        }
    }
}

/// The direction blend's weights `|d_a|^p / Σ |d_b|^p`.
pub fn blend_weights(d: DVec3) -> [f64; 3] {
    let p = [d.x, d.y, d.z].map(|c| c.abs().powf(BLEND_POWER));
    let sum: f64 = p.iter().sum();
    p.map(|v| v / sum)
}

/// `ln E[exp(−X)]` for `X` Gamma-distributed with mean `mu ≥ 0` and variance `v ≥ 0`:
/// `−(μ²/v) ln(1 + v/μ)`, and `−μ` as `v → 0`.
pub fn gamma_log_transmittance(mu: f64, v: f64) -> f64 {
    if mu <= 0.0 {
        return 0.0;
    }
    let r = v / mu;
    if r < 1e-8 {
        return -mu;
    }
    -(mu / r) * r.ln_1p()
}

impl BeamEstimator for ClassicLod<'_> {
    fn trace_beams(&self, beams: &[Beam]) -> Result<Vec<BeamThroughput>, TraceError> {
        let mut out = vec![BeamThroughput::CLEAR; beams.len()];
        let mut by_level: Vec<Vec<usize>> = vec![Vec::new(); self.pyramid.top() as usize + 1];
        for (i, b) in beams.iter().enumerate() {
            by_level[self.pyramid.level_for(b.width()) as usize].push(i);
        }
        for (l, members) in by_level.iter().enumerate() {
            if members.is_empty() {
                continue;
            }
            if l == 0 || self.method == Classic::Mip {
                let rays: Vec<Ray> = members.iter().map(|&i| *beams[i].ray()).collect();
                let answers = if l == 0 {
                    self.exact.trace(&rays)?
                } else {
                    self.mip(l as u32)?.trace(&rays)?
                };
                for (&i, t) in members.iter().zip(answers) {
                    out[i] = BeamThroughput {
                        tau: t.tau,
                        occluded: t.occluded as u8 as f64,
                    };
                }
                continue;
            }
            let answers: Vec<BeamThroughput> = members
                .par_iter()
                .with_min_len(64)
                .map_init(Vec::new, |segments, &i| {
                    self.walk(l as u32, beams[i].ray(), segments)
                })
                .collect();
            for (&i, t) in members.iter().zip(answers) {
                out[i] = t;
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxel_grid::sparse::SparseGrid;
    use voxel_grid::{Bounds, VoxelGrid};

    #[test]
    fn gamma_transmittance_tends_to_beer_lambert_and_exceeds_it() {
        assert!((gamma_log_transmittance(0.7, 0.0) + 0.7).abs() < 1e-15);
        assert!((gamma_log_transmittance(0.7, 1e-12) + 0.7).abs() < 1e-9);
        // Depth 0 or 2 with equal odds has mean 1, variance 1: E[e^−X] = (1 + e^−2) / 2 ≈ 0.568;
        // the Gamma of the same moments gives 2^−1 = 0.5, above Beer–Lambert's e^−1 ≈ 0.368.
        assert!((gamma_log_transmittance(1.0, 1.0) - 0.5f64.ln()).abs() < 1e-12);
        assert_eq!(gamma_log_transmittance(0.0, 3.0), 0.0);
    }

    #[test]
    fn every_method_is_exact_on_a_constant_grid_along_an_axis() {
        let g = VoxelGrid::filled([16, 16, 16], Bounds::unit(), 3.0).unwrap();
        let sparse = SparseGrid::from_dense(&g).unwrap();
        let pyramid = Pyramid::build(&sparse).unwrap();
        let exact = DdaTracer::new(&g);
        let ray = Ray::new(DVec3::new(0.3, 0.6, -1.0), DVec3::Z).unwrap();
        for method in [Classic::Mip, Classic::Table, Classic::Gamma] {
            let lod = ClassicLod::new(&pyramid, &exact, method);
            for width in [0.05, 0.2, 0.5] {
                let t = lod.trace_beams(&[Beam::new(ray, width).unwrap()]).unwrap()[0];
                assert!(
                    (t.tau - (-3.0f64).exp()).abs() < 1e-12,
                    "{method:?} {width}: {t:?}"
                );
                assert_eq!(t.occluded, 1.0);
            }
        }
    }
}
