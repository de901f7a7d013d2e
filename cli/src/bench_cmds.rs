//! `voxtau bench …`: reproducible benchmarks that print Markdown tables for `BENCHMARKS.md`.

use crate::progress::{Ui, print_line};
use anyhow::Result;
use clap::{Args, Subcommand};
use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use std::path::PathBuf;
use std::time::Instant;
use voxel_grid::generate::{SplitMix64, random_occupancy};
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
}

#[derive(Args)]
pub struct BenchTradeoffArgs {
    /// The grid, `.vol` or `.npy`.
    #[arg(long)]
    grid: PathBuf,
    /// A model written by `voxtau train` (the committed default model when absent).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Brick sizes for the neural compositor.
    #[arg(long, value_delimiter = ',', default_value = "4,8,16")]
    bricks: Vec<usize>,
    /// Output folder for `tradeoff.md` and `tradeoff.json`.
    #[arg(long)]
    out: PathBuf,
    /// Timed runs per method (the median is reported).
    #[arg(long, default_value_t = 3)]
    runs: usize,
}

/// One method's row of the trade-off table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TradeoffRow {
    pub method: String,
    pub parameters: String,
    pub median_seconds: f64,
    pub rays_per_second: f64,
    pub wmape: Option<f64>,
    pub concordance: Option<f64>,
    pub max_abs_error: Option<f64>,
    /// Bytes of what the method reads (grid or latents plus brick index).
    pub bytes: usize,
}

/// The demo's operating point: bricks of [`crate::compare_cmds::DEFAULT_BRICK`], 8-bit latents,
/// the most detailed bricks split while the representation stays
/// [`crate::compare_cmds::DEFAULT_COMPRESSION`]× smaller than the dense grid.
pub fn demo_options(grid: &VoxelGrid) -> compositor::Options {
    compositor::Options {
        brick_size: crate::compare_cmds::DEFAULT_BRICK,
        latent_bits: 8,
        max_bytes: Some(grid.sigma_t().len() * 4 / crate::compare_cmds::DEFAULT_COMPRESSION),
        out_of_domain: compositor::OutOfDomain::TraceExactly,
    }
}

/// The committed default model, built into the binary so the demo works anywhere.
pub fn builtin_model() -> Result<neural_model::model::Model> {
    const BYTES: &[u8] = include_bytes!("../../models/default.safetensors");
    Ok(neural_model::model::Model::from_bytes(
        BYTES,
        std::path::Path::new("<built-in models/default.safetensors>"),
    )?
    .0)
}

/// Times every method on the rays of a 512×512 view at (φ, θ) = (30°, 60°); errors are against
/// the exact DDA on the same rays, over the rays whose exact M = 1.
pub fn tradeoff(
    grid: &VoxelGrid,
    model: &neural_model::model::Model,
    bricks: &[usize],
    runs: usize,
    ui: &Ui,
) -> Result<Vec<TradeoffRow>> {
    use ground_truth::ThroughputEstimator;
    let view = ground_truth::render::OrthoView::new(
        grid.bounds(),
        30f64.to_radians(),
        60f64.to_radians(),
        512,
        512,
    );
    let rays = ground_truth::render::view_rays(&view, 1);
    let reference = DdaTracer::with_options(grid, Skipping::None, None)?.trace_rays(&rays);
    let covered: Vec<usize> = (0..rays.len()).filter(|&i| reference[i].occluded).collect();
    let actual: Vec<f64> = covered.iter().map(|&i| reference[i].tau).collect();
    let mut rows = Vec::new();
    let mut measure = |method: &str,
                       parameters: String,
                       bytes: usize,
                       estimator: &dyn ThroughputEstimator|
     -> Result<()> {
        let mut times = Vec::new();
        let mut out = Vec::new();
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            out = estimator.trace(&rays)?;
            times.push(t.elapsed().as_secs_f64());
        }
        let forecast: Vec<f64> = covered.iter().map(|&i| out[i].tau).collect();
        let seconds = median(times);
        rows.push(TradeoffRow {
            method: method.to_owned(),
            parameters,
            median_seconds: seconds,
            rays_per_second: rays.len() as f64 / seconds,
            wmape: metrics::wmape(&actual, &forecast).ok(),
            concordance: metrics::concordance(&actual, &forecast).ok(),
            max_abs_error: metrics::max_abs_error(&actual, &forecast).ok(),
            bytes,
        });
        ui.say(format!(
            "{method} {} done",
            rows.last().map_or("", |r| r.parameters.as_str())
        ));
        Ok(())
    };
    let dense = grid.sigma_t().len() * 4;
    for (name, skipping) in [("auto", Skipping::Auto), ("none", Skipping::None)] {
        let t = DdaTracer::with_options(grid, skipping, None)?;
        measure("exact DDA", format!("skipping {name}"), dense, &t)?;
    }
    let mut coarse = grid.clone();
    for factor in [2, 4] {
        coarse = coarse.downsample2(voxel_grid::lod::Reduction::Mean);
        let t = DdaTracer::with_options(&coarse, Skipping::Auto, None)?;
        measure(
            "DDA, downsampled grid",
            format!("{factor}× (block mean)"),
            coarse.sigma_t().len() * 4,
            &t,
        )?;
    }
    for eps in [1e-3, 1e-2] {
        let t = DdaTracer::with_options(grid, Skipping::Auto, Some(eps))?;
        measure("DDA, early exit", format!("τ < {eps}"), dense, &t)?;
    }
    let mut configs: Vec<(compositor::Options, String)> = bricks
        .iter()
        .map(|&b| (compositor::Options::new(b), format!("brick {b}")))
        .collect();
    configs.push((
        demo_options(grid),
        format!(
            "brick {}, 8-bit latents, split within dense/{}",
            crate::compare_cmds::DEFAULT_BRICK,
            crate::compare_cmds::DEFAULT_COMPRESSION
        ),
    ));
    for (options, name) in configs {
        let t = Instant::now();
        let comp = compositor::Compositor::with_options(model, grid, options)
            .map_err(|e| crate::grid_cmds::BadArgument(e.to_string()))?;
        let encode = t.elapsed().as_secs_f64();
        let stats = comp.stats();
        measure(
            "neural compositor",
            format!(
                "{name} ({} latents, encoded in {:.0} ms)",
                stats.unique_latents,
                1e3 * encode
            ),
            stats.representation_bytes,
            &comp,
        )?;
    }
    Ok(rows)
}

