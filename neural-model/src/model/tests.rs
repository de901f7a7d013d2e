//! Unit tests of the model: shapes, exactness of the chord code, consistency, files.

use super::*;
use candle_core::Var;

fn config(encoder: Encoder, encoding: InputEncoding) -> ModelConfig {
    ModelConfig {
        latent: 8,
        hidden: 16,
        encoder,
        angle_encoding: encoding,
        position_encoding: encoding,
        frequencies: 3,
        readout: Readout::Mlp,
        lattice: None,
    }
}

fn queries(q: usize, b: usize, dev: &Device) -> (Tensor, Tensor, Tensor) {
    let volume = Tensor::from_vec(
        (0..q as u32).map(|i| i % b as u32).collect::<Vec<_>>(),
        q,
        dev,
    )
    .unwrap();
    // Seeded (candle's CPU generator cannot be): angles in [0, 3), entry points in [0, 1)³.
    let mut rng = voxel_grid::random::SplitMix64::new(q as u64 * 31 + b as u64);
    let mut draw = |n: usize, scale: f64| -> Vec<f32> {
        (0..n).map(|_| (scale * rng.next_f64()) as f32).collect()
    };
    let angles = Tensor::from_vec(draw(2 * q, 3.0), (q, 2), dev).unwrap();
    let entry = Tensor::from_vec(draw(3 * q, 1.0), (q, 3), dev).unwrap();
    (volume, angles, entry)
}

/// A small lattice-readout model config for tests: `latent` numbers read through `lattice³` cells.
pub(crate) fn lattice_config(latent: usize, lattice: usize) -> ModelConfig {
    ModelConfig {
        latent,
        hidden: 8,
        encoder: Encoder::Linear,
        angle_encoding: InputEncoding::Fourier,
        position_encoding: InputEncoding::Fourier,
        frequencies: 1,
        readout: Readout::Lattice,
        lattice: Some(lattice),
    }
}

fn set_var(m: &Model, name: &str, values: Vec<f32>) -> Result<(), ModelError> {
    let (_, var) = m
        .sorted_vars()
        .into_iter()
        .find(|(k, _)| k == name)
        .expect("the variable exists");
    let dims = var.dims().to_vec();
    var.set(&Tensor::from_vec(values, dims, m.device())?)?;
    Ok(())
}

#[test]
fn consistency_is_zero_for_a_block_averaging_coarsening_and_matches_a_hand_computation()
-> Result<(), ModelError> {
    // L = 2, D = 8, B = V = identity: a latent is its own 2³ decoding, and a parent's cell
    // in octant o should be the mean of child o's eight cells.
    let (d, k) = (8usize, 3usize);
    let m = Model::new(lattice_config(d, 2), 5)?;
    let identity: Vec<f32> = (0..d * d).map(|i| (i / d == i % d) as u8 as f32).collect();
    set_var(&m, "g_tau.decode", identity.clone())?;
    set_var(&m, "g_tau.mix", identity)?;
    let mut rng = voxel_grid::random::SplitMix64::new(77);
    let kids: Vec<f32> = (0..8 * k * d)
        .map(|_| rng.next_f64() as f32 - 0.3)
        .collect();
    let latents = Tensor::from_vec(kids.clone(), (8 * k, d), m.device())?;
    let children: Vec<u32> = (0..8 * k as u32).collect();
    // g_w rows are (octant j, child latent i), columns parent latent c.
    let averaging: Vec<f32> = (0..8 * d * d)
        .map(|r| {
            let (j, c) = (r / (d * d), r % d);
            if j == c { 0.125 } else { 0.0 }
        })
        .collect();
    set_var(&m, "g_w.weight", averaging)?;
    let zero = m.consistency_loss(&latents, &children)?.unwrap();
    assert!(zero.to_scalar::<f32>()? < 1e-10, "{zero}");
    // A random g_w, against the loss computed by hand.
    let random: Vec<f32> = (0..8 * d * d)
        .map(|_| rng.next_f64() as f32 - 0.5)
        .collect();
    set_var(&m, "g_w.weight", random.clone())?;
    let got = m.consistency_loss(&latents, &children)?.unwrap();
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for p in 0..k {
        for c in 0..d {
            let parent: f64 = (0..8)
                .flat_map(|j| (0..d).map(move |i| (j, i)))
                .map(|(j, i)| random[(j * d + i) * d + c] as f64 * kids[(8 * p + j) * d + i] as f64)
                .sum();
            let target: f64 = (0..d)
                .map(|i| kids[(8 * p + c) * d + i] as f64)
                .sum::<f64>()
                / 8.0;
            err += (parent - target).powi(2);
            norm += target * target;
        }
    }
    let expected = err / norm;
    let got = got.to_scalar::<f32>()? as f64;
    assert!(expected > 0.1, "{expected}");
    assert!(
        (got - expected).abs() < 1e-4 * expected,
        "{got} vs {expected}"
    );
    // Other readouts have no such term.
    let mlp = Model::new(config(Encoder::Linear, InputEncoding::Fourier), 1)?;
    let w = mlp.encode(&[1.0; 8 * 8], 2)?;
    assert!(
        mlp.consistency_loss(&w, &(0..8).collect::<Vec<_>>())?
            .is_none()
    );
    Ok(())
}

