//! The scan-to-damage sequence on generated ground truth (issue 3 bars):
//! simulated multi-view scans (σ = 0.3 mm along the ray, grazing dropout,
//! 0.5% reflections, the dark plate in view) of known parts with known damage
//! at a known pose, merged, cleaned, aligned with no initial guess, and the
//! damage extracted.

mod common;

use common::{classification, pose_error, true_depth, Case};
use mend_geometry::synth::scan::{part_pose_on_plate, PosedScene};
use mend_geometry::synth::{
    default_scan_plan, default_scene, standard_case, DamageCase, DamageKind, PartKind, PointTruth,
    ScannerModel,
};

pub fn run_case(
    part: PartKind,
    damage: DamageCase,
    yaw_deg: f64,
    tilt_deg: f64,
    seed: u64,
) -> Case {
    let damaged = standard_case(part, damage).expect("standard case");
    let mut scene = default_scene(damaged);
    scene.machine_from_nominal =
        part_pose_on_plate(&scene.part, &scene.table, yaw_deg, tilt_deg, [4.0, -3.0]);
    common::run_scene(scene, &ScannerModel::default(), seed)
}

fn check(
    name: &str,
    part: PartKind,
    damage: DamageCase,
    yaw: f64,
    tilt: f64,
    seed: u64,
    regions: usize,
) {
    // The die (4-fold) and the revolved part (axial) look the same turned:
    // their rotation is only defined up to that symmetry.
    let symmetric = matches!(part, PartKind::Die | PartKind::Revolved);
    let case = run_case(part, damage, yaw, tilt, seed);
    let (mean, rot) = pose_error(&case);
    let (recall, precision, truly, fp) = classification(&case, 0.05);
    eprintln!(
        "{name}: clean {} pts, pose mean {mean:.4} mm rot {rot:.4} deg, rms {:.3}, inliers {:.3}, regions {}, recall {recall:.4} precision {precision:.4} (truly {truly}, fp {fp})",
        case.result.clean_scan.len(),
        case.result.alignment.rms_mm,
        case.result.alignment.inlier_fraction,
        case.result.damage.regions.len()
    );
    assert!(mean <= 0.03, "{name}: mean placement error {mean} mm");
    if !symmetric {
        assert!(rot <= 0.05, "{name}: rotation error {rot} deg");
    }
    assert_eq!(case.result.damage.regions.len(), regions, "{name}: regions");
    if regions > 0 {
        assert!(recall >= 0.99, "{name}: recall {recall}");
        assert!(precision >= 0.95, "{name}: precision {precision}");
    }
}

#[test]
fn die_with_a_cavity() {
    check(
        "die/cavity",
        PartKind::Die,
        DamageCase::One(DamageKind::Cavity),
        37.0,
        4.0,
        11,
        1,
    );
}

#[test]
fn die_with_abrasion() {
    check(
        "die/abrasion",
        PartKind::Die,
        DamageCase::One(DamageKind::Abrasion),
        123.0,
        -6.0,
        12,
        1,
    );
}

#[test]
fn bracket_with_attrition() {
    check(
        "bracket/attrition",
        PartKind::Bracket,
        DamageCase::One(DamageKind::Attrition),
        250.0,
        8.0,
        13,
        1,
    );
}

#[test]
fn wedge_with_fracture() {
    check(
        "wedge/fracture",
        PartKind::Wedge,
        DamageCase::One(DamageKind::Fracture),
        300.0,
        2.0,
        14,
        1,
    );
}

#[test]
fn revolved_part_with_two_sites() {
    check(
        "revolved/two-sites",
        PartKind::Revolved,
        DamageCase::TwoSites,
        75.0,
        -9.0,
        15,
        2,
    );
}

#[test]
fn undamaged_part_has_no_false_regions() {
    check(
        "die/none",
        PartKind::Die,
        DamageCase::None,
        190.0,
        10.0,
        16,
        0,
    );
}

#[test]
#[ignore = "diagnostic: prints misclassified points"]
fn diagnose_cavity_misclassifications() {
    let case = match std::env::var("DIAG").as_deref() {
        Ok("abrasion") => run_case(
            PartKind::Die,
            DamageCase::One(DamageKind::Abrasion),
            123.0,
            -6.0,
            12,
        ),
        Ok("attrition") => run_case(
            PartKind::Bracket,
            DamageCase::One(DamageKind::Attrition),
            250.0,
            8.0,
            13,
        ),
        _ => run_case(
            PartKind::Die,
            DamageCase::One(DamageKind::Cavity),
            37.0,
            4.0,
            11,
        ),
    };
    let posed: Vec<PosedScene> = default_scan_plan()
        .iter()
        .map(|&(a, b)| PosedScene::new(&case.scene, a, b))
        .collect();
    let d = &case.result.damage;
    let anchor = case.scene.part.damages()[0].anchor;
    let nominal_from_machine = case.result.alignment.machine_from_nominal.inverse();
    let samples = &case.result.nominal_samples;
    let index = mend_geometry::cloud::PointIndex::new(&samples.points);
    for (ci, &raw) in case.result.clean_source.iter().enumerate() {
        let flagged = d.region_of[ci].is_some();
        let truly = matches!(case.truth[raw], PointTruth::Part { damaged: true });
        let p = nominal_from_machine * case.result.clean_scan.points[ci];
        let near = (p - anchor).norm() < 12.0;
        if near {
            let (j, _) = index.nearest(&p).unwrap();
            let n = nominal_from_machine.rotation
                * case.result.clean_scan.normals.as_ref().unwrap()[ci];
            let dev = n
                .dot(&samples.normals.as_ref().unwrap()[j])
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees();
            eprintln!(
                "ALL {} {} td {:.3} sm {:.3} raw {:.3} dev {:.1} r {:.2}",
                truly as u8,
                flagged as u8,
                true_depth(&case, ci, &posed),
                d.smoothed_depth_mm[ci],
                -d.signed_distance_mm[ci],
                dev,
                (p - anchor).norm()
            );
        }
        if flagged != truly {
            let p = nominal_from_machine * case.result.clean_scan.points[ci];
            eprintln!(
                "{} true_depth {:.3} signed {:.3} smoothed {:.3} r_from_anchor {:.2} z {:.2}",
                if truly { "FN" } else { "FP" },
                true_depth(&case, ci, &posed),
                d.signed_distance_mm[ci],
                d.smoothed_depth_mm[ci],
                ((p - anchor).xy()).norm(),
                p.z - anchor.z
            );
        }
    }
}
