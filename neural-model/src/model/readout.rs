//! The readouts beyond `predict`: the consistency term, per-direction latents, the chord code's
//! sparse reading and the lattice chords.

use super::*;
use layers::*;

impl Model {
    /// The lattice readout's self-consistency: how far g_w is from coarsening like a mip-map, on
    /// composites of latents the batch already holds. `children` (a multiple of 8 indices into
    /// `latents` `[B, D]`) forms `children.len() / 8` composite volumes of eight children each, in
    /// g_w's `(dz, dy, dx)` order. A composite's latent `w = g_w(children)` should decode (through
    /// both `B` and `V`) to what its children decode to, block-averaged 2³ into their octants; the
    /// result is the mean squared difference relative to the target's mean square (the target
    /// carries no gradient), averaged over the levels of composites of composites that the
    /// children make (eight composites make one of the next level, and so on). `None` for the
    /// other readouts.
    ///
    /// Why: training sees sizes 1, 2 and 4 only, so the shared linear g_w is only ever applied to
    /// children from the subspace of codes of 2³-voxel cubes; what it does with the codes of 4³
    /// cubes — everything that matters at size 8 — is set by nothing but its initialisation
    /// (measured: size-8 wMAPE 0.24 with a random g_w). The term asks, without any size-8 data or
    /// labels, that coarsening a coarsened volume behave like coarsening it once.
    pub fn consistency_loss(
        &self,
        latents: &Tensor,
        children: &[u32],
    ) -> Result<Option<Tensor>, ModelError> {
        let Head::Lattice {
            lattice,
            decode,
            mix,
            ..
        } = &self.head
        else {
            return Ok(None);
        };
        let (l, d, k) = (*lattice, self.config.latent, children.len() / 8);
        if k == 0 {
            return Ok(None);
        }
        let index = Tensor::from_vec(children[..8 * k].to_vec(), 8 * k, &self.device)?;
        let both = Tensor::cat(&[decode, mix], 0)?;
        // Level one composites the batch's latents (gradients reach the encoder too); each
        // further level composites the previous level's parents in eights, detached, so the term
        // also covers the deeper coarsenings of sizes 16 and up.
        let mut level = latents.index_select(&index, 0)?;
        let (mut total, mut levels) = (None::<Tensor>, 0usize);
        while level.dim(0)? >= 8 {
            let k = level.dim(0)? / 8;
            let kids = level.narrow(0, 0, 8 * k)?;
            let (term, parent) = self.consistency_level(&kids, &both, l, d)?;
            total = Some(match total {
                Some(t) => (t + term)?,
                None => term,
            });
            levels += 1;
            level = parent.detach();
        }
        Ok(total
            .map(|t| t.affine(1.0 / levels as f64, 0.0))
            .transpose()?)
    }

    /// One level of [`Model::consistency_loss`]: the relative squared error of `kids.len() / 8`
    /// composites, and the composites' latents.
    pub(super) fn consistency_level(
        &self,
        kids: &Tensor,
        both: &Tensor,
        l: usize,
        d: usize,
    ) -> Result<(Tensor, Tensor), ModelError> {
        let (h, k) = (l / 2, kids.dim(0)? / 8);
        let parent =
            conv2x2x2(&kids.reshape((k, 2, 2, 2, d))?, &self.conv_weight, None)?.reshape((k, d))?;
        let decoded = parent.matmul(&both.t()?)?;
        // The children's decodings `[K, oz, oy, ox, head, cz, fz, cy, fy, cx, fx]`, averaged over
        // the fine offsets and laid out at parent resolution `[K, head, oz, cz, oy, cy, ox, cx]`.
        let child = kids.detach().matmul(&both.detach().t()?)?;
        let child = child
            .reshape(vec![k, 2, 2, 2, 2, h, 2, h, 2, h, 2])?
            .sum_keepdim(10)?
            .sum_keepdim(8)?
            .sum_keepdim(6)?
            .affine(1.0 / 8.0, 0.0)?
            .reshape(vec![k, 2, 2, 2, 2, h, h, h])?
            .permute(vec![0, 4, 1, 5, 2, 6, 3, 7])?
            .contiguous()?
            .reshape((k, 2 * l * l * l))?;
        let scale = child.sqr()?.mean_all()?.affine(1.0, 1e-12)?;
        let error = (decoded - &child)?.sqr()?.mean_all()?;
        Ok((error.broadcast_div(&scale)?, parent))
    }

