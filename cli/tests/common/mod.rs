//! Helpers of the CLI's end-to-end tests: running the binary, scratch folders, assertions.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs `voxtau` with `args`.
pub fn voxtau(args: &[&str]) -> Output {
    voxtau_with(args, &[])
}

/// Runs `voxtau` with the words of `words` (the subcommand and the flags and values the test
/// writes out; never a path, which may hold spaces), then each `(flag, value)` of `values`.
pub fn run(words: &str, values: &[(&str, &str)]) -> Output {
    voxtau(&args(words, values))
}

/// The arguments [`run`] passes: the words of `words`, then each `(flag, value)` of `values`.
pub fn args<'a>(words: &'a str, values: &[(&'a str, &'a str)]) -> Vec<&'a str> {
    let mut args: Vec<&str> = words.split_whitespace().collect();
    for &(flag, value) in values {
        args.extend([flag, value]);
    }
    args
}

/// Runs `voxtau` with `args` and extra environment variables.
pub fn voxtau_with(args: &[&str], env: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_voxtau"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("the voxtau binary runs")
}

/// A fresh folder for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxtau-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failed run: exit status 2 and one line naming `must_mention`.
pub fn assert_bad_input(o: &Output, must_mention: &[&str]) {
    assert_eq!(o.status.code(), Some(2), "stderr: {}", stderr(o));
    let err = stderr(o);
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "one line expected: {err}"
    );
    for m in must_mention {
        assert!(err.contains(m), "{err:?} should mention {m:?}");
    }
}

/// A successful run.
pub fn assert_ok(o: &Output) {
    assert_eq!(o.status.code(), Some(0), "stderr: {}", stderr(o));
}

pub fn write(d: &Path, name: &str, bytes: &[u8]) -> String {
    let p = d.join(name);
    std::fs::write(&p, bytes).unwrap();
    p.to_str().unwrap().to_owned()
}

/// A homogeneous unit cube of σ_t = 2 in a .vol file.
pub fn cube_grid(d: &Path) -> String {
    let g = voxel_grid::VoxelGrid::filled([4, 4, 4], voxel_grid::Bounds::unit(), 2.0).unwrap();
    let p = d.join("cube.vol");
    voxel_grid::io::write_vol(&p, &g).unwrap();
    p.to_str().unwrap().to_owned()
}

/// The committed model of the shipped default config.
pub fn committed_model() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/cube.safetensors")
        .to_str()
        .unwrap()
        .to_owned()
}

/// `tau,optical_depth,occluded` rows of a trace output.
pub fn read_results(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect()
}
