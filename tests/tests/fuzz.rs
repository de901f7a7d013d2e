//! The fuzz suite: one target per parser and one for the tracer (see `voxtau_tests::fuzz`).
//!
//! CI runs [`DEFAULT_CASES`] cases per target (over 20,000 in all, about a minute); set
//! `VOXTAU_FUZZ_CASES` for longer runs and `VOXTAU_FUZZ_SEED` to explore other mutants. Each
//! target states what a valid value is; every error must be a typed error with a printable
//! message; memory is bounded by the address-space limit `fuzz::limit_memory` sets.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use std::path::Path;
use voxel_grid::random::SplitMix64;
use voxel_grid::{Bounds, GridSummary, Vec3, VoxelGrid, io};
use voxtau_tests::fuzz::{self, Outcome, Report, Target, Verdict, check_error};

/// Cases per target in CI.
const DEFAULT_CASES: usize = 5000;

/// Runs `target` over `corpus` and fails on any failure.
fn campaign(target: Target<'_>, corpus: &[Vec<u8>], check: impl Fn(&[u8]) -> Verdict) {
    finish(target.name, fuzz::run(&target, corpus, check));
}

fn finish(name: &str, report: Report) {
    eprintln!(
        "fuzz {name}: {} cases, {} valid, {} rejected, {} failures, peak RSS {} MiB",
        report.cases,
        report.valid,
        report.rejected,
        report.failures.len(),
        report.peak_rss >> 20
    );
    if let Some((case, message, path)) = report.failures.first() {
        panic!(
            "fuzz {name}: {} failing cases; the first, case {case}: {message} (input saved to {})",
            report.failures.len(),
            path.display()
        );
    }
    assert!(
        report.valid > 0,
        "{name}: no case was valid; the corpus is broken"
    );
    assert!(
        report.rejected > 0,
        "{name}: no case was rejected; the mutator is broken"
    );
}

/// The invariants every grid must hold.
fn check_grid(g: &VoxelGrid) -> Verdict {
    let n: usize = g.resolution().iter().product();
    if n != g.sigma_t().len() || n == 0 || n as u64 > voxel_grid::MAX_VOXELS {
        return Err(format!(
            "{:?} with {} values",
            g.resolution(),
            g.sigma_t().len()
        ));
    }
    if let Some(s) = g.sigma_t().iter().find(|s| !(s.is_finite() && **s >= 0.0)) {
        return Err(format!("σ_t {s} in a valid grid"));
    }
    let b = g.bounds();
    if !(b.min().is_finite()
        && b.max().is_finite()
        && b.extent().is_finite()
        && b.max().cmpgt(b.min()).all())
    {
        return Err(format!("bounds {b:?}"));
    }
    Ok(Outcome::Valid)
}

fn sample_grids() -> Vec<VoxelGrid> {
    let b = Bounds::new(Vec3::new(-1.0, 2.0, 0.5), Vec3::new(3.0, 2.5, 0.75)).unwrap();
    vec![
        VoxelGrid::filled([1, 1, 1], Bounds::unit(), 2.0).unwrap(),
        VoxelGrid::from_fn([3, 2, 5], b, |[x, y, z]| (x + 2 * y + 3 * z) as f32 * 0.5).unwrap(),
        voxel_grid::generate::cloud(8, 4.0, 3).unwrap(),
        VoxelGrid::filled([2, 3, 1], b, 0.0).unwrap(),
    ]
}

/// A grid reader: `read` and `summarise` agree, and what they accept is valid.
fn grid_target(name: &str, extension: &str, bounds: Option<Bounds>) {
    let path = fuzz::scratch_file(name, extension);
    let corpus: Vec<Vec<u8>> = sample_grids()
        .iter()
        .map(|g| {
            io::write_grid(&path, g).unwrap();
            std::fs::read(&path).unwrap()
        })
        .collect();
    campaign(
        Target::new(name, false, DEFAULT_CASES, 1),
        &corpus,
        |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            let read = io::read_grid(&path, bounds);
            let summary = io::summarise(&path, bounds, None);
            match (read, summary) {
                (Ok(g), Ok(s)) if GridSummary::of(&g) == s => check_grid(&g),
                (Ok(_), Ok(_)) => Err("the summary disagrees with the grid".to_owned()),
                (Err(a), Err(b)) if a.to_string() == b.to_string() => check_error(&a),
                (a, b) => Err(format!(
                    "read {:?} but summarise {:?}",
                    a.map(|_| ()),
                    b.map(|_| ())
                )),
            }
        },
    );
}

