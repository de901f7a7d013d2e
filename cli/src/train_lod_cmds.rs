//! `train-lod`: fit the learned level-of-detail model on cells of its generated corpus (see
//! `neural_model::lod`).

use crate::shared::failure::Result;
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use clap::Args;
use neural_model::lod::train::{LodProgress, LodTrainingConfig, train_lod};
use std::path::PathBuf;
use std::time::Instant;
use voxel_grid::files::write_atomically;

#[derive(Args)]
pub struct TrainLodArgs {
    /// TOML config with a `[lod_model]` table (see configs/lod.toml).
    #[arg(long)]
    config: PathBuf,
    /// Output model (safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Write the learning curve (held-out loss beside the non-learned baseline's, per report)
    /// as CSV.
    #[arg(long)]
    curve: Option<PathBuf>,
}

pub fn run(args: TrainLodArgs, ui: &Ui) -> Result<()> {
    let mut outputs = vec![("--out", args.out.as_path())];
    if let Some(c) = &args.curve {
        outputs.push(("--curve", c.as_path()));
    }
    check_distinct(&[("--config", args.config.as_path())], &outputs)?;
    let config = LodTrainingConfig::read(&args.config)?;
    let start = Instant::now();
    let mut curve = String::from("step,seconds,train_loss,validation_loss,baseline_loss\n");
    let model = train_lod(&config, |p: &LodProgress| {
        let seconds = start.elapsed().as_secs_f64();
        curve.push_str(&format!(
            "{},{seconds:.1},{:.6},{:.6},{:.6}\n",
            p.step, p.train_loss, p.validation_loss, p.baseline_loss
        ));
        ui.say(format!(
            "step {:>6}  {:>6.0} s  train {:.5}  held-out {:.5} (uniform cells {:.5})",
            p.step, seconds, p.train_loss, p.validation_loss, p.baseline_loss
        ));
    })?;
    let seconds = start.elapsed().as_secs_f64();
    model.save(
        &args.out,
        &[
            (
                "voxtau_lod_training",
                toml::to_string(&config).unwrap_or_default(),
            ),
            ("training_seconds", format!("{seconds:.0}")),
        ],
    )?;
    if let Some(path) = &args.curve {
        write_atomically(path, |w| std::io::Write::write_all(w, curve.as_bytes()))?;
    }
    ui.say(format!(
        "trained {} steps in {seconds:.0} s; wrote '{}' ({} bytes of weights)",
        config.steps,
        args.out.display(),
        model.weight_bytes()
    ));
    Ok(())
}
