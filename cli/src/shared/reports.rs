//! The reports that `compare`, `bench tradeoff` and the demo write: exact and neural renders of
//! the same pixels side by side, and run time against error of every method on one set of rays.

use super::args::{DEFAULT_BRICK, demo_options};
use super::failure::{Failure, Result, create_dir};
use super::images::{HEAT_SCALE, Panel, render_image, write_image, write_panels};
use super::progress::Ui;
use compositor::representation::Representation;
use ground_truth::render::{OrthoView, ThroughputImage};
use ground_truth::{DdaTracer, Skipping, ThroughputEstimator};
use metrics::Scores;
use metrics::table::{Table, number};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;
use voxel_grid::VoxelGrid;
use voxel_grid::files::write_atomically;

/// Error and cost of one view.
#[derive(Debug, Clone, Serialize)]
pub struct ViewReport {
    pub phi_degrees: f64,
    pub theta_degrees: f64,
    /// Over the pixels the volume covers (exact M = 1): ρ_c, wMAPE and the others of τ.
    pub covered: Scores,
    /// Over the whole image: PSNR, the largest error and the occlusion agreement of every pixel.
    pub image_scores: Scores,
    pub exact_seconds: f64,
    pub neural_seconds: f64,
    pub image: String,
    /// The same scores of the baseline at the same bytes, when one is compared.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline: Option<BaselineView>,
}

/// A baseline's scores on one view.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineView {
    pub covered: Scores,
    pub image_scores: Scores,
    pub seconds: f64,
}

/// The baseline (the linear code at the same options) beside the model.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineReport {
    pub label: String,
    pub stats: compositor::Stats,
    /// Over all covered pixels of all views.
    pub covered: Scores,
}

/// The summary of a comparison.
#[derive(Debug, Clone, Serialize)]
pub struct CompareReport {
    pub grid_resolution: [usize; 3],
    pub brick: usize,
    pub latent_bits: u8,
    pub encode_seconds: f64,
    pub stats: compositor::Stats,
    /// Dense grid bytes over representation bytes.
    pub compression: f64,
    /// Bytes of the decoder's weights, shared by every volume (0 for the linear code).
    pub weight_bytes: usize,
    pub views: Vec<ViewReport>,
    /// Over all covered pixels of all views.
    pub covered: Scores,
    /// The baseline rendered beside the model, when one is compared.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline: Option<BaselineReport>,
}

/// The `(φ, θ)` of `k` views (degrees): around the volume, alternating above and below.
pub fn view_angles(k: usize) -> Vec<(f64, f64)> {
    (0..k.max(1))
        .map(|i| {
            (
                30.0 + 360.0 * i as f64 / k.max(1) as f64,
                if i % 2 == 0 { 60.0 } else { 115.0 },
            )
        })
        .collect()
}

/// How a comparison image labels a representation.
fn model_label(model: &Representation) -> &'static str {
    match model {
        Representation::Bricks(_) => "learned bricks",
        Representation::Cube(m) if m.config.readout == neural_model::model::Readout::Chord => {
            "linear code"
        }
        Representation::Cube(_) => "neural",
    }
}

/// The files `compare` writes into its folder for the views at `angles`.
pub fn compare_files(angles: &[(f64, f64)]) -> Vec<String> {
    let mut files = vec!["summary.json".to_owned(), "summary.md".to_owned()];
    for &(phi, theta) in angles {
        let name = view_name(phi, theta);
        for suffix in [".png", "_exact.exr", "_neural.exr", "_error.exr"] {
            files.push(format!("{name}{suffix}"));
        }
    }
    files
}

/// The file name stem of a view.
fn view_name(phi: f64, theta: f64) -> String {
    format!("view_phi{phi:.0}_theta{theta:.0}")
}

