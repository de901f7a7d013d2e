//! `voxtau`: the command-line face of the voxtau libraries.
//!
//! This binary only parses arguments, reads and writes files, shows progress and reports errors;
//! every computation lives in a library crate so it can be used and tested without the CLI. The
//! command files import `shared` and the libraries, never each other. Errors print as one line,
//! the cause chain joined by `: `, and exit with status 2 when the input was at fault — as each
//! library error says of itself (`shared::failure`) — and 1 otherwise.

#![forbid(unsafe_code)]

mod bench_cmds;
mod bench_codec;
mod bench_lod;
mod compare_cmds;
mod dataset_cmds;
mod demo;
mod encode_cmds;
mod eval_cmds;
mod export_cmds;
mod grid_cmds;
mod shared;
mod trace_cmds;
mod train_bricks_cmds;
mod train_cmds;
mod train_lod_cmds;
mod tsne_cmds;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "voxtau",
    version,
    about = "Neural and exact throughput of voxelised translucent media"
)]
struct Cli {
    /// Print nothing but errors (no progress bars, no summaries).
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Voxelise an OBJ mesh into a σ_t grid (.vol or .npy).
    Voxelize(grid_cmds::VoxelizeArgs),
    /// Describe a grid file (.vol, .npy, .vdb or .vtx): resolution, bounds, occupancy, σ_t range,
    /// memory, and for a .vtx how it is coded.
    Info(grid_cmds::InfoArgs),
    /// Convert a grid between .vol, .npy, OpenVDB .vdb and .vtx (read, or written lossless).
    Convert(grid_cmds::ConvertArgs),
    /// Write a procedural grid (no input files needed).
    Generate(grid_cmds::GenerateArgs),
    /// Encode a grid as a compact .vtx file (--max-bytes, --max-error, --step or --lossless), which every
    /// command that takes --grid reads without ever building the dense grid.
    Encode(encode_cmds::EncodeArgs),
    /// Throughput of rays (CSV or .npy) through a grid, one result per ray in order.
    Trace(trace_cmds::TraceArgs),
    /// An orthographic throughput image of a grid under a directional light.
    Render(trace_cmds::RenderArgs),
    /// Generate a labelled training/evaluation dataset shard (volumes, queries, exact labels).
    Dataset(dataset_cmds::DatasetArgs),
    /// Train a neural model on a dataset (config in TOML; see configs/).
    Train(train_cmds::TrainArgs),
    /// Train the learned brick model (the compositor's default) on its generated corpus.
    TrainBricks(train_bricks_cmds::TrainBricksArgs),
    /// Train the learned level-of-detail model (`--method lod-learned`) on cells of its generated corpus.
    TrainLod(train_lod_cmds::TrainLodArgs),
    /// Score a model per cube size and family, beside the paper and a block-mean baseline.
    Eval(eval_cmds::EvalArgs),
    /// Exact and neural renders of the same pixels, an error heat map and a summary.
    Compare(compare_cmds::CompareArgs),
    /// t-SNE of the angle-conditioned latent of optically equivalent structures, and how well it
    /// clusters by angle.
    Tsne(tsne_cmds::TsneArgs),
    /// Benchmarks; results are printed as a Markdown table.
    #[command(subcommand)]
    Bench(bench_cmds::BenchCommand),
    /// Scenes for other renderers: `export mitsuba` writes a Mitsuba 3 scene of a grid.
    #[command(subcommand)]
    Export(export_cmds::ExportCommand),
    /// The main job on a built-in scene (a procedural cloud, or a voxelised mesh): exact and neural
    /// renders of three views with error heat maps, the run time against error table and plot, and
    /// a report beside the paper's figures.
    Demo(demo::DemoArgs),
}

/// clap's message for a bad command line, on one line: its first paragraph (the error and what it
/// lists), without the usage and the hints that follow.
fn one_line_usage_error(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let first: Vec<&str> = text
        .lines()
        .map(str::trim)
        .take_while(|l| !l.is_empty() && !l.starts_with("Usage:"))
        .collect();
    let line = first.join(" ");
    shared::failure::escape_controls(line.strip_prefix("error: ").unwrap_or(&line))
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind::*;
            if matches!(
                e.kind(),
                DisplayHelp | DisplayVersion | DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                e.exit();
            }
            eprintln!("voxtau: error: {}", one_line_usage_error(&e));
            return ExitCode::from(2);
        }
    };
    if let Err(e) = voxel_grid::budget::check_limit_variable() {
        eprintln!(
            "voxtau: error: {}",
            shared::failure::escape_controls(&e.to_string())
        );
        return ExitCode::from(2);
    }
    let ui = shared::progress::Ui::new(cli.quiet);
    let result = match cli.command {
        Command::Voxelize(args) => grid_cmds::voxelize(args, &ui),
        Command::Info(args) => grid_cmds::info(args, &ui),
        Command::Convert(args) => grid_cmds::convert(args, &ui),
        Command::Generate(args) => grid_cmds::generate(args, &ui),
        Command::Encode(args) => encode_cmds::run(args, &ui),
        Command::Trace(args) => trace_cmds::trace(args, &ui),
        Command::Render(args) => trace_cmds::render(args, &ui),
        Command::Dataset(args) => dataset_cmds::dataset(args, &ui),
        Command::Train(args) => train_cmds::run(args, &ui),
        Command::TrainBricks(args) => train_bricks_cmds::run(args, &ui),
        Command::TrainLod(args) => train_lod_cmds::run(args, &ui),
        Command::Eval(args) => eval_cmds::run(args, &ui),
        Command::Bench(command) => bench_cmds::run(command, &ui),
        Command::Export(command) => export_cmds::run(command, &ui),
        Command::Demo(args) => demo::run(args, &ui),
        Command::Compare(args) => compare_cmds::run(args, &ui),
        Command::Tsne(args) => tsne_cmds::run(args, &ui),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            eprintln!("voxtau: error: {}", failure.one_line());
            ExitCode::from(if failure.is_bad_input() { 2 } else { 1 })
        }
    }
}
