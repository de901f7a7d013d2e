//! Batched inference: queries in a volume's unit cube ([`Model::query`]), and a whole grid as one
//! volume behind the same [`ThroughputEstimator`] interface as the exact tracer
//! ([`NeuralVolume`]).
//!
//! A volume's latent `w_n` is computed once ([`NeuralVolume::new`]); rays are then answered in
//! large batches. A ray that misses the grid's box costs a slab test and gets τ = 1, M = 0 without
//! the network. The model works in the unit cube: a grid of world edge `L` is read with
//! `σ_local = σ_world × L` and entry points `(p − lo) / L`, which leaves every optical depth as it
//! is, so the box must be a cube.

use crate::model::{Model, ModelError};
use candle_core::Tensor;
use ground_truth::{DVec3, Ray, Throughput, ThroughputEstimator, TraceError, clip_to_box};
use voxel_grid::VoxelGrid;

/// One query in a volume's unit cube.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalQuery {
    /// Index of the volume's latent in the batch passed to [`Model::query`].
    pub volume: u32,
    /// Light azimuth, radians (convention of [`ground_truth::direction_towards_light`]).
    pub phi: f32,
    /// Light polar angle, radians.
    pub theta: f32,
    /// Where the ray enters (or starts inside) the unit cube.
    pub entry: [f32; 3],
}

impl LocalQuery {
    /// A dataset query against volume `volume`.
    pub fn from_query(volume: u32, q: &crate::dataset::Query) -> Self {
        LocalQuery {
            volume,
            phi: q.phi as f32,
            theta: q.theta as f32,
            entry: [q.entry.x as f32, q.entry.y as f32, q.entry.z as f32],
        }
    }

    /// The query for a ray travelling along the unit vector `dir` from `entry`.
    pub fn from_travel(volume: u32, entry: DVec3, dir: DVec3) -> Self {
        // The light lies along −dir.
        let towards = -dir;
        let theta = towards.z.clamp(-1.0, 1.0).acos();
        let phi = towards.y.atan2(towards.x);
        LocalQuery {
            volume,
            phi: phi as f32,
            theta: theta as f32,
            entry: [entry.x as f32, entry.y as f32, entry.z as f32],
        }
    }
}

/// The direction `(φ, θ)` every query shares (bit for bit), if they share one: a directional
/// render, where per-direction work is done once.
pub(crate) fn shared_direction(queries: &[LocalQuery]) -> Option<(f32, f32)> {
    let first = queries.first()?;
    queries
        .iter()
        .all(|q| {
            q.phi.to_bits() == first.phi.to_bits() && q.theta.to_bits() == first.theta.to_bits()
        })
        .then_some((first.phi, first.theta))
}

/// `(optical depth, occluded)` from the network's `(optical depth, occlusion logit)` pairs, or
/// the first pair that is not finite as an error.
fn answers(raw: Vec<(f32, f32)>) -> Result<Vec<(f64, bool)>, ModelError> {
    if let Some(&(optical_depth, logit)) =
        raw.iter().find(|(o, l)| !(o.is_finite() && l.is_finite()))
    {
        return Err(ModelError::NonFiniteOutput {
            optical_depth,
            logit,
        });
    }
    Ok(raw.into_iter().map(|(o, l)| (o as f64, l >= 0.0)).collect())
}

/// Queries per tensor batch: large enough to amortise the per-call overhead, small enough to
/// keep a batch's intermediates in a few MB.
pub const QUERY_BATCH: usize = 32_768;

