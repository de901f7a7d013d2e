//! `voxtau bench codec`: the compact file against the volume compressors a user already has, on
//! one set of rays — bytes on disk, τ error, encode time.
//!
//! The peers are external programs run on files this command writes: `nanovdb_convert`, `xz`,
//! `zstd`, and the error-bounded float compressors ZFP (the `zfp` program) and SZ3 (`pysz`, run by
//! `python3`). A missing program is skipped with the package that provides it, so the command runs
//! (with voxtau's own rows) on a machine without them.

use crate::shared::args::GridInput;
use crate::shared::failure::{Result, bad_argument, create_dir};
use crate::shared::load::read_volume;
use crate::shared::paths::check_distinct;
use crate::shared::plots::{LabelledPoint, loglog_scatter};
use crate::shared::progress::{Ui, print_line};
use crate::shared::reports::view_angles;
use anyhow::{Context, anyhow};
use clap::Args;
use compositor::representation::Representation;
use compositor::vtx::{self, CompactFile, CompactGrid, Rate};
use ground_truth::render::{OrthoView, view_rays};
use ground_truth::{DdaTracer, Ray, Skipping, Throughput, ThroughputEstimator};
use metrics::Scores;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;
use voxel_grid::VoxelGrid;
use voxel_grid::files::write_atomically;
use voxel_grid::sparse::SparseGrid;

#[derive(Args)]
pub struct BenchCodecArgs {
    #[command(flatten)]
    input: GridInput,
    /// Output folder: `codec.md`, `codec.json`, `codec.png`, `codec.svg`, and the files measured
    /// (in `files/`).
    #[arg(long)]
    out: PathBuf,
    /// Rays per side of each of the 3 views.
    #[arg(long, default_value_t = 192, value_parser = clap::value_parser!(u32).range(8..=4096))]
    view: u32,
    /// τ error targets (`--max-error`) voxtau is encoded at, besides lossless and the byte sizes
    /// of the peers.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.01,0.003,0.001,0.0003,0.0001"
    )]
    max_error: Vec<f64>,
}

/// What `bench codec` writes into its folder: the report, and the files measured in `files/`.
pub const CODEC_FILES: [&str; 5] = ["codec.md", "codec.json", "codec.png", "codec.svg", "files"];

/// One file measured.
#[derive(Debug, Clone, serde::Serialize)]
struct CodecRow {
    /// The tool (`voxtau .vtx`, `NanoVDB`, `xz -9`, …).
    tool: String,
    /// Its setting (`--max-error 0.001`, `fp4`, …).
    setting: String,
    /// Size of the file on disk; for the learned brick decoder (which has no file) the bytes of
    /// its codes in memory, with its weights built into the binary.
    bytes: u64,
    /// Whether `bytes` is a file's size.
    file: bool,
    /// Every ray's τ within [`EXACT_TOLERANCE`] (relative) of the exact trace of the grid.
    exact: bool,
    /// wMAPE and Lin's ρ_c of τ over the rays whose exact M = 1.
    scores: Scores,
    /// Wall time of writing the file (the external tool's whole run), seconds.
    encode_seconds: f64,
    /// Wall time of tracing every ray from what was written (decoding included), seconds.
    trace_seconds: f64,
}

impl CodecRow {
    /// wMAPE of τ (NaN when every covered ray's exact τ is 0, where it is undefined).
    fn wmape(&self) -> f64 {
        self.scores.wmape.unwrap_or(f64::NAN)
    }
}

/// The relative difference in τ below which a file counts as exact.
const EXACT_TOLERANCE: f64 = 1e-12;

/// A NanoVDB codec: its name and `nanovdb_convert` flags.
const NANOVDB_CODECS: [(&str, &[&str]); 6] = [
    ("fp16", &["--fp16"]),
    ("fp8", &["--fp8"]),
    ("fp4", &["--fp4"]),
    ("fpN -a 0.05", &["--fpN", "-a", "0.05"]),
    ("fpN -a 0.2", &["--fpN", "-a", "0.2"]),
    ("fpN -a 0.5", &["--fpN", "-a", "0.5"]),
];