#[test]
fn fuzz_vol_grids() {
    grid_target("vol", "vol", None);
}

#[test]
fn fuzz_npy_grids() {
    grid_target("npy", "npy", Some(Bounds::unit()));
}

/// The OpenVDB reader, on files OpenVDB wrote (blosc, half precision, tiles, several grids) and
/// files voxtau wrote (zip), mutated.
#[test]
fn fuzz_vdb_grids() {
    let path = fuzz::scratch_file("vdb", "vdb");
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../voxel-grid/tests/data/vdb");
    let mut corpus: Vec<Vec<u8>> = ["block", "half", "several", "translated"]
        .iter()
        .map(|f| std::fs::read(fixtures.join(format!("{f}.vdb"))).unwrap())
        .collect();
    for g in sample_grids() {
        if io::write_grid(&path, &g).is_ok() {
            corpus.push(std::fs::read(&path).unwrap());
        }
    }
    campaign(
        Target::new("vdb", false, DEFAULT_CASES, 1),
        &corpus,
        |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            match io::read_grid(&path, None) {
                Ok(g) => check_grid(&g),
                Err(e) => check_error(&e),
            }
        },
    );
}

/// Rays as read: finite origins within the limit and unit directions.
fn check_rays(rays: &[Ray]) -> Verdict {
    for r in rays {
        let (o, d) = (r.origin(), r.direction());
        if !o.is_finite() || o.abs().max_element() > ground_truth::MAX_ORIGIN {
            return Err(format!("origin {o:?}"));
        }
        if !d.is_finite() || (d.length() - 1.0).abs() > 1e-12 {
            return Err(format!("direction {d:?}"));
        }
    }
    Ok(Outcome::Valid)
}

#[test]
fn fuzz_rays_csv() {
    let corpus: Vec<Vec<u8>> = [
        "ox,oy,oz,dx,dy,dz\n0,0,0,1,0,0\n-1,0.5,0.5,1,1e-30,0\n",
        "ox,oy,oz,dx,dy,dz\r\n0.3,-0.5,0.3,0,1,5e-324\r\n1e300,2,3,-1,0,0\r\n",
        "ox , oy , oz , dx , dy , dz\n  1.5e-3 , 2 , 3 , 4 , 5 , 6 \n\n",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let path = Path::new("rays.csv");
    campaign(
        Target::new("csv", true, DEFAULT_CASES, 2),
        &corpus,
        |input| match ground_truth::rays_io::parse_rays_csv(input, path) {
            Ok(rays) => check_rays(&rays),
            Err(e) => check_error(&e),
        },
    );
}

#[test]
fn fuzz_rays_npy() {
    let path = fuzz::scratch_file("rays", "npy");
    let rows = [
        0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.5, 0.5, 1.0, 5e-324, 0.0,
    ];
    let mut corpus = Vec::new();
    io::write_npy_matrix_f64(&path, 2, 6, &rows).unwrap();
    corpus.push(std::fs::read(&path).unwrap());
    let rows32: Vec<f32> = rows.iter().map(|&v| v as f32).collect();
    io::write_npy_matrix_f32(&path, 2, 6, &rows32).unwrap();
    corpus.push(std::fs::read(&path).unwrap());
    campaign(
        Target::new("rays-npy", false, DEFAULT_CASES, 3),
        &corpus,
        |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            match ground_truth::rays_io::read_rays(&path) {
                Ok(rays) => check_rays(&rays),
                Err(e) => check_error(&e),
            }
        },
    );
}

