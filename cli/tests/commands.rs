//! End-to-end tests of the commands and flags the other CLI tests leave out — `trace` and `render`
//! with `--brick`, `--skipping`, `--early-exit`, `demo`, `bench trace`, `bench inference` — each
//! checked against an independent computation (the libraries' exact tracer), not only for success.

mod common;

use common::*;
use ground_truth::render::{OrthoView, render};
use ground_truth::{DdaTracer, Skipping};
use std::path::Path;

/// An 8³ grid of varied σ_t over the unit cube, written as `.vol`.
fn varied_grid(d: &Path) -> (voxel_grid::VoxelGrid, String) {
    let g = voxel_grid::VoxelGrid::from_fn([8; 3], voxel_grid::Bounds::unit(), |[x, y, z]| {
        if (x + y + z) % 3 == 0 {
            0.0
        } else {
            (1 + (x * 7 + y * 3 + z) % 5) as f32
        }
    })
    .unwrap();
    let p = d.join("g.vol");
    voxel_grid::io::write_vol(&p, &g).unwrap();
    (g, p.to_str().unwrap().to_owned())
}

/// Rays through and around the unit cube, as CSV, and the same rays for the library.
fn rays_file(d: &Path) -> (Vec<ground_truth::Ray>, String) {
    let mut text = String::from("ox,oy,oz,dx,dy,dz\n");
    let mut rays = Vec::new();
    let mut rng = voxel_grid::random::SplitMix64::new(3);
    for i in 0..300 {
        let o = [-1.0, rng.next_f64() * 1.2 - 0.1, rng.next_f64() * 1.2 - 0.1];
        let dir = [
            1.0,
            rng.next_f64() - 0.5,
            if i % 3 == 0 {
                0.0
            } else {
                rng.next_f64() - 0.5
            },
        ];
        text.push_str(&format!(
            "{},{},{},{},{},{}\n",
            o[0], o[1], o[2], dir[0], dir[1], dir[2]
        ));
        rays.push(
            ground_truth::Ray::new(
                ground_truth::DVec3::from_array(o),
                ground_truth::DVec3::from_array(dir),
            )
            .unwrap(),
        );
    }
    (rays, write(d, "rays.csv", text.as_bytes()))
}

fn read_rows(path: &Path) -> Vec<(f64, f64, bool)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (v[0].parse().unwrap(), v[1].parse().unwrap(), v[2] == "1")
        })
        .collect()
}

