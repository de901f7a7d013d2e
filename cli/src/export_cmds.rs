//! `export mitsuba`: a Mitsuba 3 scene of a grid under `voxtau render`'s view.

use crate::shared::args::{GridInput, check_angles, parse_size};
use crate::shared::failure::{Result, bad_argument};
use crate::shared::load::read_grid;
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use clap::{Args, Subcommand};
use ground_truth::mitsuba::{SceneOptions, scene_xml};
use std::io::Write;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum ExportCommand {
    /// A Mitsuba 3 scene: the grid as a heterogeneous medium (its `.vol` written beside the
    /// scene), a directional emitter and an orthographic sensor matching `voxtau render`.
    Mitsuba(MitsubaArgs),
}

#[derive(Args)]
pub struct MitsubaArgs {
    #[command(flatten)]
    input: GridInput,
    /// The scene file (`.xml`); the grid goes beside it, as the same name with `.vol`.
    #[arg(long)]
    out: PathBuf,
    /// Light azimuth, degrees from +x towards +y (as `voxtau render --phi`).
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
    phi: f64,
    /// Light polar angle, degrees from +z (as `voxtau render --theta`).
    #[arg(long, default_value_t = 60.0, allow_negative_numbers = true)]
    theta: f64,
    /// Film size, `WIDTHxHEIGHT` pixels.
    #[arg(long, default_value = "512x512")]
    size: String,
    /// Single-scattering albedo of the medium, 0 to 1 (0: a pure absorber).
    #[arg(long, default_value_t = 0.8)]
    albedo: f64,
    /// Samples per pixel of the film.
    #[arg(long, default_value_t = 64)]
    spp: usize,
}

pub fn run(command: ExportCommand, ui: &Ui) -> Result<()> {
    match command {
        ExportCommand::Mitsuba(args) => mitsuba(args, ui),
    }
}

fn mitsuba(args: MitsubaArgs, ui: &Ui) -> Result<()> {
    let (width, height) = parse_size(&args.size)?;
    check_angles(args.phi, args.theta)?;
    if !(0.0..=1.0).contains(&args.albedo) {
        return Err(bad_argument(format!(
            "--albedo {} must lie in 0..=1",
            args.albedo
        )));
    }
    if !(1..=1 << 20).contains(&args.spp) {
        return Err(bad_argument(format!(
            "--spp {} must lie in 1..=1048576",
            args.spp
        )));
    }
    if args.out.extension().and_then(|e| e.to_str()) != Some("xml") {
        return Err(bad_argument(format!(
            "--out '{}' must be a .xml scene file",
            args.out.display()
        )));
    }
    let volume = args.out.with_extension("vol");
    check_distinct(
        &[("--grid", &args.input.grid)],
        &[("--out", &args.out), ("--out (its .vol)", &volume)],
    )?;
    let grid = read_grid(&args.input.grid, &args.input.read)?;
    let file_name = volume.file_name().and_then(|n| n.to_str()).ok_or_else(|| {
        bad_argument(format!(
            "--out '{}' is not a UTF-8 name",
            args.out.display()
        ))
    })?;
    let xml = scene_xml(
        grid.bounds(),
        file_name,
        &SceneOptions {
            phi_degrees: args.phi,
            theta_degrees: args.theta,
            width,
            height,
            albedo: args.albedo,
            samples_per_pixel: args.spp,
        },
    );
    voxel_grid::io::write_vol(&volume, &grid)?;
    voxel_grid::files::write_atomically(&args.out, |w| w.write_all(xml.as_bytes()))?;
    ui.say(format!(
        "wrote {} and {} (render with: mitsuba {})",
        args.out.display(),
        volume.display(),
        args.out.display()
    ));
    Ok(())
}
