//! What can go wrong building, running, saving and loading a model, and whose fault it is.

use super::*;

/// Errors from building, running, saving and loading models.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model configuration: {field} = {value} is invalid: {requirement}")]
    /// A config value out of its range, or a combination a readout cannot use.
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        requirement: &'static str,
    },
    #[error("cube size {size} is not a power of two from 1 to 1024")]
    /// A cube size the encoder cannot reduce to one latent.
    InvalidSize {
        /// The size given.
        size: usize,
    },
    #[error("{values} σ_t values are not whole {size}³ volumes")]
    /// σ_t values that do not fill whole volumes.
    NotWholeVolumes {
        /// σ_t values given.
        values: usize,
        /// The size given.
        size: usize,
    },
    #[error(
        "the model reads one N³ grid (N a power of two) in a cubic box; this grid is {}×{}×{} voxels over {:.6}×{:.6}×{:.6} world units",
        resolution[0], resolution[1], resolution[2], extent[0], extent[1], extent[2]
    )]
    /// A grid the model cannot read as one volume.
    UnsupportedGrid {
        /// Its resolution.
        resolution: [usize; 3],
        /// Its box's extent, world units.
        extent: [f64; 3],
    },
    #[error("a query names volume {volume}, but only {latents} latents were given")]
    /// A query names a volume with no latent.
    VolumeOutOfRange {
        /// The volume index.
        volume: u32,
        /// Latents given.
        latents: usize,
    },
    #[error("the {readout} readout has no {what}")]
    /// A readout lacks what was asked of it.
    NotInThisReadout {
        /// The readout.
        readout: &'static str,
        /// What it lacks.
        what: &'static str,
    },
    #[error("'{path}' is not a voxtau model: {reason}")]
    /// A file that is not a valid model.
    BadModelFile {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    #[error(
        "the model answered optical depth {optical_depth} (occlusion logit {logit}): its weights overflow on this input"
    )]
    /// The network's answer overflowed.
    NonFiniteOutput {
        /// The optical depth.
        optical_depth: f32,
        /// The occlusion logit.
        logit: f32,
    },
    #[error(transparent)]
    /// Encoding would exceed the memory budget.
    Memory(#[from] voxel_grid::budget::MemoryError),
    #[error(transparent)]
    /// Reading or writing the file failed.
    Io(#[from] voxel_grid::io::IoError),
    #[error("the model's configuration cannot be serialised: {0}")]
    /// The config cannot be written into the file's metadata.
    Serialise(#[from] toml::ser::Error),
    #[error("tensor computation failed: {0}")]
    /// A tensor operation failed.
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    /// Whether the input is at fault (a config, a model file, a grid, a size, a path) rather than
    /// the computation (a tensor operation, a caller's inconsistent arguments).
    pub fn is_bad_input(&self) -> bool {
        match self {
            ModelError::InvalidConfig { .. }
            | ModelError::InvalidSize { .. }
            | ModelError::NotWholeVolumes { .. }
            | ModelError::UnsupportedGrid { .. }
            | ModelError::NotInThisReadout { .. }
            | ModelError::BadModelFile { .. }
            | ModelError::NonFiniteOutput { .. }
            | ModelError::Memory(_) => true,
            ModelError::Io(e) => e.is_bad_input(),
            ModelError::VolumeOutOfRange { .. }
            | ModelError::Serialise(_)
            | ModelError::Candle(_) => false,
        }
    }
}

impl From<voxel_grid::files::WriteError> for ModelError {
    fn from(e: voxel_grid::files::WriteError) -> Self {
        ModelError::Io(e.into())
    }
}