/// The absolute error bounds ZFP (`-a`) and SZ3 (`ABS`) are run at, as fractions of the grid's
/// largest σ_t: from about NanoVDB fp4's error to below fp8's.
const ERROR_BOUNDS: [f64; 6] = [0.1, 0.03, 0.01, 0.003, 0.001, 0.0003];

/// What the peers need installed.
pub const INSTALL_HINT: &str =
    "apt-get install libnanovdb-tools xz-utils zstd zfp; pip install pysz";

/// SZ3 through `pysz`: `python3 -c SZ3_SCRIPT raw nx ny nz bound packed back` compresses the raw
/// f32 grid (x fastest) at the absolute bound into `packed` and decodes that file into `back`.
const SZ3_SCRIPT: &str = "
import sys
try:
    import numpy as np
    from pysz import sz, szConfig, szErrorBoundMode
except ImportError:
    sys.exit('pysz is not installed (pip install pysz)')
raw, nx, ny, nz, bound, packed, back = sys.argv[1:]
shape = (int(nz), int(ny), int(nx))
grid = np.fromfile(raw, dtype='<f4').reshape(shape)
config = szConfig()
config.errorBoundMode = szErrorBoundMode.ABS
config.absErrorBound = float(bound)
stream, _ = sz.compress(grid, config)
stream.tofile(packed)
decoded, _ = sz.decompress(np.fromfile(packed, dtype=np.uint8), np.float32, shape)
decoded.astype('<f4').tofile(back)
";

pub fn run(args: BenchCodecArgs, ui: &Ui) -> Result<()> {
    let written: Vec<PathBuf> = CODEC_FILES.iter().map(|f| args.out.join(f)).collect();
    let outputs: Vec<_> = written.iter().map(|p| ("--out", p.as_path())).collect();
    check_distinct(&[("--grid", args.input.grid.as_path())], &outputs)?;
    let volume = read_volume(&args.input.grid, &args.input.read, None)?;
    let grid = volume.dense()?.into_owned();
    let sparse = volume.sparse()?.into_owned();
    drop(volume);
    let name = args
        .input
        .grid
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let markdown = measure(
        &grid,
        &sparse,
        &name,
        &args.out,
        args.view as usize,
        &args.max_error,
        ui,
    )?;
    print_line(&markdown);
    Ok(())
}

