//! End-to-end tests of the `voxtau` binary: outputs, exit codes and one-line error messages.

mod common;

use common::*;
use std::path::Path;

#[test]
fn generate_writes_the_library_grid_and_info_describes_it() {
    let d = scratch("generate");
    let out = d.join("torus.vol");
    let o = run(
        "-q generate --shape torus --res 24 --sigma 3",
        &[("--out", out.to_str().unwrap())],
    );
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
        let o = run(
            "voxelize --res 8 --sigma 2.5",
            &[
                ("--mesh", obj.to_str().unwrap()),
                ("--out", out.to_str().unwrap()),
            ],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        let grid = voxel_grid::io::read_grid(&out, None).unwrap();
        assert_eq!(grid.resolution(), [8, 8, 8]);
        assert_eq!(grid.occupied_sigma_range(), Some((2.5, 2.5)));
        // A tetrahedron fills 1/6 of its box; centres are sampled, so allow slack.
        let fill = grid.occupied_count() as f64 / 512.0;
        assert!((0.1..0.3).contains(&fill), "fill {fill}");
    }
}

#[test]
fn bad_inputs_exit_2_with_one_line_naming_the_file() {
    let d = scratch("bad");
    let out = d.join("out.vol");
    let out_s = out.to_str().unwrap();
    let voxelize = |mesh: &str| run("voxelize --res 8", &[("--mesh", mesh), ("--out", out_s)]);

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

    let o = run("generate --shape cloud --res 100000", &[("--out", out_s)]);
    assert_bad_input(&o, &["limit"]);
    let o = run(
        "generate --shape cloud --res 4",
        &[("--out", d.join("x.txt").to_str().unwrap())],
    );
    assert_bad_input(&o, &["x.txt", ".vol"]);
    let o = run(
        "generate --shape sphere --res 4 --sigma NaN",
        &[("--out", out_s)],
    );
    assert_bad_input(&o, &["NaN"]);
}

