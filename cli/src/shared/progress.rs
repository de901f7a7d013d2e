//! Progress and summaries on the terminal, silenced by `--quiet`.

use indicatif::{ProgressBar, ProgressStyle};
use std::time::Duration;

/// What the user sees besides the output files.
pub struct Ui {
    quiet: bool,
}

impl Ui {
    pub fn new(quiet: bool) -> Self {
        Self { quiet }
    }

    /// A spinner for a step of unknown length; hidden when quiet or not on a terminal.
    pub fn spinner(&self, message: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new_spinner();
        bar.set_style(
            ProgressStyle::with_template("{spinner} {msg} [{elapsed}]").expect("valid template"),
        );
        bar.set_message(message.to_owned());
        bar.enable_steady_tick(Duration::from_millis(100));
        bar
    }

    /// A bar over `len` items; hidden when quiet or not on a terminal.
    pub fn bar(&self, len: u64, message: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_message(message.to_owned());
        bar
    }

    /// Lines of summary on standard output, computed only when they will be shown.
    pub fn say_with(&self, lines: impl FnOnce() -> String) {
        if !self.quiet {
            print_line(&lines());
        }
    }

    /// A line of summary on standard output, unless quiet.
    pub fn say(&self, line: impl AsRef<str>) {
        if !self.quiet {
            print_line(line.as_ref());
        }
    }
}

/// Prints a line on standard output; a closed pipe (`voxtau info g.vol | head`) is not an error.
pub fn print_line(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stdout().lock(), "{line}");
}
