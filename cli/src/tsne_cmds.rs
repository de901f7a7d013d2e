//! `tsne`: the angle-conditioned latent of optically equivalent structures, embedded and scored.

use crate::shared::args::check_encoding_budget;
use crate::shared::failure::{Result, create_dir};
use crate::shared::load::model_or_builtin;
use crate::shared::paths::check_distinct;
use crate::shared::plots::{Panel, panels_png};
use crate::shared::progress::{Ui, print_line};
use clap::Args;
use metrics::table::Table;
use neural_model::analysis::{equivalent_volumes, knn_accuracy, tau_latents, tsne};
use serde::Serialize;
use std::path::PathBuf;
use voxel_grid::files::write_atomically;

#[derive(Args)]
pub struct TsneArgs {
    /// A model written by `voxtau train` (the committed default model when absent).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Cube sizes (1, 2, 4 are trained; 8 and 16 are not).
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8,16")]
    sizes: Vec<usize>,
    /// Optically equivalent volumes per size (whole groups of 4), 4 to 1024.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(4..=1024))]
    volumes: u32,
    /// Seed of the structures (use one never used for training).
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Output folder for `tsne.png`, `tsne.json` and `tsne.md`.
    #[arg(long)]
    out: PathBuf,
}

/// The illumination angles (degrees): eight azimuths at two elevations, no two of them opposite
/// (throughput along a segment is the same both ways, so opposite directions would be the same
/// light to any exact reading).
pub const ANGLES: [(f64, f64); 8] = [
    (0.0, 40.0),
    (90.0, 40.0),
    (180.0, 40.0),
    (270.0, 40.0),
    (45.0, 75.0),
    (135.0, 75.0),
    (225.0, 75.0),
    (315.0, 75.0),
];

#[derive(Serialize)]
struct SizeScore {
    size: usize,
    points: usize,
    latent_width: usize,
    /// Leave-one-out 5-NN accuracy of the angle label in z_τ itself.
    knn_accuracy_latent: f64,
    /// The same in the 2-D t-SNE embedding.
    knn_accuracy_embedding: f64,
    chance: f64,
}

pub fn run(args: TsneArgs, ui: &Ui) -> Result<()> {
    let written: Vec<PathBuf> = ["tsne.png", "tsne.json", "tsne.md"]
        .iter()
        .map(|f| args.out.join(f))
        .collect();
    let inputs: Vec<_> = args
        .model
        .iter()
        .map(|m| ("--model", m.as_path()))
        .collect();
    let outputs: Vec<_> = written.iter().map(|p| ("--out", p.as_path())).collect();
    check_distinct(&inputs, &outputs)?;
    let model = model_or_builtin(args.model.as_deref())?;
    let volumes = args.volumes as usize;
    for &n in &args.sizes {
        check_encoding_budget(&model, volumes, n)?;
    }
    create_dir(&args.out)?;
    let angles: Vec<(f64, f64)> = ANGLES
        .iter()
        .map(|(p, t)| (p.to_radians(), t.to_radians()))
        .collect();
    let (mut panels, mut scores) = (Vec::new(), Vec::new());
    let bar = ui.bar(args.sizes.len() as u64, "t-SNE per size");
    for &n in &args.sizes {
        let sigma = equivalent_volumes(args.seed, n, volumes);
        let (z, width) = tau_latents(&model, &sigma, n, &angles)?;
        let labels: Vec<usize> = (0..volumes * angles.len())
            .map(|i| i % angles.len())
            .collect();
        let embedding = tsne(&z, width, 20.0, 1000, args.seed);
        scores.push(SizeScore {
            size: n,
            points: labels.len(),
            latent_width: width,
            knn_accuracy_latent: knn_accuracy(&z, width, &labels, 5),
            knn_accuracy_embedding: knn_accuracy(&embedding, 2, &labels, 5),
            chance: 1.0 / angles.len() as f64,
        });
        panels.push(Panel {
            title: format!("size {n}{}", if n <= 4 { "" } else { " (unseen)" }),
            points: (0..labels.len())
                .map(|i| {
                    (
                        embedding[2 * i],
                        embedding[2 * i + 1],
                        labels[i] as f64 / angles.len() as f64,
                    )
                })
                .collect(),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    panels_png(
        &args.out.join("tsne.png"),
        "t-SNE of z_τ, equivalent structures, coloured by illumination angle",
        &panels,
    )?;
    let json = serde_json::to_string_pretty(&scores)?;
    write_atomically(&args.out.join("tsne.json"), |w| {
        std::io::Write::write_all(w, json.as_bytes())
    })?;
    let mut table = Table::new(&[
        "size",
        "points",
        "z_τ width",
        "5-NN angle accuracy in z_τ",
        "in the t-SNE embedding",
        "chance",
    ]);
    for s in &scores {
        table.row(vec![
            s.size.to_string(),
            s.points.to_string(),
            s.latent_width.to_string(),
            format!("{:.3}", s.knn_accuracy_latent),
            format!("{:.3}", s.knn_accuracy_embedding),
            format!("{:.3}", s.chance),
        ]);
    }
    let md = table.markdown();
    write_atomically(&args.out.join("tsne.md"), |w| {
        std::io::Write::write_all(w, md.as_bytes())
    })?;
    print_line(&md);
    ui.say(format!("wrote {}", args.out.join("tsne.png").display()));
    Ok(())
}
