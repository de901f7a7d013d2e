//! The exact tracer against the independent references in ../shared/reference/gt (float64
//! plane-crossing sums checked against Mitsuba 3): every non-ambiguous row within |Δτ| ≤ 1e-4,
//! optical depth within 1e-4 relative, and the same occlusion flag — for every skipping mode.

use ground_truth::{DVec3, DdaTracer, Ray, Skipping};
use voxtau_tests::reference_gt_cases;

fn read_csv(path: &std::path::Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.split(',')
                .map(|v| v.trim().parse::<f64>().unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn every_reference_case_matches() {
    let Some(all) = reference_gt_cases("the reference comparison") else {
        return;
    };
    let mut cases = 0;
    for (stem, path) in all {
        let dir = path.parent().unwrap();
        let grid = voxel_grid::io::read_vol(&path).unwrap();
        let rays: Vec<Ray> = read_csv(&dir.join(format!("{stem}.rays.csv")))
            .iter()
            .map(|r| Ray::new(DVec3::new(r[0], r[1], r[2]), DVec3::new(r[3], r[4], r[5])).unwrap())
            .collect();
        let expected = read_csv(&dir.join(format!("{stem}.expected.csv")));
        assert_eq!(rays.len(), expected.len());
        for skipping in [
            Skipping::None,
            Skipping::BrickDda { brick_size: 8 },
            Skipping::BrickDda { brick_size: 3 },
            Skipping::BrickBvh { brick_size: 4 },
        ] {
            let tracer = DdaTracer::with_options(&grid, skipping, None).unwrap();
            let got = tracer.trace_rays(&rays);
            let mut worst_rel = 0.0f64;
            for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
                let (tau, od, occ, ambiguous) = (e[0], e[1], e[2] == 1.0, e[3] == 1.0);
                assert!(g.tau.is_finite() && g.optical_depth.is_finite());
                assert!(
                    (g.tau - tau).abs() <= 1e-4,
                    "{stem} row {i} {skipping:?}: tau {} vs {tau}",
                    g.tau
                );
                let rel = (g.optical_depth - od).abs() / od.abs().max(f64::MIN_POSITIVE);
                let ok = (g.optical_depth - od).abs() <= 1e-4 * od.abs()
                    || (od == 0.0 && g.optical_depth == 0.0);
                assert!(
                    ok,
                    "{stem} row {i} {skipping:?}: optical depth {} vs {od}",
                    g.optical_depth
                );
                if od != 0.0 {
                    worst_rel = worst_rel.max(rel);
                }
                if !ambiguous {
                    assert_eq!(g.occluded, occ, "{stem} row {i} {skipping:?}: occlusion");
                }
            }
            if skipping == Skipping::None {
                eprintln!(
                    "{stem}: {} rays, worst relative optical-depth error {worst_rel:.2e}",
                    rays.len()
                );
            }
        }
        cases += 1;
    }
    assert!(cases >= 9, "only {cases} reference cases");
}