#[test]
fn fuzz_obj_meshes() {
    let path = fuzz::scratch_file("mesh", "obj");
    let corpus: Vec<Vec<u8>> = [
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
        "# cube\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\nvn 0 0 1\nvt 0 0\nf 1/1/1 4/1/1 3/1/1 2/1/1\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n",
        "o a\nv -1 -1 -1\nv 1 -1 -1\nv 0 1 -1\nv 0 0 1\nf -4 -3 -2\nf -4 -3 -1\nf -3 -2 -1\nf -4 -2 -1\n",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    campaign(
        Target::new("obj", true, DEFAULT_CASES, 4),
        &corpus,
        |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            let mesh = match voxel_grid::voxelize::load_obj(&path) {
                Ok(m) => m,
                Err(e) => return check_error(&e),
            };
            let n = mesh.positions().len();
            if let Some(p) = mesh.positions().iter().find(|p| !p.is_finite()) {
                return Err(format!("vertex {p:?}"));
            }
            if let Some(t) = mesh
                .triangles()
                .iter()
                .find(|t| t.iter().any(|&i| i as usize >= n))
            {
                return Err(format!("triangle {t:?} of {n} vertices"));
            }
            for mode in [
                voxel_grid::voxelize::Mode::Solid,
                voxel_grid::voxelize::Mode::Surface,
            ] {
                match voxel_grid::voxelize::voxelize(
                    &mesh,
                    voxel_grid::voxelize::Placement::Fit { resolution: 8 },
                    mode,
                    voxel_grid::voxelize::SigmaT::Constant(1.0),
                ) {
                    Ok(g) => {
                        check_grid(&g)?;
                    }
                    Err(e) => {
                        check_error(&e)?;
                    }
                }
            }
            Ok(Outcome::Valid)
        },
    );
}

#[test]
fn fuzz_safetensors_models() {
    use neural_model::model::{Encoder, InputEncoding, Model, ModelConfig, Readout};
    let committed =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/cube.safetensors"))
            .unwrap();
    let tiny = Model::new(
        ModelConfig {
            latent: 4,
            hidden: 4,
            encoder: Encoder::Mlp,
            angle_encoding: InputEncoding::Fourier,
            position_encoding: InputEncoding::Learned,
            frequencies: 1,
            readout: Readout::Mlp,
            lattice: None,
        },
        1,
    )
    .unwrap();
    let path = fuzz::scratch_file("model", "safetensors");
    tiny.save(&path).unwrap();
    let corpus = vec![committed, std::fs::read(&path).unwrap()];
    let sigma: Vec<f32> = (0..8).map(|i| i as f32 * 0.5).collect();
    let queries: Vec<neural_model::estimator::LocalQuery> = {
        let mut rng = SplitMix64::new(5);
        (0..16)
            .map(|_| {
                let q = neural_model::dataset::random_query(&mut rng);
                neural_model::estimator::LocalQuery::from_query(0, &q)
            })
            .collect()
    };
    campaign(
        Target::new("model", false, DEFAULT_CASES / 2, 6),
        &corpus,
        |input| {
            let model = match Model::from_bytes(input, Path::new("fuzz.safetensors")) {
                Ok((m, _)) => m,
                Err(e) => return check_error(&e),
            };
            for (name, var) in model.sorted_vars() {
                let values = var
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                if values.iter().any(|v| !v.is_finite()) {
                    return Err(format!("a non-finite weight in '{name}' was accepted"));
                }
            }
            model
                .config
                .validate()
                .map_err(|e| format!("an invalid config was accepted: {e}"))?;
            // A loaded model answers: finite optical depths, whatever its weights.
            let latents = model.encode(&sigma, 2).map_err(|e| e.to_string())?;
            let answers = model.query(&latents, &queries).map_err(|e| e.to_string())?;
            if let Some(a) = answers.iter().find(|(od, _)| !od.is_finite() || *od < 0.0) {
                return Err(format!("optical depth {} from a loaded model", a.0));
            }
            Ok(Outcome::Valid)
        },
    );
}

#[test]
fn fuzz_toml_configs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let corpus: Vec<Vec<u8>> = ["learned.toml", "paper.toml"]
        .iter()
        .map(|f| std::fs::read(dir.join(f)).unwrap())
        .collect();
    let path = fuzz::scratch_file("config", "toml");
    campaign(
        Target::new("config", true, DEFAULT_CASES, 7),
        &corpus,
        |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            match neural_model::train::read_config(&path) {
                Ok(c) => {
                    c.model.validate().map_err(|e| e.to_string())?;
                    c.training.validate(&path).map_err(|e| e.to_string())?;
                    let t = &c.training;
                    let finite = [
                        t.learning_rate,
                        t.weight_decay,
                        t.clip_norm,
                        t.occlusion_weight,
                    ];
                    if finite.iter().any(|v| !v.is_finite()) {
                        return Err(format!("a non-finite value accepted: {t:?}"));
                    }
                    Ok(Outcome::Valid)
                }
                Err(e) => check_error(&e),
            }
        },
    );
}