/// The trade-off table as Markdown.
pub fn tradeoff_markdown(rows: &[TradeoffRow]) -> String {
    let f = |x: Option<f64>| x.map_or("—".to_owned(), |v| format!("{v:.4}"));
    let mut s = String::from(
        "| method | parameters | median time (s) | rays/s | wMAPE | ρ_c | max error | bytes |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {:.4} | {:.2} M | {} | {} | {} | {} |\n",
            r.method,
            r.parameters,
            r.median_seconds,
            r.rays_per_second / 1e6,
            f(r.wmape),
            f(r.concordance),
            f(r.max_abs_error),
            r.bytes
        ));
    }
    s
}

/// Writes `tradeoff.md`, `tradeoff.json` and the plot `tradeoff.{png,svg}` into `out`.
pub fn write_tradeoff(out: &std::path::Path, rows: &[TradeoffRow]) -> Result<()> {
    use voxel_grid::io::write_atomically;
    std::fs::create_dir_all(out)?;
    let md = tradeoff_markdown(rows);
    write_atomically(&out.join("tradeoff.md"), |w| {
        std::io::Write::write_all(w, md.as_bytes())
    })?;
    let json = serde_json::to_string_pretty(rows)?;
    write_atomically(&out.join("tradeoff.json"), |w| {
        std::io::Write::write_all(w, json.as_bytes())
    })?;
    // Exact methods have wMAPE 0, which a log axis cannot show: they sit on a floor of 1e-6.
    let methods: Vec<&str> = rows.iter().fold(Vec::new(), |mut m, r| {
        if !m.contains(&r.method.as_str()) {
            m.push(r.method.as_str());
        }
        m
    });
    let points: Vec<crate::plots::LabelledPoint> = rows
        .iter()
        .map(|r| crate::plots::LabelledPoint {
            x: r.median_seconds,
            y: r.wmape.unwrap_or(0.0).max(1e-6),
            label: if r.wmape.unwrap_or(0.0) > 1e-6 || r.method.starts_with("neural") {
                format!("  {}", r.parameters.split(" (").next().unwrap_or(""))
            } else {
                String::new()
            },
            series: methods.iter().position(|m| *m == r.method).unwrap_or(0),
        })
        .collect();
    let series: Vec<String> = methods.iter().map(|m| m.to_string()).collect();
    crate::plots::loglog_scatter(
        &out.join("tradeoff.png"),
        &out.join("tradeoff.svg"),
        "Run time against error on the same rays",
        "median time (s)",
        "wMAPE over occluded rays (exact: 1e-6)",
        &series,
        &points,
    )?;
    Ok(())
}

fn bench_tradeoff(args: BenchTradeoffArgs, ui: &Ui) -> Result<()> {
    let grid = crate::grid_cmds::read_grid(&args.grid, None)?;
    let model = match &args.model {
        Some(p) => neural_model::model::Model::load(p)?,
        None => builtin_model()?,
    };
    let rows = tradeoff(&grid, &model, &args.bricks, args.runs, ui)?;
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
    /// Timed runs per configuration (the median is reported).
    #[arg(long, default_value_t = 5)]
    runs: usize,
}

#[derive(Args)]
pub struct BenchTraceArgs {
    /// Mesh for the bunny scenes (voxelised solid at 64 and 256, σ_t = 30); skipped if absent.
    #[arg(long, default_value = "../shared/models/stanford-bunny.obj")]
    mesh: PathBuf,
    /// Rays per scene.
    #[arg(long, default_value_t = 1_000_000)]
    rays: usize,
    /// Timed runs per configuration (the median is reported).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Only the scenes whose name contains this text (e.g. "dense random 128", "sparse").
    #[arg(long)]
    scene: Option<String>,
}

pub fn run(command: BenchCommand, ui: &Ui) -> Result<()> {
    match command {
        BenchCommand::Trace(args) => bench_trace(args, ui),
        BenchCommand::Inference(args) => bench_inference(args, ui),
        BenchCommand::Tradeoff(args) => bench_tradeoff(args, ui),
    }
}

fn bench_inference(args: BenchInferenceArgs, ui: &Ui) -> Result<()> {
    use neural_model::estimator::LocalQuery;
    let model = neural_model::model::Model::load(&args.model)?;
    let mut table = String::from(
        "| model | size | threads | encode 64 volumes (ms) | queries/s (median) |\n| --- | --- | --- | --- | --- |\n",
    );
    let volumes = 64;
    for &n in &args.sizes {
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
            for _ in 0..args.runs.max(1) {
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
    let lo = grid.bounds().min().as_dvec3();
    let ext = grid.bounds().extent().as_dvec3();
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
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
            anyhow::bail!("no benchmark scene matches {filter:?}");
        }
    }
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
                for _ in 0..args.runs.max(1) {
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
