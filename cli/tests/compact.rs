//! End-to-end tests of `.vtx` files: `encode` writes one every grid command reads (with the same
//! answers as the grid it came from, for a lossless file), and damaged files exit 2 with one line.

mod common;

use common::*;
use std::path::Path;

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A cloud and mesh-like grid (a palette of two values, empty bricks, a constant block) in a `.vol`.
fn mixed_grid(d: &Path) -> std::path::PathBuf {
    let cloud = voxel_grid::generate::cloud(40, 6.0, 9).unwrap();
    let g = voxel_grid::VoxelGrid::from_fn([40, 40, 40], cloud.bounds(), |[x, y, z]| {
        if z >= 32 && y < 16 {
            2.0
        } else {
            cloud.sigma_t()[(z * 40 + y) * 40 + x]
        }
    })
    .unwrap();
    let p = d.join("mixed.vol");
    voxel_grid::io::write_vol(&p, &g).unwrap();
    p
}

fn rays_csv(d: &Path) -> String {
    let mut text = String::from("ox,oy,oz,dx,dy,dz\n");
    for k in 0..200 {
        let t = k as f64 * 0.173;
        text += &format!(
            "-0.5,{},{},1,{},{}\n",
            0.5 + 0.45 * t.sin(),
            0.5 + 0.45 * (1.3 * t).cos(),
            0.3 * t.cos(),
            0.2 * (0.7 * t).sin()
        );
    }
    write(d, "rays.csv", text.as_bytes())
}

#[test]
fn a_lossless_file_answers_every_grid_command_as_its_grid_does() {
    let d = scratch("vtx-commands");
    let vol = mixed_grid(&d);
    let vtx = d.join("mixed.vtx");
    let json = d.join("report.json");
    let o = run(
        "encode --lossless",
        &[
            ("--grid", path(&vol)),
            ("--out", path(&vtx)),
            ("--json", path(&json)),
        ],
    );
    assert_ok(&o);
    let file_len = std::fs::metadata(&vtx).unwrap().len();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["bytes"].as_u64(), Some(file_len), "{report}");
    assert!(file_len < std::fs::metadata(&vol).unwrap().len() / 4);

    let o = voxtau(&["info", path(&vtx)]);
    assert_ok(&o);
    let text = String::from_utf8(o.stdout).unwrap();
    let grid = voxel_grid::io::read_vol(&vol).unwrap();
    assert!(
        text.contains(&format!("{file_len} bytes on disk")),
        "{text}"
    );
    assert!(
        text.contains(&format!(
            "{} voxels with sigma_t > 0",
            grid.occupied_count()
        )),
        "{text}"
    );

    // trace: the same CSV, whatever the cache's size.
    let rays = rays_csv(&d);
    let trace = |grid: &Path, out: &str, extra: &[&str]| {
        let out = d.join(out);
        let mut args = args(
            "trace",
            &[
                ("--grid", path(grid)),
                ("--rays", &rays),
                ("--out", path(&out)),
            ],
        );
        args.extend(extra);
        assert_ok(&voxtau(&args));
        std::fs::read_to_string(out).unwrap()
    };
    let want = trace(&vol, "vol.csv", &[]);
    assert_eq!(trace(&vtx, "vtx.csv", &[]), want);
    assert_eq!(trace(&vtx, "small.csv", &["--cache-bytes", "920000"]), want);

    // render: the same image.
    let render = |grid: &Path, out: &str| {
        let out = d.join(out);
        assert_ok(&run(
            "render --phi 30 --theta 60 --size 48x40",
            &[("--grid", path(grid)), ("--out", path(&out))],
        ));
        std::fs::read(out).unwrap()
    };
    assert_eq!(render(&vtx, "vtx.png"), render(&vol, "vol.png"));

    // convert: back to the very .vol.
    let back = d.join("back.vol");
    assert_ok(&voxtau(&["convert", path(&vtx), path(&back)]));
    assert_eq!(std::fs::read(&back).unwrap(), std::fs::read(&vol).unwrap());

    // export mitsuba: the grid beside the scene is the grid.
    let scene = d.join("scene.xml");
    assert_ok(&run(
        "export mitsuba",
        &[("--grid", path(&vtx)), ("--out", path(&scene))],
    ));
    assert_eq!(
        voxel_grid::io::read_vol(&d.join("scene.vol")).unwrap(),
        grid,
        "the exported grid"
    );

    // compare: the exact renders come from the file, and match the .vol's.
    for (name, g) in [("cmp-vtx", &vtx), ("cmp-vol", &vol)] {
        assert_ok(&run(
            "compare --phi 30 --theta 60 --size 32x32 --method linear",
            &[("--grid", path(g)), ("--out", path(&d.join(name)))],
        ));
    }
    let exr = "view_phi30_theta60_exact.exr";
    let exr = |dir: &str| std::fs::read(d.join(dir).join(exr)).unwrap();
    assert_eq!(exr("cmp-vtx"), exr("cmp-vol"));
}

