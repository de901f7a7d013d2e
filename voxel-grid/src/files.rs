//! Writing files so that a reader never sees a half-written one, and a crash leaves nothing behind.
//!
//! Every output of voxtau — grids, rays, images, models, dataset shards, reports — goes through
//! [`write_atomically`]. The data is written to an anonymous file in the target's directory (Linux
//! `O_TMPFILE`: it has no name, so a `kill -9` mid-write leaves nothing), flushed to disk, and only
//! then given its name: linked into place when the target does not exist, or linked under a
//! temporary name and renamed over the old file, which `rename` replaces atomically. Readers see
//! the old file or the complete new one.
//!
//! Where `O_TMPFILE` is not available (other systems, some file systems) the data goes to a named
//! temporary sibling, `.NAME.tmp-PID-N`, instead; either way, temporary names of the same target
//! left by a process that no longer runs (a crash between link and rename, or in the fallback) are
//! swept away by the next write of that target.
//!
//! The module lives here because `voxel-grid` is the crate every other one depends on; it knows
//! nothing of grids.

use std::ffi::{OsStr, OsString};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A failed atomic write: the target's path and the cause. The target is untouched.
#[derive(Debug, thiserror::Error)]
#[error("cannot write '{path}': {source}")]
pub struct WriteError {
    /// The file that was to be written.
    pub path: PathBuf,
    #[source]
    /// What went wrong.
    pub source: std::io::Error,
}

impl WriteError {
    /// Whether the cause is the user's choice of path (a missing folder, no permission, a folder
    /// in the way, a read-only file system) rather than the machine (a full disk, an I/O error).
    pub fn is_bad_input(&self) -> bool {
        use std::io::ErrorKind::*;
        matches!(
            self.source.kind(),
            NotFound
                | PermissionDenied
                | AlreadyExists
                | InvalidInput
                | IsADirectory
                | NotADirectory
                | ReadOnlyFilesystem
                | InvalidFilename
                | DirectoryNotEmpty
        )
    }
}

/// Writes `path` atomically with the bytes `write` produces (buffered), see the module docs.
pub fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), WriteError> {
    let error = |source| WriteError {
        path: path.to_owned(),
        source,
    };
    // A symbolic link is written through: the file it names is replaced, the link kept. A link
    // to something that is not a regular file (a device, a pipe) cannot be replaced atomically.
    let resolved;
    let path = match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => match std::fs::canonicalize(path) {
            Ok(target) => {
                if std::fs::metadata(&target).is_ok_and(|t| !t.is_file()) {
                    return Err(error(std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        format!(
                            "it is a link to '{}', which is not a regular file",
                            target.display()
                        ),
                    )));
                }
                resolved = target;
                resolved.as_path()
            }
            // A dangling link: its target is created where the link points.
            Err(_) => match std::fs::read_link(path) {
                Ok(target) => {
                    resolved = match path.parent() {
                        Some(dir) if target.is_relative() => dir.join(target),
                        _ => target,
                    };
                    resolved.as_path()
                }
                Err(e) => return Err(error(e)),
            },
        },
        _ => path,
    };
    let name = path.file_name().ok_or_else(|| {
        error(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path names no file",
        ))
    })?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    if path.is_dir() {
        return Err(error(std::io::Error::new(
            std::io::ErrorKind::IsADirectory,
            "it is a folder",
        )));
    }
    sweep_stale_temporaries(&dir, name);
    write_into(&dir, path, name, write).map_err(error)
}