/// Measures `grid` (`sparse`, the same voxels) against the peers on 3 views of `side`² rays,
/// writes [`CODEC_FILES`] into `out` and returns the report as Markdown.
pub fn measure(
    grid: &VoxelGrid,
    sparse: &SparseGrid,
    name: &str,
    out: &Path,
    side: usize,
    max_errors: &[f64],
    ui: &Ui,
) -> Result<String> {
    if let Some(&bad) = max_errors.iter().find(|e| !(**e > 0.0 && e.is_finite())) {
        return Err(bad_argument(format!(
            "--max-error {bad} must be a positive number"
        )));
    }
    let written: Vec<PathBuf> = CODEC_FILES.iter().map(|f| out.join(f)).collect();
    let files = out.join("files");
    let rays = bench_rays(grid, side);
    let truth = DdaTracer::with_options(grid, Skipping::Auto, None)?.trace_rays(&rays);
    if !truth.iter().any(|t| t.occluded) {
        return Err(bad_argument(format!(
            "'{name}' has no medium any view's rays cross: nothing to measure"
        )));
    }
    create_dir(out)?;
    create_dir(&files)?;
    let bench = Bench {
        rays: &rays,
        truth: &truth,
        covered: (0..rays.len()).filter(|&i| truth[i].occluded).collect(),
    };
    let mut rows = Vec::new();
    let mut notes = Vec::new();

    // The dense f32 grid and what the general-purpose compressors make of it.
    let vol = files.join("grid.vol");
    voxel_grid::io::write_grid(&vol, grid)?;
    let exact_rows = |tool: &str, setting: &str, bytes: u64, seconds: f64| -> Result<CodecRow> {
        bench.row(tool, setting, (bytes, true), seconds, || {
            Ok(bench.truth.to_vec())
        })
    };
    rows.push(exact_rows(
        "dense .vol",
        "f32 per voxel",
        file_len(&vol)?,
        0.0,
    )?);
    for (tool, program, flags) in [
        ("xz -9", "xz", ["-9", "-k", "-c"]),
        ("zstd -19", "zstd", ["-19", "-q", "-c"]),
    ] {
        let packed = files.join(format!("grid.vol.{program}"));
        let start = Instant::now();
        match run_tool(program, &flags, Some(&vol), Some(&packed)) {
            Ok(()) => {
                let seconds = start.elapsed().as_secs_f64();
                rows.push(exact_rows(
                    tool,
                    "of the .vol (lossless)",
                    file_len(&packed)?,
                    seconds,
                )?);
            }
            Err(reason) => notes.push(format!("{tool} skipped: {reason}")),
        }
        ui.say(format!("{tool} done"));
    }

    // OpenVDB, as voxtau writes it, and NanoVDB's quantised codecs of it, decoded back.
    let vdb = files.join("grid.vdb");
    let start = Instant::now();
    voxel_grid::io::write_grid(&vdb, grid)?;
    rows.push(bench.row(
        "OpenVDB .vdb",
        "f32 leaves (voxtau's writer)",
        (file_len(&vdb)?, true),
        start.elapsed().as_secs_f64(),
        || trace_file(&vdb, bench.rays),
    )?);
    for (name, flags) in NANOVDB_CODECS {
        let nvdb = files.join(format!("grid.{}.nvdb", name.replace([' ', '-'], "")));
        let back = nvdb.with_extension("vdb");
        let mut convert: Vec<&str> = vec!["-f", "-z"];
        convert.extend(flags);
        let (input, output) = (path_str(&vdb)?, path_str(&nvdb)?);
        convert.extend([input, output]);
        let start = Instant::now();
        if let Err(reason) = run_tool("nanovdb_convert", &convert, None, None) {
            notes.push(format!("NanoVDB {name} skipped: {reason}"));
            continue;
        }
        let seconds = start.elapsed().as_secs_f64();
        run_tool(
            "nanovdb_convert",
            &["-f", output, path_str(&back)?],
            None,
            None,
        )
        .map_err(|reason| anyhow!("decoding {} back to .vdb failed: {reason}", nvdb.display()))?;
        rows.push(bench.row(
            "NanoVDB + zip",
            name,
            (file_len(&nvdb)?, true),
            seconds,
            || trace_file(&back, bench.rays),
        )?);
        std::fs::remove_file(&back).ok();
        ui.say(format!("NanoVDB {name} done"));
    }

    error_bounded_rows(grid, &files, &bench, &mut rows, &mut notes, ui)?;

    // voxtau: lossless, at error targets, and at each peer's bytes.
    let mut rates: Vec<(String, Rate)> = vec![("--lossless".to_owned(), Rate::Lossless)];
    rates.extend(
        max_errors
            .iter()
            .map(|&e| (format!("--max-error {e}"), Rate::MaxError(e))),
    );
    let peers: Vec<(String, u64)> = rows
        .iter()
        .filter(|r| r.tool != "dense .vol")
        .map(|r| (format!("{} {}", r.tool, r.setting), r.bytes))
        .collect();
    rates.extend(peers.iter().map(|(peer, bytes)| {
        (
            format!("--max-bytes {bytes} (the bytes of {peer})"),
            Rate::MaxBytes(*bytes),
        )
    }));

    // The learned brick decoder, in process (it writes no file), and the file at its bytes.
    let learned = learned_rows(grid, &bench, &mut rates)?;

    for (i, (setting, rate)) in rates.iter().enumerate() {
        let path = files.join(format!("voxtau.{i}.vtx"));
        match encode_file(sparse, *rate, &path) {
            Ok(seconds) => rows.push(bench.row(
                "voxtau .vtx",
                setting,
                (file_len(&path)?, true),
                seconds,
                || trace_compact(&path, bench.rays),
            )?),
            Err(EncodeOutcome::TooSmall(smallest)) => notes.push(format!(
                "voxtau {setting}: no file fits (the smallest is {smallest} bytes)"
            )),
            Err(EncodeOutcome::Failed(e)) => return Err(e.into()),
        }
        ui.say(format!("voxtau {setting} done"));
    }
    rows.extend(learned);

    let report = CodecReport {
        grid: name.to_owned(),
        resolution: grid.resolution(),
        rays: rays.len(),
        covered_rays: bench.covered.len(),
        targets: targets(&rows),
        rows,
        notes,
    };
    let text = serde_json::to_string_pretty(&report)?;
    write_atomically(&written[1], |w| w.write_all(text.as_bytes()))?;
    let markdown = markdown(&report);
    write_atomically(&written[0], |w| w.write_all(markdown.as_bytes()))?;
    plot(&report, &written[2], &written[3])?;
    Ok(markdown)
}

