//! Hostile inputs, each through the release binary's front door: they crashed,
//! panicked, aborted, answered wrongly, overwrote an input or exited with the wrong status. Each
//! test here failed on the code before the fix.

mod common;

use common::*;
use std::path::Path;

fn write_text(d: &Path, name: &str, text: &str) -> String {
    write(d, name, text.as_bytes())
}

/// A 4³ unit-cube grid with σ_t from `sigma_at`.
fn grid_file(d: &Path, name: &str, sigma_at: impl FnMut([usize; 3]) -> f32) -> String {
    let g =
        voxel_grid::VoxelGrid::from_fn([4, 4, 4], voxel_grid::Bounds::unit(), sigma_at).unwrap();
    let p = d.join(name);
    voxel_grid::io::write_grid(&p, &g).unwrap();
    p.to_str().unwrap().to_owned()
}

#[test]
fn subnormal_direction_components_give_the_right_answer_in_every_mode() {
    let d = scratch("rel-subnormal");
    let ones = grid_file(&d, "ones.vol", |_| 1.0);
    let single = grid_file(&d, "single.vol", |v| if v == [0, 1, 1] { 1.0 } else { 0.0 });
    let crash = write_text(
        &d,
        "crash.csv",
        "ox,oy,oz,dx,dy,dz\n0.3,-0.5,0.3,0,1,5e-324\n0.3,-0.5,0.3,0,1,-1e-310\n",
    );
    let wrong = write_text(
        &d,
        "wrong.csv",
        "ox,oy,oz,dx,dy,dz\n-0.5,0.3,0.3,1,5e-324,0\n",
    );
    let out = d.join("o.csv");
    let out_s = out.to_str().unwrap();
    for skipping in ["none", "auto", "brick-bvh", "brick-dda"] {
        for (grid, rays, depth) in [(&ones, &crash, 1.0), (&single, &wrong, 0.25)] {
            let mut args = args(
                "trace",
                &[
                    ("--grid", grid),
                    ("--rays", rays),
                    ("--out", out_s),
                    ("--skipping", skipping),
                ],
            );
            if skipping.starts_with("brick") {
                args.extend(["--brick-size", "1"]);
            }
            assert_ok(&voxtau(&args));
            for row in read_results(&out) {
                assert!((row[1] - depth).abs() < 1e-12, "{skipping}: {row:?}");
            }
        }
    }
}

