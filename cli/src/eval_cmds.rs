//! `eval`: score a model on a dataset (see `neural_model::eval`).

use crate::shared::failure::Result;
use crate::shared::paths::check_distinct;
use crate::shared::progress::{Ui, print_line};
use clap::Args;
use neural_model::eval::{evaluate, markdown};
use neural_model::model::Model;
use neural_model::train::{dataset_files, load_dataset};
use std::path::PathBuf;
use voxel_grid::files::write_atomically;

#[derive(Args)]
pub struct EvalArgs {
    /// A model written by `voxtau train`.
    #[arg(long)]
    model: PathBuf,
    /// A dataset folder (use seeds never used for training).
    #[arg(long)]
    data: PathBuf,
    /// Also write the report as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(args: EvalArgs, ui: &Ui) -> Result<()> {
    if let Some(json) = &args.json {
        let data_files = dataset_files(&args.data)?;
        let mut inputs = vec![("--model", args.model.as_path())];
        inputs.extend(data_files.iter().map(|f| ("--data", f.as_path())));
        check_distinct(&inputs, &[("--json", json)])?;
    }
    let model = Model::load(&args.model)?;
    let data = load_dataset(&args.data)?;
    let spinner = ui.spinner("evaluating");
    let rows = evaluate(&model, &data)?;
    spinner.finish_and_clear();
    print_line(&markdown(&rows));
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows)?;
        write_atomically(path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
        ui.say(format!("wrote {}", path.display()));
    }
    Ok(())
}
