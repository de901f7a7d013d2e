//! No command writes over one of its own inputs, and no two outputs of a command are one file.
//!
//! Paths are compared as the files they name: the same file under two spellings (`./a`, a
//! symbolic link, a hard link) is caught by comparing device and inode where the file exists,
//! and the canonical path of its folder plus its name where it does not yet.

use super::failure::{Result, bad_argument};
use std::path::{Path, PathBuf};

/// A flag and the path it gave.
pub type Named<'a> = (&'a str, &'a Path);

/// The file a path names, as far as it can be told: `(device, inode)` when it exists, and the
/// absolute path with its folder resolved.
fn identity(path: &Path) -> (Option<(u64, u64)>, PathBuf) {
    #[cfg(unix)]
    let inode = {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
    };
    #[cfg(not(unix))]
    let inode = None;
    let resolved = std::fs::canonicalize(path).unwrap_or_else(|_| {
        let name = path.file_name().map(PathBuf::from).unwrap_or_default();
        let parent = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
            _ => PathBuf::from("."),
        };
        std::fs::canonicalize(&parent)
            .unwrap_or_else(|_| std::path::absolute(&parent).unwrap_or(parent))
            .join(name)
    });
    (inode, resolved)
}

fn same_file(a: &Path, b: &Path) -> bool {
    let ((inode_a, path_a), (inode_b, path_b)) = (identity(a), identity(b));
    matches!((inode_a, inode_b), (Some(x), Some(y)) if x == y) || path_a == path_b
}

/// Refuses outputs that are inputs, and outputs that are each other: a one-line error naming both
/// flags.
pub fn check_distinct(inputs: &[Named<'_>], outputs: &[Named<'_>]) -> Result<()> {
    for (i, &(out_flag, out)) in outputs.iter().enumerate() {
        for &(in_flag, input) in inputs {
            if same_file(out, input) {
                return Err(bad_argument(format!(
                    "{out_flag} '{}' is the file {in_flag} reads: writing it would destroy the input; choose another output",
                    out.display()
                )));
            }
        }
        for &(other_flag, other) in &outputs[..i] {
            if same_file(out, other) {
                return Err(bad_argument(format!(
                    "{out_flag} and {other_flag} both name '{}': give each output its own file",
                    out.display()
                )));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_file_under_other_names_is_caught() {
        let d = std::env::temp_dir().join(format!("voxtau-paths-{}", std::process::id()));
        std::fs::create_dir_all(d.join("sub")).unwrap();
        let a = d.join("a.vol");
        std::fs::write(&a, b"x").unwrap();
        let dotted = d.join("sub/../a.vol");
        let linked = d.join("hard.vol");
        let _ = std::fs::remove_file(&linked);
        std::fs::hard_link(&a, &linked).unwrap();
        for other in [&a, &dotted, &linked] {
            let e = check_distinct(&[("--grid", &a)], &[("--out", other)]).unwrap_err();
            assert!(e.is_bad_input());
            let line = e.one_line();
            assert!(line.contains("--out") && line.contains("--grid"), "{line}");
        }
        // Two outputs, one not yet existing, spelt two ways.
        let new = d.join("new.png");
        let new_dotted = d.join("sub/../new.png");
        let e = check_distinct(&[], &[("--out", &new), ("--occlusion", &new_dotted)]).unwrap_err();
        assert!(
            e.one_line().contains("--occlusion and --out"),
            "{}",
            e.one_line()
        );
        assert!(check_distinct(&[("--grid", &a)], &[("--out", &new)]).is_ok());
    }
}
