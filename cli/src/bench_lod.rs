//! `voxtau bench lod`: time against error of every way to answer a far view's pixels — exact
//! rays at k × k per pixel, the level-of-detail methods, and the mip-map through finer levels
//! with k × k beams — each timed as the whole `voxtau render` command it is, on the same views.

use crate::shared::args::GridInput;
use crate::shared::failure::{Failure, Result, bad_argument};
use crate::shared::images::read_exr_tau;
use crate::shared::paths::check_distinct;
use crate::shared::plots::{LabelledPoint, loglog_scatter};
use crate::shared::progress::{Ui, print_line};
use crate::shared::reports::median;
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(Args)]
pub struct BenchLodArgs {
    #[command(flatten)]
    input: GridInput,
    /// Footprints: pixels this many voxels wide, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16")]
    footprints: Vec<f64>,
    /// Timed runs of each command (the median is reported), 1 to 100.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    runs: u32,
    /// Rays per pixel axis of the reference (exact, stratified), 2 to 64.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(2..=64))]
    reference_samples: u64,
    /// Only these methods (labels as in the report, comma-separated); all by default.
    #[arg(long, value_delimiter = ',')]
    only: Option<Vec<String>>,
    /// Output folder: `lod.md`, `lod.json`, a Pareto plot per footprint, and the renders.
    #[arg(long)]
    out: PathBuf,
}

/// The views: one along an axis, two oblique (degrees: φ, θ).
pub const VIEWS: [(&str, f64, f64); 3] = [
    ("axis", 0.0, 0.0),
    ("oblique 30/60", 30.0, 60.0),
    ("oblique 135/35", 135.0, 35.0),
];

/// A method as the `render` flags that run it.
struct Method {
    label: &'static str,
    flags: &'static [&'static str],
}

const METHODS: &[Method] = &[
    Method {
        label: "exact 1×1",
        flags: &["--method", "dda"],
    },
    Method {
        label: "exact 2×2",
        flags: &["--method", "dda", "--samples", "2"],
    },
    Method {
        label: "exact 4×4",
        flags: &["--method", "dda", "--samples", "4"],
    },
    Method {
        label: "exact 8×8",
        flags: &["--method", "dda", "--samples", "8"],
    },
    Method {
        label: "mip-map",
        flags: &["--method", "lod-mip"],
    },
    Method {
        label: "axis tables",
        flags: &["--method", "lod-table"],
    },
    Method {
        label: "Gamma cells",
        flags: &["--method", "lod-gamma"],
    },
    Method {
        label: "mip-map 2×2 beams",
        flags: &["--method", "lod-mip", "--samples", "2"],
    },
    Method {
        label: "mip-map 4×4 beams",
        flags: &["--method", "lod-mip", "--samples", "4"],
    },
    Method {
        label: "learned",
        flags: &["--method", "lod-learned"],
    },
];

/// One method at one view and footprint.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LodRow {
    pub view: String,
    pub footprint: f64,
    pub method: String,
    /// Median wall time of the whole command, seconds.
    pub seconds: f64,
    /// wMAPE of pixel τ over covered pixels (reference τ < 0.999).
    pub wmape: f64,
    /// Mean absolute error of the occluded fraction over covered pixels.
    pub occluded_mae: f64,
    /// Covered pixels.
    pub pixels: usize,
}

/// Runs `voxtau render` with `flags` into `out` (and its occlusion beside it), `runs` times;
/// the median wall time in seconds.
fn render(
    grid: &[String],
    view: (f64, f64),
    footprint: f64,
    flags: &[&str],
    out: &Path,
    occlusion: &Path,
    runs: u32,
) -> Result<f64> {
    let exe = std::env::current_exe().map_err(Failure::internal)?;
    let mut times = Vec::new();
    for _ in 0..runs {
        let start = Instant::now();
        let status = Command::new(&exe)
            .arg("-q")
            .arg("render")
            .args(grid)
            .args(["--phi", &view.0.to_string(), "--theta", &view.1.to_string()])
            .args(["--footprint", &footprint.to_string()])
            .args(flags)
            .arg("--out")
            .arg(out)
            .arg("--occlusion")
            .arg(occlusion)
            .status()
            .map_err(Failure::internal)?;
        times.push(start.elapsed().as_secs_f64());
        if !status.success() {
            return Err(Failure::internal(anyhow::anyhow!(
                "voxtau render {} failed ({status})",
                flags.join(" ")
            )));
        }
    }
    Ok(median(times))
}

