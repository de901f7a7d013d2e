//! `voxtau bench …`: reproducible benchmarks that print Markdown tables for `BENCHMARKS.md`.

use crate::shared::args::{GridInput, ModelMethodArg, check_encoding_budget};
use crate::shared::failure::Result;
use crate::shared::load::read_grid;
use crate::shared::paths::check_distinct;
use crate::shared::progress::{Ui, print_line};
use crate::shared::reports::{TRADEOFF_FILES, median, tradeoff, tradeoff_markdown, write_tradeoff};
use clap::{Args, Subcommand};
use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use std::path::PathBuf;
use std::time::Instant;
use voxel_grid::generate::random_occupancy;
use voxel_grid::random::SplitMix64;
use voxel_grid::voxelize::{Mode, Placement, SigmaT, load_obj, voxelize};
use voxel_grid::{Bounds, VoxelGrid};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Exact tracer: rays/s and voxel steps/s on dense, sparse and mesh scenes, with and without
    /// empty-space skipping, on 1 and 2 threads.
    Trace(BenchTraceArgs),
    /// Neural inference: queries/s of `Model::query` on volumes encoded once, 1 and 2 threads.
    Inference(BenchInferenceArgs),
    /// Run time against error on one fixed set of rays: exact DDA with and without skipping,
    /// downsampled grids, early exit, and the neural compositor at several brick sizes.
    Tradeoff(BenchTradeoffArgs),
    /// The compact file against the volume compressors (NanoVDB's quantised codecs zipped, the
    /// error-bounded ZFP and SZ3, xz, zstd, OpenVDB) on one set of rays: bytes on disk against τ
    /// error, with a plot.
    Codec(crate::bench_codec::BenchCodecArgs),
    /// Level of detail: time against error of exact rays per pixel, the non-learned and learned
    /// level-of-detail methods and the mip-map through finer levels, as whole `render`
    /// commands on three views at several footprints, with a Pareto plot per footprint.
    Lod(crate::bench_lod::BenchLodArgs),
    /// The sparse walk against the dense one: exact rays/s on the same rays, same run, over
    /// octave clouds at several occupancies, with their memory and a check that the answers are
    /// bit-identical.
    Sparse(BenchSparseArgs),
}

#[derive(Args)]
pub struct BenchSparseArgs {
    /// Voxels per axis of the octave clouds (at most 1024: each is also held dense).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(8..=1024))]
    res: u64,
    /// Occupancies, comma-separated fractions in (0, 1].
    #[arg(long, value_delimiter = ',', default_value = "0.05,0.2,0.6")]
    occupancy: Vec<f64>,
    /// The clouds' seed.
    #[arg(long, default_value_t = 11)]
    seed: u64,
    /// Rays per cloud.
    #[arg(long, default_value_t = 1_000_000)]
    rays: usize,
    /// Timed runs of each walk, alternating (the median is reported), 1 to 100.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=100))]
    runs: u32,
}

#[derive(Args)]
pub struct BenchTradeoffArgs {
    #[command(flatten)]
    input: GridInput,
    /// A model written by `voxtau train` (the committed default model when absent).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The compositors to measure, comma-separated: the trained model (`neural`) and the
    /// non-learned linear code (`linear`), side by side at the same settings.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "neural,linear"
    )]
    method: Vec<ModelMethodArg>,
    /// Brick sizes for the neural compositor.
    #[arg(long, value_delimiter = ',', default_value = "4,8,16")]
    bricks: Vec<usize>,
    /// How many times smaller than the dense grid (f32 per voxel) the refined brick rows are,
    /// comma-separated: the learned model, the linear code and the block-mean control are each
    /// measured at every budget (2 to 10000; 25 is the demo's operating point).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "25",
        value_parser = clap::value_parser!(u32).range(2..=10000)
    )]
    compression: Vec<u32>,
    /// Output folder for `tradeoff.md` and `tradeoff.json`.
    #[arg(long)]
    out: PathBuf,
    /// Timed runs per method (the median is reported), 1 to 100.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    runs: u32,
}