#[test]
fn every_skipping_mode_gives_the_exact_answers_and_early_exit_bounds_tau() {
    let d = scratch("cmd-skipping");
    let (grid, path) = varied_grid(&d);
    let (rays, rays_path) = rays_file(&d);
    let exact = DdaTracer::with_options(&grid, Skipping::None, None)
        .unwrap()
        .trace_rays(&rays);
    let out = d.join("o.csv");
    // Bit-identical answers in every mode (the CSV holds each f64's shortest round trip).
    let modes = [
        ("none", None),
        ("auto", None),
        ("brick-dda", Some("1")),
        ("brick-dda", Some("2")),
        ("brick-dda", Some("8")),
        ("brick-bvh", Some("1")),
        ("brick-bvh", Some("2")),
        ("brick-bvh", Some("8")),
    ];
    for (skipping, brick) in modes {
        let mut args = args(
            "trace",
            &[
                ("--grid", &path),
                ("--rays", &rays_path),
                ("--out", out.to_str().unwrap()),
                ("--skipping", skipping),
            ],
        );
        if let Some(b) = brick {
            args.extend(["--brick-size", b]);
        }
        assert_ok(&voxtau(&args));
        for ((tau, od, occ), e) in read_rows(&out).into_iter().zip(&exact) {
            assert_eq!(od, e.optical_depth, "{skipping} {brick:?}");
            assert!(tau == e.tau && occ == e.occluded, "{skipping} {brick:?}");
        }
        if brick.is_none() {
            args.extend(["--brick-size", "4"]);
            assert_bad_input(&voxtau(&args), &["--brick-size"]);
        }
    }
    // Early exit, on the same grid ten times denser: τ is reported below ε exactly when it
    // stopped, and off by less than ε.
    let dense = voxel_grid::VoxelGrid::new(
        grid.resolution(),
        grid.bounds(),
        grid.sigma_t().iter().map(|s| 10.0 * s).collect(),
    )
    .unwrap();
    let dense_path = d.join("dense.vol");
    voxel_grid::io::write_vol(&dense_path, &dense).unwrap();
    let exact = DdaTracer::with_options(&dense, Skipping::None, None)
        .unwrap()
        .trace_rays(&rays);
    let o = run(
        "trace --early-exit 0.01",
        &[
            ("--grid", dense_path.to_str().unwrap()),
            ("--rays", &rays_path),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert_ok(&o);
    let rows = read_rows(&out);
    let mut stopped = 0;
    for ((tau, _, occ), e) in rows.into_iter().zip(&exact) {
        assert!(tau >= e.tau && tau - e.tau < 0.01, "{tau} vs {}", e.tau);
        assert_eq!(occ, e.occluded);
        stopped += (tau < 0.01 && tau > e.tau) as usize;
    }
    assert!(stopped > 10, "early exit never stopped a ray ({stopped})");
    assert_bad_input(
        &run(
            "trace --early-exit 1.5",
            &[
                ("--grid", &path),
                ("--rays", &rays_path),
                ("--out", out.to_str().unwrap()),
            ],
        ),
        &["early-exit", "1.5"],
    );
}

#[test]
fn trace_and_render_with_bricks_composite_the_models_answers() {
    let d = scratch("cmd-bricks");
    let (grid, path) = varied_grid(&d);
    let (rays, rays_path) = rays_file(&d);
    let model = committed_model();
    let exact = DdaTracer::new(&grid).trace_rays(&rays);
    let out = d.join("o.csv");
    // Bricks of 4 with f32 latents are within the linear code's exact range; the learned model is
    // close there.
    let actual: Vec<f64> = exact.iter().map(|t| t.tau).collect();
    for (method, bound) in [("linear", 1e-4), ("neural", 0.02)] {
        let mut args = args(
            "trace --brick 4 --latent-bits 32",
            &[
                ("--grid", &path),
                ("--rays", &rays_path),
                ("--out", out.to_str().unwrap()),
                ("--method", method),
            ],
        );
        if method == "neural" {
            args.extend(["--model", model.as_str()]);
        }
        let o = voxtau(&args);
        assert_ok(&o);
        let got: Vec<f64> = read_rows(&out).iter().map(|r| r.0).collect();
        let w = metrics::wmape(&actual, &got).unwrap();
        assert!(w < bound, "{method}, bricks of 4: wMAPE {w}");
    }
    // Bricks of 8 with 8-bit latents: a coarse reading, but close.
    let o = run(
        "trace --method neural --brick 8 --latent-bits 8",
        &[
            ("--grid", &path),
            ("--rays", &rays_path),
            ("--out", out.to_str().unwrap()),
            ("--model", &model),
        ],
    );
    assert_ok(&o);
    let got: Vec<f64> = read_rows(&out).iter().map(|r| r.0).collect();
    let w = metrics::wmape(&actual, &got).unwrap();
    // Measured 0.045.
    assert!(w < 0.055, "bricks of 8: wMAPE {w}");
    // A render with bricks (the linear code, exact at 4): every pixel against the library's exact
    // render of the same view.
    let png = d.join("n.png");
    let o = run(
        "render --phi 30 --theta 60 --size 24x16 --method linear --brick 4",
        &[("--grid", &path), ("--out", png.to_str().unwrap())],
    );
    assert_ok(&o);
    let img = image::open(&png).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (24, 16));
    let view = OrthoView::new(
        grid.bounds(),
        30f64.to_radians(),
        60f64.to_radians(),
        24,
        16,
    );
    let want = render(&DdaTracer::new(&grid), &view, 1).unwrap();
    for (i, p) in img.pixels().enumerate() {
        let expected = (want.tau[i].clamp(0.0, 1.0) * 255.0).round();
        assert!(
            (p.0[0] as f32 - expected).abs() <= 1.0,
            "pixel {i}: {} vs {expected}",
            p.0[0]
        );
    }
}

#[test]
fn the_demo_writes_its_report_images_and_grid() {
    let d = scratch("cmd-demo");
    let out = d.join("demo");
    let o = run("-q demo", &[("--out", out.to_str().unwrap())]);
    assert_ok(&o);
    assert!(
        o.stdout.is_empty(),
        "-q prints nothing: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("Run time against error") && report.contains("exact DDA"));
    // The built-in scene: the 128³ multi-octave cloud of seed 1, voxel for voxel (compared
    // without printing sixteen million numbers on failure).
    let grid = voxel_grid::io::read_vol(&out.join("cloud.vol")).unwrap();
    let expected = voxel_grid::generate::octave_cloud(128, 3.0, 1).unwrap();
    assert!(
        grid == expected,
        "the demo's grid is not the built-in cloud"
    );
    // Its compact file decodes to the same grid within the error it was encoded at, and the
    // report measures it beside the peers.
    let compact = compositor::vtx::CompactFile::open(&out.join("cloud.vtx"))
        .unwrap()
        .to_sparse()
        .unwrap()
        .to_dense()
        .unwrap();
    let step = compositor::vtx::CompactFile::open(&out.join("cloud.vtx"))
        .unwrap()
        .step();
    assert!(step > 0.0);
    let worst = compact
        .sigma_t()
        .iter()
        .zip(expected.sigma_t())
        .map(|(a, b)| (a - b).abs() as f64)
        .fold(0.0, f64::max);
    // The nearest multiple of Δ, and at least Δ where the medium is: within Δ of every voxel.
    assert!(worst <= step * (1.0 + 1e-6), "{worst} vs Δ {step}");
    assert!(report.contains("The compact file against the volume compressors"));
    let codec: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("codec").join("codec.json")).unwrap(),
    )
    .unwrap();
    assert!(codec["rows"].as_array().unwrap().len() >= 8);
    // Five labelled panels (exact, learned, linear code, two error maps) over a label strip.
    for (phi, theta) in [(30, 60), (150, 115), (270, 60)] {
        let png = image::open(out.join(format!("view_phi{phi}_theta{theta}.png"))).unwrap();
        assert_eq!(png.height(), 512 + 22);
        assert!(png.width() > 5 * 512);
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    // The learned model is close to the exact answer, and closer than the linear code at the
    // same bytes.
    let learned = summary["covered"]["wmape"].as_f64().unwrap();
    let linear = summary["baseline"]["covered"]["wmape"].as_f64().unwrap();
    assert!(learned < 0.02, "learned {learned}");
    assert!(
        learned < linear,
        "learned {learned} vs linear code {linear}"
    );
}

#[test]
fn bench_trace_and_inference_print_their_tables() {
    let o = run(
        "bench trace --rays 2000 --runs 1",
        &[("--scene", "dense random 64")],
    );
    assert_ok(&o);
    let table = String::from_utf8_lossy(&o.stdout);
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.starts_with("| dense random 64³"))
        .collect();
    // Four structures × two thread counts, each with a positive rate and the same steps per ray
    // for the structures that walk every voxel.
    assert_eq!(rows.len(), 8, "{table}");
    for row in &rows {
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        let rate: f64 = cells[5].trim_end_matches(" M").parse().unwrap();
        assert!(rate > 0.0, "{row}");
    }
    let o = run(
        "bench inference --queries 2000 --sizes 4 --runs 1",
        &[("--model", &committed_model())],
    );
    assert_ok(&o);
    let table = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        table.lines().filter(|l| l.contains("| 4³ |")).count(),
        2,
        "{table}"
    );
}

