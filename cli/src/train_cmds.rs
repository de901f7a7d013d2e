//! `train`: fit a model to a dataset (see `neural_model::train`).

use crate::progress::Ui;
use anyhow::Result;
use clap::Args;
use neural_model::model::Model;
use neural_model::train::{load_dataset, read_config, train};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct TrainArgs {
    /// TOML config with `[model]` and `[training]` tables (see configs/).
    #[arg(long)]
    config: PathBuf,
    /// Dataset folder written by `voxtau dataset` (all finished shards in it are used).
    #[arg(long)]
    data: PathBuf,
    /// Output model (safetensors); checkpoints go to `<out>.checkpoint`.
    #[arg(long)]
    out: PathBuf,
    /// Continue from the checkpoint of an interrupted run (weights and step; Adam restarts).
    #[arg(long)]
    resume: bool,
}

pub fn run(args: TrainArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    let config = read_config(&args.config)?;
    let data = load_dataset(&args.data)?;
    let mut checkpoint_name = args.out.file_name().unwrap_or_default().to_os_string();
    checkpoint_name.push(".checkpoint");
    let checkpoint_path = args.out.with_file_name(checkpoint_name);
    let (model, first_step) = if args.resume && checkpoint_path.exists() {
        let (model, meta) = Model::load_with_metadata(&checkpoint_path)?;
        let step = meta.get("step").and_then(|s| s.parse().ok()).unwrap_or(0);
        (model, step)
    } else {
        (Model::new(config.model.clone(), config.training.seed)?, 0)
    };
    let bar = ui.bar(config.training.steps as u64, "training");
    bar.set_position(first_step as u64);
    let validation = std::cell::Cell::new(f64::NAN);
    let last = train(
        &model,
        &config.training,
        &data,
        first_step,
        |step, l1| {
            bar.set_position(step as u64);
            if step % 20 == 0 {
                bar.set_message(format!(
                    "training: L1(τ) {l1:.4}, validation {:.4}",
                    validation.get()
                ));
            }
        },
        |model, p| {
            validation.set(p.validation_l1);
            model.save_with(&checkpoint_path, &[("step", p.step.to_string())])?;
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    model.save_with(&args.out, &[("step", last.step.to_string())])?;
    let _ = std::fs::remove_file(&checkpoint_path);
    ui.say(format!(
        "trained {} steps in {:.1} s: L1(τ) train {:.4}, validation {:.4}; wrote {}",
        last.step,
        start.elapsed().as_secs_f64(),
        last.train_l1,
        last.validation_l1,
        args.out.display()
    ));
    Ok(())
}