/// Renders every view both ways — `exact`, the exact tracer of `grid`'s voxels (through a `.vtx`
/// file's brick cache, say), and `model` encoding `grid` — (and with `baseline`, when given, at
/// the same options), writes the images and `summary.{json,md}` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn compare(
    grid: &VoxelGrid,
    exact: &dyn ThroughputEstimator,
    model: &Representation,
    baseline: Option<(&str, &Representation)>,
    options: compositor::Options,
    angles: &[(f64, f64)],
    (width, height): (usize, usize),
    out: &Path,
    ui: &Ui,
) -> Result<CompareReport> {
    create_dir(out)?;
    let tracer = exact;
    let start = Instant::now();
    let comp = model.compositor(grid, options)?;
    let encode_seconds = start.elapsed().as_secs_f64();
    let stats = comp.stats();
    let base = baseline
        .map(|(label, b)| Ok::<_, Failure>((label, b.compositor(grid, options)?)))
        .transpose()?;
    let mut views = Vec::new();
    let (mut all_exact, mut all_neural, mut all_base) = (Vec::new(), Vec::new(), Vec::new());
    for &(phi, theta) in angles {
        let view = OrthoView::new(
            grid.bounds(),
            phi.to_radians(),
            theta.to_radians(),
            width,
            height,
        );
        let t = Instant::now();
        let exact = render_image(tracer, &view, 1, ui)?;
        let exact_seconds = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let neural = render_image(&comp, &view, 1, ui)?;
        let neural_seconds = t.elapsed().as_secs_f64();
        let name = view_name(phi, theta);
        write_image(
            &out.join(format!("{name}_exact.exr")),
            width,
            height,
            &exact.tau,
        )?;
        write_image(
            &out.join(format!("{name}_neural.exr")),
            width,
            height,
            &neural.tau,
        )?;
        let error: Vec<f32> = exact
            .tau
            .iter()
            .zip(&neural.tau)
            .map(|(a, b)| (a - b).abs())
            .collect();
        write_image(
            &out.join(format!("{name}_error.exr")),
            width,
            height,
            &error,
        )?;
        let png = out.join(format!("{name}.png"));
        let covered: Vec<usize> = (0..exact.tau.len())
            .filter(|&i| exact.occlusion[i] > 0.5)
            .collect();
        let flags = |img: &ThroughputImage| -> Vec<bool> {
            img.occlusion.iter().map(|&o| o > 0.5).collect()
        };
        let full_a: Vec<f64> = exact.tau.iter().map(|&v| v as f64).collect();
        let mut panels = vec![
            Panel {
                label: "exact".into(),
                values: &exact.tau,
                heat: false,
            },
            Panel {
                label: model_label(model).into(),
                values: &neural.tau,
                heat: false,
            },
        ];
        let (mut base_view, base_image, base_error);
        if let Some((label, b)) = &base {
            let t = Instant::now();
            let image = render_image(b, &view, 1, ui)?;
            let seconds = t.elapsed().as_secs_f64();
            base_error = exact
                .tau
                .iter()
                .zip(&image.tau)
                .map(|(a, b)| (a - b).abs())
                .collect::<Vec<f32>>();
            let f: Vec<f64> = covered.iter().map(|&i| image.tau[i] as f64).collect();
            let full_f: Vec<f64> = image.tau.iter().map(|&v| v as f64).collect();
            base_view = Some(BaselineView {
                covered: Scores::of(
                    &covered
                        .iter()
                        .map(|&i| exact.tau[i] as f64)
                        .collect::<Vec<_>>(),
                    &f,
                )?,
                image_scores: Scores::of(&full_a, &full_f)?
                    .with_occlusion(&flags(&exact), &flags(&image))?,
                seconds,
            });
            all_base.extend(f);
            base_image = image;
            panels.push(Panel {
                label: (*label).into(),
                values: &base_image.tau,
                heat: false,
            });
            panels.push(Panel {
                label: format!("|error|, {}", model_label(model)),
                values: &error,
                heat: true,
            });
            panels.push(Panel {
                label: format!("|error|, {label}"),
                values: &base_error,
                heat: true,
            });
        } else {
            base_view = None;
            panels.push(Panel {
                label: "|error|".into(),
                values: &error,
                heat: true,
            });
        }
        write_panels(&png, width, height, &panels)?;
        let a: Vec<f64> = covered.iter().map(|&i| exact.tau[i] as f64).collect();
        let f: Vec<f64> = covered.iter().map(|&i| neural.tau[i] as f64).collect();
        let full_f: Vec<f64> = neural.tau.iter().map(|&v| v as f64).collect();
        views.push(ViewReport {
            phi_degrees: phi,
            theta_degrees: theta,
            covered: Scores::of(&a, &f)?,
            image_scores: Scores::of(&full_a, &full_f)?
                .with_occlusion(&flags(&exact), &flags(&neural))?,
            exact_seconds,
            neural_seconds,
            image: png.file_name().unwrap().to_string_lossy().into_owned(),
            baseline: base_view.take(),
        });
        all_exact.extend(a);
        all_neural.extend(f);
    }
    let report = CompareReport {
        grid_resolution: grid.resolution(),
        brick: options.brick_size,
        latent_bits: options.latent_bits,
        encode_seconds,
        stats,
        compression: stats.dense_bytes as f64 / stats.representation_bytes.max(1) as f64,
        weight_bytes: model.weight_bytes(),
        views,
        covered: Scores::of(&all_exact, &all_neural)?,
        baseline: match &base {
            Some((label, b)) => Some(BaselineReport {
                label: (*label).to_owned(),
                stats: b.stats(),
                covered: Scores::of(&all_exact, &all_base)?,
            }),
            None => None,
        },
    };
    let json = serde_json::to_string_pretty(&report)?;
    write_atomically(&out.join("summary.json"), |w| {
        std::io::Write::write_all(w, json.as_bytes())
    })?;
    let md = markdown(&report);
    write_atomically(&out.join("summary.md"), |w| {
        std::io::Write::write_all(w, md.as_bytes())
    })?;
    Ok(report)
}

