//! Arguments several commands share: how to compute throughput (the method, the tracer, the
//! neural compositor), bounds and image sizes, and the defaults behind them.

use super::failure::{Result, bad_argument};
use clap::{Args, ValueEnum};
use compositor::representation::Representation;
use compositor::volume::Volume;
use ground_truth::{BeamEstimator, DdaTracer, Skipping, ThroughputEstimator};
use neural_model::model::Model;
use std::path::PathBuf;
use voxel_grid::{Bounds, VoxelGrid};

/// A grid named by `--grid`, and how to read it.
#[derive(Args, Clone)]
pub struct GridInput {
    /// The grid: `.vol`, `.npy`, `.vdb` or `.vtx` (a `.vtx` is traced through its brick cache,
    /// or decoded where a command needs every voxel).
    #[arg(long)]
    pub grid: PathBuf,
    #[command(flatten)]
    pub read: GridRead,
}

/// How a grid file is read besides its path: the bounds of a `.npy` (which has none) and the grid
/// to take from a `.vdb` (which can hold several).
#[derive(Args, Clone, Default)]
pub struct GridRead {
    /// Bounds of a `.npy` grid (`xmin,ymin,zmin,xmax,ymax,zmax`); the unit cube by default.
    #[arg(long, allow_hyphen_values = true)]
    pub bounds: Option<String>,
    /// The grid to read from a `.vdb` file; by default the one called `density`, or the file's
    /// only grid.
    #[arg(long, value_name = "NAME")]
    pub vdb_grid: Option<String>,
}

pub use compositor::representation::{DEFAULT_BRICK, DEFAULT_COMPRESSION, demo_options};

/// The brick cache a `.vtx` file is traced through.
#[derive(Args, Clone, Default)]
pub struct CacheArgs {
    /// Bytes of decoded bricks a `.vtx` grid is traced through (`8000000`, `64M`, `2G`); by
    /// default half the memory budget, and never more than the file's bricks. Only for `.vtx`.
    #[arg(long, value_parser = parse_cache_bytes)]
    pub cache_bytes: Option<u64>,
}

fn parse_cache_bytes(text: &str) -> std::result::Result<u64, String> {
    size_in_bytes(text, "8000000, 64M, 2G")
}

/// A flag's size in bytes (`123`, `64K`, `1.5G`), or why not, with `example` values.
pub fn size_in_bytes(text: &str, example: &str) -> std::result::Result<u64, String> {
    use voxel_grid::budget::{SizeError, parse_size};
    parse_size(text).map_err(|e| match e {
        SizeError::TooLarge => format!("{text:?} is too large: sizes go up to just under 16 EiB"),
        SizeError::NotASize => format!("{text:?} is not a size in bytes (e.g. {example})"),
    })
}

/// Checks that encoding `volumes` volumes of `n`³ voxels with `model` fits the memory budget (the
/// σ_t, and g_w's first level of `latent` features per voxel, twice), naming `--sizes n`.
pub fn check_encoding_budget(model: &Model, volumes: usize, n: usize) -> Result<()> {
    if !n.is_power_of_two() || n > 1024 {
        return Err(neural_model::model::ModelError::InvalidSize { size: n }.into());
    }
    voxel_grid::budget::check(
        format!("{volumes} volumes of {n}³ (--sizes {n})"),
        volumes as u128 * (n as u128).pow(3) * (1 + model.config.latent as u128) * 8,
    )?;
    Ok(())
}

/// Parses `x0,y0,z0,x1,y1,z1` into bounds.
pub fn parse_bounds(text: &str) -> Result<Bounds> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            bad_argument(format!(
                "bounds '{text}' are not six comma-separated numbers"
            ))
        })?;
    let [x0, y0, z0, x1, y1, z1] = values[..] else {
        return Err(bad_argument(format!(
            "bounds '{text}' need six numbers: xmin,ymin,zmin,xmax,ymax,zmax"
        )));
    };
    Ok(Bounds::new([x0, y0, z0], [x1, y1, z1])?)
}

/// The largest image edge, pixels.
pub const MAX_IMAGE_EDGE: usize = 16384;

