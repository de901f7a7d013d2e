//! `demo`: the main job on a built-in scene — exact and neural renders of three views with error
//! heat maps, the run time against error table and plot, and a report beside the paper's figures.

use crate::bench_codec::CODEC_FILES;
use crate::shared::args::{DEFAULT_COMPRESSION, ModelMethodArg, TracerArgs, demo_options};
use crate::shared::describe::describe;
use crate::shared::failure::{Result, create_dir};
use crate::shared::paths::check_distinct;
use crate::shared::progress::Ui;
use crate::shared::reports::{
    TRADEOFF_FILES, compare, compare_files, markdown, tradeoff, tradeoff_markdown, view_angles,
    write_tradeoff,
};
use clap::Args;
use compositor::representation::Representation;
use std::path::PathBuf;
use voxel_grid::GridSummary;
use voxel_grid::files::write_atomically;
use voxel_grid::voxelize::{Mode, Placement, SigmaT};

/// The far view's image, and its pixels' width in voxels.
const FAR_VIEW: &str = "far_view.png";
const FAR_FOOTPRINT: f64 = 4.0;

#[derive(Args)]
pub struct DemoArgs {
    /// Voxelise this OBJ mesh (64 voxels along its longest axis, σ_t 30) instead of the built-in
    /// multi-octave cloud (128³, σ_t up to 3).
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Where to write the demo's files.
    #[arg(long, default_value = "voxtau-demo")]
    out: PathBuf,
}

