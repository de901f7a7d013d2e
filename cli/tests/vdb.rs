//! OpenVDB files through the commands: a `.vdb` written by OpenVDB traces and renders with the
//! answers of the grid OpenVDB itself read from it, `convert` moves grids between formats, and
//! every misuse is a one-line error that writes nothing.

mod common;

use common::*;
use ground_truth::{DdaTracer, Skipping, ThroughputEstimator};
use std::path::{Path, PathBuf};
use voxel_grid::{Bounds, VoxelGrid};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../voxel-grid/tests/data/vdb")
        .join(name)
}

/// Grid `name` of fixture `file` as OpenVDB read it (the fixture's `.json`), built without
/// voxtau's reader.
fn openvdb_grid(file: &str, name: &str) -> VoxelGrid {
    let text = std::fs::read_to_string(fixture(&format!("{file}.json"))).unwrap();
    let e = &serde_json::from_str::<serde_json::Value>(&text).unwrap()[name];
    let c = |v: &serde_json::Value| -> [i64; 3] { std::array::from_fn(|i| v[i].as_i64().unwrap()) };
    let w = |v: &serde_json::Value| -> voxel_grid::DVec3 {
        voxel_grid::DVec3::from_array(std::array::from_fn(|i| v[i].as_f64().unwrap()))
    };
    let (lo, hi) = (c(&e["index_min"]), c(&e["index_max"]));
    let res = [0, 1, 2].map(|i| (hi[i] - lo[i] + 1) as usize);
    let bg = e["background"].as_f64().unwrap() as f32;
    let mut sigma = vec![bg; res.iter().product()];
    for item in e["values"].as_array().unwrap() {
        let (a, b, v) = (c(&item[0]), c(&item[1]), item[2].as_f64().unwrap() as f32);
        for z in a[2].max(lo[2])..=b[2].min(hi[2]) {
            for y in a[1].max(lo[1])..=b[1].min(hi[1]) {
                for x in a[0].max(lo[0])..=b[0].min(hi[0]) {
                    let i = ((z - lo[2]) as usize * res[1] + (y - lo[1]) as usize) * res[0]
                        + (x - lo[0]) as usize;
                    sigma[i] = v;
                }
            }
        }
    }
    let bounds = Bounds::new(w(&e["world_min"]), w(&e["world_max"])).unwrap();
    VoxelGrid::new(res, bounds, sigma).unwrap()
}

/// Bounds as a `.vol` header (f32) holds them.
fn in_f32(b: Bounds) -> Bounds {
    Bounds::new(b.min().as_vec3(), b.max().as_vec3()).unwrap()
}

/// Rays from outside `bounds` towards random points inside it, as CSV, and for the library.
fn rays_through(d: &Path, bounds: Bounds) -> (Vec<ground_truth::Ray>, String) {
    let mut rng = voxel_grid::random::SplitMix64::new(9);
    let (lo, ext) = (bounds.min(), bounds.extent());
    let mut text = String::from("ox,oy,oz,dx,dy,dz\n");
    let mut rays = Vec::new();
    for _ in 0..400 {
        let target =
            lo + ext * ground_truth::DVec3::new(rng.next_f64(), rng.next_f64(), rng.next_f64());
        let dir = ground_truth::DVec3::new(
            rng.next_f64() - 0.5,
            rng.next_f64() - 0.5,
            rng.next_f64() - 0.5,
        )
        .normalize();
        let origin = target - dir * 4.0 * ext.length();
        text.push_str(&format!(
            "{},{},{},{},{},{}\n",
            origin.x, origin.y, origin.z, dir.x, dir.y, dir.z
        ));
        rays.push(ground_truth::Ray::new(origin, dir).unwrap());
    }
    (rays, write(d, "rays.csv", text.as_bytes()))
}

