//! `train-bricks`: fit the learned brick model on its generated corpus (see
//! `neural_model::brick`).

use crate::shared::failure::Result;
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use clap::Args;
use neural_model::brick::train::{BrickProgress, BrickTrainingConfig, train_bricks};
use std::path::PathBuf;
use std::time::Instant;
use voxel_grid::files::write_atomically;

#[derive(Args)]
pub struct TrainBricksArgs {
    /// TOML config with a `[brick_model]` table (see configs/bricks.toml).
    #[arg(long)]
    config: PathBuf,
    /// Output model (safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Write the learning curve (held-out wMAPE of τ beside the block mean, per report) as CSV.
    #[arg(long)]
    curve: Option<PathBuf>,
}

pub fn run(args: TrainBricksArgs, ui: &Ui) -> Result<()> {
    let mut outputs = vec![("--out", args.out.as_path())];
    if let Some(c) = &args.curve {
        outputs.push(("--curve", c.as_path()));
    }
    check_distinct(&[("--config", args.config.as_path())], &outputs)?;
    let config = BrickTrainingConfig::read(&args.config)?;
    let start = Instant::now();
    let mut curve = String::from(
        "step,seconds,train_wmape,validation_wmape,block_mean_wmape,occlusion_agreement\n",
    );
    let model = train_bricks(&config, |p: &BrickProgress| {
        let seconds = start.elapsed().as_secs_f64();
        curve.push_str(&format!(
            "{},{seconds:.1},{:.6},{:.6},{:.6},{:.6}\n",
            p.step, p.train_wmape, p.validation_wmape, p.block_mean_wmape, p.occlusion_agreement
        ));
        ui.say(format!(
            "step {:>6}  {:>6.0} s  train {:.4}  held-out {:.4} (block mean {:.4})  M agreement {:.4}",
            p.step, seconds, p.train_wmape, p.validation_wmape, p.block_mean_wmape, p.occlusion_agreement
        ));
    })?;
    let seconds = start.elapsed().as_secs_f64();
    model.save(
        &args.out,
        &[
            (
                "voxtau_brick_training",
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
