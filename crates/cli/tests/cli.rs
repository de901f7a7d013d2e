//! End-to-end tests of the `voxtau` binary: outputs, exit codes and one-line error messages.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn voxtau(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_voxtau"))
        .args(args)
        .output()
        .expect("the voxtau binary runs")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("voxtau-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failed run: exit status 2 and one line naming `must_mention`.
fn assert_bad_input(o: &Output, must_mention: &[&str]) {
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

#[test]
fn generate_writes_the_library_grid_and_info_describes_it() {
    let d = scratch("generate");
    let out = d.join("torus.vol");
    let o = voxtau(&[
        "-q",
        "generate",
        "--shape",
        "torus",
        "--res",
        "24",
        "--sigma",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(o.stdout.is_empty(), "quiet prints nothing");
    let grid = voxel_grid::io::read_vol(&out).unwrap();
    assert_eq!(grid, voxel_grid::generate::torus(24, 3.0).unwrap());
    let o = voxtau(&["info", out.to_str().unwrap()]);
    assert!(o.status.success());
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains("24 x 24 x 24"), "{text}");
    assert!(
        text.contains(&format!(
            "{} voxels with sigma_t > 0",
            grid.occupied_count()
        )),
        "{text}"
    );
    assert!(text.contains("memory"), "{text}");
}

#[test]
fn voxelize_writes_a_solid_grid_in_both_formats() {
    let d = scratch("voxelize");
    let obj = d.join("tetra.obj");
    std::fs::write(
        &obj,
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
    )
    .unwrap();
    for name in ["t.vol", "t.npy"] {
        let out = d.join(name);
        let o = voxtau(&[
            "voxelize",
            "--mesh",
            obj.to_str().unwrap(),
            "--res",
            "8",
            "--sigma",
            "2.5",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let grid = voxel_grid::io::read_grid(&out, None).unwrap();
        assert_eq!(grid.resolution(), [8, 8, 8]);
        assert_eq!(grid.occupied_sigma_range(), Some((2.5, 2.5)));
        // A tetrahedron fills 1/6 of its box; centres are sampled, so allow slack.
        let fill = grid.occupied_count() as f64 / 512.0;
        assert!((0.1..0.3).contains(&fill), "fill {fill}");
    }
}

fn write(d: &Path, name: &str, bytes: &[u8]) -> String {
    let p = d.join(name);
    std::fs::write(&p, bytes).unwrap();
    p.to_str().unwrap().to_owned()
}

#[test]
fn bad_inputs_exit_2_with_one_line_naming_the_file() {
    let d = scratch("bad");
    let out = d.join("out.vol");
    let out_s = out.to_str().unwrap();
    let voxelize = |mesh: &str| voxtau(&["voxelize", "--mesh", mesh, "--res", "8", "--out", out_s]);

    let nan = write(&d, "nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n");
    assert_bad_input(&voxelize(&nan), &["nan.obj", "non-finite"]);
    let empty = write(&d, "empty.obj", b"");
    assert_bad_input(&voxelize(&empty), &["empty.obj", "no triangles"]);
    let index = write(&d, "index.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n");
    assert_bad_input(&voxelize(&index), &["index.obj"]);
    let missing = d.join("missing.obj");
    assert_bad_input(&voxelize(missing.to_str().unwrap()), &["missing.obj"]);
    assert!(!out.exists(), "no output after a failed run");

    let short = write(&d, "short.vol", b"VOL\x03\x01\x00");
    assert_bad_input(&voxtau(&["info", &short]), &["short.vol", "truncated"]);
    let mut bytes = voxel_grid::io::vol_bytes(&voxel_grid::generate::sphere(4, 1.0).unwrap());
    bytes[4] = 3;
    let enc = write(&d, "enc.vol", &bytes);
    assert_bad_input(&voxtau(&["info", &enc]), &["enc.vol", "uint8"]);
    let mut bytes = voxel_grid::io::vol_bytes(&voxel_grid::generate::sphere(4, 1.0).unwrap());
    bytes[48..52].copy_from_slice(&(-2.0f32).to_le_bytes());
    let neg = write(&d, "neg.vol", &bytes);
    assert_bad_input(&voxtau(&["info", &neg]), &["neg.vol", "-2"]);

    let o = voxtau(&[
        "generate", "--shape", "cloud", "--res", "100000", "--out", out_s,
    ]);
    assert_bad_input(&o, &["limit"]);
    let o = voxtau(&[
        "generate",
        "--shape",
        "cloud",
        "--res",
        "4",
        "--out",
        d.join("x.txt").to_str().unwrap(),
    ]);
    assert_bad_input(&o, &["x.txt", ".vol"]);
    let o = voxtau(&[
        "generate", "--shape", "sphere", "--res", "4", "--sigma", "NaN", "--out", out_s,
    ]);
    assert_bad_input(&o, &["NaN"]);
}