#[test]
fn a_vdb_written_by_openvdb_traces_as_the_grid_openvdb_reads() {
    let d = scratch("vdb-trace");
    for (file, name) in [
        ("translated", None),
        ("several", Some("smoke")),
        ("half", None),
    ] {
        let grid = openvdb_grid(file, name.unwrap_or("density"));
        let (rays, rays_csv) = rays_through(&d, grid.bounds());
        let out = d.join("out.csv");
        let path = fixture(&format!("{file}.vdb"));
        let mut args = args(
            "trace",
            &[("--grid", path.to_str().unwrap()), ("--rays", &rays_csv)],
        );
        args.extend(["--out", out.to_str().unwrap()]);
        if let Some(n) = name {
            args.extend(["--vdb-grid", n]);
        }
        assert_ok(&voxtau(&args));
        let want = DdaTracer::with_options(&grid, Skipping::None, None)
            .unwrap()
            .trace(&rays)
            .unwrap();
        let text = std::fs::read_to_string(&out).unwrap();
        let rows: Vec<&str> = text.lines().skip(1).collect();
        assert_eq!(rows.len(), rays.len());
        let mut occluded = 0;
        for (row, w) in rows.iter().zip(&want) {
            let v: Vec<&str> = row.split(',').collect();
            let tau: f64 = v[0].parse().unwrap();
            assert!((tau - w.tau).abs() <= 1e-9, "{file}: {row} vs {w:?}");
            assert_eq!(v[2] == "1", w.occluded, "{file}: {row}");
            occluded += w.occluded as usize;
        }
        assert!(occluded > 50, "{file}: rays should cross the grid");
        let png = d.join("view.png");
        assert_ok(&run(
            "render --phi 30 --theta 60 --size 32x32",
            &[
                ("--grid", path.to_str().unwrap()),
                ("--out", png.to_str().unwrap()),
            ],
        ));
    }
}

#[test]
fn convert_moves_grids_between_formats_and_refuses_what_it_cannot_write() {
    let d = scratch("vdb-convert");
    let vol = d.join("t.vol");
    let vdb = d.join("t.vdb");
    let back = d.join("back.npy");
    let source = fixture("translated.vdb");
    for (a, b) in [(&source, &vol), (&vol, &vdb), (&vdb, &back)] {
        assert_ok(&voxtau(&[
            "convert",
            a.to_str().unwrap(),
            b.to_str().unwrap(),
        ]));
    }
    let want = openvdb_grid("translated", "density");
    let got = voxel_grid::io::read_vol(&vol).unwrap();
    assert_eq!(got.sigma_t(), want.sigma_t());
    assert_eq!(got.bounds(), in_f32(want.bounds()));
    let again = voxel_grid::io::read_npy(&back, Bounds::unit()).unwrap();
    assert_eq!(again.sigma_t(), want.sigma_t());
    // Misuse: one line, exit 2, nothing written.
    let stretched = d.join("stretched.vol");
    let g = VoxelGrid::new(
        [2, 2, 2],
        Bounds::new(voxel_grid::Vec3::ZERO, voxel_grid::Vec3::new(1.0, 1.0, 3.0)).unwrap(),
        vec![1.0; 8],
    )
    .unwrap();
    voxel_grid::io::write_vol(&stretched, &g).unwrap();
    let out = d.join("never.vdb");
    let o = out.to_str().unwrap();
    assert_bad_input(
        &voxtau(&["convert", stretched.to_str().unwrap(), o]),
        &["not cubes"],
    );
    let cut = write(&d, "cut.vdb", &std::fs::read(&source).unwrap()[..3000]);
    assert_bad_input(&voxtau(&["convert", &cut, o]), &["cut.vdb", "OpenVDB"]);
    let src = source.to_str().unwrap();
    assert_bad_input(
        &voxtau(&["convert", src, o, "--vdb-grid", "temperature"]),
        &["no grid named 'temperature'", "density"],
    );
    assert_bad_input(
        &voxtau(&["convert", src, o, "--bounds", "0,0,0,1,1,1"]),
        &["--bounds"],
    );
    assert_bad_input(
        &voxtau(&["convert", vol.to_str().unwrap(), o, "--vdb-grid", "density"]),
        &["--vdb-grid", ".vol"],
    );
    assert_bad_input(&voxtau(&["convert", src, src]), &["translated.vdb"]);
    assert!(!out.exists());
    assert_eq!(
        std::fs::read(&source).unwrap(),
        std::fs::read(fixture("translated.vdb")).unwrap()
    );
    for bad in ["rotated.vdb", "vector.vdb"] {
        let p = fixture(bad);
        assert_bad_input(&voxtau(&["info", p.to_str().unwrap()]), &[bad]);
    }
}