#[test]
fn no_command_writes_over_its_inputs_or_twice_to_one_file() {
    let d = scratch("rel-overwrite");
    let grid = cube_grid(&d);
    let npy = d.join("g.npy");
    voxel_grid::io::write_grid(
        &npy,
        &voxel_grid::io::read_grid(Path::new(&grid), None).unwrap(),
    )
    .unwrap();
    let npy = npy.to_str().unwrap();
    let rays = write_text(&d, "r.csv", "ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n");
    let mesh = write_text(
        &d,
        "mesh.npy",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
    );
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/learned.toml");
    let config_copy = d.join("train.toml");
    std::fs::copy(&config, &config_copy).unwrap();
    let config_copy = config_copy.to_str().unwrap();
    let data = d.join("data");
    assert_ok(&run(
        "dataset --sizes 1 --volumes 4 --queries-per-volume 2",
        &[("--out", data.to_str().unwrap())],
    ));
    let manifest = data.join("shard-000-of-001/manifest.json");
    let model = committed_model();
    let model_copy = d.join("m.safetensors");
    std::fs::copy(&model, &model_copy).unwrap();
    let model_copy = model_copy.to_str().unwrap();
    let png = d.join("p.png");
    let png = png.to_str().unwrap();
    let cases: Vec<(Vec<&str>, [&str; 2], &str)> = vec![
        (
            args(
                "trace",
                &[("--grid", &grid), ("--rays", &rays), ("--out", &rays)],
            ),
            ["--out", "--rays"],
            &rays,
        ),
        (
            args(
                "trace",
                &[("--grid", npy), ("--rays", &rays), ("--out", npy)],
            ),
            ["--out", "--grid"],
            npy,
        ),
        (
            args(
                "eval",
                &[
                    ("--model", model_copy),
                    ("--data", data.to_str().unwrap()),
                    ("--json", model_copy),
                ],
            ),
            ["--json", "--model"],
            model_copy,
        ),
        (
            args(
                "eval",
                &[
                    ("--model", model_copy),
                    ("--data", data.to_str().unwrap()),
                    ("--json", manifest.to_str().unwrap()),
                ],
            ),
            ["--json", "--data"],
            manifest.to_str().unwrap(),
        ),
        (
            args(
                "train",
                &[
                    ("--config", config_copy),
                    ("--data", data.to_str().unwrap()),
                    ("--out", config_copy),
                ],
            ),
            ["--out", "--config"],
            config_copy,
        ),
        (
            args("voxelize --res 4", &[("--mesh", &mesh), ("--out", &mesh)]),
            ["--out", "--mesh"],
            &mesh,
        ),
        (
            args(
                "render --phi 0 --theta 0 --size 4x4",
                &[("--grid", &grid), ("--out", png), ("--occlusion", png)],
            ),
            ["--occlusion", "--out"],
            &grid,
        ),
    ];
    for (args, flags, input) in cases {
        let before = std::fs::read(input).unwrap();
        let o = voxtau(&args);
        assert_bad_input(&o, &flags);
        assert_eq!(
            std::fs::read(input).unwrap(),
            before,
            "{args:?} changed its input"
        );
    }
}

#[test]
fn input_sized_allocations_are_refused_with_the_flag_and_the_bytes() {
    let d = scratch("rel-memory");
    let grid = cube_grid(&d);
    let model = committed_model();
    let out = d.join("o");
    let out_s = out.to_str().unwrap();
    let png = d.join("big.png");
    // At a 64 MiB budget: what the commands would need, named, instead of an abort.
    let small = [("VOXTAU_MEMORY_LIMIT", "64M")];
    let random_out = format!("{out_s}.vol");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            args(
                "render --phi 0 --theta 0 --size 16384x16384",
                &[("--grid", &grid), ("--out", png.to_str().unwrap())],
            ),
            "--size 16384x16384",
        ),
        (
            args("bench inference --sizes 256", &[("--model", &model)]),
            "--sizes 256",
        ),
        (args("tsne --sizes 128", &[("--out", out_s)]), "--sizes 128"),
        (
            args(
                "generate --shape random --res 512",
                &[("--out", &random_out)],
            ),
            "random grid",
        ),
    ];
    for (args, mention) in cases {
        let o = voxtau_with(&args, &small);
        // The bytes it would need, in GiB or TiB.
        assert_bad_input(&o, &[mention, "iB of memory"]);
    }
    // At the default budget, the hostile sizes are refused too (they need TiB).
    assert_bad_input(
        &run("bench inference --sizes 1024", &[("--model", &model)]),
        &["--sizes 1024", "TiB"],
    );
    assert_bad_input(
        &run("tsne --sizes 1024", &[("--out", out_s)]),
        &["--sizes 1024"],
    );
    // Streaming: a 128³ grid (8 MiB) is generated and described within a 1 MiB budget, while
    // tracing it is refused: neither its dense array nor its occupied bricks fit.
    let tiny = [("VOXTAU_MEMORY_LIMIT", "1M")];
    let big = d.join("big.vol");
    let big_s = big.to_str().unwrap();
    assert_ok(&voxtau_with(
        &[
            "generate", "--shape", "cloud", "--res", "128", "--out", big_s,
        ],
        &tiny,
    ));
    let o = voxtau_with(&["info", big_s], &tiny);
    assert_ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("128 x 128 x 128"));
    let rays = write(&d, "r.csv", b"ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n");
    let o = voxtau_with(
        &[
            "trace",
            "--grid",
            big_s,
            "--rays",
            &rays,
            "--out",
            &format!("{out_s}.csv"),
        ],
        &tiny,
    );
    assert_bad_input(&o, &["big.vol", "bricks of a sparse grid", "of memory"]);
}