#[test]
fn the_rate_controls_write_files_within_their_targets() {
    let d = scratch("vtx-rates");
    let vol = d.join("cloud.vol");
    voxel_grid::io::write_vol(
        &vol,
        &voxel_grid::generate::octave_cloud(48, 3.0, 2).unwrap(),
    )
    .unwrap();
    let grid = voxel_grid::io::read_vol(&vol).unwrap();
    let lossless = d.join("lossless.vtx");
    assert_ok(&run(
        "encode --lossless",
        &[("--grid", path(&vol)), ("--out", path(&lossless))],
    ));
    let lossless_len = std::fs::metadata(&lossless).unwrap().len();
    let budget = lossless_len / 3;
    let small = d.join("small.vtx");
    assert_ok(&run(
        "encode",
        &[
            ("--grid", path(&vol)),
            ("--out", path(&small)),
            ("--max-bytes", &budget.to_string()),
        ],
    ));
    let len = std::fs::metadata(&small).unwrap().len();
    assert!(
        len <= budget && len > budget / 2,
        "{len} bytes for a budget of {budget}"
    );
    // The τ error of --max-error, measured here on rays the encoder never saw.
    let target = 0.002;
    let lossy = d.join("lossy.vtx");
    assert_ok(&run(
        "encode",
        &[
            ("--grid", path(&vol)),
            ("--out", path(&lossy)),
            ("--max-error", &target.to_string()),
        ],
    ));
    let decoded = d.join("lossy.vol");
    assert_ok(&voxtau(&["convert", path(&lossy), path(&decoded)]));
    let decoded = voxel_grid::io::read_vol(&decoded).unwrap();
    let view = ground_truth::render::OrthoView::new(grid.bounds(), 0.4, 1.1, 96, 96);
    let rays = ground_truth::render::view_rays(&view, 1);
    let want = ground_truth::DdaTracer::new(&grid).trace_rays(&rays);
    let got = ground_truth::DdaTracer::new(&decoded).trace_rays(&rays);
    let (a, f): (Vec<f64>, Vec<f64>) = want
        .iter()
        .zip(&got)
        .filter(|(w, _)| w.occluded)
        .map(|(w, g)| (w.tau, g.tau))
        .unzip();
    let error = metrics::wmape(&a, &f).unwrap();
    assert!(
        error > 0.0 && error < 2.0 * target,
        "wMAPE {error} for a target of {target}"
    );
}