/// The rays of 3 square views of `side`² rays around the grid.
fn bench_rays(grid: &VoxelGrid, side: usize) -> Vec<Ray> {
    view_angles(3)
        .into_iter()
        .flat_map(|(phi, theta)| {
            let view = OrthoView::new(
                grid.bounds(),
                phi.to_radians(),
                theta.to_radians(),
                side,
                side,
            );
            view_rays(&view, 1)
        })
        .collect()
}

/// The rays, the exact answers on them, and the rays the exact trace finds covered.
struct Bench<'a> {
    rays: &'a [Ray],
    truth: &'a [Throughput],
    covered: Vec<usize>,
}

impl Bench<'_> {
    /// Measures one file: traces it with `trace` and scores τ against the exact trace.
    fn row(
        &self,
        tool: &str,
        setting: &str,
        (bytes, file): (u64, bool),
        encode_seconds: f64,
        trace: impl FnOnce() -> Result<Vec<Throughput>>,
    ) -> Result<CodecRow> {
        let start = Instant::now();
        let got = trace()?;
        let trace_seconds = start.elapsed().as_secs_f64();
        // Exact to the rounding of a file's voxel-to-world transform (OpenVDB stores it in f64
        // as a voxel size and an origin): what a lossless file of the same voxels gives.
        let exact = got.len() == self.truth.len()
            && got.iter().zip(self.truth).all(|(a, b)| {
                a.occluded == b.occluded && (a.tau - b.tau).abs() <= EXACT_TOLERANCE * b.tau
            });
        let actual: Vec<f64> = self.covered.iter().map(|&i| self.truth[i].tau).collect();
        let forecast: Vec<f64> = self.covered.iter().map(|&i| got[i].tau).collect();
        Ok(CodecRow {
            tool: tool.to_owned(),
            setting: setting.to_owned(),
            bytes,
            file,
            exact,
            scores: Scores::of(&actual, &forecast)?,
            encode_seconds,
            trace_seconds,
        })
    }
}

/// ZFP and SZ3 at each of [`ERROR_BOUNDS`]: the compressed file's size, decoded back by the same
/// tool and traced exactly. Both bound each voxel's error, so a voxel that was 0 decodes to a
/// small σ_t of either sign; a negative one is read as 0, as a renderer would.
fn error_bounded_rows(
    grid: &VoxelGrid,
    files: &Path,
    bench: &Bench,
    rows: &mut Vec<CodecRow>,
    notes: &mut Vec<String>,
    ui: &Ui,
) -> Result<()> {
    let largest = grid.sigma_t().iter().fold(0.0f32, |m, &s| m.max(s)) as f64;
    if largest <= 0.0 {
        return Ok(());
    }
    let raw = files.join("grid.f32");
    write_atomically(&raw, |w| voxel_grid::io::write_f32s(w, grid.sigma_t()))?;
    let [nx, ny, nz] = grid.resolution().map(|n| n.to_string());
    let back = files.join("decoded.f32");
    let (raw_str, back_str) = (path_str(&raw)?, path_str(&back)?);
    for (tool, program) in [("ZFP", "zfp"), ("SZ3", "python3")] {
        for fraction in ERROR_BOUNDS {
            let bound = format!("{:e}", fraction * largest);
            let setting = format!("absolute error {fraction} × max σ_t");
            let packed = files.join(format!("grid.{}{fraction}", tool.to_lowercase()));
            let packed_str = path_str(&packed)?;
            // What writes the file, and what decodes it back (SZ3's script does both).
            let (compress, decode): (Vec<&str>, Option<Vec<&str>>) = match tool {
                "ZFP" => (
                    vec![
                        "-q", "-h", "-f", "-3", &nx, &ny, &nz, "-a", &bound, "-i", raw_str, "-z",
                        packed_str,
                    ],
                    Some(vec!["-q", "-h", "-z", packed_str, "-o", back_str]),
                ),
                _ => (
                    vec![
                        "-c", SZ3_SCRIPT, raw_str, &nx, &ny, &nz, &bound, packed_str, back_str,
                    ],
                    None,
                ),
            };
            let start = Instant::now();
            if let Err(reason) = run_tool(program, &compress, None, None) {
                notes.push(format!("{tool} skipped: {reason}"));
                break;
            }
            let seconds = start.elapsed().as_secs_f64();
            if let Some(decode) = decode {
                run_tool(program, &decode, None, None).map_err(|reason| {
                    anyhow!("decoding {} back failed: {reason}", packed.display())
                })?;
            }
            let decoded = read_decoded(&back, grid)?;
            rows.push(
                bench.row(tool, &setting, (file_len(&packed)?, true), seconds, || {
                    Ok(DdaTracer::with_options(&decoded, Skipping::Auto, None)?
                        .trace_rays(bench.rays))
                })?,
            );
            std::fs::remove_file(&back).ok();
            ui.say(format!("{tool} {fraction} done"));
        }
    }
    std::fs::remove_file(&raw).ok();
    Ok(())
}