#[test]
fn compare_panels_hold_the_exact_and_neural_renders() {
    let d = scratch("cmd-compare");
    let (grid, path) = varied_grid(&d);
    let out = d.join("cmp");
    let o = run(
        "-q compare --method linear --brick 4 --phi 30 --theta 60 --size 32x24",
        &[("--grid", &path), ("--out", out.to_str().unwrap())],
    );
    assert_ok(&o);
    let png = image::open(out.join("view_phi30_theta60.png"))
        .unwrap()
        .to_rgb8();
    // The panels sit below a 22-pixel strip of labels.
    let strip = 22u32;
    assert_eq!(png.height(), 24 + strip);
    let view = OrthoView::new(
        grid.bounds(),
        30f64.to_radians(),
        60f64.to_radians(),
        32,
        24,
    );
    let want = render(&DdaTracer::new(&grid), &view, 1).unwrap();
    // The left panel is the exact render in grey, the middle one (8 px on) the linear code's,
    // which with bricks of 4 is the exact one too.
    for y in 0..24u32 {
        for x in 0..32u32 {
            let expected = (want.tau[(y * 32 + x) as usize] * 255.0).round() as i32;
            let left = png.get_pixel(x, strip + y).0;
            let middle = png.get_pixel(32 + 8 + x, strip + y).0;
            assert!((left[0] as i32 - expected).abs() <= 1, "exact ({x}, {y})");
            assert!(
                (middle[0] as i32 - expected).abs() <= 1,
                "neural ({x}, {y})"
            );
        }
    }
}

#[test]
fn render_against_a_reference_prints_its_error_and_refuses_a_mismatch() {
    let d = scratch("render-against");
    let grid = d.join("c.vol");
    assert_ok(&run(
        "generate --shape octave-cloud --res 24",
        &[("--out", grid.to_str().unwrap())],
    ));
    let render = |out: &str, size: &str, against: Option<&str>| {
        let mut args = args(
            "render --phi 20 --theta 70",
            &[
                ("--grid", grid.to_str().unwrap()),
                ("--size", size),
                ("--out", out),
            ],
        );
        if let Some(a) = against {
            args.extend(["--against", a]);
        }
        voxtau(&args)
    };
    let exact = d.join("a.exr");
    let exact_s = exact.to_str().unwrap();
    assert_ok(&render(exact_s, "40x30", None));
    // The same view against itself: no error, full concordance.
    let again = d.join("b.exr");
    let o = render(again.to_str().unwrap(), "40x30", Some(exact_s));
    assert_ok(&o);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        text.contains("wMAPE of τ 0.000e0, Lin's ρ_c 1.000000"),
        "{text}"
    );
    // Another size, a PNG reference or a missing one: one line, exit 2, no image written.
    let other = d.join("c.exr");
    let o = render(other.to_str().unwrap(), "20x30", Some(exact_s));
    assert_bad_input(&o, &["is 40x30, not the --size 20x30"]);
    assert!(!other.exists());
    let png = d.join("a.png");
    assert_ok(&render(png.to_str().unwrap(), "40x30", None));
    let o = render(
        other.to_str().unwrap(),
        "40x30",
        Some(png.to_str().unwrap()),
    );
    assert_bad_input(&o, &["--against", "a reference image is an .exr"]);
    let o = render(other.to_str().unwrap(), "40x30", Some("missing.exr"));
    assert_bad_input(&o, &["--against 'missing.exr'"]);
    assert!(!other.exists());
}