fn write_into(
    dir: &Path,
    path: &Path,
    name: &OsStr,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    if let Some(file) = anonymous_file(dir)? {
        let file = fill(file, write)?;
        return give_name(&file, dir, path, name);
    }
    let tmp = dir.join(temporary_name(name));
    let result = File::create(&tmp)
        .and_then(|file| fill(file, write))
        .and_then(|_| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes through a buffer and flushes everything to disk.
fn fill(
    file: File,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> std::io::Result<File> {
    let mut w = BufWriter::with_capacity(1 << 20, file);
    write(&mut w)?;
    let file = w.into_inner().map_err(|e| e.into_error())?;
    file.sync_all()?;
    Ok(file)
}

/// An unnamed file in `dir` (`O_TMPFILE`), or `None` where the file system has no such thing.
#[cfg(target_os = "linux")]
fn anonymous_file(dir: &Path) -> std::io::Result<Option<File>> {
    use rustix::fs::{CWD, Mode, OFlags, openat};
    match openat(
        CWD,
        dir,
        OFlags::TMPFILE | OFlags::WRONLY | OFlags::CLOEXEC,
        Mode::from_raw_mode(0o666),
    ) {
        Ok(fd) => Ok(Some(File::from(fd))),
        Err(e)
            if [
                rustix::io::Errno::OPNOTSUPP,
                rustix::io::Errno::ISDIR,
                rustix::io::Errno::INVAL,
            ]
            .contains(&e) =>
        {
            Ok(None)
        }
        Err(e) => Err(e.into()),
    }
}

/// Gives the complete anonymous `file` the name `path`: linked straight there when nothing is
/// in the way, else linked under a temporary name and renamed over the old file.
#[cfg(target_os = "linux")]
fn give_name(file: &File, dir: &Path, path: &Path, name: &OsStr) -> std::io::Result<()> {
    use rustix::fs::{AtFlags, CWD, linkat};
    use std::os::fd::AsRawFd;
    let fd_path = format!("/proc/self/fd/{}", file.as_raw_fd());
    match linkat(CWD, fd_path.as_str(), CWD, path, AtFlags::SYMLINK_FOLLOW) {
        Ok(()) => return Ok(()),
        Err(rustix::io::Errno::EXIST) => {}
        Err(e) => return Err(e.into()),
    }
    let tmp = dir.join(temporary_name(name));
    linkat(CWD, fd_path.as_str(), CWD, &tmp, AtFlags::SYMLINK_FOLLOW)?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

/// `.NAME.tmp-PID-N`, unique within the process.
fn temporary_name(name: &OsStr) -> OsString {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut tmp = OsString::from(".");
    tmp.push(name);
    tmp.push(format!(
        ".tmp-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    tmp
}

/// Removes `dir/.NAME.tmp-PID-N` files whose process no longer runs (only where that can be
/// told, i.e. with `/proc`). Best effort: errors are ignored.
fn sweep_stale_temporaries(dir: &Path, name: &OsStr) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let mut prefix = OsString::from(".");
    prefix.push(name);
    prefix.push(".tmp-");
    let Some(prefix) = prefix.to_str() else {
        return;
    };
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(rest) = file_name.to_str().and_then(|n| n.strip_prefix(prefix)) else {
            continue;
        };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("voxtau-files-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn names(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn writes_replace_atomically_and_leave_nothing_else() {
        let d = dir("replace");
        let p = d.join("out.txt");
        write_atomically(&p, |w| w.write_all(b"first")).unwrap();
        write_atomically(&p, |w| w.write_all(b"second")).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(names(&d), ["out.txt"]);
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let d = dir("fail");
        let p = d.join("out.txt");
        write_atomically(&p, |w| w.write_all(b"old")).unwrap();
        let e = write_atomically(&p, |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("disk on fire"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("out.txt") && e.to_string().contains("disk on fire"));
        assert!(!e.is_bad_input());
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(names(&d), ["out.txt"]);
        let missing = write_atomically(&d.join("no/such/dir/x"), |_| Ok(())).unwrap_err();
        assert!(missing.is_bad_input(), "{missing}");
        let folder = write_atomically(&d, |_| Ok(())).unwrap_err();
        assert!(folder.is_bad_input(), "{folder}");
    }

    #[test]
    fn stale_temporaries_of_dead_processes_are_swept() {
        let d = dir("sweep");
        // PID 2^22 + 1 is above Linux's pid_max ceiling (2^22): no such process.
        let stale = d.join(".out.txt.tmp-4194305-0");
        let other = d.join(".other.txt.tmp-4194305-0");
        std::fs::write(&stale, b"junk").unwrap();
        std::fs::write(&other, b"junk").unwrap();
        write_atomically(&d.join("out.txt"), |w| w.write_all(b"x")).unwrap();
        if Path::new("/proc/self").exists() {
            assert!(!stale.exists());
        }
        assert!(
            other.exists(),
            "only the target's own temporaries are swept"
        );
    }
}