pub fn run(args: DemoArgs, ui: &Ui) -> Result<()> {
    let grid_name = if args.mesh.is_some() {
        "mesh.vol"
    } else {
        "cloud.vol"
    };
    let compact_name = if args.mesh.is_some() {
        "mesh.vtx"
    } else {
        "cloud.vtx"
    };
    let angles = view_angles(3);
    let mut written: Vec<PathBuf> = compare_files(&angles)
        .iter()
        .map(String::as_str)
        .chain(TRADEOFF_FILES)
        .chain([grid_name, compact_name, "report.md", FAR_VIEW])
        .map(|f| args.out.join(f))
        .chain(CODEC_FILES.iter().map(|f| args.out.join("codec").join(f)))
        .collect();
    written.sort();
    let inputs: Vec<_> = args.mesh.iter().map(|m| ("--mesh", m.as_path())).collect();
    let outputs: Vec<_> = written.iter().map(|p| ("--out", p.as_path())).collect();
    check_distinct(&inputs, &outputs)?;
    create_dir(&args.out)?;
    let grid = match &args.mesh {
        Some(mesh_path) => {
            let spinner = ui.spinner("voxelising mesh");
            let mesh = voxel_grid::voxelize::load_obj(mesh_path)?;
            let grid = voxel_grid::voxelize::voxelize(
                &mesh,
                Placement::Fit { resolution: 64 },
                Mode::Solid,
                SigmaT::Constant(30.0),
            )?;
            spinner.finish_and_clear();
            grid
        }
        None => voxel_grid::generate::octave_cloud(128, 3.0, 1)?,
    };
    let path = args.out.join(grid_name);
    voxel_grid::io::write_grid(&path, &grid)?;
    let description = describe(&GridSummary::of(&grid));
    ui.say(format!("wrote {}", path.display()));
    ui.say(&description);
    // Exact, learned and linear-code renders of three views at the same bytes, and the trade-off
    // table.
    let model = Representation::builtin()?;
    let linear = Representation::linear()?;
    let exact = TracerArgs::automatic().tracer(&grid)?;
    let report = compare(
        &grid,
        &exact,
        &model,
        Some(("linear code", &linear)),
        demo_options(&grid),
        &angles,
        (512, 512),
        &args.out,
        ui,
    )?;
    let rows = tradeoff(
        &grid,
        &[
            (ModelMethodArg::Neural.label(), &model),
            (ModelMethodArg::Linear.label(), &linear),
        ],
        &[4, 8, 16],
        &[DEFAULT_COMPRESSION],
        3,
        ui,
    )?;
    write_tradeoff(&args.out, &rows)?;
    // The scene as a compact file, and the file against the volume compressors a user has.
    let sparse = voxel_grid::sparse::SparseGrid::from_dense(&grid)?;
    let spinner = ui.spinner("encoding the compact file");
    let (bytes, encoded) = compositor::vtx::encode(&sparse, compositor::vtx::Rate::MaxError(1e-3))?;
    spinner.finish_and_clear();
    let compact_path = args.out.join(compact_name);
    write_atomically(&compact_path, |w| std::io::Write::write_all(w, &bytes))?;
    ui.say(format!(
        "wrote {} ({} bytes, {:.1}× smaller than the dense grid; probe wMAPE of τ {:.2e})",
        compact_path.display(),
        encoded.bytes,
        (grid.sigma_t().len() * 4) as f64 / encoded.bytes.max(1) as f64,
        encoded.probe_wmape
    ));
    let codec = crate::bench_codec::measure(
        &grid,
        &sparse,
        grid_name,
        &args.out.join("codec"),
        192,
        &[1e-2, 1e-3, 1e-4],
        ui,
    )?;
    // A far view: every pixel 4 voxels wide, exact at 16 × 16 rays against the learned level of
    // detail and the mip-map.
    let far = crate::shared::far_view::far_view(
        &sparse,
        &exact,
        grid.voxel_size().max_element(),
        FAR_FOOTPRINT,
        (30.0, 60.0),
        &args.out.join(FAR_VIEW),
        ui,
    )?;
    let far_text = format!(
        "## A far view: every pixel a beam of {} voxels

The view at (φ, θ) = (30°, 60°) at {}×{} pixels, each the mean τ over its square (`voxtau render --footprint {}`), answered three ways (`{FAR_VIEW}`: exact with 16 × 16 rays per pixel | the learned level of detail, `--method lod-learned` | the mip-map of σ, `--method lod-mip` | both |error| heat maps). wMAPE of τ over the covered pixels: learned {:.4}, mip-map {:.4}, and exact with 4 × 4 rays per pixel {:.4}; {:.3} s exact 16 × 16, {:.3} s learned, {:.3} s mip-map, {:.3} s exact 4 × 4 (each level-of-detail pyramid built beforehand). Stored in the `.vtx` (`voxtau encode --lod`), the learned levels would add {} bytes to its {}. When to use which — on the volumes measured, exact supersampling was faster at equal error: docs/lod.md.\n",
        far.footprint,
        far.width,
        far.height,
        far.footprint,
        far.learned_wmape,
        far.mip_wmape,
        far.exact4_wmape,
        far.reference_seconds,
        far.learned_seconds,
        far.mip_seconds,
        far.exact4_seconds,
        far.levels_bytes,
        encoded.bytes,
    );
    let text = format!(
        "# voxtau demo\n\nScene: {} ({}).\n\n{}\n## Run time against error\n\nOn the 262,144 rays of a 512×512 view at (φ, θ) = (30°, 60°); errors against the exact DDA over the rays it finds occluded.\n\n{}\n## The compact file against the volume compressors\n\n`{}` is the scene at `voxtau encode --max-error 0.001`: {} bytes. The peers are measured when their tools are installed (`{}`); the plot is `codec/codec.png`.\n\n{}\n\nFiles: `view_*.png` (exact | learned bricks | linear code | both |error| heat maps with their colour bar, each panel labelled), `view_*_{{exact,neural,error}}.exr` (linear f32), `summary.json`, `tradeoff.json`, `codec/` (the files measured and their table), the grid itself and its compact file.\n",
        path.display(),
        description.lines().next().unwrap_or(""),
        markdown(&report),
        tradeoff_markdown(&rows),
        compact_path.display(),
        encoded.bytes,
        crate::bench_codec::INSTALL_HINT,
        codec,
    ) + "\n"
        + &far_text;
    let report_path = args.out.join("report.md");
    write_atomically(&report_path, |w| {
        std::io::Write::write_all(w, text.as_bytes())
    })?;
    ui.say(format!(
        "over the covered pixels of {} views: learned bricks rho_c {:.4}, wMAPE {:.4}; linear code at the same bytes wMAPE {:.4}",
        report.views.len(),
        report.covered.concordance.unwrap_or(f64::NAN),
        report.covered.wmape.unwrap_or(f64::NAN),
        report
            .baseline
            .as_ref()
            .and_then(|b| b.covered.wmape)
            .unwrap_or(f64::NAN)
    ));
    ui.say(format!("report: {}", report_path.display()));
    Ok(())
}