/// The grid a peer decoded into `path` (raw f32, `like`'s layout), negative and NaN σ_t read as 0.
fn read_decoded(path: &Path, like: &VoxelGrid) -> Result<VoxelGrid> {
    let count = like.sigma_t().len();
    let mut file = std::fs::File::open(path)
        .with_context(|| format!("reading the decoded {}", path.display()))?;
    let len = file
        .metadata()
        .with_context(|| format!("reading the size of {}", path.display()))?
        .len();
    if len != count as u64 * 4 {
        return Err(anyhow!(
            "{} holds {len} bytes, not the {} of the grid's voxels",
            path.display(),
            count * 4
        )
        .into());
    }
    let mut sigma = voxel_grid::io::read_f32s(&mut file, count, path)?;
    for s in &mut sigma {
        *s = if s.is_finite() { s.max(0.0) } else { 0.0 };
    }
    Ok(VoxelGrid::new(like.resolution(), like.bounds(), sigma)?)
}

/// The built-in learned brick decoder at dense/25 and dense/50 (its codes' bytes in memory),
/// with the `.vtx` at each of those bytes added to `rates` for the side-by-side.
fn learned_rows(
    grid: &VoxelGrid,
    bench: &Bench,
    rates: &mut Vec<(String, Rate)>,
) -> Result<Vec<CodecRow>> {
    let model = Representation::builtin()?;
    let mut rows = Vec::new();
    for compression in [25usize, 50] {
        let options = compositor::Options {
            max_bytes: Some(grid.sigma_t().len() * 4 / compression),
            ..compositor::representation::demo_options(grid)
        };
        let start = Instant::now();
        let comp = model.compositor(grid, options)?;
        let seconds = start.elapsed().as_secs_f64();
        let bytes = comp.stats().representation_bytes as u64;
        rows.push(bench.row(
            "learned brick decoder",
            &format!("dense/{compression}, in memory (no file; weights in the binary)"),
            (bytes, false),
            seconds,
            || Ok(comp.trace(bench.rays)?),
        )?);
        rates.push((
            format!("--max-bytes {bytes} (the learned decoder's bytes at dense/{compression})"),
            Rate::MaxBytes(bytes),
        ));
    }
    Ok(rows)
}

/// Why a `.vtx` was not written.
enum EncodeOutcome {
    /// The budget is below the smallest file.
    TooSmall(u64),
    Failed(anyhow::Error),
}

/// Encodes `sparse` at `rate` into `path`; the wall time.
fn encode_file(
    sparse: &SparseGrid,
    rate: Rate,
    path: &Path,
) -> std::result::Result<f64, EncodeOutcome> {
    let start = Instant::now();
    let (bytes, _) = match vtx::encode(sparse, rate) {
        Ok(done) => done,
        Err(vtx::VtxError::BudgetTooSmall { smallest, .. }) => {
            return Err(EncodeOutcome::TooSmall(smallest));
        }
        Err(e) => return Err(EncodeOutcome::Failed(e.into())),
    };
    write_atomically(path, |w| w.write_all(&bytes)).map_err(|e| EncodeOutcome::Failed(e.into()))?;
    Ok(start.elapsed().as_secs_f64())
}