impl Model {
    /// `(optical depth, occluded)` for each query against `latents` `[B, D]`, in batches of
    /// [`QUERY_BATCH`]. When every query shares one direction (a directional render) and the
    /// model has per-direction latents, z_τ is computed once per volume, not per query.
    pub fn query(
        &self,
        latents: &Tensor,
        queries: &[LocalQuery],
    ) -> Result<Vec<(f64, bool)>, ModelError> {
        if let Some(raw) = self.lattice_query(latents, queries)? {
            return answers(raw);
        }
        let device = self.device().clone();
        let mut out = Vec::with_capacity(queries.len());
        // One direction for every query (a directional render): z_τ once per volume.
        let directional = match shared_direction(queries) {
            Some((phi, theta)) => self.directional_latents(latents, phi, theta)?,
            None => None,
        };
        for chunk in queries.chunks(QUERY_BATCH) {
            let n = chunk.len();
            let volume = Tensor::from_vec(chunk.iter().map(|q| q.volume).collect(), n, &device)?;
            let entry = Tensor::from_vec(
                chunk.iter().flat_map(|q| q.entry).collect(),
                (n, 3),
                &device,
            )?;
            let p = match &directional {
                Some(z_tau) => self.predict_directional(
                    z_tau,
                    &volume,
                    &entry,
                    (chunk[0].phi, chunk[0].theta),
                )?,
                None => {
                    let angles = Tensor::from_vec(
                        chunk.iter().flat_map(|q| [q.phi, q.theta]).collect(),
                        (n, 2),
                        &device,
                    )?;
                    self.predict(latents, &volume, &angles, &entry)?
                }
            };
            let od = p.optical_depth.to_vec1::<f32>()?;
            let logit = p.occlusion_logit.to_vec1::<f32>()?;
            out.extend(od.into_iter().zip(logit));
        }
        answers(out)
    }
}

/// A whole grid answered by the model as one volume.
pub struct NeuralVolume<'m> {
    model: &'m Model,
    latent: Tensor,
    lo: DVec3,
    hi: DVec3,
    edge: f64,
}

impl<'m> NeuralVolume<'m> {
    /// Encodes `grid` once. It must be an `N³` grid with `N` a power of two and a cubic box.
    pub fn new(model: &'m Model, grid: &VoxelGrid) -> Result<Self, ModelError> {
        let [nx, ny, nz] = grid.resolution();
        let (lo, hi) = ground_truth::grid_box(grid);
        let size = hi - lo;
        let edge = size.x;
        let cubic = (size.y - edge).abs() <= 1e-6 * edge && (size.z - edge).abs() <= 1e-6 * edge;
        if nx != ny || ny != nz || !nx.is_power_of_two() || !cubic {
            return Err(ModelError::UnsupportedGrid {
                resolution: grid.resolution(),
                extent: size.to_array(),
            });
        }
        let local: Vec<f32> = grid
            .sigma_t()
            .iter()
            .map(|&s| (s as f64 * edge) as f32)
            .collect();
        let latent = model.encode(&local, nx)?;
        Ok(Self {
            model,
            latent,
            lo,
            hi,
            edge,
        })
    }

    /// Throughput of each ray, in order.
    pub fn trace_rays(&self, rays: &[Ray]) -> Result<Vec<Throughput>, ModelError> {
        let mut queries = Vec::with_capacity(rays.len());
        let mut hit = Vec::with_capacity(rays.len());
        for ray in rays {
            match clip_to_box(ray, self.lo, self.hi) {
                Some((t0, t1)) if t1 > t0 => {
                    let entry = (ray.at(t0) - self.lo) / self.edge;
                    queries.push(LocalQuery::from_travel(0, entry, ray.direction()));
                    hit.push(true);
                }
                _ => hit.push(false),
            }
        }
        let answers = self.model.query(&self.latent, &queries)?;
        let mut answers = answers.into_iter();
        Ok(hit
            .into_iter()
            .map(|h| match (h, h.then(|| answers.next()).flatten()) {
                (true, Some((od, occluded))) => Throughput {
                    tau: (-od).exp(),
                    optical_depth: od,
                    occluded,
                    voxels_visited: 0,
                },
                _ => Throughput::CLEAR,
            })
            .collect())
    }
}