#[test]
fn latents_and_predictions_have_the_right_shapes_for_every_size() -> Result<(), ModelError> {
    let chord = ModelConfig::chord(8);
    for config in [
        config(Encoder::Linear, InputEncoding::Fourier),
        config(Encoder::Mlp, InputEncoding::Learned),
        chord,
        lattice_config(8, 4),
    ] {
        let m = Model::new(config, 1)?;
        for n in [1usize, 2, 4, 8, 16] {
            let sigma = vec![1.0f32; 3 * n * n * n];
            let w = m.encode(&sigma, n)?;
            assert_eq!(w.dims(), &[3, 8]);
            let (v, a, e) = queries(7, 3, m.device());
            let p = m.predict(&w, &v, &a, &e)?;
            assert_eq!(p.optical_depth.dims(), &[7]);
            assert_eq!(p.occlusion_logit.dims(), &[7]);
        }
        assert!(matches!(
            m.encode(&[1.0; 27], 3),
            Err(ModelError::InvalidSize { size: 3 })
        ));
    }
    Ok(())
}

/// Optical depth and occlusion of the chord model for `queries` through one `n³` grid.
fn chord_answers(
    m: &Model,
    sigma: &[f32],
    n: usize,
    queries: &[crate::dataset::Query],
) -> Result<(Vec<f32>, Vec<bool>), ModelError> {
    let dev = m.device();
    let volume = Tensor::zeros(queries.len(), DType::U32, dev)?;
    let angles: Vec<f32> = queries
        .iter()
        .flat_map(|q| [q.phi as f32, q.theta as f32])
        .collect();
    let entry: Vec<f32> = queries
        .iter()
        .flat_map(|q| [q.entry.x as f32, q.entry.y as f32, q.entry.z as f32])
        .collect();
    let p = m.predict(
        &m.encode(sigma, n)?,
        &volume,
        &Tensor::from_vec(angles, (queries.len(), 2), dev)?,
        &Tensor::from_vec(entry, (queries.len(), 3), dev)?,
    )?;
    let od = p.optical_depth.to_vec1::<f32>()?;
    let occluded = p
        .occlusion()?
        .to_vec1::<f32>()?
        .iter()
        .map(|&m| m > 0.5)
        .collect();
    Ok((od, occluded))
}