fn bench_tradeoff(args: BenchTradeoffArgs, ui: &Ui) -> Result<()> {
    let written: Vec<PathBuf> = TRADEOFF_FILES.iter().map(|f| args.out.join(f)).collect();
    let mut inputs = vec![("--grid", args.input.grid.as_path())];
    inputs.extend(args.model.as_deref().map(|m| ("--model", m)));
    let outputs: Vec<_> = written.iter().map(|p| ("--out", p.as_path())).collect();
    check_distinct(&inputs, &outputs)?;
    let grid = read_grid(&args.input.grid, &args.input.read)?;
    let models = args
        .method
        .iter()
        .map(|m| {
            let path = (*m == ModelMethodArg::Neural)
                .then_some(args.model.as_deref())
                .flatten();
            Ok((m.label(), m.model(path)?))
        })
        .collect::<Result<Vec<_>>>()?;
    let models: Vec<_> = models.iter().map(|(l, m)| (*l, m)).collect();
    let compressions: Vec<usize> = args.compression.iter().map(|&c| c as usize).collect();
    let rows = tradeoff(
        &grid,
        &models,
        &args.bricks,
        &compressions,
        args.runs as usize,
        ui,
    )?;
    write_tradeoff(&args.out, &rows)?;
    print_line(&tradeoff_markdown(&rows));
    Ok(())
}

#[derive(Args)]
pub struct BenchInferenceArgs {
    /// A model written by `voxtau train`.
    #[arg(long)]
    model: PathBuf,
    /// Queries per timed run (dataset-distributed, spread over 64 random volumes).
    #[arg(long, default_value_t = 1_000_000)]
    queries: usize,
    /// Cube sizes of the volumes.
    #[arg(long, value_delimiter = ',', default_value = "4,16")]
    sizes: Vec<usize>,
    /// Timed runs per configuration (the median is reported), 1 to 100.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=100))]
    runs: u32,
}

#[derive(Args)]
pub struct BenchTraceArgs {
    /// Mesh for the bunny scenes (voxelised solid at 64 and 256, σ_t = 30); skipped if absent.
    #[arg(long, default_value = "../shared/models/stanford-bunny.obj")]
    mesh: PathBuf,
    /// Rays per scene.
    #[arg(long, default_value_t = 1_000_000)]
    rays: usize,
    /// Timed runs per configuration (the median is reported), 1 to 100.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=100))]
    runs: u32,
    /// Only the scenes whose name contains this text (e.g. "dense random 128", "sparse").
    #[arg(long)]
    scene: Option<String>,
}

pub fn run(command: BenchCommand, ui: &Ui) -> Result<()> {
    match command {
        BenchCommand::Trace(args) => bench_trace(args, ui),
        BenchCommand::Inference(args) => bench_inference(args, ui),
        BenchCommand::Tradeoff(args) => bench_tradeoff(args, ui),
        BenchCommand::Codec(args) => crate::bench_codec::run(args, ui),
        BenchCommand::Lod(args) => crate::bench_lod::run(args, ui),
        BenchCommand::Sparse(args) => bench_sparse(args, ui),
    }
}

