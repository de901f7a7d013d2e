//! `train`: fit a model to a dataset (see `neural_model::train`).

use crate::shared::failure::Result;
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use clap::Args;
use neural_model::model::Model;
use neural_model::train::{
    TrainError, TrainingConfig, dataset_files, load_dataset, read_config, train,
};
use std::path::{Path, PathBuf};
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
    /// Continue from the checkpoint of an interrupted run (weights and step; Adam restarts). The
    /// config must be the one the checkpoint was made with (`steps` may grow).
    #[arg(long)]
    resume: bool,
}

/// The metadata key of the `[training]` table a model was trained with.
const TRAINING_KEY: &str = "voxtau_training";

/// The `[training]` table as the checkpoint stores it, `steps` and `checkpoint_every` left out:
/// a resumed run may go on for longer or checkpoint at another pace.
fn resumable(training: &TrainingConfig) -> String {
    let mut t = training.clone();
    t.steps = 0;
    t.checkpoint_every = 1;
    toml::to_string(&t).unwrap_or_default()
}

/// Loads the checkpoint and checks that it was made with `config`'s tables.
fn load_checkpoint(
    path: &Path,
    config: &neural_model::train::ConfigFile,
) -> Result<(Model, usize)> {
    let (model, meta) = Model::load_with_metadata(path)?;
    let mismatch = |table| TrainError::ResumeMismatch {
        checkpoint: path.to_owned(),
        table,
    };
    if model.config != config.model {
        return Err(mismatch("model").into());
    }
    if meta.get(TRAINING_KEY) != Some(&resumable(&config.training)) {
        return Err(mismatch("training").into());
    }
    let step = meta.get("step").and_then(|s| s.parse().ok()).unwrap_or(0);
    Ok((model, step))
}

pub fn run(args: TrainArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    let mut checkpoint_name = args.out.file_name().unwrap_or_default().to_os_string();
    checkpoint_name.push(".checkpoint");
    let checkpoint_path = args.out.with_file_name(checkpoint_name);
    let data_files = dataset_files(&args.data)?;
    let mut inputs = vec![("--config", args.config.as_path())];
    inputs.extend(data_files.iter().map(|f| ("--data", f.as_path())));
    check_distinct(
        &inputs,
        &[
            ("--out", &args.out),
            ("--out's checkpoint", &checkpoint_path),
        ],
    )?;
    let config = read_config(&args.config)?;
    let data = load_dataset(&args.data)?;
    let (model, first_step) = if args.resume && checkpoint_path.exists() {
        load_checkpoint(&checkpoint_path, &config)?
    } else {
        (Model::new(config.model.clone(), config.training.seed)?, 0)
    };
    let training_meta = resumable(&config.training);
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
            model.save_with(
                &checkpoint_path,
                &[
                    ("step", p.step.to_string()),
                    (TRAINING_KEY, training_meta.clone()),
                ],
            )?;
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    model.save_with(
        &args.out,
        &[
            ("step", last.step.to_string()),
            (TRAINING_KEY, training_meta.clone()),
        ],
    )?;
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