/// Light angles (degrees) must be finite numbers.
pub fn check_angles(phi: f64, theta: f64) -> Result<()> {
    if !(phi.is_finite() && theta.is_finite()) {
        return Err(bad_argument(format!(
            "angles phi {phi} and theta {theta} must be finite"
        )));
    }
    Ok(())
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_size(text: &str) -> Result<(usize, usize)> {
    let bad = || {
        bad_argument(format!(
            "image size '{text}' is not WIDTHxHEIGHT with both in 1..={MAX_IMAGE_EDGE}"
        ))
    };
    let (w, h) = text.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (usize, usize) = (
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    );
    if !(1..=MAX_IMAGE_EDGE).contains(&w) || !(1..=MAX_IMAGE_EDGE).contains(&h) {
        return Err(bad());
    }
    Ok((w, h))
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum MethodArg {
    /// The exact voxel walk.
    Dda,
    /// The learned model (built in, or `--model`), compositing bricks of 8 at 8 bits within a
    /// 25th of the dense grid unless told otherwise (`--brick whole`: one volume).
    Neural,
    /// The non-learned baseline: the least-squares 64-number linear code of each brick (the
    /// same defaults), read along each ray's exact chords; no `--model`.
    Linear,
    /// Level of detail, the default: the non-learned method that measured best (per-cell
    /// equivalent σ along each axis, as `lod-table`; docs/lod.md says why it is not the learned one).
    Lod,
    /// Level of detail, learned: each beam walks the cells of its footprint's level, each cell's
    /// learned latent decoded for the beam's direction (the built-in model, or `--model`).
    LodLearned,
    /// Level of detail, non-learned: the mip-map of σ (mean per cell), traced along the centre ray.
    LodMip,
    /// Level of detail, non-learned: per cell the equivalent σ along each axis, blended by the
    /// direction.
    LodTable,
    /// Level of detail, non-learned: per cell a non-exponential (Gamma) transmittance from the
    /// mean σ and the column variance.
    LodGamma,
}

impl MethodArg {
    /// The non-learned level-of-detail method this names, if it is one.
    pub fn classic_lod(self) -> Option<compositor::lod::classic::Classic> {
        use compositor::lod::classic::Classic;
        match self {
            MethodArg::LodMip => Some(Classic::Mip),
            MethodArg::Lod | MethodArg::LodTable => Some(Classic::Table),
            MethodArg::LodGamma => Some(Classic::Gamma),
            _ => None,
        }
    }

    /// Whether this is a level-of-detail method (it answers beams itself).
    pub fn is_lod(self) -> bool {
        self == MethodArg::LodLearned || self.classic_lod().is_some()
    }
}

/// The representation `compare` and `bench tradeoff` measure against the exact answer.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum ModelMethodArg {
    /// A trained model: `--model`, or the built-in one.
    Neural,
    /// The non-learned linear code (no `--model`).
    Linear,
}

impl ModelMethodArg {
    /// The representation this method reads volumes with: the file, the built-in brick model, or
    /// the linear code.
    pub fn model(self, path: Option<&std::path::Path>) -> Result<Representation> {
        match (self, path) {
            (ModelMethodArg::Neural, path) => Ok(Representation::load_or_builtin(path)?),
            (ModelMethodArg::Linear, None) => Ok(Representation::linear()?),
            (ModelMethodArg::Linear, Some(_)) => Err(bad_argument(
                "--method linear is derived from ray geometry and takes no --model",
            )),
        }
    }

    /// How reports name it.
    pub fn label(self) -> &'static str {
        match self {
            ModelMethodArg::Neural => "neural compositor",
            ModelMethodArg::Linear => "linear code compositor (non-learned)",
        }
    }
}