#[test]
fn corrupt_datasets_are_one_line_errors_for_eval_and_train() {
    let d = scratch("rel-shards");
    let data = d.join("data");
    assert_ok(&run(
        "dataset --sizes 1,2 --volumes 8 --queries-per-volume 4",
        &[("--out", data.to_str().unwrap())],
    ));
    let shard = data.join("shard-000-of-001");
    let model = committed_model();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/learned.toml");
    let cases = [
        ("size2_volumes.npy", 3, f32::NAN, "size2_volumes.npy"),
        ("size2_volumes.npy", 5, -1.0, "σ_t"),
        ("size1_queries.npy", 1, f32::NAN, "theta"),
        ("size1_queries.npy", 2, 7.0, "the entry x"),
        ("size1_labels.npy", 0, 2.0, "tau"),
        ("size1_meta.npy", 1, 9.0, "family"),
    ];
    for (file, index, value, mention) in cases {
        let path = shard.join(file);
        let original = std::fs::read(&path).unwrap();
        let mut bytes = original.clone();
        let at = data_start(&bytes) + 4 * index;
        bytes[at..at + 4].copy_from_slice(&value.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let data_s = data.to_str().unwrap();
        assert_bad_input(
            &run("eval", &[("--model", &model), ("--data", data_s)]),
            &[mention],
        );
        let out = d.join("m.safetensors");
        let o = run(
            "train",
            &[
                ("--config", config.to_str().unwrap()),
                ("--data", data_s),
                ("--out", out.to_str().unwrap()),
            ],
        );
        assert_bad_input(&o, &[mention]);
        std::fs::write(&path, &original).unwrap();
    }
    // A truncated shard file is bad input too (it exited 1).
    let path = shard.join("size1_labels.npy");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
    assert_bad_input(
        &run(
            "eval",
            &[("--model", &model), ("--data", data.to_str().unwrap())],
        ),
        &["size1_labels.npy", "truncated"],
    );
}

/// Where the data of a version 1.0 `.npy` file starts.
fn data_start(bytes: &[u8]) -> usize {
    10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize
}

#[test]
fn nonsense_models_configs_and_flags_are_refused() {
    let d = scratch("rel-nonsense");
    let grid = cube_grid(&d);
    let rays = write_text(&d, "r.csv", "ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n");
    let out = d.join("o.csv");
    let out_s = out.to_str().unwrap();
    // Model files with a NaN or an infinite weight.
    let model = neural_model::model::Model::load(Path::new(&committed_model())).unwrap();
    for (name, value) in [
        ("nan.safetensors", f32::NAN),
        ("inf.safetensors", f32::INFINITY),
    ] {
        let (_, var) = model.sorted_vars().into_iter().next().unwrap();
        let t = var.as_tensor();
        let mut values = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let keep = values.clone();
        values[0] = value;
        var.set(&candle_core::Tensor::from_vec(values, t.dims(), t.device()).unwrap())
            .unwrap();
        let p = d.join(name);
        model.save(&p).unwrap();
        var.set(&candle_core::Tensor::from_vec(keep, t.dims(), t.device()).unwrap())
            .unwrap();
        let o = run(
            "trace --method neural",
            &[
                ("--grid", &grid),
                ("--rays", &rays),
                ("--out", out_s),
                ("--model", p.to_str().unwrap()),
            ],
        );
        assert_bad_input(&o, &[name, "finite"]);
    }
    // Config values without bounds.
    let data = d.join("data");
    assert_ok(&run(
        "dataset --sizes 1 --volumes 64 --queries-per-volume 2",
        &[("--out", data.to_str().unwrap())],
    ));
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/learned.toml"),
    )
    .unwrap();
    for (from, to, field) in [
        (
            "occlusion_weight = 0.1",
            "occlusion_weight = -1.0",
            "occlusion_weight",
        ),
        (
            "learning_rate = 1.5e-3",
            "learning_rate = 1e30",
            "learning_rate",
        ),
        (
            "batch_volumes = 32",
            "batch_volumes = 1000000",
            "batch_volumes",
        ),
    ] {
        assert!(text.contains(from), "{from}");
        let config = write_text(&d, &format!("{field}.toml"), &text.replace(from, to));
        let o = run(
            "train",
            &[
                ("--config", &config),
                ("--data", data.to_str().unwrap()),
                ("--out", d.join("m.safetensors").to_str().unwrap()),
            ],
        );
        assert_bad_input(&o, &[field]);
    }
    // --resume with a config the checkpoint was not made with.
    let short = write_text(
        &d,
        "short.toml",
        &text
            .replace("steps = 20000", "steps = 3")
            .replace("warmup_steps = 300", "warmup_steps = 1")
            .replace("checkpoint_every = 1000", "checkpoint_every = 1"),
    );
    let trained = d.join("r.safetensors");
    assert_ok(&run(
        "train",
        &[
            ("--config", &short),
            ("--data", data.to_str().unwrap()),
            ("--out", trained.to_str().unwrap()),
        ],
    ));
    std::fs::copy(&trained, d.join("r.safetensors.checkpoint")).unwrap();
    let base = std::fs::read_to_string(&short).unwrap();
    for (from, to, table) in [
        ("hidden = 16", "hidden = 8", "[model]"),
        (
            "learning_rate = 1.5e-3",
            "learning_rate = 1e-2",
            "[training]",
        ),
    ] {
        let changed = write_text(&d, "changed.toml", &base.replace(from, to));
        let o = run(
            "train --resume",
            &[
                ("--config", &changed),
                ("--data", data.to_str().unwrap()),
                ("--out", trained.to_str().unwrap()),
            ],
        );
        assert_bad_input(&o, &["r.safetensors.checkpoint", table]);
    }
    // Flags that need another flag, and values out of range.
    for (extra, mention) in [
        (vec!["--brick-size", "0"], "--brick-size"),
        (vec!["--latent-bits", "8"], "--method"),
        (vec!["--max-bytes", "100"], "--method"),
        (vec!["--brick", "whole"], "--method"),
        (vec!["--out-of-domain", "split"], "--method"),
        (vec!["--method", "linear", "--latent-bits", "4"], "4"),
        (vec!["--bounds", "0,0,0,1,1,1"], "--bounds"),
    ] {
        let mut all = args(
            "trace",
            &[("--grid", &grid), ("--rays", &rays), ("--out", out_s)],
        );
        all.extend(extra);
        assert_bad_input(&voxtau(&all), &[mention]);
    }
    // A .npy header NumPy itself rejects (an extra key), with a control byte in it.
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1, 1), '\u{1b}[2J': 1}";
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    let padded = format!("{header}{}\n", " ".repeat(63 - (10 + header.len()) % 64));
    bytes.extend_from_slice(&(padded.len() as u16).to_le_bytes());
    bytes.extend_from_slice(padded.as_bytes());
    bytes.extend_from_slice(&1f32.to_le_bytes());
    let npy = write(&d, "bad.npy", &bytes);
    let o = voxtau(&["info", &npy]);
    assert_bad_input(&o, &["bad.npy", "keys"]);
    assert!(
        !stderr(&o).trim_end().chars().any(|c| c.is_control()),
        "{:?}",
        stderr(&o)
    );
}