#[test]
fn export_mitsuba_writes_the_scene_and_its_grid_and_refuses_bad_flags() {
    let d = scratch("export-mitsuba");
    let source = fixture("translated.vdb");
    let src = source.to_str().unwrap();
    let scene = d.join("scene.xml");
    let s = scene.to_str().unwrap();
    assert_ok(&run("export mitsuba", &[("--grid", src), ("--out", s)]));
    let xml = std::fs::read_to_string(&scene).unwrap();
    for part in [
        r#"type="heterogeneous""#,
        r#"<string name="filename" value="scene.vol"/>"#,
        r#"<string name="filter_type" value="nearest"/>"#,
        r#"type="orthographic""#,
        r#"type="directional""#,
        r#"<integer name="width" value="512"/>"#,
    ] {
        assert!(xml.contains(part), "{part} missing from {xml}");
    }
    // The grid beside the scene is the grid OpenVDB reads from the fixture.
    let written = voxel_grid::io::read_vol(&d.join("scene.vol")).unwrap();
    let want = openvdb_grid("translated", "density");
    assert_eq!(written.sigma_t(), want.sigma_t());
    assert_eq!(written.bounds(), in_f32(want.bounds()));
    let other = d.join("other.xml");
    let o = other.to_str().unwrap();
    for (flags, mention) in [
        (&["--albedo", "1.5"][..], "--albedo"),
        (&["--size", "0x3"], "image size"),
        (&["--spp", "0"], "--spp"),
        (&["--theta", "nan"], "finite"),
    ] {
        let mut args = args("export mitsuba", &[("--grid", src), ("--out", o)]);
        args.extend(flags);
        assert_bad_input(&voxtau(&args), &[mention]);
    }
    let not_xml = d.join("scene.txt");
    let n = not_xml.to_str().unwrap();
    assert_bad_input(
        &run("export mitsuba", &[("--grid", src), ("--out", n)]),
        &[".xml"],
    );
    // The grid's .vol would overwrite the input.
    let vol = d.join("in.vol");
    std::fs::copy(d.join("scene.vol"), &vol).unwrap();
    let clash = d.join("in.xml");
    let v = vol.to_str().unwrap();
    let c = clash.to_str().unwrap();
    assert_bad_input(
        &run("export mitsuba", &[("--grid", v), ("--out", c)]),
        &["in.vol"],
    );
    assert!(!other.exists() && !clash.exists() && !not_xml.exists());
}

