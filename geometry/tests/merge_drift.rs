//! Calibration drift (issue 3, step 1; the thesis traced its 0.2–0.3 mm
//! merge errors to it): views scanned with the true `machine_from_scanner`
//! but merged with one that is off by 0.5° and 0.5 mm must still merge to
//! within the scanner noise when `merge.refine` is on (multi-view ICP,
//! registration/merge.rs), and must not without it, which is what shows the
//! refinement does the work. (Measured: 0.475 mm RMS without refinement,
//! 0.009 mm with it; 0.009 mm when the calibration was right to begin with.)
//!
//! The error measured is the views' disagreement with each other: refinement
//! holds view 0 fixed, so the whole merged cloud keeps view 0's share of the
//! drift as one rigid offset G (the alignment to the nominal absorbs it).
//! Each part point is compared with its true position carried by G, so the
//! scanner's own noise cancels and only the merge's error is left.

use mend_geometry::kinematics::rotation_about_line;
use mend_geometry::math::{Isometry3, Vector3};
use mend_geometry::registration::merge::{merge_views, MergeConfig, Merged, View};
use mend_geometry::synth::{
    default_scan_plan, default_scene, simulate_views, standard_case, DamageCase, PartKind,
    PointTruth, ScanScene, ScannerModel, SimView,
};
use nalgebra::{Translation3, UnitQuaternion};

/// Depth noise of the simulated scanner (the σ), mm.
const SIGMA_MM: f64 = 0.3;

struct Drifted {
    scene: ScanScene,
    sims: Vec<SimView>,
    views: Vec<View>,
    machine_from_scanner_drifted: Isometry3,
}

fn drifted_case() -> Drifted {
    let part = standard_case(PartKind::Die, DamageCase::None).expect("die");
    let mut scene = default_scene(part);
    // A 120 mm fixture plate instead of 300 mm: the views still share the
    // plate around the part, and refinement has a fifth of the points to
    // match, which keeps the test fast.
    scene.plate_half_size_mm = 60.0;
    // Quarter-resolution frames (516 × 386): the views still overlap by
    // thousands of points on the part, and the test stays fast.
    let scanner = ScannerModel {
        columns: 516,
        rows: 386,
        depth_sigma_mm: SIGMA_MM,
        ..ScannerModel::default()
    };
    let sims = simulate_views(&scene, &scanner, &default_scan_plan(), 21).expect("simulate");
    let views = sims
        .iter()
        .cloned()
        .map(mend_geometry::synth::SimView::into_view)
        .collect();
    // The drift: 0.5° about an oblique axis through the part (the point the
    // scanner looks at, 20 mm above the table centre) and 0.5 mm along an
    // oblique direction, in F0: machine_from_scanner' = drift ·
    // machine_from_scanner. (The same 0.5° about the scanner's own optical
    // centre, 500 mm away, would move the part by 4.4 mm: that is a
    // calibration off by millimetres, not half of one.)
    let centre = scene.table.yaw_axis_point + Vector3::new(0.0, 0.0, 20.0);
    let axis = Vector3::new(1.0, -2.0, 0.7);
    let shift = Vector3::new(0.4, 0.2, -0.7).normalize() * 0.5;
    let machine_drift =
        Isometry3::from_parts(Translation3::from(shift), UnitQuaternion::identity())
            * rotation_about_line(&centre, &axis, 0.5);
    Drifted {
        machine_from_scanner_drifted: machine_drift * scene.machine_from_scanner,
        scene,
        sims,
        views,
    }
}