#[test]
fn exit_status_two_is_for_bad_input_and_messages_name_their_paths() {
    let d = scratch("rel-status");
    let grid = cube_grid(&d);
    let rays = write_text(&d, "r.csv", "ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n");
    let out = d.join("o.csv");
    let out_s = out.to_str().unwrap();
    let missing = d.join("missing.safetensors");
    assert_bad_input(
        &run(
            "trace --method neural",
            &[
                ("--grid", &grid),
                ("--rays", &rays),
                ("--out", out_s),
                ("--model", missing.to_str().unwrap()),
            ],
        ),
        &["missing.safetensors"],
    );
    assert_bad_input(
        &run(
            "bench inference --sizes 3",
            &[("--model", &committed_model())],
        ),
        &["size 3"],
    );
    // Bounds whose extent overflows say so, not "must be finite".
    let npy = d.join("g.npy");
    voxel_grid::io::write_grid(
        &npy,
        &voxel_grid::io::read_grid(Path::new(&grid), None).unwrap(),
    )
    .unwrap();
    let o = voxtau(&[
        "info",
        npy.to_str().unwrap(),
        "--bounds",
        "-1.7e308,0,0,1.7e308,1,1",
    ]);
    assert_bad_input(&o, &["overflows"]);
    // A grid the model cannot read as one volume is the grid's fault, not the model's.
    let odd = {
        let g = voxel_grid::VoxelGrid::filled([3, 3, 3], voxel_grid::Bounds::unit(), 1.0).unwrap();
        let p = d.join("odd.vol");
        voxel_grid::io::write_vol(&p, &g).unwrap();
        p
    };
    let o = run(
        "trace --method neural --brick whole",
        &[
            ("--grid", odd.to_str().unwrap()),
            ("--rays", &rays),
            ("--out", out_s),
            ("--model", &committed_model()),
        ],
    );
    assert_bad_input(&o, &["3×3×3"]);
    assert!(!stderr(&o).contains("configuration"), "{}", stderr(&o));
    // Write failures name the path: an output folder inside a file.
    let blocked = Path::new(&grid).join("sub");
    for args in [
        args(
            "bench tradeoff --bricks 4 --runs 1",
            &[("--grid", &grid), ("--out", blocked.to_str().unwrap())],
        ),
        args(
            "tsne --sizes 1 --volumes 4",
            &[("--out", blocked.to_str().unwrap())],
        ),
    ] {
        let o = voxtau(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("cube.vol/sub"), "{}", stderr(&o));
    }
}