fn bench_sparse(args: BenchSparseArgs, ui: &Ui) -> Result<()> {
    use voxel_grid::generate::{Shape, generate_sparse};
    if let Some(bad) = args.occupancy.iter().find(|f| !(**f > 0.0 && **f <= 1.0)) {
        return Err(crate::shared::failure::bad_argument(format!(
            "--occupancy {bad}: occupancies are fractions in (0, 1]"
        )));
    }
    voxel_grid::budget::check(
        format!("{} rays (--rays)", args.rays),
        args.rays as u128 * ground_truth::BYTES_PER_TRACED_RAY,
    )?;
    let res = args.res as usize;
    print_line(&format!(
        "octave clouds {res}³ (seed {}), {} random rays each, exact τ with automatic skipping on {} threads, median of {} alternating runs\n",
        args.seed,
        args.rays,
        rayon::current_num_threads(),
        args.runs
    ));
    print_line(
        "| occupancy | occupied bricks | dense bytes | sparse bytes | dense rays/s | sparse rays/s | sparse / dense | answers |",
    );
    print_line("| --- | --- | --- | --- | --- | --- | --- | --- |");
    let bar = ui.bar(args.occupancy.len() as u64, "benchmarking");
    for &target in &args.occupancy {
        let sparse = generate_sparse(Shape::OctaveCloud, res, 4.0, args.seed, Some(target))?;
        let dense = sparse.to_dense()?;
        let rays = random_rays(&dense, args.rays, 42);
        let dense_tracer = DdaTracer::with_options(&dense, Skipping::Auto, None)?;
        let sparse_tracer = ground_truth::Tracer::build(&sparse, Skipping::Auto, None)?;
        let (mut dense_times, mut sparse_times) = (Vec::new(), Vec::new());
        let mut identical = true;
        for _ in 0..args.runs {
            let start = Instant::now();
            let want = dense_tracer.trace_rays(&rays);
            dense_times.push(start.elapsed().as_secs_f64());
            let start = Instant::now();
            let got = sparse_tracer.trace_rays(&rays);
            sparse_times.push(start.elapsed().as_secs_f64());
            identical &= want.iter().zip(&got).all(|(a, b)| {
                a.tau.to_bits() == b.tau.to_bits()
                    && a.optical_depth.to_bits() == b.optical_depth.to_bits()
                    && a.occluded == b.occluded
            });
        }
        let (d, s) = (median(dense_times), median(sparse_times));
        let [nx, ny, nz] = sparse.bricks_per_axis();
        bar.suspend(|| {
            print_line(&format!(
                "| {:.1}% (asked {:.0}%) | {:.1}% | {:.1} MB | {:.1} MB | {:.2} M | {:.2} M | {:.2}× | {} |",
                100.0 * dense.occupied_count() as f64 / dense.voxel_count() as f64,
                100.0 * target,
                100.0 * sparse.occupied_bricks() as f64 / (nx * ny * nz) as f64,
                dense.voxel_count() as f64 * 4.0 / 1e6,
                sparse.memory_bytes() as f64 / 1e6,
                rays.len() as f64 / d / 1e6,
                rays.len() as f64 / s / 1e6,
                d / s,
                if identical { "bit-identical" } else { "DIFFER" }
            ))
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}

fn bench_inference(args: BenchInferenceArgs, ui: &Ui) -> Result<()> {
    use neural_model::estimator::LocalQuery;
    let model = neural_model::model::Model::load(&args.model)?;
    voxel_grid::budget::check_items::<[u8; 48]>(
        format!("{} queries (--queries)", args.queries),
        args.queries as u128,
    )?;
    let mut table = String::from(
        "| model | size | threads | encode 64 volumes (ms) | queries/s (median) |\n| --- | --- | --- | --- | --- |\n",
    );
    let volumes = 64;
    for &n in &args.sizes {
        check_encoding_budget(&model, volumes, n)?;
        let mut rng = SplitMix64::new(n as u64);
        let sigma: Vec<f32> = (0..volumes * n * n * n)
            .map(|_| {
                if rng.next_f64() < 0.5 {
                    0.0
                } else {
                    16.0 * rng.next_f64() as f32
                }
            })
            .collect();
        let queries: Vec<LocalQuery> = (0..args.queries)
            .map(|i| {
                let q = neural_model::dataset::random_query(&mut rng);
                LocalQuery::from_query((i % volumes) as u32, &q)
            })
            .collect();
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            let (mut encode, mut query) = (Vec::new(), Vec::new());
            for _ in 0..args.runs {
                let t = Instant::now();
                let latents = pool.install(|| model.encode(&sigma, n))?;
                encode.push(t.elapsed().as_secs_f64());
                let t = Instant::now();
                let out = pool.install(|| model.query(&latents, &queries))?;
                query.push(t.elapsed().as_secs_f64());
                std::hint::black_box(out);
            }
            let name = args
                .model
                .file_name()
                .map_or(String::new(), |f| f.to_string_lossy().into_owned());
            table.push_str(&format!(
                "| {name} | {n}³ | {threads} | {:.2} | {:.3} M |\n",
                1e3 * median(encode),
                args.queries as f64 / median(query) / 1e6
            ));
            ui.say(format!("size {n}, {threads} thread(s) done"));
        }
    }
    print_line(&table);
    Ok(())
}

/// A few balls in a 256³ unit cube, about 1% of the voxels occupied.
fn sparse_balls(res: usize, seed: u64) -> VoxelGrid {
    let mut rng = SplitMix64::new(seed);
    let balls: Vec<(DVec3, f64)> = (0..5)
        .map(|_| {
            let c = DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64()) * 0.7 + 0.15;
            (c, 0.078)
        })
        .collect();
    let inv = 1.0 / res as f64;
    VoxelGrid::from_fn([res; 3], Bounds::unit(), |[x, y, z]| {
        let p = (DVec3::new(x as f64, y as f64, z as f64) + 0.5) * inv;
        if balls
            .iter()
            .any(|(c, r)| (p - *c).length_squared() <= r * r)
        {
            5.0
        } else {
            0.0
        }
    })
    .expect("a 256³ grid is within the limits")
}

/// Rays from a sphere around the box towards uniform random points inside it.
pub fn random_rays(grid: &VoxelGrid, count: usize, seed: u64) -> Vec<Ray> {
    let mut rng = SplitMix64::new(seed);
    let lo = grid.bounds().min();
    let ext = grid.bounds().extent();
    let centre = lo + ext * 0.5;
    let radius = ext.length();
    (0..count)
        .map(|_| {
            let z = rng.next_f64() * 2.0 - 1.0;
            let phi = rng.next_f64() * std::f64::consts::TAU;
            let s = (1.0 - z * z).sqrt();
            let origin = centre + DVec3::new(s * phi.cos(), s * phi.sin(), z) * radius;
            let target = lo + ext * DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64());
            Ray::new(origin, target - origin).expect("distinct points")
        })
        .collect()
}