#[test]
fn trace_csv_gives_beer_lambert_per_row_in_order() {
    let d = scratch("trace");
    let grid = cube_grid(&d);
    // Along x through the cube (length 1), diagonal (√3), a miss, and from inside (0.25).
    let rays = write(
        &d,
        "rays.csv",
        b"ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n-1,-1,-1,2,2,2\n5,5,5,1,0,0\n0.5,0.5,0.75,0,0,3\n",
    );
    let out = d.join("out.csv");
    let o = run(
        "trace",
        &[
            ("--grid", &grid),
            ("--rays", &rays),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("tau,optical_depth,occluded"));
    let expected = [2.0, 2.0 * 3f64.sqrt(), 0.0, 0.5];
    for (line, od) in lines.zip(expected) {
        let f: Vec<&str> = line.split(',').collect();
        let got: f64 = f[1].parse().unwrap();
        assert!((got - od).abs() < 1e-12, "{line} vs {od}");
        assert!((f[0].parse::<f64>().unwrap() - (-od).exp()).abs() < 1e-12);
        assert_eq!(f[2], if od > 0.0 { "1" } else { "0" });
    }
    // The binary path gives the same numbers.
    let npy_out = d.join("out.npy");
    let mut rays_npy = voxel_grid::io::npy_header(&[4, 6]);
    for v in [
        [-1.0f32, 0.5, 0.5, 1.0, 0.0, 0.0],
        [-1.0, -1.0, -1.0, 2.0, 2.0, 2.0],
        [5.0, 5.0, 5.0, 1.0, 0.0, 0.0],
        [0.5, 0.5, 0.75, 0.0, 0.0, 3.0],
    ] {
        for x in v {
            rays_npy.extend_from_slice(&x.to_le_bytes());
        }
    }
    let rays_npy_path = write(&d, "rays.npy", &rays_npy);
    let o = run(
        "trace",
        &[
            ("--grid", &grid),
            ("--rays", &rays_npy_path),
            ("--out", npy_out.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let (rows, values) = voxel_grid::io::read_npy_matrix(&npy_out, 3).unwrap();
    assert_eq!(rows, 4);
    for (r, od) in expected.iter().enumerate() {
        assert!((values[3 * r + 1] - od).abs() < 1e-6, "{values:?}");
    }
}

#[test]
fn trace_method_linear_uses_the_csv_columns_of_the_dda_and_is_exact_on_a_4_cube() {
    let d = scratch("trace-neural");
    // A 4³ grid of varied σ in a cubic box away from the origin, and rays that hit and miss.
    let sigma: Vec<f32> = (0..64).map(|i| ((i * 7) % 5) as f32 * 0.8).collect();
    let bounds = voxel_grid::Bounds::new([1.0, 0.0, -2.0], [3.0, 2.0, 0.0]).unwrap();
    let g = voxel_grid::VoxelGrid::new([4; 3], bounds, sigma).unwrap();
    let grid = d.join("g.vol");
    voxel_grid::io::write_vol(&grid, &g).unwrap();
    let rays = write(
        &d,
        "rays.csv",
        b"ox,oy,oz,dx,dy,dz
0,0.3,-1.1,1,0.1,0
2.2,1.7,3,0.05,-0.1,-1
9,9,9,1,0,0
-1,-1,-3,2,1.1,1.05
",
    );
    let (exact, neural) = (d.join("exact.csv"), d.join("neural.csv"));
    let trace = |extra: &[&str], out: &Path| {
        let mut args = args(
            "trace",
            &[("--grid", grid.to_str().unwrap()), ("--rays", &rays)],
        );
        args.extend_from_slice(&["--out", out.to_str().unwrap()]);
        args.extend_from_slice(extra);
        voxtau(&args)
    };
    let o = trace(&[], &exact);
    assert!(o.status.success(), "{}", stderr(&o));
    // The linear code read as one volume holds a 4³ grid exactly, M included.
    let model = committed_model();
    let o = trace(&["--method", "linear", "--brick", "whole"], &neural);
    assert!(o.status.success(), "{}", stderr(&o));
    let (a, b) = (
        std::fs::read_to_string(&exact).unwrap(),
        std::fs::read_to_string(&neural).unwrap(),
    );
    assert_eq!(b.lines().next(), Some("tau,optical_depth,occluded"));
    assert_eq!(a.lines().count(), b.lines().count());
    for (la, lb) in a.lines().zip(b.lines()).skip(1) {
        let fa: Vec<f64> = la.split(',').map(|x| x.parse().unwrap()).collect();
        let fb: Vec<f64> = lb.split(',').map(|x| x.parse().unwrap()).collect();
        assert!(
            (fa[1] - fb[1]).abs() <= 1e-4 * (1.0 + fa[1]),
            "{la} vs {lb}"
        );
        assert_eq!(fa[2], fb[2], "{la} vs {lb}");
    }
    // The miss is clear without the network.
    assert_eq!(b.lines().nth(3), Some("1,0,0"));
    // A grid the model cannot read, a missing model and a bad model file are clear errors.
    let odd = d.join("odd.vol");
    let g3 = voxel_grid::VoxelGrid::filled([3, 3, 3], voxel_grid::Bounds::unit(), 1.0).unwrap();
    voxel_grid::io::write_vol(&odd, &g3).unwrap();
    let o = run(
        "trace --method neural --brick whole",
        &[
            ("--grid", odd.to_str().unwrap()),
            ("--rays", &rays),
            ("--out", neural.to_str().unwrap()),
            ("--model", &model),
        ],
    );
    assert_bad_input(&o, &["power of two", "3×3×3"]);
    // Without --model, --method neural reads the grid with the built-in learned brick model.
    let o = trace(&["--method", "neural"], &neural);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(&neural).unwrap().lines().count(),
        a.lines().count()
    );
    let o = trace(&["--method", "linear", "--model", &model], &neural);
    assert_bad_input(&o, &["--method linear", "--model"]);
    let junk = write(&d, "junk.safetensors", b"nonsense");
    let o = trace(&["--method", "neural", "--model", &junk], &neural);
    assert_bad_input(&o, &["junk.safetensors"]);
    // Without flags the neural methods composite at the demo's operating point: bricks of 8,
    // 8-bit latents, within a 25th of the dense bytes (4³ × 4 / 25 = 10 here).
    let explicit = d.join("explicit.csv");
    for method in ["neural", "linear"] {
        let o = trace(&["--method", method], &neural);
        assert!(o.status.success(), "{}", stderr(&o));
        let flags = ["--brick", "8", "--latent-bits", "8", "--max-bytes", "10"];
        let o = trace(&[&["--method", method][..], &flags].concat(), &explicit);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(
            std::fs::read_to_string(&neural).unwrap(),
            std::fs::read_to_string(&explicit).unwrap(),
            "{method}"
        );
    }
    // The built-in brick model reads bricks of 8 only; a cube command refuses a brick model.
    let o = trace(&["--method", "neural", "--brick", "4"], &neural);
    assert_bad_input(&o, &["bricks of 8", "--brick 4"]);
    let o = trace(&["--method", "neural", "--brick", "whole"], &neural);
    assert_bad_input(&o, &["--brick whole", "bricks of 8"]);
    let o = trace(
        &[
            "--method",
            "linear",
            "--brick",
            "whole",
            "--latent-bits",
            "8",
        ],
        &neural,
    );
    assert_bad_input(&o, &["--brick whole", "--latent-bits"]);
    let o = trace(&["--method", "neural", "--brick", "eight"], &neural);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("whole"), "{}", stderr(&o));
    let brick_model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.safetensors");
    let o = run(
        "bench inference --queries 10",
        &[("--model", brick_model.to_str().unwrap())],
    );
    assert_bad_input(&o, &["brick model", "default.safetensors"]);
}

/// wMAPE of the first CSV column of two `trace` outputs.
fn tau_wmape(exact: &Path, estimate: &Path) -> f64 {
    let column = |p: &Path| -> Vec<f64> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect()
    };
    let (a, f) = (column(exact), column(estimate));
    assert_eq!(a.len(), f.len());
    let err: f64 = a.iter().zip(&f).map(|(a, f)| (a - f).abs()).sum();
    err / a.iter().sum::<f64>()
}

#[test]
fn trace_method_neural_with_the_learned_model_is_close_to_the_exact_answer_on_held_out_cubes() {
    // Cubes of the data generator under a seed no committed model was trained on, placed in a
    // box away from the origin, lit by random directions of the dataset's query distribution.
    let d = scratch("trace-learned");
    let (lo, edge) = (ground_truth::DVec3::new(-3.0, 1.0, 2.0), 2.5);
    // The paper's protocol (optically equivalent structures ± morphology) and the issue's
    // required bounds: wMAPE ≤ 0.049 at size 4, ≤ 0.12 at size 8.
    for (n, bound) in [(4usize, 0.049), (8, 0.12)] {
        let mut rng = voxel_grid::random::SplitMix64::new(0x4e1d + n as u64);
        let (mut exact_sum, mut rows) = (0.0, String::from("ox,oy,oz,dx,dy,dz\n"));
        let mut grids = Vec::new();
        for index in (0..400).map(|i| 17 * i + 5) {
            let (unit, family, _) = neural_model::dataset::volume(0x5eed_7e57, n, index);
            let paper = matches!(
                family,
                neural_model::dataset::Family::Equivalent
                    | neural_model::dataset::Family::EquivalentMorph
            );
            if paper && grids.len() < 40 {
                grids.push(unit);
            }
        }
        assert_eq!(grids.len(), 40);
        let mut scores = Vec::new();
        for (g, unit) in grids.iter().enumerate() {
            let bounds = voxel_grid::Bounds::new(
                lo.as_vec3(),
                (lo + ground_truth::DVec3::splat(edge)).as_vec3(),
            )
            .unwrap();
            // σ_t per world unit scaled by 1 / edge: the same optical depths as in the unit cube.
            let sigma = unit.sigma_t().iter().map(|s| s / edge as f32).collect();
            let grid = voxel_grid::VoxelGrid::new([n; 3], bounds, sigma).unwrap();
            let path = d.join(format!("g{n}_{g}.vol"));
            voxel_grid::io::write_vol(&path, &grid).unwrap();
            rows.truncate("ox,oy,oz,dx,dy,dz\n".len());
            for _ in 0..32 {
                let ray = neural_model::dataset::random_query(&mut rng).ray();
                // Start a little outside the box, back along the ray.
                let o = lo + edge * (ray.origin() - 0.1 * ray.direction());
                let dir = ray.direction();
                rows.push_str(&format!(
                    "{},{},{},{},{},{}\n",
                    o.x, o.y, o.z, dir.x, dir.y, dir.z
                ));
            }
            let rays = write(&d, &format!("r{n}_{g}.csv"), rows.as_bytes());
            let (exact, learned) = (
                d.join(format!("e{n}_{g}.csv")),
                d.join(format!("l{n}_{g}.csv")),
            );
            let base = ["trace", "--grid", path.to_str().unwrap(), "--rays", &rays];
            let o = voxtau(&[&base[..], &["--out", exact.to_str().unwrap()]].concat());
            assert_ok(&o);
            let o = voxtau(
                &[
                    &base[..],
                    &["--out", learned.to_str().unwrap(), "--method", "neural"],
                    &["--model", &committed_model()],
                ]
                .concat(),
            );
            assert_ok(&o);
            scores.push((exact, learned));
        }
        // wMAPE over every ray of every cube of this size.
        let (mut num, mut den) = (0.0, 0.0);
        for (exact, learned) in &scores {
            let w = tau_wmape(exact, learned);
            let total: f64 = std::fs::read_to_string(exact)
                .unwrap()
                .lines()
                .skip(1)
                .map(|l| l.split(',').next().unwrap().parse::<f64>().unwrap())
                .sum();
            num += w * total;
            den += total;
        }
        exact_sum += den;
        let wmape = num / exact_sum;
        assert!(wmape < bound, "size {n}: wMAPE {wmape} (bound {bound})");
    }
}

#[test]
fn trace_names_the_bad_row() {
    let d = scratch("trace-bad");
    let grid = cube_grid(&d);
    let out = d.join("out.csv");
    let out_s = out.to_str().unwrap();
    // Each file is a header line, then rows.
    let h = "ox,oy,oz,dx,dy,dz\n";
    for (name, header, rows, mention) in [
        ("short.csv", h, "0,0,0,1,0,0\n0,0,0,1\n", "line 3"),
        ("nan.csv", h, "0,0,0,1,0,0\nnan,0,0,1,0,0\n", "line 3"),
        ("inf.csv", h, "0,0,0,inf,0,0\n", "line 2"),
        ("zero.csv", h, "0,0,0,0,0,0\n", "zero"),
        ("text.csv", h, "0,0,zero,1,0,0\n", "not a number"),
        ("header.csv", "x,y,z\n", "", "header"),
    ] {
        let rays = write(&d, name, format!("{header}{rows}").as_bytes());
        let o = run(
            "trace",
            &[("--grid", &grid), ("--rays", &rays), ("--out", out_s)],
        );
        assert_bad_input(&o, &[name, mention]);
        assert!(!out.exists());
    }
}

#[test]
fn render_writes_png_and_exr_with_the_documented_mapping() {
    let d = scratch("render");
    let grid = cube_grid(&d);
    let png = d.join("tau.png");
    let exr = d.join("tau.exr");
    let occ = d.join("occ.png");
    // Light from straight above: every pixel over the cube sees depth 1, τ = e^-2.
    let o = run(
        "-q render --phi 0 --theta 0 --size 16x8",
        &[
            ("--grid", &grid),
            ("--out", png.to_str().unwrap()),
            ("--occlusion", occ.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(&png).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (16, 8));
    let expected = ((-2.0f64).exp() * 255.0).round() as u8;
    assert_eq!(img.get_pixel(8, 4).0[0], expected);
    // Square pixels: the 1 × 1 cube fills the middle 8 columns of the 16 × 8 image.
    assert_eq!(img.get_pixel(0, 4).0[0], 255);
    assert_eq!(
        image::open(&occ).unwrap().to_luma8().get_pixel(8, 4).0[0],
        255
    );
    let o = run(
        "-q render --phi 0 --theta 0 --size 16x8 --samples 2",
        &[("--grid", &grid), ("--out", exr.to_str().unwrap())],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(&exr).unwrap().to_rgb32f();
    assert!((img.get_pixel(8, 4).0[0] - (-2.0f32).exp()).abs() < 1e-6);
    let o = run(
        "render --phi 0 --theta 0 --size 0x8",
        &[("--grid", &grid), ("--out", png.to_str().unwrap())],
    );
    assert_bad_input(&o, &["0x8"]);
}

#[test]
fn dataset_writes_a_finished_shard_and_rejects_bad_arguments() {
    let d = scratch("dataset");
    let out = d.join("ds");
    let o = run(
        "-q dataset --sizes 1,4 --volumes 9 --queries-per-volume 7 --seed 5 --shard 1/2",
        &[("--out", out.to_str().unwrap())],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let shard = out.join("shard-001-of-002");
    let manifest = std::fs::read_to_string(shard.join("manifest.json")).unwrap();
    assert!(manifest.contains("\"volumes_in_shard\": 4"), "{manifest}");
    let (rows, labels) =
        voxel_grid::io::read_npy_matrix(&shard.join("size4_labels.npy"), 2).unwrap();
    assert_eq!(rows, 4 * 7);
    assert!(
        labels
            .chunks(2)
            .all(|l| (0.0..=1.0).contains(&l[0]) && (l[1] == 0.0 || l[1] == 1.0))
    );
    for (extra, mention) in [
        (vec!["--sizes", "3"], "size 3"),
        (vec!["--shard", "2/2"], "shard 2/2"),
        (vec!["--shard", "x"], "shard 'x'"),
    ] {
        let mut all = args(
            "dataset --volumes 4 --queries-per-volume 2",
            &[("--out", out.to_str().unwrap())],
        );
        all.extend(extra);
        assert_bad_input(&voxtau(&all), &[mention]);
    }
}

#[test]
fn train_writes_a_loadable_model_and_names_bad_configs() {
    let d = scratch("train");
    let data = d.join("data");
    let o = run(
        "-q dataset --sizes 1,2 --volumes 40 --queries-per-volume 16",
        &[("--out", data.to_str().unwrap())],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let config = "[model]\nlatent = 8\nhidden = 16\nencoder = \"linear\"\nangle_encoding = \"fourier\"\nposition_encoding = \"fourier\"\nfrequencies = 2\n\n[training]\nsteps = 30\nlearning_rate = 1e-3\nweight_decay = 0.0\nbatch_volumes = 4\nqueries_per_volume = 8\nvalidation_percent = 20\nclip_norm = 1.0\nocclusion_weight = 0.1\ncheckpoint_every = 10\nseed = 3\n";
    let cfg = write(&d, "tiny.toml", config.as_bytes());
    let out = d.join("m.safetensors");
    let o = run(
        "-q train",
        &[
            ("--config", &cfg),
            ("--data", data.to_str().unwrap()),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let model = neural_model::model::Model::load(&out).unwrap();
    assert_eq!(model.config.latent, 8);
    let json = d.join("report.json");
    let o = run(
        "eval",
        &[
            ("--model", out.to_str().unwrap()),
            ("--data", data.to_str().unwrap()),
            ("--json", json.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8(o.stdout).unwrap();
    assert!(
        table.contains("| 2 | all |") && table.contains("| 1 | blob |"),
        "{table}"
    );
    assert!(
        std::fs::read_to_string(&json)
            .unwrap()
            .contains("\"block_mean\"")
    );
    let junk = write(&d, "junk.safetensors", b"junk");
    let o = run(
        "eval",
        &[("--model", &junk), ("--data", data.to_str().unwrap())],
    );
    assert_bad_input(&o, &["junk.safetensors"]);
    let bad = write(
        &d,
        "bad.toml",
        config.replace("latent = 8", "latent = 0").as_bytes(),
    );
    let o = run(
        "train",
        &[
            ("--config", &bad),
            ("--data", data.to_str().unwrap()),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert_bad_input(&o, &["bad.toml", "latent"]);
    let o = run(
        "train",
        &[
            ("--config", &cfg),
            ("--data", d.join("nothing").to_str().unwrap()),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert_bad_input(&o, &["nothing"]);
}

#[test]
fn compare_writes_images_and_a_summary_and_is_exact_with_bricks_of_4() {
    let d = scratch("compare");
    let sigma: Vec<f32> = (0..8 * 8 * 8)
        .map(|i| ((i * 13) % 7) as f32 * 0.5)
        .collect();
    let g = voxel_grid::VoxelGrid::new([8; 3], voxel_grid::Bounds::unit(), sigma).unwrap();
    let grid = d.join("g.vol");
    voxel_grid::io::write_vol(&grid, &g).unwrap();
    let out = d.join("cmp");
    // The linear code holds bricks of 4 exactly.
    let o = run(
        "-q compare --method linear --brick 4 --latent-bits 32 --views 2 --size 64x48",
        &[
            ("--grid", grid.to_str().unwrap()),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["views"].as_array().unwrap().len(), 2);
    assert!(
        summary["covered"]["wmape"].as_f64().unwrap() < 1e-5,
        "{summary}"
    );
    assert_eq!(summary["stats"]["bricks"], 8);
    let png = image::open(out.join("view_phi30_theta60.png")).unwrap();
    // The panels and a 22-pixel strip of labels above them.
    assert_eq!(png.height(), 48 + 22);
    assert!(png.width() > 3 * 64);
    assert!(out.join("view_phi30_theta60_error.exr").is_file());
    // A brick size that is not a power of two is a one-line error.
    let model = committed_model();
    let o = run(
        "compare --brick 3",
        &[
            ("--grid", grid.to_str().unwrap()),
            ("--model", &model),
            ("--out", out.to_str().unwrap()),
        ],
    );
    assert_bad_input(&o, &["brick size 3"]);
}

#[test]
fn tsne_and_tradeoff_write_their_tables_and_plots() {
    let d = scratch("tsne");
    let out = d.join("tsne");
    let model = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/paper.safetensors")
        .to_str()
        .unwrap()
        .to_owned();
    let o = run(
        "-q tsne --sizes 1,2 --volumes 4",
        &[("--model", &model), ("--out", out.to_str().unwrap())],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let scores: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("tsne.json")).unwrap()).unwrap();
    assert_eq!(scores.as_array().unwrap().len(), 2);
    // The paper's trained design clusters z_τ by angle far above chance (1/8).
    for s in scores.as_array().unwrap() {
        let acc = s["knn_accuracy_latent"].as_f64().unwrap();
        assert!(acc > 0.5, "{s}");
        assert_eq!(s["chance"].as_f64(), Some(0.125));
    }
    // One 360×400 panel per size.
    let png = image::open(out.join("tsne.png")).unwrap();
    assert_eq!((png.width(), png.height()), (720, 400));
    // The trade-off table on a small grid: every method present, exact rows error-free.
    let grid = d.join("g.vol");
    let sigma: Vec<f32> = (0..16 * 16 * 16).map(|i| ((i * 7) % 5) as f32).collect();
    let g = voxel_grid::VoxelGrid::new([16; 3], voxel_grid::Bounds::unit(), sigma).unwrap();
    voxel_grid::io::write_vol(&grid, &g).unwrap();
    let t = d.join("tradeoff");
    let o = run(
        "-q bench tradeoff --bricks 4,8 --compression 25,50 --runs 1",
        &[
            ("--grid", grid.to_str().unwrap()),
            ("--out", t.to_str().unwrap()),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.join("tradeoff.json")).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    // Eight DDA rows (skipping, downsampled as dense f32 and as 8-bit bricks, early exit), then
    // per brick configuration the learned brick model (bricks of 8 only) and the linear code:
    // 4 (linear), 8 (both), refined within dense/25 and dense/50 (both); then the learned
    // model's block-mean control at each budget.
    assert_eq!(rows.len(), 17);
    for (row, budget) in [
        (11, "dense/25"),
        (13, "dense/50"),
        (15, "dense/25"),
        (16, "dense/50"),
    ] {
        let parameters = rows[row]["parameters"].as_str().unwrap();
        assert!(parameters.contains(budget), "{parameters}");
        assert!(rows[row]["bytes"].as_u64().unwrap() <= 16 * 16 * 16 * 4 / 25);
    }
    for row in [15, 16] {
        assert_eq!(rows[row]["method"], "block-mean bricks (control)");
        assert_eq!(rows[row]["weight_bytes"].as_u64(), Some(0));
    }
    assert_eq!(rows[0]["scores"]["wmape"].as_f64(), Some(0.0));
    assert_eq!(rows[8]["method"], "linear code compositor (non-learned)");
    assert_eq!(rows[9]["method"], "neural compositor");
    assert_eq!(rows[10]["method"], "linear code compositor (non-learned)");
    // Bricks of 4 are exact with the linear code; the learned model at bricks of 8 is close.
    assert!(
        rows[8]["scores"]["wmape"].as_f64().unwrap() < 1e-5,
        "{:?}",
        rows[8]
    );
    // (This grid is a periodic voxel-scale pattern, the hardest case for a 2× code: the learned
    // model is no worse than the linear code there — measured 0.0836 against 0.0842.)
    let wmape = |r: &serde_json::Value| r["scores"]["wmape"].as_f64().unwrap();
    assert!(
        wmape(&rows[9]) <= wmape(&rows[10]),
        "{:?} vs {:?}",
        rows[9],
        rows[10]
    );
    // The decoder's weights, reported apart: every f32 of the built-in brick model's file, and
    // none for the linear code; the DDA rows have none either.
    let builtin = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.safetensors");
    let tensors = candle_core::safetensors::load(builtin, &candle_core::Device::Cpu).unwrap();
    let file_weights: usize = tensors.values().map(|t| t.elem_count() * 4).sum();
    assert_eq!(rows[9]["weight_bytes"].as_u64(), Some(file_weights as u64));
    assert_eq!(rows[8]["weight_bytes"].as_u64(), Some(0));
    assert_eq!(rows[0]["weight_bytes"].as_u64(), Some(0));
    let table = std::fs::read_to_string(t.join("tradeoff.md")).unwrap();
    assert!(table.contains(&format!("| {file_weights} |")), "{table}");
    let plot = image::open(t.join("tradeoff.png")).unwrap();
    assert_eq!((plot.width(), plot.height()), (960, 640));
    assert!(
        std::fs::read_to_string(t.join("tradeoff.svg"))
            .unwrap()
            .contains("<svg")
    );
}