#[test]
fn a_killed_run_leaves_no_temporary_file() {
    let d = scratch("rel-kill");
    let out = d.join("g.vol");
    for delay_ms in [30u64, 120, 400] {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_voxtau"))
            .args([
                "generate",
                "--shape",
                "cloud",
                "--res",
                "192",
                "--out",
                out.to_str().unwrap(),
                "-q",
            ])
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        let _ = child.kill();
        let _ = child.wait();
        let names: Vec<String> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(
            names.iter().all(|n| n == "g.vol"),
            "after {delay_ms} ms: {names:?}"
        );
        if out.exists() {
            // Whatever is there is complete.
            assert_eq!(
                std::fs::metadata(&out).unwrap().len(),
                48 + 4 * 192u64.pow(3)
            );
        }
    }
}

#[test]
fn errors_name_the_flag_or_input_at_fault_not_the_output() {
    let d = scratch("rel-blame");
    let g = d.join("g.vol");
    let g_s = g.to_str().unwrap();
    for (flags, mention) in [
        (vec!["--res", "0"], "--res 0"),
        (vec!["--res", "2000"], "--res 2000"),
        (vec!["--res", "16", "--sigma=nan"], "--sigma NaN"),
        (vec!["--res", "16", "--sigma=-1"], "--sigma -1"),
    ] {
        let mut args = args("generate --shape cloud", &[("--out", g_s)]);
        args.extend(flags);
        let o = voxtau(&args);
        assert_bad_input(&o, &[mention]);
        assert!(!stderr(&o).contains("g.vol"), "{}", stderr(&o));
        assert!(!g.exists());
    }
    // A grid of non-cubic voxels cannot become a .vdb: the input is named, and why.
    let nc =
        voxel_grid::VoxelGrid::from_fn([4, 4, 2], voxel_grid::Bounds::unit(), |_| 1.0).unwrap();
    let nc_path = d.join("nc.vol");
    voxel_grid::io::write_grid(&nc_path, &nc).unwrap();
    let o = voxtau(&[
        "convert",
        nc_path.to_str().unwrap(),
        d.join("nc.vdb").to_str().unwrap(),
    ]);
    assert_bad_input(&o, &["'", "nc.vol", "not cubes", ".vdb"]);
    assert!(!stderr(&o).contains("cannot read"), "{}", stderr(&o));
    assert!(!d.join("nc.vdb").exists());
    // Range errors of a brick-training config name the file.
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/bricks.toml"),
    )
    .unwrap();
    let bad = write_text(
        &d,
        "bad-bricks.toml",
        &regex_free_replace(&text, "steps = ", "steps = 0 #"),
    );
    let o = run(
        "train-bricks",
        &[
            ("--config", &bad),
            ("--out", d.join("b.safetensors").to_str().unwrap()),
        ],
    );
    assert_bad_input(&o, &["bad-bricks.toml", "steps = 0"]);
    // --resume with no checkpoint names the checkpoint it looked for.
    let o = run(
        "train --resume",
        &[
            (
                "--config",
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../configs/learned.toml")
                    .to_str()
                    .unwrap(),
            ),
            ("--data", d.to_str().unwrap()),
            ("--out", d.join("fresh.safetensors").to_str().unwrap()),
        ],
    );
    assert_bad_input(&o, &["--resume", "fresh.safetensors.checkpoint"]);
}