fn bench_trace(args: BenchTraceArgs, ui: &Ui) -> Result<()> {
    let mut scenes: Vec<(String, VoxelGrid)> = Vec::new();
    for res in [64, 128, 256] {
        scenes.push((
            format!("dense random {res}³"),
            random_occupancy(res, 1.0, 10.0, res as u64)?,
        ));
    }
    let sparse = sparse_balls(256, 7);
    let fill = 100.0 * sparse.occupied_count() as f64 / sparse.voxel_count() as f64;
    scenes.push((format!("sparse balls 256³ ({fill:.1}% occupied)"), sparse));
    match load_obj(&args.mesh) {
        Ok(mesh) => {
            for res in [64, 256] {
                let g = voxelize(
                    &mesh,
                    Placement::Fit { resolution: res },
                    Mode::Solid,
                    SigmaT::Constant(30.0),
                )?;
                let [x, y, z] = g.resolution();
                scenes.push((format!("bunny {x}×{y}×{z}"), g));
            }
        }
        Err(e) => ui.say(format!("(bunny scenes skipped: {e})")),
    }
    if let Some(filter) = &args.scene {
        scenes.retain(|(name, _)| name.contains(filter.as_str()));
        if scenes.is_empty() {
            return Err(crate::shared::failure::bad_argument(format!(
                "no benchmark scene matches {filter:?}"
            )));
        }
    }
    voxel_grid::budget::check(
        format!("{} rays per scene (--rays)", args.rays),
        args.rays as u128 * ground_truth::BYTES_PER_TRACED_RAY,
    )?;
    print_line(&format!(
        "{} random rays per scene (from a sphere around the box towards uniform points inside it), median of {} runs\n",
        args.rays, args.runs
    ));
    print_line("| scene | skipping | threads | median time | rays/s | voxel steps/s | steps/ray |");
    print_line("| --- | --- | --- | --- | --- | --- | --- |");
    let bar = ui.bar((scenes.len() * 8) as u64, "benchmarking");
    for (name, grid) in &scenes {
        let rays = random_rays(grid, args.rays, 42);
        for skipping in [
            Skipping::None,
            Skipping::BrickDda { brick_size: 8 },
            Skipping::BrickBvh { brick_size: 4 },
            Skipping::BrickBvh { brick_size: 8 },
        ] {
            let tracer = DdaTracer::with_options(grid, skipping, None)?;
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()?;
                let mut times = Vec::new();
                let mut steps = 0u64;
                for _ in 0..args.runs {
                    let start = Instant::now();
                    let out = pool.install(|| tracer.trace_rays(&rays));
                    times.push(start.elapsed().as_secs_f64());
                    steps = out.iter().map(|t| t.voxels_visited as u64).sum();
                }
                let t = median(times);
                let label = match skipping {
                    Skipping::Auto => "auto".to_owned(),
                    Skipping::None => "none".to_owned(),
                    Skipping::BrickDda { brick_size } => format!("brick DDA {brick_size}³"),
                    Skipping::BrickBvh { brick_size } => format!("brick BVH {brick_size}³"),
                };
                bar.suspend(|| {
                    print_line(&format!(
                        "| {name} | {label} | {threads} | {:.1} ms | {:.2} M | {:.0} M | {:.1} |",
                        t * 1e3,
                        rays.len() as f64 / t / 1e6,
                        steps as f64 / t / 1e6,
                        steps as f64 / rays.len() as f64
                    ))
                });
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    Ok(())
}