    /// The chord lengths of each query's ray through the `l³` lattice, `[Q, l³]` (data, not in the
    /// graph): the geometric input of the lattice readout.
    pub(super) fn chord_matrix(
        &self,
        l: usize,
        angles: &Tensor,
        entry: &Tensor,
    ) -> Result<Tensor, ModelError> {
        use rayon::prelude::*;
        let cells = l * l * l;
        let angles = f32_values(angles)?;
        let entry = f32_values(entry)?;
        let q = angles.len() / 2;
        let mut out = vec![0.0f32; q * cells];
        out.par_chunks_mut(cells)
            .enumerate()
            .with_min_len(256)
            .for_each_init(Vec::new, |ell, (i, row)| {
                query_chords(&angles, &entry, i, l, ell);
                for &(c, len) in ell.iter() {
                    row[c as usize] += len as f32;
                }
            });
        Ok(Tensor::from_vec(out, (q, cells), &self.device)?)
    }

    /// f_τ(z_τ, f_x(entry)) of the MLP readout.
    pub(super) fn mlp_readout(
        &self,
        position_mlp: Option<&Mlp>,
        f_tau: &Mlp,
        z_tau: &Tensor,
        entry: &Tensor,
    ) -> Result<Prediction, ModelError> {
        let z_x = match position_mlp {
            Some(mlp) => mlp.forward(entry)?.relu()?,
            None => self.fourier(entry)?,
        };
        let out = f_tau.forward(&Tensor::cat(&[z_tau, &z_x], 1)?)?;
        Ok(Prediction {
            optical_depth: softplus(&out.narrow(1, 0, 1)?.squeeze(1)?)?,
            raw_optical_depth: None,
            occlusion_logit: out.narrow(1, 1, 1)?.squeeze(1)?,
        })
    }

    /// For one illumination direction (a directional render): z_τ = g_τ(z_ω, w_n) of every
    /// volume of `latents` `[B, D]`, computed once — `None` for the chord readout, whose reading
    /// has no per-direction latent.
    pub fn directional_latents(
        &self,
        latents: &Tensor,
        phi: f32,
        theta: f32,
    ) -> Result<Option<Tensor>, ModelError> {
        let b = latents.dim(0)?;
        match &self.head {
            Head::Mlp { g_tau, .. } => {
                let angles = Tensor::from_vec([phi, theta].repeat(b), (b, 2), &self.device)?;
                let z_omega = match &self.angle_mlp {
                    Some(mlp) => mlp.forward(&angles)?.relu()?,
                    None => self.fourier(&self.light_direction(&angles)?)?,
                };
                Ok(Some(
                    g_tau
                        .forward(&Tensor::cat(&[latents, &z_omega], 1)?)?
                        .relu()?,
                ))
            }
            Head::Lattice {
                decode, angle, mix, ..
            } => {
                let angles = Tensor::from_vec(vec![phi, theta], (1, 2), &self.device)?;
                let z_omega = self.fourier(&self.light_direction(&angles)?)?;
                Ok(Some(lattice_latent(latents, &z_omega, decode, angle, mix)?))
            }
            Head::Chord { .. } => Ok(None),
        }
    }

    /// Predictions from [`Model::directional_latents`] for that direction `(phi, theta)`:
    /// `z_tau` `[B, H]`, `volume` `[Q]`, `entry` `[Q, 3]` — the same numbers as
    /// [`Model::predict`] with that direction.
    pub fn predict_directional(
        &self,
        z_tau: &Tensor,
        volume: &Tensor,
        entry: &Tensor,
        (phi, theta): (f32, f32),
    ) -> Result<Prediction, ModelError> {
        let z = z_tau.index_select(volume, 0)?;
        match &self.head {
            Head::Mlp {
                position_mlp,
                f_tau,
                ..
            } => self.mlp_readout(position_mlp.as_ref(), f_tau, &z, entry),
            Head::Lattice {
                lattice, occlusion, ..
            } => {
                let q = z.dim(0)?;
                let angles = Tensor::from_vec([phi, theta].repeat(q), (q, 2), &self.device)?;
                let ell = self.chord_matrix(*lattice, &angles, entry)?;
                lattice_readout(&z, &ell, occlusion)
            }
            Head::Chord { .. } => Err(ModelError::NotInThisReadout {
                readout: "chord",
                what: "directional latents",
            }),
        }
    }

    /// True for the chord readout.
    pub fn is_chord(&self) -> bool {
        matches!(self.head, Head::Chord { .. })
    }