/// The neural compositor's settings, shared by every command that uses it.
#[derive(Args, Clone)]
pub struct NeuralArgs {
    /// A model written by `voxtau train-bricks` or `voxtau train`; without it `--method neural`
    /// uses the built-in learned brick model (bricks of 8).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Composite the grid as bricks of this many voxels per axis (a power of two), or `whole`:
    /// read it as one volume (an N³ grid, N a power of two; `voxtau train` models only).
    /// Default 8, the demo's operating point: the built-in model's brick, where it is measured
    /// (BENCHMARKS.md); `whole` costs accuracy on anything larger than the model's training cubes.
    #[arg(long, value_parser = parse_brick)]
    pub brick: Option<BrickArg>,
    /// Bits per stored latent number, 32 or 8 (8: one f32 scale per brick). Default 8: a brick
    /// of 8³ then takes 68 bytes against 2,048 dense; 32 is 4× the bytes for a little accuracy.
    #[arg(long)]
    pub latent_bits: Option<u8>,
    /// Refine the worst-decoded bricks while the representation stays within this many bytes.
    /// Default: a 25th of the dense grid (f32 per voxel), the demo's operating point; `0` stores
    /// the codes alone (smallest, least accurate), larger budgets approach the exact answer.
    #[arg(long)]
    pub max_bytes: Option<usize>,
    /// Bricks whose σ_t × edge exceeds the model's domain (16) are traced exactly (`exact`), split
    /// in eight when that brings them into the domain (`split`), or read by the model anyway
    /// (`extrapolate`). Needs --brick.
    #[arg(long, value_enum, default_value = "exact")]
    pub out_of_domain: OutOfDomainArg,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum OutOfDomainArg {
    Exact,
    Split,
    Extrapolate,
}

impl OutOfDomainArg {
    pub fn policy(self) -> compositor::OutOfDomain {
        match self {
            OutOfDomainArg::Exact => compositor::OutOfDomain::TraceExactly,
            OutOfDomainArg::Split => compositor::OutOfDomain::Split,
            OutOfDomainArg::Extrapolate => compositor::OutOfDomain::Extrapolate,
        }
    }
}

/// `--brick`: a brick size, or the whole grid as one volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BrickArg {
    Size(usize),
    Whole,
}

fn parse_brick(text: &str) -> std::result::Result<BrickArg, String> {
    if text == "whole" {
        return Ok(BrickArg::Whole);
    }
    text.parse()
        .map(BrickArg::Size)
        .map_err(|_| format!("{text:?} is neither a brick size (a power of two) nor `whole`"))
}

impl NeuralArgs {
    /// The brick size to composite at, or `None` for `--brick whole`.
    pub fn brick_size(&self) -> Option<usize> {
        match self.brick {
            None => Some(DEFAULT_BRICK),
            Some(BrickArg::Size(s)) => Some(s),
            Some(BrickArg::Whole) => None,
        }
    }

    /// The compositor options for `brick` on `grid`: the flags given, the demo's operating point
    /// for the rest.
    pub fn options(&self, brick: usize, grid: &VoxelGrid) -> compositor::Options {
        compositor::Options {
            brick_size: brick,
            latent_bits: self.latent_bits.unwrap_or(8),
            max_bytes: Some(
                self.max_bytes
                    .unwrap_or_else(|| compositor::representation::default_max_bytes(grid)),
            ),
            out_of_domain: self.out_of_domain.policy(),
        }
    }
}

/// How `trace` and `render` compute throughput: the method and the settings of each.
#[derive(Args, Clone)]
pub struct MethodArgs {
    /// How to compute throughput.
    #[arg(long, value_enum, default_value = "dda")]
    pub method: MethodArg,
    /// Per beam (a pixel, or a ray with a width): `k × k` stratified rays, jittered within their
    /// squares by a generator seeded from the beam, for `dda`, `neural` and `linear`; `k × k`
    /// beams of a k-th of the width for the `lod` methods, each at its own footprint's level.
    /// 1 to 64; 1 is the centre ray (or the whole beam).
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
    #[command(flatten)]
    pub neural: NeuralArgs,
    #[command(flatten)]
    pub tracer: TracerArgs,
}

