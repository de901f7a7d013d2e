//! How a command fails: the error, and whether the user's input caused it.
//!
//! Every library error says itself whether it is the input's fault (`is_bad_input()`); the
//! conversions below ask it once, where the `?` crosses into the CLI, so `main` only reads the
//! answer: exit status 2 for bad input, 1 for an internal failure. Nothing downcasts.

use std::fmt;
use std::path::Path;

/// A command's failure: the error (with its cause chain) and who is at fault.
pub struct Failure {
    error: anyhow::Error,
    bad_input: bool,
}

/// A command's result.
pub type Result<T, E = Failure> = std::result::Result<T, E>;

impl Failure {
    /// The user's input is at fault (exit status 2).
    pub fn input(error: impl Into<anyhow::Error>) -> Self {
        Self {
            error: error.into(),
            bad_input: true,
        }
    }

    /// Something else failed: the machine, or voxtau itself (exit status 1).
    pub fn internal(error: impl Into<anyhow::Error>) -> Self {
        Self {
            error: error.into(),
            bad_input: false,
        }
    }

    /// Whether the input caused it.
    pub fn is_bad_input(&self) -> bool {
        self.bad_input
    }

    /// The message on one line: the cause chain joined by `: ` (a cause the line already ends
    /// with is not repeated), line breaks as spaces and control characters escaped, so a file's
    /// bytes quoted in an error cannot drive the terminal.
    pub fn one_line(&self) -> String {
        let mut line = String::new();
        for cause in self.error.chain() {
            let text = cause.to_string();
            if line.ends_with(&text) {
                continue;
            }
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
        escape_controls(&line)
    }
}

/// `text` with line breaks as spaces and every other control character as a `\u{…}` escape.
pub fn escape_controls(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '\n' | '\r' | '\t' => out.push(' '),
            c if c.is_control() => out.extend(c.escape_unicode()),
            c => out.push(c),
        }
    }
    out
}

impl fmt::Debug for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} ({})",
            self.one_line(),
            if self.bad_input {
                "bad input"
            } else {
                "internal"
            }
        )
    }
}

/// An argument the libraries cannot check (a malformed list, a flag that contradicts another).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadArgument(pub String);

/// A bad argument, as a failure.
pub fn bad_argument(message: impl Into<String>) -> Failure {
    Failure::input(BadArgument(message.into()))
}

/// Library errors, classified by themselves.
macro_rules! classified {
    ($($t:ty),* $(,)?) => {
        $(impl From<$t> for Failure {
            fn from(e: $t) -> Self {
                Failure { bad_input: e.is_bad_input(), error: e.into() }
            }
        })*
    };
}

classified!(
    voxel_grid::GridError,
    voxel_grid::io::IoError,
    voxel_grid::files::WriteError,
    voxel_grid::voxelize::MeshError,
    ground_truth::TraceError,
    ground_truth::rays_io::RaysFileError,
    neural_model::dataset::DatasetError,
    neural_model::model::ModelError,
    neural_model::train::TrainError,
    compositor::CompositorError,
    compositor::volume::VolumeError,
    compositor::lod::LodError,
    compositor::vtx::VtxError,
    voxel_grid::sparse::SparseError,
);

impl From<voxel_grid::budget::MemoryError> for Failure {
    fn from(e: voxel_grid::budget::MemoryError) -> Self {
        Failure::input(e)
    }
}

impl From<BadArgument> for Failure {
    fn from(e: BadArgument) -> Self {
        Failure::input(e)
    }
}

/// Errors that are never the input's: metrics of our own numbers, serialising our own reports,
/// building a thread pool, drawing a plot.
macro_rules! internal {
    ($($t:ty),* $(,)?) => {
        $(impl From<$t> for Failure {
            fn from(e: $t) -> Self {
                Failure::internal(e)
            }
        })*
    };
}

internal!(
    metrics::MetricError,
    serde_json::Error,
    rayon::ThreadPoolBuildError,
    anyhow::Error,
);

/// Creates an output folder (and its parents), naming it in the error.
pub fn create_dir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|source| {
        voxel_grid::files::WriteError {
            path: path.to_owned(),
            source,
        }
        .into()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_one_line_without_control_characters() {
        let f = bad_argument("header \u{1b}[2Jcleared\nsecond line\u{7}");
        let line = f.one_line();
        assert!(!line.chars().any(|c| c.is_control()), "{line:?}");
        assert!(line.contains("\\u{1b}") && line.contains("second line"));
        assert!(f.is_bad_input());
    }

    #[test]
    fn library_errors_classify_themselves() {
        let read = voxel_grid::io::IoError::UnknownExtension {
            path: "x.raw".into(),
        };
        assert!(Failure::from(read).is_bad_input());
        let full = voxel_grid::files::WriteError {
            path: "x".into(),
            source: std::io::Error::from(std::io::ErrorKind::StorageFull),
        };
        assert!(!Failure::from(full).is_bad_input());
        let internal = neural_model::model::ModelError::VolumeOutOfRange {
            volume: 3,
            latents: 1,
        };
        let traced = ground_truth::TraceError::estimator(internal.is_bad_input(), internal);
        assert!(!Failure::from(traced).is_bad_input());
    }
}