/// Traces `rays` through a `.vtx` file read from disk, at the default cache.
fn trace_compact(path: &Path, rays: &[Ray]) -> Result<Vec<Throughput>> {
    let file = CompactFile::open(path)?;
    let cache = compositor::volume::default_cache_bytes()
        .min(file.decoded_bytes())
        .max(CompactGrid::minimum_cache_bytes(&file));
    let grid = CompactGrid::new(file, cache)?;
    Ok(grid.trace(rays)?)
}

/// Traces `rays` exactly through a grid file read whole.
fn trace_file(path: &Path, rays: &[Ray]) -> Result<Vec<Throughput>> {
    let grid = voxel_grid::io::read_grid(path, None)?;
    Ok(DdaTracer::with_options(&grid, Skipping::Auto, None)?.trace_rays(rays))
}

fn file_len(path: &Path) -> Result<u64> {
    Ok(std::fs::metadata(path)
        .with_context(|| format!("reading the size of {}", path.display()))?
        .len())
}

fn path_str(path: &Path) -> Result<&str> {
    path.to_str()
        .ok_or_else(|| bad_argument(format!("'{}' is not UTF-8", path.display())))
}

/// Runs `program` with `args` (stdin from `input`, stdout into `output` when given); why it
/// could not, in one line.
fn run_tool(
    program: &str,
    args: &[&str],
    input: Option<&Path>,
    output: Option<&Path>,
) -> std::result::Result<(), String> {
    let mut command = Command::new(program);
    command.args(args).stderr(Stdio::piped());
    if let Some(i) = input {
        command.stdin(std::fs::File::open(i).map_err(|e| format!("{}: {e}", i.display()))?);
    }
    match output {
        Some(o) => {
            command.stdout(std::fs::File::create(o).map_err(|e| format!("{}: {e}", o.display()))?);
        }
        None => {
            command.stdout(Stdio::null());
        }
    }
    let done = command.output().map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => format!("{program} is not installed ({INSTALL_HINT})"),
        _ => format!("{program} could not run: {e}"),
    })?;
    if done.status.success() {
        Ok(())
    } else {
        let stderr = String::from_utf8_lossy(&done.stderr);
        Err(format!(
            "{program} failed ({}): {}",
            done.status,
            stderr.lines().next().unwrap_or("")
        ))
    }
}

#[derive(Debug, serde::Serialize)]
struct CodecReport {
    grid: String,
    resolution: [usize; 3],
    rays: usize,
    covered_rays: usize,
    rows: Vec<CodecRow>,
    /// voxtau at each peer's bytes against the peer.
    targets: Vec<Target>,
    notes: Vec<String>,
}

/// voxtau's file at a peer's bytes against the peer's: no more bytes, and at most half the
/// error (exact where the peer is exact).
#[derive(Debug, serde::Serialize)]
struct Target {
    peer: String,
    peer_bytes: u64,
    peer_wmape: f64,
    peer_exact: bool,
    voxtau_bytes: u64,
    voxtau_wmape: f64,
    voxtau_exact: bool,
    met: bool,
}

fn targets(rows: &[CodecRow]) -> Vec<Target> {
    rows.iter()
        .filter(|r| r.tool != "voxtau .vtx" && r.tool != "dense .vol")
        .filter_map(|peer| {
            let name = format!("{} {}", peer.tool, peer.setting);
            let ours = rows.iter().find(|r| {
                r.tool == "voxtau .vtx" && r.setting.ends_with(&format!("(the bytes of {name})"))
            })?;
            let met = ours.bytes <= peer.bytes
                && if peer.exact {
                    ours.exact
                } else {
                    ours.exact || ours.wmape() <= 0.5 * peer.wmape()
                };
            Some(Target {
                peer: name,
                peer_bytes: peer.bytes,
                peer_wmape: peer.wmape(),
                peer_exact: peer.exact,
                voxtau_bytes: ours.bytes,
                voxtau_wmape: ours.wmape(),
                voxtau_exact: ours.exact,
                met,
            })
        })
        .collect()
}