impl ThroughputEstimator for NeuralVolume<'_> {
    fn trace(&self, rays: &[Ray]) -> Result<Vec<Throughput>, TraceError> {
        self.trace_rays(rays)
            .map_err(|e| TraceError::estimator(e.is_bad_input(), e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_direction_reuses_z_tau_and_gives_the_per_query_answers() {
        let config = ModelConfig {
            latent: 8,
            hidden: 16,
            encoder: Encoder::Mlp,
            angle_encoding: InputEncoding::Learned,
            position_encoding: InputEncoding::Fourier,
            frequencies: 2,
            readout: Readout::Mlp,
            lattice: None,
        };
        let model = Model::new(config, 2).unwrap();
        let sigma: Vec<f32> = (0..3 * 64).map(|i| (i % 5) as f32).collect();
        let latents = model.encode(&sigma, 4).unwrap();
        let mut rng = SplitMix64::new(6);
        let queries: Vec<LocalQuery> = (0..500)
            .map(|i| LocalQuery {
                volume: (i % 3) as u32,
                phi: 0.7,
                theta: 1.1,
                entry: [rng.next_f64() as f32, rng.next_f64() as f32, 0.0],
            })
            .collect();
        assert!(
            model
                .directional_latents(&latents, 0.7, 1.1)
                .unwrap()
                .is_some()
        );
        let shared = model.query(&latents, &queries).unwrap();
        // The per-query path, straight through `predict`.
        let dev = model.device();
        let n = queries.len();
        let p = model
            .predict(
                &latents,
                &Tensor::from_vec(queries.iter().map(|q| q.volume).collect(), n, dev).unwrap(),
                &Tensor::from_vec([0.7f32, 1.1].repeat(n), (n, 2), dev).unwrap(),
                &Tensor::from_vec(queries.iter().flat_map(|q| q.entry).collect(), (n, 3), dev)
                    .unwrap(),
            )
            .unwrap();
        let od = p.optical_depth.to_vec1::<f32>().unwrap();
        for (a, b) in shared.iter().zip(od) {
            assert!((a.0 - b as f64).abs() <= 1e-6 * (1.0 + a.0), "{a:?} vs {b}");
        }
    }
    use crate::model::{Encoder, InputEncoding, ModelConfig, Readout};
    use ground_truth::{DdaTracer, Skipping};
    use voxel_grid::Bounds;
    use voxel_grid::random::SplitMix64;

    #[test]
    fn a_chord_model_traces_small_grids_in_any_cubic_box_exactly_and_misses_are_clear() {
        let model = Model::new(ModelConfig::chord(64), 1).unwrap();
        let mut rng = SplitMix64::new(4);
        let sigma: Vec<f32> = (0..64).map(|_| 3.0 * rng.next_f64() as f32).collect();
        let bounds = Bounds::new([-1.0, 2.0, 0.5], [1.0, 4.0, 2.5]).unwrap();
        let grid = VoxelGrid::new([4; 3], bounds, sigma).unwrap();
        let neural = NeuralVolume::new(&model, &grid).unwrap();
        let exact = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
        let rays: Vec<Ray> = (0..3000)
            .map(|_| {
                let o = DVec3::new(
                    -3.0 + 6.0 * rng.next_f64(),
                    0.0 + 6.0 * rng.next_f64(),
                    -1.5 + 6.0 * rng.next_f64(),
                );
                let target = DVec3::new(
                    -1.0 + 2.0 * rng.next_f64(),
                    2.0 + 2.0 * rng.next_f64(),
                    0.5 + 2.0 * rng.next_f64(),
                );
                Ray::new(o, target - o + 0.3 * DVec3::X).unwrap()
            })
            .collect();
        let got = neural.trace_rays(&rays).unwrap();
        let mut misses = 0;
        for (ray, g) in rays.iter().zip(&got) {
            let e = exact.trace_ray(ray);
            assert!(
                (g.optical_depth - e.optical_depth).abs() <= 2e-4 * (1.0 + e.optical_depth),
                "{g:?} vs {e:?}"
            );
            if clip_to_box(ray, DVec3::new(-1.0, 2.0, 0.5), DVec3::new(1.0, 4.0, 2.5)).is_none() {
                misses += 1;
                assert_eq!(*g, Throughput::CLEAR);
            }
        }
        assert!(misses > 20, "{misses}");
        // Not a power-of-two cube, or not a cubic box: clear errors.
        let odd = VoxelGrid::new([3; 3], Bounds::unit(), vec![1.0; 27]).unwrap();
        assert!(matches!(
            NeuralVolume::new(&model, &odd),
            Err(ModelError::UnsupportedGrid {
                resolution: [3, 3, 3],
                ..
            })
        ));
        let flat = VoxelGrid::new(
            [4; 3],
            Bounds::new([0.0; 3], [1.0, 1.0, 2.0]).unwrap(),
            vec![1.0; 64],
        )
        .unwrap();
        let e = NeuralVolume::new(&model, &flat).err().unwrap().to_string();
        assert!(e.contains("cubic"), "{e}");
    }
}