/// The summary as Markdown.
pub fn markdown(r: &CompareReport) -> String {
    let mut s = format!(
        "# Exact vs neural throughput\n\nGrid {}×{}×{}, bricks of {} voxels: {} bricks, {} occupied, {} split in eight, {} refined ({} octant occupancy masks, {} octant residuals, {} octants stored at 4 bits, {} at the latents' bits), {} distinct latents of {}-bit numbers, {} traced exactly (outside the model's σ domain). Representation {} bytes against {} dense ({:.1}× smaller); encoding took {:.3} s. The decoder's weights are {} bytes more, shared by every volume: {} bytes with them on this one volume, {} with them amortised over 100.\n\nρ_c and wMAPE are over the pixels the volume covers (exact M = 1); PSNR, the largest error and M agreement over the whole image. Images: exact | neural | |error| (black 0 → yellow {HEAT_SCALE} and above; colour bar on the right).\n\n",
        r.grid_resolution[0],
        r.grid_resolution[1],
        r.grid_resolution[2],
        r.brick,
        r.stats.bricks,
        r.stats.occupied_bricks,
        r.stats.split_bricks,
        r.stats.raw_bricks,
        r.stats.masked_octants,
        r.stats.residual_octants,
        r.stats.coarse_octants,
        r.stats.stored_octants,
        r.stats.unique_latents,
        r.latent_bits,
        r.stats.exact_bricks,
        r.stats.representation_bytes,
        r.stats.dense_bytes,
        r.compression,
        r.encode_seconds,
        r.weight_bytes,
        r.stats.representation_bytes + r.weight_bytes,
        r.stats.representation_bytes + r.weight_bytes.div_ceil(100),
    );
    let mut t = Table::new(&[
        "view (φ, θ)",
        "covered pixels",
        "ρ_c",
        "wMAPE",
        "PSNR (dB)",
        "max error",
        "M agreement",
        "exact (s)",
        "neural (s)",
        "image",
    ]);
    for v in &r.views {
        t.row(vec![
            format!("({:.0}°, {:.0}°)", v.phi_degrees, v.theta_degrees),
            v.covered.count.to_string(),
            number(v.covered.concordance, 4),
            number(v.covered.wmape, 4),
            number(v.image_scores.psnr_db, 1),
            number(v.image_scores.max_abs_error, 4),
            number(v.image_scores.occlusion_agreement, 4),
            format!("{:.3}", v.exact_seconds),
            format!("{:.3}", v.neural_seconds),
            v.image.clone(),
        ]);
    }
    t.row(vec![
        "all views".to_owned(),
        r.covered.count.to_string(),
        number(r.covered.concordance, 4),
        number(r.covered.wmape, 4),
    ]);
    s.push_str(&t.markdown());
    if let Some(b) = &r.baseline {
        let mut t = Table::new(&[
            "view (φ, θ)",
            &format!("{} ρ_c", b.label),
            &format!("{} wMAPE", b.label),
            &format!("{} M agreement", b.label),
            "seconds",
        ]);
        for v in &r.views {
            if let Some(bv) = &v.baseline {
                t.row(vec![
                    format!("({:.0}°, {:.0}°)", v.phi_degrees, v.theta_degrees),
                    number(bv.covered.concordance, 4),
                    number(bv.covered.wmape, 4),
                    number(bv.image_scores.occlusion_agreement, 4),
                    format!("{:.3}", bv.seconds),
                ]);
            }
        }
        t.row(vec![
            "all views".to_owned(),
            number(b.covered.concordance, 4),
            number(b.covered.wmape, 4),
        ]);
        s.push_str(&format!(
            "\nBeside it, the {} at the same options: {} bytes, {} of its bricks split in eight.\n\n",
            b.label, b.stats.representation_bytes, b.stats.split_bricks
        ));
        s.push_str(&t.markdown());
    }
    s.push_str("\nThe paper (Gillooly et al., CVMP 2023) reports ρ_c 0.961 / wMAPE 0.049 at cube size 4 and 0.920 / 0.093 at size 8.\n");
    s
}