/// `text` with the first line starting `prefix` starting `with` instead.
fn regex_free_replace(text: &str, prefix: &str, with: &str) -> String {
    let mut done = false;
    text.lines()
        .map(|l| {
            if !done && l.starts_with(prefix) {
                done = true;
                format!("{with}{}", &l[prefix.len()..])
            } else {
                l.to_owned()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn the_neural_method_answers_grids_beyond_its_range_exactly() {
    let d = scratch("rel-huge-sigma");
    let rays = write_text(
        &d,
        "r.csv",
        "ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n-1,0.3,0.6,1,0.1,0\n0.5,0.5,-3,0,0,1\n",
    );
    let out = d.join("o.csv");
    for sigma in [2e38f32, 1e33, 1e20] {
        let grid = grid_file(&d, "huge.vol", |_| sigma);
        let mut answers = Vec::new();
        for method in ["dda", "neural"] {
            assert_ok(&run(
                "trace",
                &[
                    ("--grid", &grid),
                    ("--rays", &rays),
                    ("--out", out.to_str().unwrap()),
                    ("--method", method),
                ],
            ));
            answers.push(read_results(&out));
        }
        // Analytic: σ times the length inside the unit cube (1 along each of these rays but the
        // oblique one, 1/cos).
        for (k, row) in answers[1].iter().enumerate() {
            let length = if k == 1 { (1.0f64 + 0.01).sqrt() } else { 1.0 };
            let want = sigma as f64 * length;
            assert_eq!(row[0], 0.0, "τ at σ {sigma}");
            assert!(
                (row[1] - want).abs() <= 1e-9 * want,
                "σ {sigma}, ray {k}: {} vs {want}",
                row[1]
            );
            assert_eq!(row[2], 1.0);
        }
        assert_eq!(answers[0], answers[1], "σ {sigma}");
    }
}

#[test]
fn outputs_write_through_links_and_refuse_devices() {
    let d = scratch("rel-links");
    let grid = grid_file(&d, "g.vol", |_| 1.0);
    let rays = write_text(&d, "r.csv", "ox,oy,oz,dx,dy,dz\n-1,0.5,0.5,1,0,0\n");
    let real = d.join("real.csv");
    std::fs::write(&real, "old").unwrap();
    let link = d.join("link.csv");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    assert_ok(&run(
        "-q trace",
        &[
            ("--grid", &grid),
            ("--rays", &rays),
            ("--out", link.to_str().unwrap()),
        ],
    ));
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    let rows = read_results(&real);
    assert!((rows[0][1] - 1.0).abs() < 1e-12, "{rows:?}");
    let device = d.join("full.csv");
    std::os::unix::fs::symlink("/dev/full", &device).unwrap();
    let o = run(
        "trace",
        &[
            ("--grid", &grid),
            ("--rays", &rays),
            ("--out", device.to_str().unwrap()),
        ],
    );
    assert_bad_input(&o, &["full.csv", "/dev/full", "not a regular file"]);
    assert!(
        std::fs::symlink_metadata(&device)
            .unwrap()
            .file_type()
            .is_symlink()
    );
}

#[test]
fn a_memory_limit_that_is_not_a_size_is_refused_naming_the_variable() {
    let d = scratch("rel-limit");
    let out = d.join("g.vol");
    let generate = args(
        "generate --shape sphere --res 8",
        &[("--out", out.to_str().unwrap())],
    );
    for bad in ["1MB", "1MiB", "-1", "garbage", "", "nan"] {
        let o = voxtau_with(&generate, &[("VOXTAU_MEMORY_LIMIT", bad)]);
        assert_bad_input(&o, &["VOXTAU_MEMORY_LIMIT", "not a size in bytes"]);
        assert!(!out.exists(), "{bad:?}: nothing is written");
    }
    for good in ["64M", "1.5G", "100000000", " 2g "] {
        let o = voxtau_with(&generate, &[("VOXTAU_MEMORY_LIMIT", good)]);
        assert!(o.status.success(), "{good:?}: {}", stderr(&o));
    }
}

#[test]
fn a_size_too_large_for_64_bits_is_called_too_large() {
    let d = scratch("rel-size");
    let grid = d.join("g.vol");
    assert!(
        voxtau(&args(
            "generate --shape sphere --res 8",
            &[("--out", grid.to_str().unwrap())]
        ))
        .status
        .success()
    );
    let out = d.join("g.vtx");
    let (grid, out) = (grid.to_str().unwrap(), out.to_str().unwrap());
    for (words, value) in [
        ("encode --max-bytes", "18446744073709551615"),
        ("encode --max-bytes", "18E9G"),
        ("render --cache-bytes", "99999999T"),
    ] {
        let mut a = args(words, &[("--grid", grid), ("--out", out)]);
        a.insert(2, value);
        let o = voxtau(&a);
        assert_bad_input(&o, &["too large", value]);
    }
    let o = voxtau(&args(
        "encode --max-bytes 12Q",
        &[("--grid", grid), ("--out", out)],
    ));
    assert_bad_input(&o, &["not a size in bytes"]);
}

#[test]
fn a_fifo_or_a_directory_as_the_grid_is_refused_without_blocking() {
    let d = scratch("rel-fifo");
    let fifo = d.join("g.vol");
    // A FIFO with no writer: opening it would block forever.
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let folder = d.join("dir.vtx");
    std::fs::create_dir(&folder).unwrap();
    for grid in [&fifo, &folder] {
        let g = grid.to_str().unwrap();
        for a in [
            vec!["info", g],
            vec![
                "render", "--grid", g, "--phi", "0", "--theta", "0", "--out", "x.png",
            ],
            vec!["encode", "--grid", g, "--lossless", "--out", "x.vtx"],
        ] {
            let o = voxtau(&a);
            assert_bad_input(&o, &["not a regular file", g]);
        }
    }
}