#[test]
fn fuzz_dataset_manifests_and_shards() {
    use neural_model::dataset::{DatasetSpec, generate_shard, read_shard, write_shard};
    let root = fuzz::scratch_file("dataset", "d");
    let _ = std::fs::remove_dir_all(&root);
    let spec = DatasetSpec {
        sizes: vec![1, 2],
        volumes: 8,
        queries_per_volume: 3,
        seed: 4,
    };
    let blocks = generate_shard(&spec, (0, 1), &|_| {}).unwrap();
    let dir = write_shard(&root, &spec, (0, 1), &blocks).unwrap();
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let mut total = Report::default();
    let per_file = fuzz::cases(DEFAULT_CASES) / files.len() + 1;
    for (k, file) in files.iter().enumerate() {
        let pristine = std::fs::read(file).unwrap();
        let text = file.extension().is_some_and(|e| e == "json");
        let name = format!("dataset-{}", file.file_name().unwrap().to_string_lossy());
        let target = Target {
            name: &name,
            text,
            cases: per_file,
            seed: fuzz::seed(8 + k as u64),
        };
        let report = fuzz::run(&target, std::slice::from_ref(&pristine), |input| {
            std::fs::write(file, input).map_err(|e| e.to_string())?;
            let verdict = match read_shard(&dir) {
                Ok((manifest, blocks)) => {
                    manifest
                        .spec
                        .validate((manifest.shard_index, manifest.shard_count))
                        .map_err(|e| e.to_string())?;
                    for b in &blocks {
                        if b.volumes.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
                            return Err("an invalid σ_t accepted".to_owned());
                        }
                        for q in &b.queries {
                            if !(q.phi.is_finite()
                                && (0.0..=std::f64::consts::PI).contains(&q.theta))
                            {
                                return Err(format!("query {q:?} accepted"));
                            }
                            q.ray();
                        }
                        if b.labels.iter().any(|l| !(0.0..=1.0).contains(&l.0)) {
                            return Err("a label outside [0, 1] accepted".to_owned());
                        }
                    }
                    Ok(Outcome::Valid)
                }
                Err(e) => check_error(&e),
            };
            std::fs::write(file, &pristine).map_err(|e| e.to_string())?;
            verdict
        });
        total.cases += report.cases;
        total.valid += report.valid;
        total.rejected += report.rejected;
        total.failures.extend(report.failures);
        total.peak_rss = total.peak_rss.max(report.peak_rss);
    }
    finish("dataset", total);
}

/// Grids for the tracer target: extreme σ_t, thin, offset far from the origin.
fn tracer_grids() -> Vec<VoxelGrid> {
    let mut rng = SplitMix64::new(11);
    let mut random = |res: [usize; 3], bounds: Bounds, top: f64| {
        VoxelGrid::from_fn(res, bounds, |_| {
            if rng.next_f64() < 0.4 {
                0.0
            } else {
                10f64.powf(-20.0 + rng.next_f64() * (top.log10() + 20.0)) as f32
            }
        })
        .unwrap()
    };
    vec![
        random([4, 4, 4], Bounds::unit(), 3e38),
        random(
            [5, 1, 3],
            Bounds::new(Vec3::new(-2.0, 0.0, 1.0), Vec3::new(3.0, 0.25, 4.0)).unwrap(),
            1e10,
        ),
        random(
            [8, 8, 8],
            Bounds::new(Vec3::new(1e7, 0.0, 0.0), Vec3::new(1e7 + 1.0, 1.0, 1.0)).unwrap(),
            10.0,
        ),
        random(
            [1, 1, 64],
            Bounds::new(Vec3::ZERO, Vec3::new(1.0, 1.0, 64.0)).unwrap(),
            1e30,
        ),
    ]
}