/// One method's row of the trade-off table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TradeoffRow {
    pub method: String,
    pub parameters: String,
    pub median_seconds: f64,
    pub rays_per_second: f64,
    /// τ against the exact DDA's over the rays it finds occluded.
    pub scores: Scores,
    /// Bytes of what the method reads per volume (grid, or latents plus brick index and split
    /// tables).
    pub bytes: usize,
    /// Bytes of the decoder's weights, shared by every volume (0 for methods without one).
    pub weight_bytes: usize,
}

/// Times every method on the rays of a 512×512 view at (φ, θ) = (30°, 60°); errors are against
/// the exact DDA on the same rays, over the rays whose exact M = 1.
pub fn tradeoff(
    grid: &VoxelGrid,
    models: &[(&str, &Representation)],
    bricks: &[usize],
    compressions: &[usize],
    runs: usize,
    ui: &Ui,
) -> Result<Vec<TradeoffRow>> {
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
                       (bytes, weight_bytes): (usize, usize),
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
            scores: Scores::of(&actual, &forecast)?,
            bytes,
            weight_bytes,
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
        measure("exact DDA", format!("skipping {name}"), (dense, 0), &t)?;
    }
    let mut coarse = grid.clone();
    for factor in [2, 4] {
        coarse = coarse.downsample2(voxel_grid::lod::Reduction::Mean);
        let t = DdaTracer::with_options(&coarse, Skipping::Auto, None)?;
        measure(
            "DDA, downsampled grid",
            format!("{factor}× (block mean, dense f32)"),
            (coarse.sigma_t().len() * 4, 0),
            &t,
        )?;
        // The same level stored as compactly as the bricks: 8-bit, empty bricks skipped.
        let (stored, bytes) = compositor::baseline::stored_8bit(&coarse);
        let t = DdaTracer::with_options(&stored, Skipping::Auto, None)?;
        measure(
            "DDA, downsampled grid",
            format!("{factor}× (block mean, 8-bit bricks of 8³, empty skipped)"),
            (bytes, 0),
            &t,
        )?;
    }
    for eps in [1e-3, 1e-2] {
        let t = DdaTracer::with_options(grid, Skipping::Auto, Some(eps))?;
        measure("DDA, early exit", format!("τ < {eps}"), (dense, 0), &t)?;
    }
    let mut configs: Vec<(compositor::Options, String)> = bricks
        .iter()
        .map(|&b| (compositor::Options::new(b), format!("brick {b}")))
        .collect();
    for &compression in compressions {
        configs.push((
            refined_options(grid, compression),
            format!("brick {DEFAULT_BRICK}, 8-bit latents, split within dense/{compression}"),
        ));
    }
    for ((options, name), (label, model)) in configs
        .iter()
        .flat_map(|c| models.iter().map(move |m| (c, m)))
        // The brick model reads bricks of its own size only.
        .filter(|((o, _), (_, m))| {
            !matches!(m, Representation::Bricks(_)) || o.brick_size == neural_model::brick::BRICK
        })
    {
        let t = Instant::now();
        let comp = model.compositor(grid, *options)?;
        let encode = t.elapsed().as_secs_f64();
        let stats = comp.stats();
        measure(
            label,
            format!(
                "{name} ({} latents, encoded in {:.0} ms)",
                stats.unique_latents,
                1e3 * encode
            ),
            (stats.representation_bytes, model.weight_bytes()),
            &comp,
        )?;
    }
    // The learned brick model's control: block means in its code's bytes, refined the same way.
    for &compression in compressions {
        let t = Instant::now();
        let comp =
            compositor::BrickCompositor::block_mean(grid, refined_options(grid, compression))?;
        let encode = t.elapsed().as_secs_f64();
        measure(
            "block-mean bricks (control)",
            format!(
                "brick 8, 64 8-bit block means per brick, refined like the learned model within dense/{compression} (encoded in {:.0} ms)",
                1e3 * encode
            ),
            (comp.stats().representation_bytes, 0),
            &comp,
        )?;
    }
    Ok(rows)
}