#[test]
fn the_chord_code_is_exact_on_grids_its_lattice_holds_and_least_squares_beyond()
-> Result<(), ModelError> {
    use ground_truth::{DdaTracer, Skipping};
    use voxel_grid::lod::Reduction;
    use voxel_grid::{Bounds, VoxelGrid};
    // L = 2: exact for every grid of up to 2³ cells and for finer grids that are constant
    // on the 2³ lattice's cells (M too: the ray crosses a positive cell exactly when it
    // crosses an occupied voxel); beyond, per grid, no worse in mean square than the 2³
    // block mean (the coarsening is least squares for any grid statistics).
    let m = Model::new(ModelConfig::chord(8), 3)?;
    let mut rng = voxel_grid::random::SplitMix64::new(12);
    for n in [1usize, 2, 4, 8] {
        let cells = n * n * n;
        let block: Vec<f32> = (0..8)
            .map(|_| {
                if rng.next_f64() < 0.4 {
                    0.0
                } else {
                    8.0 * rng.next_f64() as f32
                }
            })
            .collect();
        let random: Vec<f32> = (0..cells)
            .map(|_| {
                if rng.next_f64() < 0.5 {
                    0.0
                } else {
                    8.0 * rng.next_f64() as f32
                }
            })
            .collect();
        let coarse: Vec<f32> = (0..cells)
            .map(|i| {
                let (x, y, z) = (i % n, (i / n) % n, i / (n * n));
                let h = n.div_ceil(2);
                block[x / h + 2 * (y / h + 2 * (z / h))]
            })
            .collect();
        let queries: Vec<crate::dataset::Query> = (0..2000)
            .map(|_| crate::dataset::random_query(&mut rng))
            .collect();
        for (name, sigma) in [("lattice-constant", &coarse), ("random", &random)] {
            let grid = VoxelGrid::new([n; 3], Bounds::unit(), sigma.clone()).unwrap();
            let tracer = DdaTracer::with_options(&grid, Skipping::None, None).unwrap();
            let mut mean = grid.clone();
            while mean.resolution()[0] > 2 {
                mean = mean.downsample2(Reduction::Mean);
            }
            let mean_tracer = DdaTracer::with_options(&mean, Skipping::None, None).unwrap();
            let (od, occluded) = chord_answers(&m, sigma, n, &queries)?;
            let (mut code_sq, mut mean_sq) = (0.0f64, 0.0f64);
            for ((q, &got), &flag) in queries.iter().zip(&od).zip(&occluded) {
                let exact = tracer.trace_ray(&q.ray());
                let got = got as f64;
                if n <= 2 || name == "lattice-constant" {
                    assert!(
                        (got - exact.optical_depth).abs() <= 1e-4 * (1.0 + exact.optical_depth),
                        "{name} n {n}: {got} vs {}",
                        exact.optical_depth
                    );
                    assert_eq!(flag, exact.occluded, "{name} n {n}");
                }
                code_sq += (got - exact.optical_depth).powi(2);
                mean_sq +=
                    (mean_tracer.trace_ray(&q.ray()).optical_depth - exact.optical_depth).powi(2);
            }
            assert!(
                code_sq <= 1.05 * mean_sq + 1e-6,
                "{name} n {n}: code {code_sq} vs block mean {mean_sq}"
            );
            if n >= 4 && name == "random" {
                assert!(mean_sq > 0.0);
            }
        }
    }
    // The baseline constructor is this model at D = 64, and it has nothing to train.
    let linear = Model::linear_code()?;
    assert_eq!(linear.config.lattice(), Some(4));
    assert!(linear.trainable_vars().is_empty());
    Ok(())
}

#[test]
fn chord_models_need_a_linear_encoder_and_a_cube_latent() {
    let mut c = ModelConfig::chord(27);
    assert!(matches!(
        Model::new(c.clone(), 1),
        Err(ModelError::InvalidConfig {
            field: "latent",
            ..
        })
    ));
    c.latent = 8;
    c.encoder = Encoder::Mlp;
    assert!(matches!(
        Model::new(c, 1),
        Err(ModelError::InvalidConfig {
            field: "encoder",
            ..
        })
    ));
}

#[test]
fn the_same_seed_gives_the_same_model_and_another_seed_another() -> Result<(), ModelError> {
    let weights = |seed| -> Result<Vec<Vec<f32>>, ModelError> {
        let m = Model::new(config(Encoder::Mlp, InputEncoding::Learned), seed)?;
        m.sorted_vars()
            .iter()
            .map(|(_, v)| Ok(v.as_tensor().flatten_all()?.to_vec1::<f32>()?))
            .collect()
    };
    assert_eq!(weights(3)?, weights(3)?);
    assert_ne!(weights(3)?, weights(4)?);
    Ok(())
}

#[test]
fn linear_encoder_latent_is_linear_in_sigma() -> Result<(), ModelError> {
    let m = Model::new(config(Encoder::Linear, InputEncoding::Fourier), 1)?;
    // Zero bias: w(2σ) = 2·w(σ) and w(σ₁ + σ₂) = w(σ₁) + w(σ₂).
    m.sorted_vars()
        .iter()
        .find(|(k, _)| k == "g_w.bias")
        .unwrap()
        .1
        .set(&Tensor::zeros(8, DType::F32, m.device())?)?;
    let a: Vec<f32> = (0..64).map(|i| (i % 7) as f32).collect();
    let b: Vec<f32> = (0..64).map(|i| (i % 3) as f32 * 0.5).collect();
    let sum: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
    let wa = m.encode(&a, 4)?.to_vec2::<f32>()?;
    let wb = m.encode(&b, 4)?.to_vec2::<f32>()?;
    let ws = m.encode(&sum, 4)?.to_vec2::<f32>()?;
    for k in 0..8 {
        assert!((ws[0][k] - wa[0][k] - wb[0][k]).abs() < 1e-3, "{k}");
    }
    Ok(())
}