/// wMAPE of τ and the MAE of the occluded fraction over the pixels the reference sees covered.
fn errors(reference: &(Vec<f32>, Vec<f32>), tau: &[f32], occluded: &[f32]) -> (f64, f64, usize) {
    let (mut err, mut total, mut occ, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for i in 0..tau.len() {
        let a = reference.0[i] as f64;
        if a >= 0.999 {
            continue;
        }
        err += (a - tau[i] as f64).abs();
        total += a;
        occ += (reference.1[i] as f64 - occluded[i] as f64).abs();
        n += 1;
    }
    (err / total.max(f64::MIN_POSITIVE), occ / n.max(1) as f64, n)
}

pub fn run(args: BenchLodArgs, ui: &Ui) -> Result<()> {
    check_distinct(
        &[("--grid", args.input.grid.as_path())],
        &[("--out", args.out.as_path())],
    )?;
    for &f in &args.footprints {
        if !(f.is_finite() && f > 0.0) {
            return Err(bad_argument(format!(
                "--footprints: {f} is not a number of voxels > 0"
            )));
        }
    }
    let methods: Vec<&Method> = match &args.only {
        None => METHODS.iter().collect(),
        Some(only) => {
            for o in only {
                if !METHODS.iter().any(|m| m.label == o) {
                    return Err(bad_argument(format!(
                        "--only: {o:?} is none of the methods ({})",
                        METHODS
                            .iter()
                            .map(|m| m.label)
                            .collect::<Vec<_>>()
                            .join(", ")
                    )));
                }
            }
            METHODS
                .iter()
                .filter(|m| only.iter().any(|o| o == m.label))
                .collect()
        }
    };
    std::fs::create_dir_all(args.out.join("renders")).map_err(Failure::input)?;
    let mut grid = vec!["--grid".to_owned(), args.input.grid.display().to_string()];
    if let Some(b) = &args.input.read.bounds {
        grid.extend(["--bounds".to_owned(), b.clone()]);
    }
    if let Some(v) = &args.input.read.vdb_grid {
        grid.extend(["--vdb-grid".to_owned(), v.clone()]);
    }
    let samples = args.reference_samples.to_string();
    let reference_flags = ["--method", "dda", "--samples", samples.as_str()];
    let mut rows = Vec::new();
    for (v, &(view, phi, theta)) in VIEWS.iter().enumerate() {
        for &footprint in &args.footprints {
            let file = |name: &str| {
                args.out
                    .join("renders")
                    .join(format!("v{v}_s{footprint}_{name}"))
            };
            let (ref_tau, ref_occ) = (file("reference.exr"), file("reference_occ.exr"));
            let bar = ui.spinner(&format!("{view}, footprint {footprint}: the reference"));
            render(
                &grid,
                (phi, theta),
                footprint,
                &reference_flags,
                &ref_tau,
                &ref_occ,
                1,
            )?;
            let reference = (
                read_exr_tau(&ref_tau, "the reference")?.2,
                read_exr_tau(&ref_occ, "the reference")?.2,
            );
            for (m, method) in methods.iter().enumerate() {
                bar.set_message(format!("{view}, footprint {footprint}: {}", method.label));
                let (tau, occ) = (file(&format!("m{m}.exr")), file(&format!("m{m}_occ.exr")));
                let seconds = render(
                    &grid,
                    (phi, theta),
                    footprint,
                    method.flags,
                    &tau,
                    &occ,
                    args.runs,
                )?;
                let (wmape, occluded_mae, pixels) = errors(
                    &reference,
                    &read_exr_tau(&tau, "a render")?.2,
                    &read_exr_tau(&occ, "a render")?.2,
                );
                rows.push(LodRow {
                    view: view.to_owned(),
                    footprint,
                    method: method.label.to_owned(),
                    seconds,
                    wmape,
                    occluded_mae,
                    pixels,
                });
            }
            bar.finish_and_clear();
        }
    }
    write_report(&args.out, &args.input.grid, &rows, &args.footprints)?;
    print_line(&markdown(&rows));
    Ok(())
}

/// The report: one table row per method, view and footprint.
pub fn markdown(rows: &[LodRow]) -> String {
    let mut s = String::from(
        "| view | footprint | method | whole command (s) | wMAPE of τ | occluded MAE |\n| --- | ---: | --- | ---: | ---: | ---: |\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.3} | {:.4} | {:.4} |\n",
            r.view, r.footprint, r.method, r.seconds, r.wmape, r.occluded_mae
        ));
    }
    s
}

fn write_report(out: &Path, grid: &Path, rows: &[LodRow], footprints: &[f64]) -> Result<()> {
    let write = |name: &str, text: &str| {
        voxel_grid::files::write_atomically(&out.join(name), |f| {
            std::io::Write::write_all(f, text.as_bytes())
        })
        .map_err(Failure::from)
    };
    write("lod.md", &markdown(rows))?;
    write(
        "lod.json",
        &serde_json::to_string_pretty(rows).map_err(Failure::internal)?,
    )?;
    let series: Vec<String> = {
        let mut s: Vec<String> = Vec::new();
        for r in rows {
            if !s.contains(&r.method) {
                s.push(r.method.clone());
            }
        }
        s
    };
    for &footprint in footprints {
        let points: Vec<LabelledPoint> = rows
            .iter()
            .filter(|r| r.footprint == footprint && r.wmape > 0.0)
            .map(|r| LabelledPoint {
                x: r.seconds,
                y: r.wmape,
                label: String::new(),
                series: series.iter().position(|s| *s == r.method).unwrap_or(0),
            })
            .collect();
        if points.is_empty() {
            continue;
        }
        loglog_scatter(
            &out.join(format!("pareto_s{footprint}.png")),
            &out.join(format!("pareto_s{footprint}.svg")),
            &format!(
                "{}: footprint {footprint} voxels, three views",
                grid.file_name().unwrap_or_default().to_string_lossy()
            ),
            "whole command, s",
            "wMAPE of τ (covered pixels)",
            &series,
            &points,
        )
        .map_err(Failure::internal)?;
    }
    Ok(())
}