    /// The MLP readout's angle-conditioned latent z_τ = g_τ(w_n, z_ω) of every volume of
    /// `latents` `[B, D]` under every angle `(φ, θ)` (radians): row `v·A + a`, row-major. The chord
    /// readout has no such vector (see [`crate::analysis`]).
    pub fn angle_conditioned(
        &self,
        latents: &Tensor,
        angles: &[(f64, f64)],
    ) -> Result<Vec<f64>, ModelError> {
        let (b, a) = (latents.dim(0)?, angles.len());
        let volume: Vec<u32> = (0..b * a).map(|i| (i / a) as u32).collect();
        let flat: Vec<f32> = (0..b * a)
            .flat_map(|i| [angles[i % a].0 as f32, angles[i % a].1 as f32])
            .collect();
        let angles = Tensor::from_vec(flat, (b * a, 2), &self.device)?;
        let w = latents.index_select(&Tensor::from_vec(volume, b * a, &self.device)?, 0)?;
        let z_tau = match &self.head {
            Head::Mlp { g_tau, .. } => {
                let z_omega = match &self.angle_mlp {
                    Some(mlp) => mlp.forward(&angles)?.relu()?,
                    None => self.fourier(&self.light_direction(&angles)?)?,
                };
                g_tau.forward(&Tensor::cat(&[&w, &z_omega], 1)?)?.relu()?
            }
            Head::Lattice {
                decode, angle, mix, ..
            } => {
                let z_omega = self.fourier(&self.light_direction(&angles)?)?;
                lattice_latent(&w, &z_omega, decode, angle, mix)?
            }
            Head::Chord { .. } => {
                return Err(ModelError::NotInThisReadout {
                    readout: "chord",
                    what: "angle-conditioned latent z_τ = g_τ(z_ω, w_n)",
                });
            }
        };
        Ok(z_tau
            .flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    /// For each query: the optical depth `max(0, ℓ · w)` and whether the ray crosses a cell with
    /// a positive code.
    pub(super) fn chord_reading(
        &self,
        lattice: usize,
        latents: &Tensor,
        volume: &Tensor,
        angles: &Tensor,
        entry: &Tensor,
    ) -> Result<(Vec<f32>, Vec<bool>), ModelError> {
        use rayon::prelude::*;
        let cells = lattice.pow(3);
        let codes = f32_values(latents)?;
        let volume = volume.to_vec1::<u32>()?;
        let angles = f32_values(angles)?;
        let entry = f32_values(entry)?;
        let q = volume.len();
        let b = codes.len() / cells;
        if let Some(&bad) = volume.iter().find(|&&v| v as usize >= b) {
            return Err(ModelError::VolumeOutOfRange {
                volume: bad,
                latents: b,
            });
        }
        // A cell counts as occupied above 1e-4 of its volume's largest code value: g_w's f32
        // sums leave rounding residue of about 1e-7 relative in cells that are empty.
        let positive: Vec<f32> = codes
            .chunks(cells)
            .map(|c| 1e-4 * c.iter().fold(0.0f32, |m, w| m.max(w.abs())))
            .collect();
        let mut od = vec![0.0f32; q];
        let mut crossed = vec![false; q];
        const CHUNK: usize = 512;
        od.par_chunks_mut(CHUNK)
            .zip(crossed.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(chunk, (od, crossed))| {
                let mut ell = Vec::new();
                for (r, (od, crossed)) in od.iter_mut().zip(crossed.iter_mut()).enumerate() {
                    let i = chunk * CHUNK + r;
                    query_chords(&angles, &entry, i, lattice, &mut ell);
                    let v = volume[i] as usize;
                    let code = &codes[v * cells..][..cells];
                    let mut depth = 0.0f64;
                    *crossed = false;
                    for &(c, len) in &ell {
                        let w = code[c as usize];
                        depth += w as f64 * len;
                        *crossed |= w > positive[v] && len > 0.0;
                    }
                    *od = depth.max(0.0) as f32;
                }
            });
        Ok((od, crossed))
    }

    /// The lattice readout's answers for queries, computed sparsely: per volume `B·w` and `V·w`
    /// once (`[B, L³]` each), per query only the at most `3L − 2` lattice cells its chord
    /// crosses — the same numbers as [`Model::predict`] (which builds the dense `[Q, L³]` chord
    /// matrix for the autograd graph) without touching the other cells: `(optical depth,
    /// occlusion logit)` per query, checked by the caller. `None` for the other readouts.
    pub(crate) fn lattice_query(
        &self,
        latents: &Tensor,
        queries: &[crate::estimator::LocalQuery],
    ) -> Result<Option<Vec<(f32, f32)>>, ModelError> {
        use rayon::prelude::*;
        let Head::Lattice {
            lattice,
            decode,
            angle,
            mix,
            occlusion,
        } = &self.head
        else {
            return Ok(None);
        };
        let l = *lattice;
        let cells = l * l * l;
        let base = latents
            .matmul(&decode.t()?)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let mixed = latents.matmul(&mix.t()?)?.flatten_all()?.to_vec1::<f32>()?;
        let b = base.len() / cells;
        if let Some(bad) = queries.iter().find(|q| q.volume as usize >= b) {
            return Err(ModelError::VolumeOutOfRange {
                volume: bad.volume,
                latents: b,
            });
        }
        let (features, width) = (self.config.frequencies, angle.dim(1)?);
        let u = angle.flatten_all()?.to_vec1::<f32>()?;
        let gate = occlusion.to_plain()?;
        // z_ω of the light direction, as `fourier(light_direction(angles))` lays it out:
        // [v, sin(π·2⁰v), cos(π·2⁰v), sin(π·2¹v), …], each part three wide.
        let z_omega = |phi: f32, theta: f32| -> Vec<f32> {
            let v = [
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            ];
            let mut z = v.to_vec();
            for k in 0..features {
                let scale = (std::f64::consts::PI * 2f64.powi(k as i32)) as f32;
                z.extend(v.iter().map(|x| (x * scale).sin()));
                z.extend(v.iter().map(|x| (x * scale).cos()));
            }
            debug_assert_eq!(z.len(), width);
            z
        };
        let gain_of = |z: &[f32], c: usize| -> f32 {
            u[c * width..(c + 1) * width]
                .iter()
                .zip(z)
                .map(|(a, b)| a * b)
                .sum()
        };
        // One direction for every query (a directional render): U·z_ω once for every cell.
        let shared = crate::estimator::shared_direction(queries).map(|(phi, theta)| {
            let z = z_omega(phi, theta);
            (0..cells).map(|c| gain_of(&z, c)).collect::<Vec<f32>>()
        });
        let answers: Vec<(f32, f32)> = queries
            .par_iter()
            .with_min_len(256)
            .map_init(Vec::new, |ell, q| {
                let dir = ground_truth::light_travel_direction(q.phi as f64, q.theta as f64);
                let x = ground_truth::DVec3::new(
                    q.entry[0] as f64,
                    q.entry[1] as f64,
                    q.entry[2] as f64,
                );
                crate::lattice::chords(x, dir, l, ell);
                let z = match shared {
                    Some(_) => Vec::new(),
                    None => z_omega(q.phi, q.theta),
                };
                let v = q.volume as usize;
                let (mut od, mut positive, mut total) = (0.0f32, 0.0f32, 0.0f32);
                for &(c, len) in ell.iter() {
                    let c = c as usize;
                    let gain = match &shared {
                        Some(g) => g[c],
                        None => gain_of(&z, c),
                    };
                    let value = base[v * cells + c] + gain * mixed[v * cells + c];
                    let len = len as f32;
                    od += len * value;
                    positive += len * value.max(0.0);
                    total += len;
                }
                let od = od.max(0.0);
                let log = |t: f32| (t + 1e-6).ln();
                let logit = gate.first_output(&[log(od), log(positive), log(total)]);
                (od, logit)
            })
            .collect();
        Ok(Some(answers))
    }
}

/// The values of `t`, any shape and float type, as f32s in row-major order.
fn f32_values(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

/// The chords of query `i` (its angles `(φ, θ)` at `angles[2i..]`, its entry point at
/// `entry[3i..]`) through the `lattice³` cells, into `ell`.
fn query_chords(
    angles: &[f32],
    entry: &[f32],
    i: usize,
    lattice: usize,
    ell: &mut Vec<(u32, f64)>,
) {
    let dir = ground_truth::light_travel_direction(angles[2 * i] as f64, angles[2 * i + 1] as f64);
    let x = ground_truth::DVec3::new(
        entry[3 * i] as f64,
        entry[3 * i + 1] as f64,
        entry[3 * i + 2] as f64,
    );
    crate::lattice::chords(x, dir, lattice, ell);
}