#[test]
fn a_vdb_whose_box_is_over_the_budget_is_traced_sparsely_and_refused_densely() {
    // OpenVDB's sparse fixture: five voxels in a box of 210 × 201 × 301 (51 MB as dense f32).
    let d = scratch("vdb-sparse-budget");
    let vdb = fixture("sparse.vdb");
    let rays = write(
        &d,
        "rays.csv",
        b"ox,oy,oz,dx,dy,dz\n-100,0,0,1,0,0\n7,7,-100,0,0,1\n40,3,400,0,0,-1\n0,50,50,1,0,0\n",
    );
    let out = d.join("o.csv");
    let limit = [("VOXTAU_MEMORY_LIMIT", "32M")];
    // `voxtau trace` of the rays through `grid` into `out`, under the limit, with `extra` flags.
    let trace = |grid: &Path, out: &Path, extra: &[&str]| {
        let head = ["trace", "--grid", grid.to_str().unwrap(), "--rays", &rays];
        let tail = ["--out", out.to_str().unwrap()];
        voxtau_with(&[&head[..], extra, &tail[..]].concat(), &limit)
    };
    let o = voxtau_with(&["info", vdb.to_str().unwrap()], &limit);
    assert_ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("traced       sparse"));
    assert_ok(&trace(&vdb, &out, &[]));
    // Each ray crosses one voxel of the fixture along its unit edge (voxel centres at integer
    // index coordinates, voxel size 1), or none.
    let text = std::fs::read_to_string(&out).unwrap();
    let depths: Vec<f64> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    assert_eq!(depths, [1.5, 0.125, 2.25, 0.0]);
    // Converted to a .vol it is written a slice at a time from the bricks, within the budget:
    // every voxel of the box, the five traced above among them.
    let vol = d.join("dense.vol");
    assert_ok(&voxtau_with(
        &["convert", vdb.to_str().unwrap(), vol.to_str().unwrap()],
        &limit,
    ));
    assert_eq!(
        std::fs::metadata(&vol).unwrap().len(),
        48 + 4 * 210 * 201 * 301
    );
    assert_ok(&trace(&vol, &d.join("v.csv"), &[]));
    assert_eq!(std::fs::read_to_string(d.join("v.csv")).unwrap(), text);
    // Forced dense (the linear code reads the dense grid), the same budget refuses it, naming
    // the bytes.
    let o = trace(&vdb, &d.join("l.csv"), &["--method", "linear"]);
    assert_bad_input(&o, &["MiB"]);
    assert!(!d.join("l.csv").exists());
}

#[test]
fn generate_writes_grids_beyond_the_dense_limit_as_vdb_only() {
    // 1100³ is over MAX_VOXELS as a dense array: a .vol is refused naming --res, a .vdb is
    // built sparse (σ_t 0 keeps it quick: nothing is occupied, so nothing is evaluated).
    let d = scratch("vdb-generate-big");
    let big = |ext: &str| {
        let out = d.join(format!("big.{ext}"));
        let args = [
            "--shape", "sphere", "--res", "1100", "--sigma", "0", "--out",
        ];
        (
            voxtau(&[&["generate"], &args[..], &[out.to_str().unwrap()]].concat()),
            out,
        )
    };
    assert_bad_input(&big("vol").0, &["--res 1100", "a .vdb holds larger grids"]);
    let (o, vdb) = big("vdb");
    assert_ok(&o);
    // Nothing active: the file reads as an empty grid, which has no extent.
    let o = voxtau(&["info", vdb.to_str().unwrap()]);
    assert_bad_input(&o, &["no active voxels"]);
    // An occupancy only for the shapes that have one, and within (0, 1].
    for (shape, value) in [("sphere", "0.5"), ("cloud", "0"), ("octave-cloud", "1.5")] {
        let o = run(
            "generate --res 16",
            &[
                ("--shape", shape),
                ("--occupancy", value),
                ("--out", d.join("x.vdb").to_str().unwrap()),
            ],
        );
        assert_bad_input(&o, &[&format!("--occupancy {value}")]);
    }
    let o = run(
        "generate --shape octave-cloud --res 64 --occupancy 0.2",
        &[("--out", d.join("c.vdb").to_str().unwrap())],
    );
    assert_ok(&o);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    let line = text.lines().find(|l| l.starts_with("occupancy")).unwrap();
    let percent: f64 = line
        .split_once('(')
        .and_then(|(_, p)| p.strip_suffix("%)"))
        .and_then(|p| p.parse().ok())
        .unwrap_or(f64::NAN);
    assert!((percent - 20.0).abs() < 2.0, "{text}");
}
