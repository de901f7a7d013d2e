//! End-to-end tests of beams and the level-of-detail methods: widths in `trace`, footprints in
//! `render`, levels stored in a `.vtx`, and the bad input around them.

mod common;

use common::*;
use std::path::Path;

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A 64³ octave cloud in a `.vol`.
fn cloud(d: &Path) -> std::path::PathBuf {
    let p = d.join("cloud.vol");
    assert_ok(&run(
        "generate --shape octave-cloud --res 64 --seed 3 --sigma 30",
        &[("--out", path(&p))],
    ));
    p
}

fn beams_csv(d: &Path, width: f64) -> String {
    let mut text = String::from("ox,oy,oz,dx,dy,dz,width\n");
    for k in 0..150 {
        let t = k as f64 * 0.173;
        text += &format!(
            "{},{},-1,{},{},1,{width}\n",
            0.5 + 0.4 * t.sin(),
            0.5 + 0.4 * (1.3 * t).cos(),
            0.3 * t.cos(),
            0.2 * (0.7 * t).sin()
        );
    }
    write(d, "beams.csv", text.as_bytes())
}

#[test]
fn beams_are_traced_by_every_method_and_a_narrow_one_is_its_ray() {
    let d = scratch("lod-trace");
    let grid = cloud(&d);
    let beams = beams_csv(&d, 8.0 / 64.0);
    for method in [
        "dda",
        "neural",
        "linear",
        "lod",
        "lod-learned",
        "lod-mip",
        "lod-table",
        "lod-gamma",
    ] {
        let out = d.join(format!("{method}.csv"));
        let o = run(
            &format!("trace --method {method}"),
            &[
                ("--grid", path(&grid)),
                ("--rays", &beams),
                ("--out", path(&out)),
            ],
        );
        assert_ok(&o);
        let r = read_results(&out);
        assert_eq!(r.len(), 150, "{method}");
        for row in &r {
            // Mean τ in [0, 1], −ln of it, an occluded fraction in [0, 1].
            assert!(
                (0.0..=1.0).contains(&row[0]) && (0.0..=1.0).contains(&row[2]),
                "{row:?}"
            );
            assert!(
                (row[1] + row[0].ln()).abs() <= 1e-12 * (1.0 + row[1]),
                "{row:?}"
            );
        }
    }
    // A beam under a voxel wide, through a level-of-detail method, is the ray's exact trace.
    let narrow = beams_csv(&d, 0.5 / 64.0);
    let rays: String = std::fs::read_to_string(&narrow)
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_owned() + "\n")
        .collect();
    let rays = write(&d, "rays.csv", rays.as_bytes());
    let exact = d.join("exact.csv");
    assert_ok(&run(
        "trace",
        &[
            ("--grid", path(&grid)),
            ("--rays", &rays),
            ("--out", path(&exact)),
        ],
    ));
    let lod = d.join("narrow.csv");
    assert_ok(&run(
        "trace --method lod-learned",
        &[
            ("--grid", path(&grid)),
            ("--rays", &narrow),
            ("--out", path(&lod)),
        ],
    ));
    for (a, b) in read_results(&exact).iter().zip(read_results(&lod)) {
        assert_eq!(a[0], b[0]);
        assert_eq!(a[2], b[2]);
    }
}

#[test]
fn stored_levels_answer_a_far_view_as_the_levels_built_in_memory() {
    let d = scratch("lod-stored");
    let grid = cloud(&d);
    let vtx = d.join("cloud.vtx");
    let o = run(
        "encode --lossless --lod",
        &[("--grid", path(&grid)), ("--out", path(&vtx))],
    );
    assert_ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("levels       level 3 and coarser"));
    let info = voxtau(&["info", path(&vtx)]);
    let info = String::from_utf8_lossy(&info.stdout).into_owned();
    assert!(
        info.contains("learned level-of-detail codes of level 3"),
        "{info}"
    );
    let render = |grid: &Path, out: &Path| {
        run(
            "render --method lod-learned --phi 30 --theta 60 --footprint 8",
            &[("--grid", path(grid)), ("--out", path(out))],
        )
    };
    let (from_vol, from_vtx) = (d.join("vol.exr"), d.join("vtx.exr"));
    assert_ok(&render(&grid, &from_vol));
    let o = render(&vtx, &from_vtx);
    assert_ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("from the file's"));
    assert_eq!(
        std::fs::read(&from_vol).unwrap(),
        std::fs::read(&from_vtx).unwrap(),
        "the stored level answers as the one built in memory"
    );
    // A file without levels says it builds them in memory.
    let plain = d.join("plain.vtx");
    assert_ok(&run(
        "encode --lossless",
        &[("--grid", path(&grid)), ("--out", path(&plain))],
    ));
    let o = render(&plain, &d.join("plain.exr"));
    assert_ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("built in memory"));
}

#[test]
fn bad_widths_and_sample_counts_are_one_line_errors() {
    let d = scratch("lod-bad");
    let grid = cloud(&d);
    let out = d.join("out.csv");
    for width in ["0", "-0.1", "nan", "inf"] {
        let beams = write(
            &d,
            "bad.csv",
            format!("ox,oy,oz,dx,dy,dz,width\n0.5,0.5,-1,0,0,1,{width}\n").as_bytes(),
        );
        let o = run(
            "trace --method lod",
            &[
                ("--grid", path(&grid)),
                ("--rays", &beams),
                ("--out", path(&out)),
            ],
        );
        assert_bad_input(&o, &["line 2", "beam width"]);
    }
    let beams = beams_csv(&d, 0.1);
    let o = run(
        "trace --samples 0",
        &[
            ("--grid", path(&grid)),
            ("--rays", &beams),
            ("--out", path(&out)),
        ],
    );
    assert_bad_input(&o, &["0 rays per beam axis"]);
    let rays = write(&d, "rays.csv", b"ox,oy,oz,dx,dy,dz\n0.5,0.5,-1,0,0,1\n");
    let o = run(
        "trace --samples 2",
        &[
            ("--grid", path(&grid)),
            ("--rays", &rays),
            ("--out", path(&out)),
        ],
    );
    assert_bad_input(&o, &["--samples 2 needs beams"]);
    let o = run(
        "render --phi 0 --theta 0 --samples 0",
        &[("--grid", path(&grid)), ("--out", path(&d.join("x.exr")))],
    );
    assert_bad_input(&o, &["0 rays per beam axis"]);
    let o = run(
        "render --phi 0 --theta 0 --footprint -2",
        &[("--grid", path(&grid)), ("--out", path(&d.join("x.exr")))],
    );
    assert_bad_input(&o, &["--footprint"]);
    assert!(!out.exists(), "no output after a refusal");
}