/// A tracer of each grid in each skipping mode, `[grid][mode]`.
fn tracers_per_mode<'a>(grids: &'a [VoxelGrid], modes: &[Skipping]) -> Vec<Vec<DdaTracer<'a>>> {
    grids
        .iter()
        .map(|g| {
            modes
                .iter()
                .map(|&m| DdaTracer::with_options(g, m, None).unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn fuzz_the_tracer_against_the_plane_crossing_integrator() {
    let grids = tracer_grids();
    let modes = [
        Skipping::None,
        Skipping::Auto,
        Skipping::BrickDda { brick_size: 1 },
        Skipping::BrickDda { brick_size: 3 },
        Skipping::BrickBvh { brick_size: 1 },
        Skipping::BrickBvh { brick_size: 2 },
        Skipping::BrickBvh { brick_size: 8 },
    ];
    let tracers = tracers_per_mode(&grids, &modes);
    // A case is a grid index and six f64 (origin, direction), mutated as bytes: NaN, ±∞,
    // subnormals and huge values land in the components.
    let ray = |grid: u8, v: [f64; 6]| {
        let mut bytes = vec![grid];
        for x in v {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        bytes
    };
    let corpus = vec![
        ray(0, [0.3, -0.5, 0.3, 0.0, 1.0, 5e-324]),
        ray(0, [-0.5, 0.3, 0.25, 1.0, 5e-324, 0.0]),
        ray(0, [0.4375, -0.5, 0.3125, 0.0, 1.0, 1.0]),
        ray(1, [-3.0, 0.125, 2.5, 1.0, 0.0, 0.0]),
        ray(1, [-3.0, -1.0, 0.0, 1.0, 0.25, 1.0]),
        ray(2, [1e7 - 1.0, 0.5, 0.5, 1.0, 0.0, 1e-300]),
        ray(2, [1e7 + 0.25, -1.0, 0.75, 0.0, 1.0, -1.0]),
        ray(3, [0.5, 0.5, -10.0, 1e-30, 0.0, 1.0]),
        ray(3, [0.0, 0.0, 100.0, 0.0, 0.0, -1.0]),
    ];
    campaign(
        Target::new("tracer", false, 2 * DEFAULT_CASES, 9),
        &corpus,
        |input| {
            if input.len() < 49 {
                return Ok(Outcome::Rejected);
            }
            let g = input[0] as usize % grids.len();
            let v: Vec<f64> = input[1..49]
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect();
            let r = match Ray::new(DVec3::new(v[0], v[1], v[2]), DVec3::new(v[3], v[4], v[5])) {
                Ok(r) => r,
                Err(e) => return check_error(&e),
            };
            let answers: Vec<_> = tracers[g].iter().map(|t| t.trace_rays(&[r])[0]).collect();
            for (t, m) in answers.iter().zip(&modes) {
                let single = tracers[g][modes.iter().position(|x| x == m).unwrap()].trace_ray(&r);
                if single != *t {
                    return Err(format!("{m:?}: one ray {single:?}, batch {t:?}"));
                }
                if !(t.optical_depth.is_finite()
                    && t.optical_depth >= 0.0
                    && (0.0..=1.0).contains(&t.tau))
                {
                    return Err(format!("{m:?} {r:?}: {t:?}"));
                }
            }
            let grid = &grids[g];
            let diagonal = grid.bounds().extent().length();
            let far = r.origin().distance(grid.bounds().centre()) > 1e6 * diagonal;
            if far {
                // Beyond the reference's precision: bounded by the densest σ_t over the diagonal.
                let densest = grid.sigma_range().1 as f64;
                if let Some(t) = answers
                    .iter()
                    .find(|t| t.optical_depth > densest * diagonal * (1.0 + 1e-9))
                {
                    return Err(format!("{r:?}: {t:?} beyond the densest chord"));
                }
                return Ok(Outcome::Valid);
            }
            voxtau_tests::tracer_agrees(grid, &r, &r, false, &answers).map(|_| Outcome::Valid)
        },
    );
}

/// Grids of non-dyadic f32 bounds for the exactness targets, and every skipping mode's tracer.
fn exactness_grids() -> Vec<VoxelGrid> {
    use voxtau_tests::rational::grid_with;
    vec![
        grid_with([7, 5, 3], [-0.3, 0.1, 0.25], [1.0, 1.2, 0.75], 1),
        grid_with([4, 4, 4], [0.0; 3], [1.0; 3], 2),
        grid_with([6, 1, 5], [-2.7, 1e3, 0.7], [3.3, 0.07, 2.1], 3),
        grid_with([3, 6, 2], [1e4, -1e4, 3.0], [0.9, 1.7, 0.3], 4),
    ]
}

/// A little-endian f64 from 8 bytes of `input` at `at` (zero past its end).
fn f64_at(input: &[u8], at: usize) -> f64 {
    let mut b = [0u8; 8];
    for (k, v) in b.iter_mut().enumerate() {
        *v = input.get(at + k).copied().unwrap_or(0);
    }
    f64::from_le_bytes(b)
}

/// Rays along an axis at, and a few ulps either side of, a voxel plane of each other axis:
/// every skipping mode against the rational integrator (bytes: grid, axis, the two planes,
/// their ulp offsets, where the ray starts along its axis and which way it goes).
#[test]
fn fuzz_axis_rays_beside_voxel_planes() {
    use voxtau_tests::rational::{plane_coordinate, rational_optical_depth};
    let grids = exactness_grids();
    let modes = [
        Skipping::None,
        Skipping::Auto,
        Skipping::BrickDda { brick_size: 2 },
        Skipping::BrickBvh { brick_size: 1 },
    ];
    let tracers = tracers_per_mode(&grids, &modes);
    let corpus = vec![
        vec![0, 2, 6, 1, 0xff, 0, 0],
        vec![1, 0, 2, 2, 1, 0xfe, 1],
        vec![2, 1, 3, 0, 3, 0, 2],
    ];
    campaign(
        Target::new("axis rays beside planes", false, DEFAULT_CASES, 31),
        &corpus,
        |input| {
            if input.len() < 7 {
                return Ok(Outcome::Rejected);
            }
            let g = input[0] as usize % grids.len();
            let grid = &grids[g];
            let res = grid.resolution();
            let axis = input[1] as usize % 3;
            let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
            // Offsets of up to 4 ulps either way.
            let ulps = |byte: u8| (byte as i8 as i32).clamp(-4, 4);
            let mut o = [0.0; 3];
            o[b] = plane_coordinate(grid, b, input[2] as usize % (res[b] + 1), ulps(input[4]));
            o[c] = plane_coordinate(grid, c, input[3] as usize % (res[c] + 1), ulps(input[5]));
            let (lo, hi) = (grid.bounds().min()[axis], grid.bounds().max()[axis]);
            o[axis] = match input[6] % 3 {
                0 => lo - 1.0,
                1 => hi + 1.0,
                _ => 0.5 * (lo + hi),
            };
            let mut d = [0.0; 3];
            d[axis] = if input[6] % 3 == 1 { -1.0 } else { 1.0 };
            let (want, occluded) = rational_optical_depth(grid, o, d);
            let ray =
                Ray::new(DVec3::from_array(o), DVec3::from_array(d)).map_err(|e| e.to_string())?;
            for (m, t) in modes.iter().zip(&tracers[g]) {
                let got = t.trace_ray(&ray);
                if (got.optical_depth - want).abs() > 1e-13 * want.max(1e-300)
                    || got.occluded != occluded
                {
                    return Err(format!(
                        "{m:?} {o:?} {d:?}: {got:?}, want {want} ({occluded})"
                    ));
                }
            }
            Ok(Outcome::Valid)
        },
    );
}

/// Rays from far away (up to 1e6 box diagonals, along mutated directions, aimed at a mutated
/// point of the box): the optical depth within 1e-9 (relative) of the rational integrator's on
/// the ray as given, or within what grazing the box's edge can change (the tracer's docs).
#[test]
fn fuzz_far_origins() {
    use voxtau_tests::rational::rational_optical_depth;
    let grids = exactness_grids();
    let tracers: Vec<DdaTracer<'_>> = grids.iter().map(DdaTracer::new).collect();
    let case = |g: u8, target: [f64; 3], d: [f64; 3], distance: f64| {
        let mut bytes = vec![g];
        for x in target.into_iter().chain(d).chain([distance]) {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        bytes
    };
    let corpus = vec![
        case(0, [0.3, 0.5, 0.7], [1.0, 0.3, -0.2], 1e6),
        case(1, [0.5, 0.5, 0.5], [0.0, 1.0, 1e-9], 3e5),
        case(2, [0.1, 0.9, 0.4], [-0.7, 0.1, 0.7], 17.0),
        case(3, [0.8, 0.2, 0.6], [0.2, -1.0, 0.4], 9e5),
    ];
    campaign(
        Target::new("far origins", false, DEFAULT_CASES, 37),
        &corpus,
        |input| {
            if input.is_empty() {
                return Ok(Outcome::Rejected);
            }
            let g = input[0] as usize % grids.len();
            let grid = &grids[g];
            let b = grid.bounds();
            // Fractions of the box in [0, 1], a direction, a distance in diagonals up to 1e6.
            let unit = |x: f64| if x.is_finite() { x.abs().fract() } else { 0.5 };
            let target = b.min()
                + b.extent()
                    * DVec3::new(
                        unit(f64_at(input, 1)),
                        unit(f64_at(input, 9)),
                        unit(f64_at(input, 17)),
                    );
            let d = DVec3::new(f64_at(input, 25), f64_at(input, 33), f64_at(input, 41));
            if !(d.is_finite() && d.length() > 1e-100 && d.length() < 1e100) {
                return Ok(Outcome::Rejected);
            }
            let d = d.normalize();
            let distance = f64_at(input, 49);
            if !(distance.is_finite() && (0.0..=1e6).contains(&distance.abs())) {
                return Ok(Outcome::Rejected);
            }
            let o = target - d * distance.abs() * b.extent().length();
            let (want, _) = rational_optical_depth(grid, o.to_array(), d.to_array());
            let ray = Ray::new(o, d).map_err(|e| e.to_string())?;
            let got = tracers[g].trace_ray(&ray);
            let error = (got.optical_depth - want).abs();
            // The documented bound: 1e-9 relative, except that whether a ray within 2⁻⁵⁰·D of
            // the box's edge hits it, and pieces under 2⁻⁴⁹ of the diagonal, are decided in f64.
            let diagonal = b.extent().length();
            let edge = grid.sigma_range().1 as f64
                * (4.0 * 2f64.powi(-49) * diagonal
                    + 4.0 * 2f64.powi(-50) * distance.abs() * diagonal);
            // A ray through a point within that distance of a face may run along the face,
            // in or out of the box as f64 decides: any answer up to the chord's is right.
            let near_face = (0..3).any(|a| {
                (target[a] - b.min()[a])
                    .abs()
                    .min((b.max()[a] - target[a]).abs())
                    <= 4.0 * 2f64.powi(-50) * distance.abs() * diagonal
            });
            if near_face
                && got.optical_depth <= grid.sigma_range().1 as f64 * diagonal * (1.0 + 1e-9)
            {
                return Ok(Outcome::Valid);
            }
            if error > 1e-9 * want && error > edge {
                return Err(format!("{o:?} {d:?}: {} vs {want}", got.optical_depth));
            }
            Ok(Outcome::Valid)
        },
    );
}

/// The `.vtx` reader and decoder on mutated files: half the cases have their checksums
/// recomputed (`vtx::file::reseal`) so the mutation reaches the index and chunk decoders. A file
/// that opens must decode to a valid grid whose summary is the one `summary` gives, and trace
/// through the chunk cache exactly as through the decoded grid; every error is the file's fault.
#[test]
fn fuzz_vtx_files() {
    use compositor::vtx::{self, CompactFile, CompactGrid, Rate};
    use voxel_grid::sparse::SparseGrid;
    let grids = [
        voxel_grid::generate::cloud(16, 6.0, 4).unwrap(),
        voxel_grid::generate::sphere(20, 3.0).unwrap(),
        voxel_grid::generate::menger(27, 5.0).unwrap(),
        VoxelGrid::from_fn([17, 9, 24], Bounds::unit(), |[x, y, z]| {
            if z < 16 { 2.5 } else { (x + y) as f32 * 0.25 }
        })
        .unwrap(),
        // A diagonal ramp with more values than a palette holds: its rows recur shifted, and
        // its chunks are f32 compressed by zstd.
        VoxelGrid::from_fn([40, 24, 20], Bounds::unit(), |[x, y, z]| {
            (1.0 + 2.0 * x as f32 + y as f32 + z as f32 / 4.0) / 10.0
        })
        .unwrap(),
    ];
    let mut corpus = Vec::new();
    for g in &grids {
        let sparse = SparseGrid::from_dense(g).unwrap();
        corpus.push(vtx::encode(&sparse, Rate::Lossless).unwrap().0);
        // A fine step (chunks coded by causal prediction) and a coarse one (coarse to fine).
        for step in [0.05, 4.0] {
            if let Ok((bytes, _)) = vtx::encode(&sparse, Rate::Step(step)) {
                corpus.push(bytes);
            }
        }
    }
    assert!(
        corpus.iter().any(|b| {
            CompactFile::from_bytes(b.clone())
                .unwrap()
                .chunk_counts()
                .interpolated
                > 0
        }),
        "the corpus has no interpolated chunk"
    );
    assert!(
        corpus.iter().any(|b| CompactFile::from_bytes(b.clone())
            .unwrap()
            .chunk_counts()
            .zstd_float
            > 0),
        "the corpus has no zstd chunk of f32"
    );
    let rays: Vec<Ray> = (0..24)
        .map(|k| {
            let t = k as f64 * 0.37;
            Ray::new(
                DVec3::new(
                    -0.5,
                    0.1 + 0.8 * (t.sin() * 0.5 + 0.5),
                    0.05 + 0.03 * k as f64,
                ),
                DVec3::new(1.0, 0.2 * t.cos(), 0.3 * (0.7 * t).sin()),
            )
            .unwrap()
        })
        .collect();
    let check = |bytes: Vec<u8>| -> Verdict {
        let file = match CompactFile::from_bytes(bytes.clone()) {
            Ok(f) => f,
            Err(e) if e.is_bad_input() => return check_error(&e),
            Err(e) => return Err(format!("an internal error on open: {e}")),
        };
        let decoded = match file.to_sparse() {
            Ok(g) => g,
            Err(e) if e.is_bad_input() => {
                // The chunk cache must fail the same way, not trace garbage, whether it holds
                // every brick or as few as a ray needs, and again when asked again. (A corrupt
                // chunk no ray crosses is not read: tracing may then succeed.)
                let whole = file.decoded_bytes();
                let minimum = CompactGrid::minimum_cache_bytes(&file);
                for cache in [whole.max(minimum), minimum] {
                    let grid = CompactFile::from_bytes(bytes.clone())
                        .and_then(|f| CompactGrid::new(f, cache))
                        .map_err(|e| format!("the file opened once but not twice: {e}"))?;
                    let answers = || {
                        grid.trace(&rays).map(|t| {
                            t.iter()
                                .map(voxtau_tests::sparse::answer)
                                .collect::<Vec<_>>()
                        })
                    };
                    let (first, again) = (answers(), answers());
                    match (&first, &again) {
                        (Err(a), Err(b)) if a.is_bad_input() && b.is_bad_input() => {}
                        (Ok(a), Ok(b)) if a == b => {}
                        _ => {
                            return Err(format!(
                                "decoding fails ({e}); tracing through a {cache}-byte cache \
                                 gives {:?} then {:?}",
                                first.as_ref().err(),
                                again.as_ref().err()
                            ));
                        }
                    }
                }
                return check_error(&e);
            }
            Err(e) => return Err(format!("an internal error on decode: {e}")),
        };
        let summary = file.summary().map_err(|e| format!("summary fails: {e}"))?;
        if summary != decoded.summary() {
            return Err("the file's summary disagrees with its decoded grid".to_owned());
        }
        let dense = decoded.to_dense().map_err(|e| e.to_string())?;
        check_grid(&dense)?;
        let exact = DdaTracer::new(&dense).trace_rays(&rays);
        let minimum = CompactGrid::minimum_cache_bytes(&file);
        let cached = CompactGrid::new(file, minimum)
            .and_then(|g| g.trace(&rays))
            .map_err(|e| format!("the decoded file does not trace: {e}"))?;
        // Bit for bit in what a ray carries; the count of voxels visited depends on skipping.
        let physics = voxtau_tests::sparse::answer;
        if !cached.iter().map(physics).eq(exact.iter().map(physics)) {
            return Err("tracing through the chunk cache differs from the decoded grid".to_owned());
        }
        Ok(Outcome::Valid)
    };
    campaign(
        Target::new("vtx", false, DEFAULT_CASES, 5),
        &corpus,
        |input| {
            let mut sealed = input.to_vec();
            if input.len() % 2 == 0 && vtx::file::reseal(&mut sealed) {
                check(sealed)
            } else {
                check(input.to_vec())
            }
        },
    );
}