impl MethodArgs {
    /// The representation when the method needs one: `--model`, or the built-in brick model
    /// (the level-of-detail methods read theirs in [`Self::lod`]).
    pub fn load_model(&self) -> Result<Option<Representation>> {
        match self.method {
            MethodArg::Neural => Ok(Some(Representation::load_or_builtin(
                self.neural.model.as_deref(),
            )?)),
            MethodArg::Linear => Ok(Some(
                ModelMethodArg::Linear.model(self.neural.model.as_deref())?,
            )),
            MethodArg::Dda
            | MethodArg::Lod
            | MethodArg::LodLearned
            | MethodArg::LodMip
            | MethodArg::LodTable
            | MethodArg::LodGamma => Ok(None),
        }
    }

    /// Whether the method reads the dense grid (the neural and linear compositors).
    pub fn needs_dense(&self) -> bool {
        matches!(self.method, MethodArg::Neural | MethodArg::Linear)
    }

    /// The level-of-detail method over `volume`, for the level-of-detail methods: the learned
    /// one from the levels a `.vtx` stores, or built in memory from the voxels (saying so).
    pub fn lod(
        &self,
        volume: &Volume,
        ui: &super::progress::Ui,
    ) -> Result<Option<compositor::lod::Lod>> {
        use compositor::lod::{Lod, LodMethod};
        let method = match (self.method, self.method.classic_lod()) {
            (MethodArg::LodLearned, _) => LodMethod::Learned,
            (_, Some(c)) => {
                if self.neural.model.is_some() {
                    return Err(bad_argument(
                        "the non-learned lod methods (lod, lod-mip, lod-table, lod-gamma) take no --model",
                    ));
                }
                LodMethod::Classic(c)
            }
            (_, None) => return Ok(None),
        };
        if let (LodMethod::Learned, Volume::Compact(grid)) = (method, volume) {
            let stored = grid.file().stored_levels().map_err(|source| {
                compositor::volume::VolumeError::Vtx {
                    path: grid.file().path().to_owned(),
                    source,
                }
            })?;
            if let Some(stored) = stored {
                let level = stored.level;
                let lod = Lod::from_stored(grid.file(), stored, self.neural.model.as_deref())?;
                ui.say(format!(
                    "levels of detail: level {level} and coarser, from the file's {} bytes of levels",
                    grid.file().levels_bytes()
                ));
                return Ok(Some(lod));
            }
            ui.say(
                "levels of detail: the file stores none (encode --lod); built in memory from its voxels",
            );
        } else if let Volume::Compact(_) = volume {
            ui.say("levels of detail: non-learned, built in memory from the file's voxels");
        }
        Ok(Some(Lod::build(
            &*volume.sparse()?,
            method,
            self.neural.model.as_deref(),
        )?))
    }