#[test]
fn save_then_load_gives_identical_predictions_and_bad_files_are_named() -> Result<(), ModelError> {
    let dir = std::env::temp_dir().join(format!("voxtau-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    let m = Model::new(config(Encoder::Mlp, InputEncoding::Fourier), 1)?;
    m.save(&path)?;
    let back = Model::load(&path)?;
    assert_eq!(back.config, m.config);
    let sigma: Vec<f32> = (0..2 * 64).map(|i| (i % 5) as f32).collect();
    let (v, a, e) = queries(9, 2, m.device());
    let p1 = m
        .predict(&m.encode(&sigma, 4)?, &v, &a, &e)?
        .tau()?
        .to_vec1::<f32>()?;
    let p2 = back
        .predict(&back.encode(&sigma, 4)?, &v, &a, &e)?
        .tau()?
        .to_vec1::<f32>()?;
    assert_eq!(p1, p2);
    // Corrupt and mismatched files.
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"not a model").unwrap();
    assert!(matches!(
        Model::load(&junk),
        Err(ModelError::BadModelFile { .. })
    ));
    let truncated = dir.join("short.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert!(matches!(
        Model::load(&truncated),
        Err(ModelError::BadModelFile { .. })
    ));
    let other = dir.join("plain.safetensors");
    candle_core::safetensors::save(
        &HashMap::from([("x", Tensor::zeros(2, DType::F32, m.device())?)]),
        &other,
    )?;
    match Model::load(&other) {
        Err(e) => assert!(e.to_string().contains("plain.safetensors"), "{e}"),
        Ok(_) => panic!("a plain safetensors file loaded as a model"),
    }
    Ok(())
}

#[test]
fn the_loss_falls_when_overfitting_a_tiny_set() -> Result<(), ModelError> {
    use candle_nn::Optimizer;
    let m = Model::new(config(Encoder::Linear, InputEncoding::Fourier), 1)?;
    let dev = m.device().clone();
    let sigma: Vec<f32> = (0..4 * 8).map(|i| ((i * 7) % 5) as f32).collect();
    let (v, a, e) = queries(32, 4, &dev);
    let mut rng = voxel_grid::random::SplitMix64::new(8);
    let target: Vec<f32> = (0..32).map(|_| 0.1 + 0.8 * rng.next_f64() as f32).collect();
    let target = Tensor::from_vec(target, 32, &dev)?;
    let vars: Vec<Var> = m.sorted_vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: 1e-2,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let loss_of = |m: &Model| -> Result<Tensor, ModelError> {
        let p = m.predict(&m.encode(&sigma, 2)?, &v, &a, &e)?;
        Ok((p.tau()? - &target)?.abs()?.mean_all()?)
    };
    let first = loss_of(&m)?.to_scalar::<f32>()?;
    for _ in 0..200 {
        let loss = loss_of(&m)?;
        opt.backward_step(&loss)?;
    }
    let last = loss_of(&m)?.to_scalar::<f32>()?;
    assert!(last < 0.5 * first, "{first} → {last}");
    Ok(())
}

#[test]
fn the_sparse_lattice_query_gives_the_dense_prediction() -> Result<(), ModelError> {
    use crate::estimator::LocalQuery;
    let m = Model::new(lattice_config(8, 4), 3)?;
    let mut rng = voxel_grid::random::SplitMix64::new(21);
    let sigma: Vec<f32> = (0..3 * 64).map(|_| 4.0 * rng.next_f64() as f32).collect();
    let w = m.encode(&sigma, 4)?;
    for one_direction in [false, true] {
        let (v, mut a, e) = queries(300, 3, m.device());
        if one_direction {
            a = Tensor::from_vec([0.7f32, 2.1].repeat(300), (300, 2), m.device())?;
        }
        let dense = m.predict(&w, &v, &a, &e)?;
        let od = dense.optical_depth.to_vec1::<f32>()?;
        let logit = dense.occlusion_logit.to_vec1::<f32>()?;
        let (vs, av, ev) = (
            v.to_vec1::<u32>()?,
            a.to_vec2::<f32>()?,
            e.to_vec2::<f32>()?,
        );
        let local: Vec<LocalQuery> = (0..300)
            .map(|i| LocalQuery {
                volume: vs[i],
                phi: av[i][0],
                theta: av[i][1],
                entry: [ev[i][0], ev[i][1], ev[i][2]],
            })
            .collect();
        let sparse = m.query(&w, &local)?;
        let mut positive = 0;
        for i in 0..300 {
            let (got, flag) = sparse[i];
            assert!(
                (got - od[i] as f64).abs() <= 1e-4 * (1.0 + od[i] as f64),
                "{i}: sparse {got}, dense {}",
                od[i]
            );
            if logit[i].abs() > 1e-3 {
                assert_eq!(flag, logit[i] >= 0.0, "{i}");
            }
            positive += (od[i] > 0.0) as usize;
        }
        // Not a comparison of zeros.
        assert!(positive > 30, "{positive}");
    }
    Ok(())
}