/// The demo's operating point with the budget `compression`× smaller than the dense grid.
fn refined_options(grid: &VoxelGrid, compression: usize) -> compositor::Options {
    compositor::Options {
        max_bytes: Some(grid.sigma_t().len() * 4 / compression),
        ..demo_options(grid)
    }
}

/// The files `write_tradeoff` writes into its folder.
pub const TRADEOFF_FILES: [&str; 4] = [
    "tradeoff.md",
    "tradeoff.json",
    "tradeoff.png",
    "tradeoff.svg",
];

/// The trade-off table as Markdown.
pub fn tradeoff_markdown(rows: &[TradeoffRow]) -> String {
    let mut t = Table::new(&[
        "method",
        "parameters",
        "median time (s)",
        "rays/s",
        "wMAPE",
        "ρ_c",
        "max error",
        "bytes per volume",
        "decoder weights (bytes)",
        "bytes, weights on 1 volume",
        "bytes, weights over 100",
    ]);
    for r in rows {
        t.row(vec![
            r.method.clone(),
            r.parameters.clone(),
            format!("{:.4}", r.median_seconds),
            format!("{:.2} M", r.rays_per_second / 1e6),
            number(r.scores.wmape, 4),
            number(r.scores.concordance, 4),
            number(r.scores.max_abs_error, 4),
            r.bytes.to_string(),
            r.weight_bytes.to_string(),
            (r.bytes + r.weight_bytes).to_string(),
            (r.bytes + r.weight_bytes.div_ceil(100)).to_string(),
        ]);
    }
    t.markdown()
}

/// Writes `tradeoff.md`, `tradeoff.json` and the plot `tradeoff.{png,svg}` into `out`.
pub fn write_tradeoff(out: &Path, rows: &[TradeoffRow]) -> Result<()> {
    create_dir(out)?;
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
    let points: Vec<super::plots::LabelledPoint> = rows
        .iter()
        .map(|r| super::plots::LabelledPoint {
            x: r.median_seconds,
            y: r.scores.wmape.unwrap_or(0.0).max(1e-6),
            label: if r.scores.wmape.unwrap_or(0.0) > 1e-6 || r.method.contains("compositor") {
                format!("  {}", r.parameters.split(" (").next().unwrap_or(""))
            } else {
                String::new()
            },
            series: methods.iter().position(|m| *m == r.method).unwrap_or(0),
        })
        .collect();
    let series: Vec<String> = methods.iter().map(|m| m.to_string()).collect();
    super::plots::loglog_scatter(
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

/// The median of some timings.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}