    /// The beam estimator: `rays` (from [`Self::estimator`]) through `--samples` lines per beam,
    /// or the level-of-detail method `lod` (beams narrower than two voxels through `rays`),
    /// `--samples` sub-beams per beam.
    pub fn beam_estimator<'a>(
        &self,
        rays: &'a dyn ThroughputEstimator,
        lod: Option<&'a compositor::lod::Lod>,
    ) -> Result<Box<dyn BeamEstimator + 'a>> {
        use ground_truth::beam::{SubBeams, Supersampled};
        ground_truth::beam::check_samples(self.samples)?;
        Ok(match lod {
            None => Box::new(Supersampled::new(rays, self.samples)?),
            Some(lod) => Box::new(SubBeams::new(lod.estimator(rays), self.samples)?),
        })
    }

    /// The estimator for `volume`, behind the common interface (`model` from
    /// [`Self::load_model`]; `dense`, the volume's dense grid, when [`Self::needs_dense`]).
    pub fn estimator<'a>(
        &self,
        volume: &'a Volume,
        dense: Option<&'a VoxelGrid>,
        model: Option<&'a Representation>,
    ) -> Result<Box<dyn ThroughputEstimator + 'a>> {
        if self.method == MethodArg::Dda || self.method.is_lod() {
            if self.neural.brick.is_some()
                || self.neural.latent_bits.is_some()
                || self.neural.max_bytes.is_some()
                || self.neural.out_of_domain != OutOfDomainArg::Exact
            {
                return Err(bad_argument(
                    "--brick, --latent-bits, --max-bytes and --out-of-domain set up --method neural or linear, not the exact tracer or the lod methods",
                ));
            }
            return Ok(volume.exact(self.tracer.skipping()?, self.tracer.early_exit)?);
        }
        if self.tracer.changed() {
            return Err(bad_argument(
                "--skipping, --brick-size and --early-exit set up the exact tracer (--method dda)",
            ));
        }
        let grid = dense.expect("the caller reads the dense grid for the neural methods");
        Ok(match (self.method, self.neural.brick_size(), model) {
            (MethodArg::Neural | MethodArg::Linear, None, Some(Representation::Cube(model))) => {
                if self.neural.latent_bits.is_some() || self.neural.max_bytes.is_some() {
                    return Err(bad_argument(
                        "--brick whole reads the grid as one volume: --latent-bits and --max-bytes apply to bricks",
                    ));
                }
                Box::new(neural_model::estimator::NeuralVolume::new(model, grid)?)
            }
            // The brick model reads nothing but bricks of its own size.
            (MethodArg::Neural | MethodArg::Linear, None, Some(Representation::Bricks(_))) => {
                return Err(bad_argument(format!(
                    "--brick whole: the learned brick model reads bricks of {} only",
                    neural_model::brick::BRICK
                )));
            }
            (MethodArg::Neural | MethodArg::Linear, Some(brick), Some(model)) => {
                Box::new(model.compositor(grid, self.neural.options(brick, grid))?)
            }
            (MethodArg::Neural | MethodArg::Linear, _, None) => {
                return Err(bad_argument("--method neural needs --model M.safetensors"));
            }
            (_, _, _) => unreachable!("the exact and lod methods are answered above"),
        })
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum SkippingArg {
    /// By brick occupancy: none over 50% of 8³ bricks occupied, the brick BVH otherwise (default).
    Auto,
    /// Walk coarse cells and bricks, descend into non-empty ones.
    BrickDda,
    /// Find where each ray crosses boxes of non-empty bricks with a BVH, walk those stretches.
    BrickBvh,
    /// Walk every voxel.
    None,
}

/// How the exact tracer is set up, shared by the commands that trace.
#[derive(Args, Clone)]
pub struct TracerArgs {
    /// Empty-space skipping structure.
    #[arg(long, value_enum, default_value = "auto")]
    pub skipping: SkippingArg,
    /// Brick edge (voxels) of --skipping brick-dda and brick-bvh (default 8).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1 << 30))]
    pub brick_size: Option<u32>,
    /// Stop a ray once τ falls below this (the absolute error of τ is then below it); off by default.
    #[arg(long)]
    pub early_exit: Option<f64>,
}

impl TracerArgs {
    /// The defaults: automatic skipping, no early exit.
    pub fn automatic() -> Self {
        Self {
            skipping: SkippingArg::Auto,
            brick_size: None,
            early_exit: None,
        }
    }

    /// Whether any flag was given.
    pub fn changed(&self) -> bool {
        self.skipping != SkippingArg::Auto || self.brick_size.is_some() || self.early_exit.is_some()
    }

    /// The skipping structure; `--brick-size` without a structure that has bricks is an error.
    pub fn skipping(&self) -> Result<Skipping> {
        let brick_size = self.brick_size.unwrap_or(DEFAULT_BRICK as u32) as usize;
        Ok(match self.skipping {
            SkippingArg::BrickDda => Skipping::BrickDda { brick_size },
            SkippingArg::BrickBvh => Skipping::BrickBvh { brick_size },
            SkippingArg::Auto | SkippingArg::None if self.brick_size.is_some() => {
                return Err(bad_argument(
                    "--brick-size sets the bricks of --skipping brick-dda or brick-bvh",
                ));
            }
            SkippingArg::Auto => Skipping::Auto,
            SkippingArg::None => Skipping::None,
        })
    }

    pub fn tracer<'g>(&self, grid: &'g VoxelGrid) -> Result<DdaTracer<'g>> {
        Ok(DdaTracer::with_options(
            grid,
            self.skipping()?,
            self.early_exit,
        )?)
    }
}
