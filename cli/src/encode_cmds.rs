//! `encode`: a grid as a compact `.vtx` file, at one rate control.

use crate::shared::args::GridInput;
use crate::shared::failure::{Result, bad_argument};
use crate::shared::load::read_volume;
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use clap::Args;
use compositor::vtx::{self, Rate};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
#[command(group(clap::ArgGroup::new("rate").required(true).multiple(false)))]
pub struct EncodeArgs {
    #[command(flatten)]
    input: GridInput,
    /// The compact file to write (`.vtx`).
    #[arg(long)]
    out: PathBuf,
    /// The most accurate file of at most this many bytes (`40000`, `64K`, `2M`).
    #[arg(long, group = "rate", value_parser = parse_size_bytes)]
    max_bytes: Option<u64>,
    /// The smallest file whose wMAPE of τ over the encoder's 8,192 probe lines is at most this.
    #[arg(long, group = "rate", allow_negative_numbers = true)]
    max_error: Option<f64>,
    /// Every voxel exact.
    #[arg(long, group = "rate")]
    lossless: bool,
    /// One encode at this quantisation step Δ of σ_t (1/world units), no rate search: for
    /// volumes where the searches' repeated encodes take long.
    #[arg(long, group = "rate", allow_negative_numbers = true)]
    step: Option<f64>,
    /// Also store the learned level-of-detail codes of this level and coarser (cells of
    /// 2^LEVEL voxels, 1 to 4; 3 when given bare), so `--method lod-learned` reads a far view from them
    /// alone (docs/lod.md). Computed from the grid given, before any lossy coding.
    #[arg(long, value_name = "LEVEL", num_args = 0..=1, default_missing_value = "3",
          value_parser = clap::value_parser!(u32).range(1..=neural_model::lod::TOP_LEVEL as i64))]
    lod: Option<u32>,
    /// Also write the encoder's report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn parse_size_bytes(text: &str) -> std::result::Result<u64, String> {
    crate::shared::args::size_in_bytes(text, "40000, 64K, 2M")
}

pub fn run(args: EncodeArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    if voxel_grid::io::lowercase_extension(&args.out).as_deref() != Some("vtx") {
        return Err(bad_argument(format!(
            "--out '{}' must be a .vtx file",
            args.out.display()
        )));
    }
    let mut outputs = vec![("--out", args.out.as_path())];
    if let Some(j) = &args.json {
        outputs.push(("--json", j));
    }
    check_distinct(&[("--grid", &args.input.grid)], &outputs)?;
    let rate = match (args.max_bytes, args.max_error, args.step) {
        (Some(b), _, _) => Rate::MaxBytes(b),
        (_, Some(e), _) => Rate::MaxError(e),
        (_, _, Some(step)) => Rate::Step(step),
        _ => Rate::Lossless,
    };
    let volume = read_volume(&args.input.grid, &args.input.read, None)?;
    let spinner = ui.spinner("encoding");
    let sparse = volume.sparse()?;
    let (mut bytes, report) = vtx::encode(&sparse, rate)?;
    let levels = match args.lod {
        None => None,
        Some(level) => {
            spinner.set_message("encoding the levels of detail");
            let lod =
                compositor::lod::Lod::build(&sparse, compositor::lod::LodMethod::Learned, None)?;
            let before = bytes.len();
            match lod.stored_level(level)? {
                Some(stored) => {
                    vtx::append_levels(&mut bytes, &stored)?;
                    Some((level, stored.cells.len(), bytes.len() - before))
                }
                None => {
                    return Err(bad_argument(format!(
                        "--lod {level}: this grid has no level {level} (its coarsest is {})",
                        lod.pyramid().top()
                    )));
                }
            }
        }
    };
    voxel_grid::files::write_atomically(&args.out, |w| w.write_all(&bytes))?;
    spinner.finish_and_clear();
    if let Some(j) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        voxel_grid::files::write_atomically(j, |w| w.write_all(text.as_bytes()))?;
    }
    let dense = sparse
        .resolution()
        .iter()
        .map(|&n| n as u64)
        .product::<u64>()
        * 4;
    ui.say(format!(
        "wrote {} ({:.2} s)",
        args.out.display(),
        start.elapsed().as_secs_f64()
    ));
    ui.say_with(|| describe_report(&report, dense));
    if let Some((level, cells, added)) = levels {
        ui.say(format!(
            "levels       level {level} and coarser: {cells} cells, {added} bytes ({:.1} % of the bricks' {})",
            100.0 * added as f64 / report.bytes.max(1) as f64,
            report.bytes
        ));
    }
    Ok(())
}

/// The encoder's report in words.
fn describe_report(r: &vtx::EncodeReport, dense: u64) -> String {
    let quality = if r.step > 0.0 {
        format!(
            "lossy: σ_t quantised at Δ = {:e} (1/world units) in {} bricks; probe wMAPE of τ {:.6} over {} lines",
            r.step, r.quantised_bricks, r.probe_wmape, r.probe_lines
        )
    } else {
        "lossless: every voxel exact".to_owned()
    };
    format!(
        "bytes        {} ({:.1}× smaller than the dense f32 grid)\n\
         quality      {quality}\n\
         bricks       {} of {} occupied: {} constant, {} palette, {} exact f32, {} quantised\n\
         decoder      none (no model weights)\n\
         rate control {} encodes",
        r.bytes,
        dense as f64 / r.bytes.max(1) as f64,
        r.occupied_bricks,
        r.bricks,
        r.constant_bricks,
        r.palette_bricks,
        r.float_bricks,
        r.quantised_bricks,
        r.attempts,
    )
}
