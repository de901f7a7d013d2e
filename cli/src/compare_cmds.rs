//! `compare`: exact and neural renders of the same pixels, side by side with an error heat map,
//! and a summary of error, time and size (see `shared::reports::compare`).

use crate::shared::args::{
    CacheArgs, GridInput, ModelMethodArg, NeuralArgs, TracerArgs, parse_size,
};
use crate::shared::failure::{Result, bad_argument};
use crate::shared::load::read_volume;
use crate::shared::paths::check_distinct;
use crate::shared::progress::{Ui, print_line};
use crate::shared::reports::{compare, compare_files, markdown, view_angles};
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct CompareArgs {
    #[command(flatten)]
    input: GridInput,
    #[command(flatten)]
    cache: CacheArgs,
    /// What to compare with the exact answer: a trained model (`--model`, or the built-in one)
    /// or the non-learned linear code.
    #[arg(long, value_enum, default_value = "neural")]
    method: ModelMethodArg,
    /// The compositor (`--brick` defaults to 8 here; without `--model`, the built-in model).
    #[command(flatten)]
    neural: NeuralArgs,
    /// One view: light azimuth, degrees (with --theta).
    #[arg(long, allow_negative_numbers = true, requires = "theta")]
    phi: Option<f64>,
    /// One view: light polar angle, degrees (with --phi).
    #[arg(long, allow_negative_numbers = true, requires = "phi")]
    theta: Option<f64>,
    /// Several views around the volume (1 to 64; ignored with --phi/--theta).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=64))]
    views: u32,
    /// Image size, `WIDTHxHEIGHT` pixels.
    #[arg(long, default_value = "512x512")]
    size: String,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    tracer: TracerArgs,
}

pub fn run(args: CompareArgs, ui: &Ui) -> Result<()> {
    let (width, height) = parse_size(&args.size)?;
    let angles = match (args.phi, args.theta) {
        (Some(p), Some(t)) => vec![(p, t)],
        _ => view_angles(args.views as usize),
    };
    if angles
        .iter()
        .any(|(p, t)| !(p.is_finite() && t.is_finite()))
    {
        return Err(bad_argument("angles must be finite"));
    }
    let written: Vec<PathBuf> = compare_files(&angles)
        .iter()
        .map(|f| args.out.join(f))
        .collect();
    let mut inputs = vec![("--grid", args.input.grid.as_path())];
    inputs.extend(args.neural.model.as_deref().map(|m| ("--model", m)));
    let outputs: Vec<_> = written.iter().map(|p| ("--out", p.as_path())).collect();
    check_distinct(&inputs, &outputs)?;
    let model = args.method.model(args.neural.model.as_deref())?;
    let volume = read_volume(&args.input.grid, &args.input.read, args.cache.cache_bytes)?;
    let exact = volume.exact(args.tracer.skipping()?, args.tracer.early_exit)?;
    let grid = volume.dense()?;
    let Some(brick) = args.neural.brick_size() else {
        return Err(bad_argument(
            "compare composites bricks: --brick whole is for trace and render",
        ));
    };
    let options = args.neural.options(brick, &grid);
    let report = compare(
        &grid,
        exact.as_ref(),
        &model,
        None,
        options,
        &angles,
        (width, height),
        &args.out,
        ui,
    )?;
    print_line(&markdown(&report));
    ui.say(format!("wrote {}", args.out.join("summary.md").display()));
    Ok(())
}