/// Bytes `at..at + 4` of a little-endian u32.
fn put_u32(bytes: &mut [u8], at: usize, v: u32) {
    bytes[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn damaged_files_and_bad_options_exit_2_with_one_line() {
    let d = scratch("vtx-bad");
    let vol = mixed_grid(&d);
    let vtx = d.join("good.vtx");
    assert_ok(&run(
        "encode --lossless",
        &[("--grid", path(&vol)), ("--out", path(&vtx))],
    ));
    let good = std::fs::read(&vtx).unwrap();
    let rays = rays_csv(&d);
    let out = d.join("out.csv");
    let check = |name: &str, bytes: &[u8], mention: &str| {
        let p = write(&d, name, bytes);
        assert_bad_input(&voxtau(&["info", &p]), &[name, mention]);
        assert_bad_input(
            &run(
                "trace",
                &[("--grid", &p), ("--rays", &rays), ("--out", path(&out))],
            ),
            &[name, mention],
        );
        assert!(!out.exists(), "{name}: no output after a failed run");
    };
    check("truncated.vtx", &good[..good.len() - 7], "truncated");
    check("header.vtx", &good[..60], "header");
    let mut flipped = good.clone();
    let last = flipped.len() - 20;
    flipped[last] ^= 0x10;
    check("flipped.vtx", &flipped, "checksum");
    let mut version = good.clone();
    version[8] = 9;
    check("version.vtx", &version, "version 9");
    let mut header = good.clone();
    header[40] ^= 1;
    check("crc.vtx", &header, "checksum");
    // A decoder this build lacks, with the header's checksum made right again.
    let mut decoder = good.clone();
    decoder[88] = 3;
    decoder[96] = 0xab;
    compositor::vtx::file::reseal(&mut decoder);
    check("decoder.vtx", &decoder, "decoder");
    let mut not = good.clone();
    put_u32(&mut not, 0, 0x1234_5678);
    check("magic.vtx", &not, "not a .vtx");

    // Options.
    let new = d.join("new.vtx");
    let encode = |extra: &[&str]| {
        let mut args = args("encode", &[("--grid", path(&vol)), ("--out", path(&new))]);
        args.extend(extra);
        voxtau(&args)
    };
    assert_bad_input(
        &encode(&["--max-bytes", "100"]),
        &["--max-bytes 100", "smallest"],
    );
    assert_bad_input(&encode(&["--max-error", "-1"]), &["--max-error"]);
    assert_bad_input(
        &encode(&["--lossless", "--max-error", "0.1"]),
        &["--max-error"],
    );
    assert_bad_input(&encode(&[]), &["--lossless"]);
    assert!(!new.exists(), "no output after a failed encode");
    assert_bad_input(
        &run(
            "encode --lossless",
            &[("--grid", path(&vtx)), ("--out", path(&vtx))],
        ),
        &["good.vtx"],
    );
    assert_eq!(std::fs::read(&vtx).unwrap(), good, "the input is untouched");
    assert_bad_input(
        &run(
            "encode --lossless",
            &[("--grid", path(&vol)), ("--out", path(&d.join("x.vol")))],
        ),
        &["x.vol", ".vtx"],
    );
    assert_bad_input(
        &run(
            "trace --cache-bytes 1M",
            &[
                ("--grid", path(&vol)),
                ("--rays", &rays),
                ("--out", path(&out)),
            ],
        ),
        &["--cache-bytes", "mixed.vol"],
    );
    assert_bad_input(
        &run(
            "trace --cache-bytes 10",
            &[
                ("--grid", path(&vtx)),
                ("--rays", &rays),
                ("--out", path(&out)),
            ],
        ),
        &["cache"],
    );
}

/// `voxtau bench codec` of `vol` into `out` (24² rays a view, one error target) with `env`, and
/// the report it writes.
fn bench_codec(vol: &Path, out: &Path, env: &[(&str, &str)]) -> serde_json::Value {
    let o = voxtau_with(
        &[
            "-q",
            "bench",
            "codec",
            "--grid",
            path(vol),
            "--out",
            path(out),
            "--view",
            "24",
            "--max-error",
            "0.01",
        ],
        env,
    );
    assert_ok(&o);
    serde_json::from_slice(&std::fs::read(out.join("codec.json")).unwrap()).unwrap()
}

#[test]
fn bench_codec_measures_the_files_it_writes_and_skips_missing_tools() {
    let d = scratch("vtx-bench-codec");
    let vol = mixed_grid(&d);
    let out = d.join("codec");
    // No external tool on the PATH: the peers are skipped with what to install.
    let empty = d.join("no-tools");
    std::fs::create_dir_all(&empty).unwrap();
    let report = bench_codec(&vol, &out, &[("PATH", path(&empty))]);
    let rows = report["rows"].as_array().unwrap();
    let row = |tool: &str, setting: &str| {
        rows.iter()
            .find(|r| r["tool"] == tool && r["setting"].as_str().unwrap().starts_with(setting))
            .unwrap_or_else(|| panic!("no row {tool} {setting}"))
    };
    // The dense file: a 48-byte header and 4 bytes a voxel.
    assert_eq!(row("dense .vol", "f32")["bytes"], 48 + 4 * 40 * 40 * 40);
    // Each voxtau row is the size of a file on disk that decodes to what the row says.
    let lossless = row("voxtau .vtx", "--lossless");
    assert_eq!(lossless["exact"], true);
    let files: Vec<u64> = std::fs::read_dir(out.join("files"))
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .collect();
    assert!(files.contains(&lossless["bytes"].as_u64().unwrap()));
    let lossy = row("voxtau .vtx", "--max-error 0.01");
    assert!(lossy["bytes"].as_u64() < lossless["bytes"].as_u64());
    let wmape = lossy["scores"]["wmape"].as_f64().unwrap();
    assert!(wmape > 0.0 && wmape < 0.02, "{wmape}");
    // The learned decoder and the file at its bytes, side by side.
    assert_eq!(row("learned brick decoder", "dense/25")["file"], false);
    row("voxtau .vtx", "--max-bytes");
    let notes = report["notes"].as_array().unwrap();
    for tool in ["xz", "zstd", "NanoVDB fp4", "ZFP", "SZ3"] {
        assert!(
            notes.iter().any(|n| {
                let n = n.as_str().unwrap();
                n.starts_with(tool) && n.contains("apt-get install")
            }),
            "{tool}: {notes:?}"
        );
    }
    for f in ["codec.md", "codec.png", "codec.svg"] {
        assert!(out.join(f).metadata().unwrap().len() > 100, "{f}");
    }
}

/// Whether `program` runs here (the peers are optional: not installed, their test has nothing to
/// check).
fn installed(program: &str, probe: &[&str]) -> bool {
    std::process::Command::new(program)
        .args(probe)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn bench_codec_traces_what_zfp_and_sz3_decode_back() {
    let d = scratch("vtx-bench-codec-peers");
    let probe = d.join("probe.f32");
    std::fs::write(&probe, [0u8; 4]).unwrap();
    let packed = d.join("probe.zfp");
    let zfp = installed(
        "zfp",
        &[
            "-q",
            "-f",
            "-1",
            "1",
            "-a",
            "0.1",
            "-i",
            path(&probe),
            "-z",
            path(&packed),
        ],
    );
    let sz3 = installed("python3", &["-c", "import pysz"]);
    if !zfp && !sz3 {
        eprintln!("neither zfp nor pysz is installed: nothing to check");
        return;
    }
    let vol = mixed_grid(&d);
    let out = d.join("codec");
    let report = bench_codec(&vol, &out, &[]);
    let rows = report["rows"].as_array().unwrap();
    let sizes: Vec<u64> = std::fs::read_dir(out.join("files"))
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .collect();
    for (tool, present) in [("ZFP", zfp), ("SZ3", sz3)] {
        if !present {
            continue;
        }
        let ours: Vec<&serde_json::Value> = rows.iter().filter(|r| r["tool"] == tool).collect();
        assert_eq!(ours.len(), 6, "{tool}: {rows:?}");
        let wmape = |r: &serde_json::Value| r["scores"]["wmape"].as_f64().unwrap();
        for r in &ours {
            // Each row is a file on disk, and the file at its bytes is measured beside it.
            assert!(sizes.contains(&r["bytes"].as_u64().unwrap()), "{tool}: {r}");
            assert!(rows.iter().any(|v| {
                v["tool"] == "voxtau .vtx"
                    && v["setting"]
                        .as_str()
                        .unwrap()
                        .ends_with(&format!("{tool} {})", r["setting"].as_str().unwrap()))
            }));
        }
        // Bounds from a tenth of the largest σ_t down to 0.0003 of it: the loosest file is the
        // smallest, and the tightest is within 0.0003·σ_max per voxel, which over at most 40·√3
        // voxels of σ_t ≤ 6 keeps τ within a few parts in a thousand.
        let (loose, tight) = (ours[0], ours[5]);
        assert!(loose["bytes"].as_u64() < tight["bytes"].as_u64(), "{tool}");
        assert!(wmape(tight) < 5e-3, "{tool}: {}", wmape(tight));
        assert!(wmape(loose) > wmape(tight), "{tool}");
    }
}