/// RMS and 95th percentile (mm) of the distance between each merged part
/// point and its true position in F0 carried by view 0's rigid offset.
fn merge_error(case: &Drifted, merged: &Merged) -> (f64, f64) {
    let true_from_view: Vec<Isometry3> = case
        .sims
        .iter()
        .map(|s| {
            case.scene.table.home_from_scanner(
                &case.scene.machine_from_scanner,
                s.alpha_deg,
                s.beta_deg,
            )
        })
        .collect();
    // G = est_0 · true_0⁻¹: the common offset view 0 carries.
    let common = merged.machine_from_view[0] * true_from_view[0].inverse();
    let mut errors = Vec::new();
    for (i, sim) in case.sims.iter().enumerate() {
        let est = merged.machine_from_view[i];
        let truth = common * true_from_view[i];
        for (p, t) in sim.cloud_in_scanner.points.iter().zip(&sim.truth) {
            if matches!(t, PointTruth::Part { .. }) {
                errors.push((est * p - truth * p).norm());
            }
        }
    }
    assert!(errors.len() > 5_000, "{} part points", errors.len());
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    errors.sort_by(f64::total_cmp);
    (rms, errors[errors.len() * 95 / 100])
}

#[test]
fn refinement_absorbs_a_half_degree_half_millimetre_calibration_drift() {
    let case = drifted_case();
    let plain = MergeConfig {
        refine: false,
        ..MergeConfig::default()
    };
    let refined = MergeConfig {
        refine: true,
        ..MergeConfig::default()
    };

    let unrefined = merge_views(
        &case.views,
        &case.scene.table,
        &case.machine_from_scanner_drifted,
        &plain,
    );
    let (rms_plain, p95_plain) = merge_error(&case, &unrefined);

    let merged = merge_views(
        &case.views,
        &case.scene.table,
        &case.machine_from_scanner_drifted,
        &refined,
    );
    let (rms, p95) = merge_error(&case, &merged);
    // Per view, how far each merge is from the consistent one (at the table
    // centre, and degrees): shows what refinement left over.
    let t: Vec<Isometry3> = case
        .sims
        .iter()
        .map(|s| {
            case.scene.table.home_from_scanner(
                &case.scene.machine_from_scanner,
                s.alpha_deg,
                s.beta_deg,
            )
        })
        .collect();
    let common = unrefined.machine_from_view[0] * t[0].inverse();
    let centre = case.scene.table.yaw_axis_point;
    for (i, truth) in t.iter().enumerate() {
        let ideal = common * truth;
        let off = |m: &Isometry3| {
            let d = ideal * m.inverse();
            (
                (d * centre - centre).norm(),
                d.rotation.angle().to_degrees(),
            )
        };
        eprintln!(
            "view {i}: kinematic {:?}, refined {:?} (mm, deg) from consistent",
            off(&unrefined.machine_from_view[i]),
            off(&merged.machine_from_view[i])
        );
    }
    eprintln!(
        "drifted calibration: without refinement rms {rms_plain:.3} mm (p95 {p95_plain:.3}), \
         with refinement rms {rms:.3} mm (p95 {p95:.3}); corrections {:?}",
        merged.corrections
    );

    // Control: the drift really is visible in a plain merge, the views
    // disagreeing by more than the noise…
    assert!(
        rms_plain > SIGMA_MM,
        "the drift should spoil an unrefined merge: rms {rms_plain} mm"
    );
    // …and refinement brings them within the scanner noise.
    assert!(rms <= SIGMA_MM, "refined merge rms {rms} mm");
    // View 0 is held fixed; the others moved.
    assert!(merged.corrections[0].0 < 1e-9 && merged.corrections[0].1 < 1e-9);
    assert!(merged.corrections[1..].iter().all(|&(mm, _)| mm > 0.05));
}

#[test]
fn refinement_leaves_a_correct_calibration_correct() {
    let case = drifted_case();
    let merged = merge_views(
        &case.views,
        &case.scene.table,
        &case.scene.machine_from_scanner,
        &MergeConfig {
            refine: true,
            ..MergeConfig::default()
        },
    );
    let (rms, p95) = merge_error(&case, &merged);
    eprintln!("true calibration, refined: rms {rms:.3} mm (p95 {p95:.3})");
    assert!(
        rms <= SIGMA_MM / 4.0,
        "refinement spoiled a good merge: rms {rms} mm"
    );
    assert!(p95 <= SIGMA_MM / 2.0, "p95 {p95} mm");
}
