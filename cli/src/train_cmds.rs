//! `train`: fit a model to a dataset (see `neural_model::train`).

use crate::shared::failure::{Result, bad_argument};
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use clap::Args;
use neural_model::dataset::Family;
use neural_model::eval::wmape_by_size;
use neural_model::model::Model;
use neural_model::train::Progress;
use neural_model::train::{
    TrainError, TrainingConfig, dataset_files, load_dataset, read_config, train,
};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use voxel_grid::files::write_atomically;

/// One checkpoint of the learning curve: the progress, the training seconds so far and the
/// held-out wMAPE per cube size.
type CurvePoint = (Progress, f64, Vec<(usize, f64)>);

/// The learning curve: one row per checkpoint.
#[derive(Default)]
struct LearningCurve {
    sizes: Vec<usize>,
    rows: Vec<CurvePoint>,
}

impl LearningCurve {
    fn push(&mut self, p: Progress, seconds: f64, by_size: Vec<(usize, f64)>) {
        for &(size, _) in &by_size {
            if !self.sizes.contains(&size) {
                self.sizes.push(size);
            }
        }
        self.rows.push((p, seconds, by_size));
    }

    fn csv(&self) -> String {
        let mut out = String::from("step,seconds,train_l1,validation_l1");
        for size in &self.sizes {
            out.push_str(&format!(",wmape_size_{size}"));
        }
        out.push('\n');
        for (p, seconds, by_size) in &self.rows {
            out.push_str(&format!(
                "{},{seconds:.2},{:.6},{:.6}",
                p.step, p.train_l1, p.validation_l1
            ));
            for size in &self.sizes {
                match by_size.iter().find(|(s, _)| s == size) {
                    Some((_, w)) => out.push_str(&format!(",{w:.6}")),
                    None => out.push(','),
                }
            }
            out.push('\n');
        }
        out
    }
}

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
    /// A held-out dataset folder (other seeds; sizes never trained on welcome) to score at every
    /// checkpoint for the learning curve (needs --curve).
    #[arg(long, requires = "curve")]
    held_out: Option<PathBuf>,
    /// Write the learning curve here as CSV: per checkpoint the step, the training wall time in
    /// seconds (scoring excluded), the training and validation L1(τ), and the held-out wMAPE of
    /// τ per cube size over the paper's families (optically equivalent ± morphology).
    #[arg(long, requires = "held_out")]
    curve: Option<PathBuf>,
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
    if args.resume && !checkpoint_path.exists() {
        return Err(bad_argument(format!(
            "--resume: there is no checkpoint '{}' to resume from (run without --resume to start afresh)",
            checkpoint_path.display()
        )));
    }
    let data_files = dataset_files(&args.data)?;
    let held_out_files = match &args.held_out {
        Some(dir) => dataset_files(dir)?,
        None => Vec::new(),
    };
    let mut inputs = vec![("--config", args.config.as_path())];
    inputs.extend(data_files.iter().map(|f| ("--data", f.as_path())));
    inputs.extend(held_out_files.iter().map(|f| ("--held-out", f.as_path())));
    let mut outputs = vec![
        ("--out", args.out.as_path()),
        ("--out's checkpoint", checkpoint_path.as_path()),
    ];
    if let Some(curve) = &args.curve {
        outputs.push(("--curve", curve.as_path()));
    }
    check_distinct(&inputs, &outputs)?;
    let config = read_config(&args.config)?;
    let data = load_dataset(&args.data)?;
    let held_out = args.held_out.as_deref().map(load_dataset).transpose()?;
    let mut curve = LearningCurve::default();
    let mut scoring = Duration::ZERO;
    let (model, first_step) = if args.resume {
        load_checkpoint(&checkpoint_path, &config)?
    } else {
        (Model::new(config.model.clone(), config.training.seed)?, 0)
    };
    let training_meta = resumable(&config.training);
    let bar = ui.bar(config.training.steps as u64, "training");
    bar.set_position(first_step as u64);
    let validation = std::cell::Cell::new(f64::NAN);
    let training_start = Instant::now();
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
            if let Some(blocks) = &held_out {
                let scored = Instant::now();
                let trained = training_start.elapsed() - scoring;
                let by_size = wmape_by_size(model, blocks, |f| {
                    matches!(f, Family::Equivalent | Family::EquivalentMorph)
                })?;
                curve.push(p, trained.as_secs_f64(), by_size);
                if let Some(path) = &args.curve {
                    // Each checkpoint rewrites it, so an interrupted run keeps its curve so far.
                    let text = curve.csv();
                    write_atomically(path, |w| std::io::Write::write_all(w, text.as_bytes()))
                        .map_err(neural_model::model::ModelError::from)?;
                }
                scoring += scored.elapsed();
            }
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
        "trained {} steps in {:.1} s (scoring the held-out set excluded): L1(τ) train {:.4}, validation {:.4}; wrote {}",
        last.step,
        (start.elapsed() - scoring).as_secs_f64(),
        last.train_l1,
        last.validation_l1,
        args.out.display()
    ));
    Ok(())
}