fn wmape_text(exact: bool, wmape: f64) -> String {
    if exact {
        "exact".to_owned()
    } else {
        format!("{wmape:.2e}")
    }
}

fn markdown(r: &CodecReport) -> String {
    let mut s = format!(
        "Grid {} ({}×{}×{}), {} rays in 3 views, {} covered. Bytes are file sizes on disk unless \
         marked *in memory*; wMAPE of τ over the covered rays against the exact trace of the \
         grid; *exact* means every τ within 1e-12 (relative) of the exact trace, the rounding of a file's voxel-to-world transform.\n\n\
         | tool | setting | bytes | wMAPE of τ | ρ_c | encode s | trace s |\n\
         | --- | --- | ---: | ---: | ---: | ---: | ---: |\n",
        r.grid, r.resolution[0], r.resolution[1], r.resolution[2], r.rays, r.covered_rays
    );
    let mut sorted: Vec<&CodecRow> = r.rows.iter().collect();
    sorted.sort_by_key(|row| row.bytes);
    for row in sorted {
        s += &format!(
            "| {} | {} | {}{} | {} | {:.6} | {:.2} | {:.2} |\n",
            row.tool,
            row.setting,
            row.bytes,
            if row.file { "" } else { " *in memory*" },
            wmape_text(row.exact, row.wmape()),
            row.scores.concordance.unwrap_or(f64::NAN),
            row.encode_seconds,
            row.trace_seconds,
        );
    }
    if !r.targets.is_empty() {
        s += "\nAt each peer's bytes: voxtau's file has no more bytes and at most half the \
              peer's wMAPE (exact where the peer is exact).\n\n\
              | peer | peer bytes | peer wMAPE | voxtau bytes | voxtau wMAPE | met |\n\
              | --- | ---: | ---: | ---: | ---: | --- |\n";
        for t in &r.targets {
            s += &format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                t.peer,
                t.peer_bytes,
                wmape_text(t.peer_exact, t.peer_wmape),
                t.voxtau_bytes,
                wmape_text(t.voxtau_exact, t.voxtau_wmape),
                if t.met { "yes" } else { "**no**" }
            );
        }
    }
    for n in &r.notes {
        s += &format!("\n- {n}");
    }
    s
}

/// The rate–distortion plot: bytes against wMAPE, log–log, exact files on a floor below the
/// smallest error measured.
fn plot(r: &CodecReport, png: &Path, svg: &Path) -> Result<()> {
    let series = [
        "voxtau .vtx",
        "NanoVDB + zip",
        "lossless (xz, zstd, OpenVDB, dense)",
        "learned brick decoder (in memory)",
        "ZFP",
        "SZ3",
    ];
    let smallest = r
        .rows
        .iter()
        .filter(|row| !row.exact && row.wmape() > 0.0)
        .map(CodecRow::wmape)
        .fold(1e-4f64, f64::min);
    let floor = smallest / 10.0;
    let series_of = |tool: &str| match tool {
        "voxtau .vtx" => 0,
        "NanoVDB + zip" => 1,
        "learned brick decoder" => 3,
        "ZFP" => 4,
        "SZ3" => 5,
        _ => 2,
    };
    // One "exact" label per series, at its smallest exact file.
    let first_exact: Vec<Option<u64>> = (0..series.len())
        .map(|k| {
            r.rows
                .iter()
                .filter(|row| row.exact && series_of(&row.tool) == k)
                .map(|row| row.bytes)
                .min()
        })
        .collect();
    let points: Vec<LabelledPoint> = r
        .rows
        .iter()
        .map(|row| LabelledPoint {
            x: row.bytes.max(1) as f64,
            y: if row.exact {
                floor
            } else {
                row.wmape().max(floor)
            },
            label: if row.exact && first_exact[series_of(&row.tool)] == Some(row.bytes) {
                "exact".to_owned()
            } else {
                String::new()
            },
            series: series_of(&row.tool),
        })
        .collect();
    let series: Vec<String> = series.iter().map(|s| s.to_string()).collect();
    Ok(loglog_scatter(
        png,
        svg,
        &format!(
            "{}: bytes against τ error (exact files at the floor)",
            r.grid
        ),
        "bytes",
        "wMAPE of τ",
        &series,
        &points,
    )?)
}
